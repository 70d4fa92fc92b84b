"""Trajectory learning scored against ground truth, with the peers, side by side.

    .venv/bin/python benchmarks/bench_trajectory.py [--maneuvers flip,loop,tictoc,airshow]
        [--n-demos 5] [--seed 0] [--data DIR] [--iters 10] [--json OUT.json]

For each maneuver: 5 human-like demos are flown in the full-effects simulator (or read
from ``DIR/<maneuver>`` if present), the intended trajectory is read from the
ground-truth sidecar (used here for scoring only, never by learning), and we report,
after the best time alignment to the intended trajectory (heli_torch.metrics):

* RMS position (m) / attitude (deg) error of: the learned trajectory (with the
  maneuver's prior knowledge from conf/prior_sets, and without), every demo, the naive
  time-normalised mean, tslearn's DTW barycenter averaging (DBA) and soft-DTW
  barycenter of the same demos;
* the position spread (RMS distance from the mean position) of learned and demos;
* the alignment error |tau_hat - tau_true| in hidden steps (median), where tau_true
  maps each frame's true nominal maneuver time to a hidden step through the learned
  trajectory's own time axis (DP alignment of the intended trajectory onto it);
* the wall time of learning (EM + alignment, after the data are loaded).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from heli_torch.data import load_demos, read_ground_truth
from heli_torch.dynamics import CrudeModel
from heli_torch.dynamics.identify import load_params
from heli_torch.geometry import quat_normalize
from heli_torch.inference.em import learn_trajectory
from heli_torch.inference.priors import prior_from_dict
from heli_torch.inference.trajectory import TrajectoryLearningConfig, initial_alignment, interpolate_demos_on_grid
from heli_torch.metrics import aligned_error, position_spread, resample

ROOT = Path(__file__).resolve().parents[1]


def _demos(maneuver: str, n: int, seed: int, data: Path):
    root = data / maneuver
    if not (root / "meta" / "info.json").exists():
        from heli_torch.data.make_demos import make_demos

        t0 = time.perf_counter()
        make_demos(maneuver=maneuver, n_demos=n, root=root, seed=seed)
        print(f"  flew {n} {maneuver} demos in {time.perf_counter() - t0:.1f} s -> {root}")
    return root


def _tslearn_peers(series: list[np.ndarray], length: int) -> dict[str, np.ndarray]:
    from tslearn.barycenters import dtw_barycenter_averaging, softdtw_barycenter

    out = {}
    X = [s for s in series]
    t0 = time.perf_counter()
    out["DBA (tslearn)"] = dtw_barycenter_averaging(X, barycenter_size=length, max_iter=10, tol=1e-4)
    out["_t_DBA (tslearn)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    out["soft-DTW barycenter (tslearn)"] = softdtw_barycenter(X, gamma=1.0, max_iter=30, init=out["DBA (tslearn)"])
    out["_t_soft-DTW barycenter (tslearn)"] = time.perf_counter() - t0
    return out


def _as_state(a: np.ndarray) -> torch.Tensor:
    x = torch.as_tensor(a, dtype=torch.float64).clone()
    x[:, 6:10] = quat_normalize(x[:, 6:10])
    return x


def _alignment_error(learned, demos, tens, fps_demo) -> float:
    """median |tau_hat - tau_true| (hidden steps)."""
    intended = tens["intended_state"].double()
    T = learned.state.shape[0]
    Ti = intended.shape[0]
    # map by attitude (drift-free): the learned trajectory may sit metres away from the
    # intended one in position (unidentifiable mean drift) while its timing is right
    al = aligned_error(learned.state, intended, attitude_weight_m_per_rad=20.0)
    hidden_of_intended = al["tau"].double() * (T - 1) / (2 * (Ti - 1))  # intended frame -> hidden step
    errs = []
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        s = tens["time_warp"][k, :n].double().numpy() * fps_demo  # intended frame index of each demo frame
        tau_true = np.interp(s, np.arange(Ti), hidden_of_intended.numpy())
        errs.append(np.abs(learned.tau[k, :n].double().numpy() - tau_true))
    return float(np.median(np.concatenate(errs)))


def _consensus_alignment_error(learned, demos, tens, fps_demo) -> float:
    """median over demos and nominal times s of |tau_k(s) - mean_l tau_l(s)| (hidden
    steps): frames flown at the same true maneuver time should map to one hidden step,
    whatever the hidden trajectory's own time axis."""
    ends = [float(tens["time_warp"][k, int(demos.lengths[k]) - 1]) for k in range(len(demos))]
    grid = np.linspace(0.0, min(ends), 400)
    taus = []
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        s = tens["time_warp"][k, :n].double().numpy()
        taus.append(np.interp(grid, s, learned.tau[k, :n].double().numpy()))
    taus = np.stack(taus)
    return float(np.median(np.abs(taus - taus.mean(0, keepdims=True))))


def run(maneuver: str, args) -> dict:
    root = _demos(maneuver, args.n_demos, args.seed, Path(args.data))
    demos = load_demos(root)
    tens, meta = read_ground_truth(root)
    intended = tens["intended_state"].double()
    model = CrudeModel(load_params(ROOT / "conf" / "identified" / "sim_crude.json"))
    prior_file = ROOT / "conf" / "prior_sets" / f"{maneuver}.yaml"
    priors = OmegaConf.to_container(OmegaConf.load(prior_file)) if prior_file.exists() else []
    rows = {}
    learned = {}
    for label, pri in (("learned (with prior)", priors), ("learned (no prior)", [])):
        if label == "learned (with prior)" and not priors:
            continue
        cfg = TrajectoryLearningConfig(max_iters=args.iters, priors=[prior_from_dict(p) for p in pri])
        t0 = time.perf_counter()
        res = learn_trajectory(demos.state, demos.action, demos.lengths, demos.dt, model, cfg)
        dt_learn = time.perf_counter() - t0
        e = aligned_error(res.state, intended)
        rows[label] = {"rms_pos": e["rms_pos"], "rms_att_deg": e["rms_att_deg"], "spread": position_spread(res.state),
                       "time_s": dt_learn, "iterations": len(res.objective),
                       "align_err_median": _alignment_error(res, demos, tens, demos.fps),
                       "align_err_consensus": _consensus_alignment_error(res, demos, tens, demos.fps)}  # fmt: skip
        learned[label] = res
    demo_rows = []
    series = []
    for k in range(len(demos)):
        d = demos.state[k, : int(demos.lengths[k])]
        e = aligned_error(d, intended)
        demo_rows.append({"rms_pos": e["rms_pos"], "rms_att_deg": e["rms_att_deg"], "spread": position_spread(d), "frames": int(demos.lengths[k])})
        series.append(d.numpy())
    res0 = next(iter(learned.values()))
    T = res0.state.shape[0]
    tau0 = initial_alignment(demos.lengths, T, demos.state.shape[1])
    xs, _ = interpolate_demos_on_grid(demos.state, tau0, demos.lengths, T)
    naive = xs.mean(0)
    naive[:, 6:10] = quat_normalize(naive[:, 6:10])
    e = aligned_error(naive, intended)
    rows["naive time-normalised mean"] = {"rms_pos": e["rms_pos"], "rms_att_deg": e["rms_att_deg"], "spread": position_spread(naive)}
    if not args.no_tslearn:
        n_mean = int(demos.lengths.double().mean())
        # tslearn works on one rate; subsample long demos to keep its O(N^2) DTW tractable
        step = max(1, n_mean // 600)
        peers = _tslearn_peers([s[::step] for s in series], n_mean // step)
        for name, bary in peers.items():
            if name.startswith("_t_"):
                continue
            b = _as_state(bary)
            e = aligned_error(resample(b, n_mean), intended)
            rows[name] = {"rms_pos": e["rms_pos"], "rms_att_deg": e["rms_att_deg"], "spread": position_spread(b), "time_s": peers["_t_" + name]}
    mean_demo = float(np.mean([r["rms_pos"] for r in demo_rows]))
    best_demo = float(np.min([r["rms_pos"] for r in demo_rows]))
    return {"maneuver": maneuver, "rows": rows, "demos": demo_rows, "mean_demo_rms_pos": mean_demo, "best_demo_rms_pos": best_demo,
            "intended_spread": position_spread(intended), "hidden_steps": T, "demo_frames": [int(v) for v in demos.lengths]}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maneuvers", default="flip,loop,tictoc,airshow")
    ap.add_argument("--n-demos", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--data", default=str(ROOT / "outputs" / "bench_demos"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--no-tslearn", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    results = []
    for m in args.maneuvers.split(","):
        print(f"== {m}")
        r = run(m, args)
        results.append(r)
        print(f"  demos: {len(r['demo_frames'])} x {r['demo_frames']} frames; hidden steps {r['hidden_steps']}; intended spread {r['intended_spread']:.2f} m")
        print(f"  {'':34s} {'RMS pos (m)':>11s} {'RMS att (deg)':>13s} {'spread (m)':>10s} {'time (s)':>9s} {'align med':>9s} {'consensus':>9s}")
        for name, row in r["rows"].items():
            print(f"  {name:34s} {row['rms_pos']:11.2f} {row['rms_att_deg']:13.1f} {row['spread']:10.2f} "
                  f"{row.get('time_s', float('nan')):9.1f} {row.get('align_err_median', float('nan')):9.2f} {row.get('align_err_consensus', float('nan')):9.2f}")  # fmt: skip
        for k, row in enumerate(r["demos"]):
            print(f"  {'demo ' + str(k):34s} {row['rms_pos']:11.2f} {row['rms_att_deg']:13.1f} {row['spread']:10.2f}")
        for name, row in r["rows"].items():
            if name.startswith("learned"):
                print(f"  {name}: {row['rms_pos'] / r['mean_demo_rms_pos']:.2f} x mean demo, {row['rms_pos'] / r['best_demo_rms_pos']:.2f} x best demo")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
