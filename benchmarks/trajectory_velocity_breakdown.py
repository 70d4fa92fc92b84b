#!/usr/bin/env python
"""Where a learned trajectory loses velocity against the truth (scoring only).

For one case of ``bench_trajectory.py`` (family/maneuver, demos flown once into
``--data``) and train.py's learning options with overrides (``--override '{"drift": false}'``):

* the learned trajectory, the demos averaged per hidden step under the *learned*
  alignment (drift removed: how good the alignment alone is), and the oracle mean at
  true timing: RMS position / velocity / attitude errors (``bench_trajectory._errors``);
* the velocity error per tenth of the maneuver, learned against oracle;
* per demo, how far its frames sit from the demos' median on the learned time axis
  (at equal true maneuver time), per tenth.

    .venv/bin/python benchmarks/trajectory_velocity_breakdown.py hard flip
    .venv/bin/python benchmarks/trajectory_velocity_breakdown.py hard flip --override '{"drift": false}'
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_trajectory as bt  # noqa: E402

from heli_torch.geometry import quat_normalize  # noqa: E402
from heli_torch.inference.em import learn_trajectory  # noqa: E402
from heli_torch.metrics import aligned_error, resample  # noqa: E402
from heli_torch.workflows.train import learning_config, load_prior_sets, resolve_priors, select_model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("family")
    ap.add_argument("maneuver")
    ap.add_argument("--data", default=str(bt.ROOT / "outputs" / "bench_demos"))
    ap.add_argument("--override", default="{}", help="JSON of learning options (train.py learning.*)")
    ap.add_argument("--iters", type=int, default=10)
    a = ap.parse_args()
    torch.set_num_threads(1)
    args = argparse.Namespace(data=a.data, n_demos=5, seed=0)
    case = bt._sim_case(a.family, a.maneuver, args)
    demos, intended = case["demos"], case["intended"]
    model, _ = select_model({"params": str(bt.ROOT / "conf/identified/sim_crude.json")}, demos, torch.float64,
                            bt.ROOT / "conf/identified/sim_crude.json")  # fmt: skip
    priors = resolve_priors("auto", [case["task"]], load_prior_sets(bt.ROOT / "conf/prior_sets"))
    cfg = learning_config({"max_iters": a.iters, **json.loads(a.override)}, priors, torch.float64)
    res = learn_trajectory(demos.state, demos.action, demos.lengths, demos.dt, model, cfg)
    T, K = res.state.shape[0], len(demos)
    acc = torch.zeros(T, 13, dtype=torch.float64)
    cnt = torch.zeros(T, 1, dtype=torch.float64)
    for k in range(K):
        nk = int(demos.lengths[k])
        tau = res.tau[k, :nk]
        x = demos.state[k, :nk].double().clone()
        x[:, 0:3] -= res.drift[k, tau]
        q = x[:, 6:10]
        x[:, 6:10] = torch.where((q * res.state[tau, 6:10]).sum(-1, keepdim=True) < 0, -q, q)
        acc.index_add_(0, tau, x)
        cnt.index_add_(0, tau, torch.ones(nk, 1, dtype=torch.float64))
    ok = cnt[:, 0] > 0
    am = acc[ok] / cnt[ok]
    am[:, 6:10] = quat_normalize(am[:, 6:10])
    oracle = bt._oracle_mean(case)
    rows = {"learned": res.state, "aligned mean (learned alignment)": am, "oracle: mean at true timing": oracle}
    print(f"== {a.family}/{a.maneuver} {a.override}")
    for k_, v in rows.items():
        e = bt._errors(v, intended)
        print(f"  {k_:34s} pos {e['rms_pos']:.3f} m  vel {e['rms_vel']:.3f} m/s  att {e['rms_att_deg']:.2f} deg")
    nI, fps = intended.shape[0], case["truth_fps"]

    def vel_err(x):
        xi = resample(x, nI) if abs(x.shape[0] - nI) > 1 else x
        al = aligned_error(xi, intended)
        return (resample(xi, 2 * (nI - 1) + 1)[al["tau"], 3:6] - intended[:, 3:6]).norm(dim=-1)

    eL, eO = vel_err(res.state), vel_err(oracle)
    print("  from (s)   learned vel   oracle vel   |v_true|   |w_true|")
    for s in np.array_split(np.arange(nI), 10):
        print(f"  {s[0] / fps:7.1f}   {eL[s].pow(2).mean().sqrt():10.3f}   {eO[s].pow(2).mean().sqrt():10.3f}"
              f"   {intended[s, 3:6].norm(dim=-1).mean():8.2f}   {intended[s, 10:13].norm(dim=-1).mean():8.2f}")  # fmt: skip
    g = np.linspace(0, nI / fps - 0.05, 200)
    H = np.stack([np.interp(g, case["true_s"][k], res.tau[k, : int(demos.lengths[k])].double().numpy() * res.dt) for k in range(K)])
    off = np.abs(H - np.median(H, 0))
    print("  from (s)   per demo: largest offset from the demos' median on the learned time axis (s)")
    for s in np.array_split(np.arange(200), 10):
        print(f"  {g[s[0]]:7.1f}   " + " ".join(f"{off[k, s].max():.2f}" for k in range(K)))


if __name__ == "__main__":
    main()
