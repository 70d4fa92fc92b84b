"""Trajectory learning scored against ground truth, beside its peers, on three families of demos.

    .venv/bin/python benchmarks/bench_trajectory.py [--families default,hard,foreign]
        [--maneuvers flip,loop,racetrack] [--n-demos 5] [--seed 0] [--iters 10]
        [--variant LABEL:KEY=VAL[,KEY=VAL...] ...] [--set KEY=VAL ...] [--json OUT.json]
    .venv/bin/python benchmarks/bench_trajectory.py --alignment-step --maneuvers airshow

Families: ``default`` (demos flown in the full-effects simulator by the default human-like
pilots, conf/pilot/default.yaml), ``hard`` (the same simulator, conf/pilot/hard.yaml:
durations 0.8-1.2x, rate varying up to +-35 % within a flight, delays 40-120 ms, gains
+-20 %, drift a random walk of 0.3 m/sqrt(s)) and ``foreign`` (recordings written outside
this project, ``--foreign DIR``, default ../shared/foreign/racetrack with its
``racetrack.truth.npz``). Simulated demos are flown once into ``--data/<family>/<maneuver>``
and reused. The truth (the intended trajectory, each frame's true nominal time) is read
for scoring only; learning never sees it.

For each case, against the intended trajectory after the best time alignment
(:func:`heli_torch.metrics.aligned_error`; RMS position m, velocity m/s, attitude deg):

* ``learned``: ``learn_trajectory`` as ``train.py`` runs it by default (the model
  ``train.py`` picks for the dataset, the maneuver's prior set of conf/prior_sets when
  there is one), and each ``--variant`` (config overrides, for ablations);
* ``oracle: mean at true timing``: the demos averaged at equal true nominal time (needs
  the truth: a bound no learner that only sees the demos can be expected to beat by much);
* ``time-normalised mean`` (each demo stretched linearly to one length), tslearn's ``DBA``
  on positions and on the full state (standardised per channel), and tslearn's soft-DTW
  barycenter (full state, initialised at that DBA);
* the demos (mean, best, worst);
* with ``--true-alignment``, ``learned at the true alignment (oracle)``: the same learning
  with every demo's alignment held at its true timing, which separates the error that
  better alignment could remove from what the smoother and model leave.

And the timing: frames flown at the same true time should land at one point of the
estimated time axis (:func:`heli_torch.metrics.timing_disagreement`: median and worst
seconds apart): for the learned alignments, the linear stretch they start from, and two
oracles that align each demo straight to the true intended trajectory by DTW (on
velocity; on position and velocity).

``--alignment-step`` times one EM alignment step (cost + DP) on the maneuver's demos at the
initial hidden trajectory, side by side: the dense ``K x N x T`` cost with the DP
restricted to the band, the banded cost on the same band, and the banded cost on the
narrow band the adaptive schedule uses from the second step on; all must agree.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch.data import load_demos, read_ground_truth
from heli_torch.geometry import quat_normalize
from heli_torch.inference.em import learn_trajectory
from heli_torch.inference.trajectory import TrajectoryLearningConfig, hidden_steps, initial_alignment, interpolate_demos_on_grid
from heli_torch.metrics import aligned_error, resample, timing_disagreement
from heli_torch.workflows.train import learning_config, load_prior_sets, resolve_priors, select_model

FOREIGN = ROOT.parent / "shared" / "foreign" / "racetrack"


# ----------------------------------------------------------------------------- cases


def _sim_case(family: str, maneuver: str, args) -> dict:
    """Demos of ``maneuver`` flown by the ``family`` pilots (flown once, then reused)."""
    root = Path(args.data) / family / maneuver
    if not (root / "meta" / "info.json").exists():
        from heli_torch.workflows.make_demos import make_demos

        pilot = {k: v for k, v in (OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "pilot" / f"{family}.yaml")) or {}).items() if v is not None}
        t0 = time.perf_counter()
        make_demos(maneuver=maneuver, n_demos=args.n_demos, root=root, seed=args.seed, pilot=pilot)
        print(f"  flew {args.n_demos} {maneuver} demos ({family} pilots) in {time.perf_counter() - t0:.1f} s -> {root}")
    demos = load_demos(root)
    tens, _ = read_ground_truth(root)
    s = [tens["time_warp"][k, : int(demos.lengths[k])].double().numpy() for k in range(len(demos))]
    return {"name": f"{family}/{maneuver}", "root": root, "demos": demos, "intended": tens["intended_state"].double(), "true_s": s,
            "truth_fps": demos.fps, "task": maneuver}  # fmt: skip


def _foreign_case(root: Path) -> dict:
    demos = load_demos(root)
    truth = np.load(str(root).rstrip("/") + ".truth.npz")
    s = [np.asarray(truth[f"demo{k}_s"], dtype=np.float64) for k in range(len(demos))]
    return {"name": f"foreign/{root.name}", "root": root, "demos": demos, "intended": torch.as_tensor(truth["gt_state"], dtype=torch.float64),
            "true_s": s, "truth_fps": 50.0, "task": sorted(set(demos.tasks))[0]}  # fmt: skip


# ----------------------------------------------------------------------------- rows


def _errors(x: torch.Tensor, intended: torch.Tensor) -> dict:
    n = intended.shape[0]
    e = aligned_error(resample(x, n) if abs(x.shape[0] - n) > 1 else x, intended)
    return {"rms_pos": e["rms_pos"], "rms_vel": e["rms_vel"], "rms_att_deg": e["rms_att_deg"]}


def _as_state(a: np.ndarray) -> torch.Tensor:
    x = torch.as_tensor(a, dtype=torch.float64).clone()
    x[:, 6:10] = quat_normalize(x[:, 6:10])
    return x


def _oracle_mean(case) -> torch.Tensor:
    """The demos averaged at equal true nominal time, on the truth's frames."""
    demos, intended = case["demos"], case["intended"]
    g = np.arange(intended.shape[0]) / case["truth_fps"]
    acc = torch.zeros(len(g), 13, dtype=torch.float64)
    cnt = torch.zeros(len(g), 1, dtype=torch.float64)
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        s = case["true_s"][k]
        x = torch.stack([torch.as_tensor(np.interp(g, s, demos.state[k, :n, c].double().numpy())) for c in range(13)], -1)
        q = quat_normalize(x[:, 6:10])
        x[:, 6:10] = torch.where((q * intended[:, 6:10]).sum(-1, keepdim=True) < 0, -q, q)
        ok = torch.as_tensor((g >= s[0]) & (g <= s[-1]))
        acc[ok] += x[ok]
        cnt[ok] += 1
    z = acc / cnt.clamp(min=1)
    z[:, 6:10] = quat_normalize(z[:, 6:10])
    return z


def _peers(case) -> dict:
    """tslearn's DBA (positions; full state standardised) and soft-DTW barycenter."""
    from tslearn.barycenters import dtw_barycenter_averaging, softdtw_barycenter

    demos = case["demos"]
    series = [demos.state[k, : int(demos.lengths[k])].double().numpy() for k in range(len(demos))]
    n_mean = int(demos.lengths.double().mean())
    step = max(1, n_mean // 600)  # tslearn's DTW is O(N^2) per pair: subsample long demos
    sub = [s[::step] for s in series]
    allf = np.concatenate(series)
    mu, sd = allf.mean(0), allf.std(0) + 1e-9
    out = {}
    t0 = time.perf_counter()
    pos = dtw_barycenter_averaging([s[:, 0:3] for s in sub], barycenter_size=n_mean // step, max_iter=10, tol=1e-4)
    t_pos = time.perf_counter() - t0
    # positions alone: velocity by differences, attitude and rates unknown (scored on positions)
    out["DBA on positions (tslearn)"] = (pos, t_pos)
    t0 = time.perf_counter()
    full = dtw_barycenter_averaging([(s - mu) / sd for s in sub], barycenter_size=n_mean // step, max_iter=10, tol=1e-4)
    out["DBA on the full state (tslearn)"] = (full * sd + mu, time.perf_counter() - t0)
    t0 = time.perf_counter()
    soft = softdtw_barycenter([(s - mu) / sd for s in sub], gamma=1.0, max_iter=30, init=full)
    out["soft-DTW barycenter (tslearn)"] = (soft * sd + mu, time.perf_counter() - t0)
    return out


def _dtw_to_truth(case, **weights) -> list[np.ndarray]:
    """Each demo aligned by DTW straight onto the true intended trajectory: the truth time (s)
    matched to every frame (an oracle alignment)."""
    demos, intended = case["demos"], case["intended"]
    Ti = intended.shape[0]
    out = []
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        al = aligned_error(intended, demos.state[k, :n].double(), band=0.1, **weights)
        out.append(al["tau"].double().numpy() * (Ti - 1) / (2 * (n - 1)) / case["truth_fps"])
    return out


def _learn(case, overrides: dict, args) -> dict:
    """One learning run as train.py would do it, scored."""
    demos = case["demos"]
    overrides = dict(overrides)
    choice = overrides.pop("model", args.model)  # a variant's model=...: auto, identified (on the demos, always) or a file
    default = None if choice == "identified" else ROOT / "conf" / "identified" / "sim_crude.json"
    model, mreport = select_model({"params": "auto"} if choice in ("auto", "identified") else {"params": choice}, demos, torch.float64,
                                  default)  # fmt: skip
    priors = resolve_priors("auto", [case["task"]], load_prior_sets(ROOT / "conf" / "prior_sets"))
    cfg = learning_config({"max_iters": args.iters, **overrides}, priors, torch.float64)
    t0 = time.perf_counter()
    res = learn_trajectory(demos.state, demos.action, demos.lengths, demos.dt, model, cfg)
    t = time.perf_counter() - t0
    row = _errors(res.state, case["intended"])
    times = [res.tau[k, : int(demos.lengths[k])].double().numpy() * res.dt for k in range(len(demos))]
    med, worst = timing_disagreement(times, case["true_s"])
    row.update({"time_s": t, "align_med_s": med, "align_worst_s": worst, "iterations": len(res.objective),
                "model": mreport.get("chosen"), "priors": [p["kind"] for p in priors]})  # fmt: skip
    return row


def _true_tau(case, T: int, max_step: int) -> torch.Tensor:
    """Every frame's hidden step from its true nominal time (the truth; an oracle): the true
    times mapped linearly onto the hidden axis, rounded to a path the DP could take (first
    frame at 0, last at T - 1, steps 1..max_step)."""
    demos = case["demos"]
    K, N = demos.state.shape[:2]
    lo = min(float(s[0]) for s in case["true_s"])
    hi = max(float(s[-1]) for s in case["true_s"])
    tau = torch.full((K, N), -1, dtype=torch.long)
    for k in range(K):
        n = int(demos.lengths[k])
        t = np.rint((np.asarray(case["true_s"][k], dtype=np.float64) - lo) / (hi - lo) * (T - 1)).astype(np.int64)
        t[0], t[-1] = 0, T - 1
        for j in range(1, n):  # forward: steps of 1..max_step
            t[j] = min(max(t[j], t[j - 1] + 1), t[j - 1] + max_step)
        t[-1] = T - 1
        for j in range(n - 2, -1, -1):  # backward: the end reached, steps still 1..max_step
            t[j] = max(min(t[j], t[j + 1] - 1), t[j + 1] - max_step)
        tau[k, :n] = torch.as_tensor(t)
    return tau


def _learn_at_true_alignment(case, overrides: dict, args) -> dict:
    """``learn_trajectory`` with every demo's alignment held at the truth (the alignment step
    returns it unchanged): the error left when the timing is perfect, i.e. what the smoother,
    the model, the bias and the drift make of perfectly aligned demos. A bound on what
    better alignment alone could bring; it reads the truth, so it is a diagnostic only."""
    import heli_torch.inference.em as em

    demos = case["demos"]
    d = TrajectoryLearningConfig()  # the learned rows' factor and max_step (the tau must fit em's grid)
    fixed = _true_tau(case, hidden_steps(demos.lengths, d.factor), d.max_step)
    saved = em.initial_alignment, em.hard_alignment_step
    em.initial_alignment = lambda lengths, T_, N_: fixed.clone()
    em.hard_alignment_step = lambda *a, **k: type("Fixed", (), {"tau": fixed.clone()})()
    try:
        return _learn(case, {**overrides, "alignment": "hard", "factor": d.factor, "max_step": d.max_step}, args)
    finally:
        em.initial_alignment, em.hard_alignment_step = saved


def run_case(case, args) -> dict:
    demos, intended = case["demos"], case["intended"]
    rows: dict[str, dict] = {}
    variants = [("learned", {})] + [(lab, ov) for lab, ov in args.variants]
    for label, ov in variants:
        rows[label] = _learn(case, {**args.overrides, **ov}, args)
        r = rows[label]
        print(f"  {label}: {r['rms_pos']:.3f} m, {r['time_s']:.1f} s, timing {r['align_med_s']:.3f} / {r['align_worst_s']:.2f} s", flush=True)
    if args.true_alignment:
        label = "learned at the true alignment (oracle)"
        rows[label] = r = _learn_at_true_alignment(case, args.overrides, args)
        print(f"  {label}: {r['rms_pos']:.3f} m, timing {r['align_med_s']:.3f} / {r['align_worst_s']:.2f} s", flush=True)
    rows["oracle: mean at true timing"] = _errors(_oracle_mean(case), intended)
    K, N = demos.state.shape[:2]
    T = hidden_steps(demos.lengths, TrajectoryLearningConfig().factor)
    tau0 = initial_alignment(demos.lengths, T, N)
    xs, inside = interpolate_demos_on_grid(demos.state.double(), tau0, demos.lengths, T)
    naive = xs.mean(0)
    naive[:, 6:10] = quat_normalize(naive[:, 6:10])
    rows["time-normalised mean"] = _errors(naive, intended)
    if not args.no_tslearn:
        for name, (bary, t) in _peers(case).items():
            if bary.shape[1] == 3:
                e = aligned_error(resample(torch.as_tensor(np.concatenate([bary, np.tile([0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0], (len(bary), 1))], 1)),
                                           intended.shape[0]), intended, attitude_weight_m_per_rad=0.0)  # fmt: skip
                rows[name] = {"rms_pos": e["rms_pos"], "rms_vel": float("nan"), "rms_att_deg": float("nan"), "time_s": t}
            else:
                rows[name] = {**_errors(_as_state(bary), intended), "time_s": t}
    d = [_errors(demos.state[k, : int(demos.lengths[k])].double(), intended) for k in range(K)]
    for key in ("rms_pos", "rms_vel", "rms_att_deg"):
        vals = [r[key] for r in d]
        rows.setdefault("demos (mean)", {})[key] = float(np.mean(vals))
        rows.setdefault("demos (best)", {})[key] = float(np.min(vals))
        rows.setdefault("demos (worst)", {})[key] = float(np.max(vals))
    timing = {"learned": (rows["learned"]["align_med_s"], rows["learned"]["align_worst_s"])}
    lin = [tau0[k, : int(demos.lengths[k])].double().numpy() / (2 * demos.fps) for k in range(K)]
    timing["linear stretch (initial)"] = timing_disagreement(lin, case["true_s"])
    timing["oracle: DTW to the truth, velocity"] = timing_disagreement(
        _dtw_to_truth(case, position_weight=0.0, attitude_weight_m_per_rad=0.0, velocity_weight_s=1.0), case["true_s"])
    timing["oracle: DTW to the truth, position + velocity"] = timing_disagreement(
        _dtw_to_truth(case, attitude_weight_m_per_rad=0.0, velocity_weight_s=1.0), case["true_s"])
    return {"case": case["name"], "rows": rows, "timing": timing, "demo_frames": [int(v) for v in demos.lengths], "hidden_steps": T}


def _print(r) -> None:
    print(f"== {r['case']}: {len(r['demo_frames'])} demos of {min(r['demo_frames'])}-{max(r['demo_frames'])} frames, {r['hidden_steps']} hidden steps")
    print(f"  {'':44s} {'pos (m)':>8s} {'vel (m/s)':>9s} {'att (deg)':>9s} {'time (s)':>8s}")
    for name, row in r["rows"].items():
        print(f"  {name:44s} {row['rms_pos']:8.3f} {row['rms_vel']:9.3f} {row['rms_att_deg']:9.2f} {row.get('time_s', float('nan')):8.1f}")
    print("  timing: frames of equal true time, seconds apart on the estimated axis (median / worst)")
    for name, (m, w) in r["timing"].items():
        print(f"    {name:52s} {m:6.3f} / {w:5.2f}")
    L, o = r["rows"]["learned"], r["rows"]["oracle: mean at true timing"]
    dm = r["rows"]["demos (mean)"]
    print(f"  learned: pos {L['rms_pos'] / o['rms_pos']:.2f}x the oracle, vel {L['rms_vel'] / dm['rms_vel']:.2f}x and att "
          f"{L['rms_att_deg'] / dm['rms_att_deg']:.2f}x the mean demo's")  # fmt: skip


def _parse_kv(items: str) -> dict:
    out = {}
    for item in filter(None, items.split(",")):
        key, sep, val = item.partition("=")
        if not sep:
            raise SystemExit(f"{item!r}: expected KEY=VALUE")
        out[key] = OmegaConf.to_container(OmegaConf.create(f"v: {val}"))["v"]
    return out


def alignment_step(maneuver: str, args) -> None:
    """Time one alignment step three ways (module docstring) and check they agree."""
    from heli_torch.dynamics import CrudeModel
    from heli_torch.dynamics.identify import load_params
    from heli_torch.inference.alignment import hard_align
    from heli_torch.inference.em import _hard_alignment_step
    from heli_torch.inference.trajectory import Layout, TrajectoryLearningConfig, alignment_cost, initial_hidden, observed_bias

    demos = _sim_case("default", maneuver, args)["demos"]
    model = CrudeModel(load_params(ROOT / "conf" / "identified" / "sim_crude.json"))
    K, N, _ = demos.state.shape
    cfg = TrajectoryLearningConfig()
    T = hidden_steps(demos.lengths, cfg.factor)
    layout = Layout(K)
    mask = torch.arange(N)[None] < demos.lengths[:, None]
    gam = observed_bias(model, demos.state, demos.action, demos.dt, mask)
    tau0 = initial_alignment(demos.lengths, T, N)
    z = initial_hidden(demos.state, demos.action, gam, tau0, demos.lengths, T, layout)
    var = torch.cat([torch.as_tensor(v, dtype=torch.float64).reshape(-1) ** 2 for v in
                     (cfg.sigma_obs_state, [cfg.sigma_obs_control] * 4, cfg.sigma_obs_bias)])  # fmt: skip
    log_d = torch.log(torch.full((K, 3), 1 / 3, dtype=torch.float64))
    band = max(int(round(cfg.band * T)), 6)
    band_min = max(int(round(cfg.band_min * T)), 24)
    print(f"== {maneuver}: K={K}, N_max={N}, T={T}; band +-{band} (first step), +-{band_min} (adaptive floor)")

    def dense():
        C = alignment_cost(z, demos.state, demos.action, gam, var, layout)
        return hard_align(C, log_d, demos.lengths, start="fixed", end="fixed", band=band, band_center=tau0.clamp(min=0))

    t0 = time.perf_counter()
    ref = dense()
    t_dense = time.perf_counter() - t0
    t0 = time.perf_counter()
    wide = _hard_alignment_step(z, demos.state, demos.action, gam, var, layout, tau0, log_d, demos.lengths, band)
    t_wide = time.perf_counter() - t0
    t0 = time.perf_counter()
    narrow = _hard_alignment_step(z, demos.state, demos.action, gam, var, layout, ref.tau, log_d, demos.lengths, band_min)
    t_narrow = time.perf_counter() - t0
    gb = lambda w: K * N * w * 9 / 1e9  # noqa: E731  cost (float64) + int8 choices
    print(f"  dense cost + banded DP   {t_dense:7.2f} s  cost+choices {gb(T):6.2f} GB   (1.00x)")
    print(f"  banded cost, same band   {t_wide:7.2f} s  cost+choices {gb(2 * band + 1):6.2f} GB   ({t_wide / t_dense:.2f}x)  same tau: {torch.equal(wide.tau, ref.tau)}")
    print(f"  banded cost, narrow band {t_narrow:7.2f} s  cost+choices {gb(2 * band_min + 1):6.2f} GB   ({t_narrow / t_dense:.2f}x)  same tau: {torch.equal(narrow.tau, ref.tau)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="default,hard,foreign")
    ap.add_argument("--maneuvers", default="flip,loop,racetrack")
    ap.add_argument("--foreign", default=str(FOREIGN), help="a foreign dataset with DIR.truth.npz beside it (gt_state, demo{k}_s)")
    ap.add_argument("--model", default="auto", help="model.params as train.py takes it (default auto, as train.py)")
    ap.add_argument("--n-demos", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--data", default=str(ROOT / "outputs" / "bench_demos"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-tslearn", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="learning override for every learned row")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL:KEY=VAL,...", help="an extra learned row (ablation); model=auto|identified|FILE picks its dynamics model")
    ap.add_argument("--alignment-step", action="store_true", help="time one alignment step: dense vs banded cost")
    ap.add_argument("--true-alignment", action="store_true",
                    help="an extra row: learning with every demo's alignment held at the truth (an oracle: what is left "
                         "when the timing is perfect)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.overrides = _parse_kv(",".join(args.set))
    args.variants = []
    for v in args.variant:
        label, sep, kv = v.partition(":")
        if not sep:
            raise SystemExit(f"--variant {v!r}: expected LABEL:KEY=VAL,...")
        args.variants.append((label, _parse_kv(kv)))
    if args.alignment_step:
        for m in args.maneuvers.split(","):
            alignment_step(m, args)
        return
    results = []
    for fam in args.families.split(","):
        if fam == "foreign":
            root = Path(args.foreign)
            if not (root / "meta" / "info.json").exists():
                print(f"== foreign: {root} not found, skipped")
                continue
            cases = [lambda root=root: _foreign_case(root)]
        else:
            cases = [lambda fam=fam, m=m: _sim_case(fam, m, args) for m in args.maneuvers.split(",")]
        for make in cases:
            case = make()
            print(f"== {case['name']}", flush=True)
            r = run_case(case, args)
            _print(r)
            results.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
