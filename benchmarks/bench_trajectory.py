"""Trajectory learning scored against ground truth, with the peers, side by side.

    .venv/bin/python benchmarks/bench_trajectory.py [--maneuvers flip,loop,tictoc,airshow]
        [--n-demos 5] [--seed 0] [--data DIR] [--iters 10] [--json OUT.json] [--set KEY=VALUE ...]
    .venv/bin/python benchmarks/bench_trajectory.py --alignment-step --maneuvers airshow

``--alignment-step`` times one EM alignment step (cost + DP) on the maneuver's demos at
the initial hidden trajectory, side by side in one process: the dense ``K x N x T``
cost with the DP restricted to the band (the previous implementation), the banded
cost on the same band, and the banded cost on the narrow band the adaptive schedule
uses from the second step on; it checks that all three return the same alignment.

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
  "consensus" (frames of equal nominal time should share a hidden step, whatever the
  learned time axis), the same with each demo's constant offset removed ("- offset":
  a per-demo lag would show as the difference), and the floor of the truth-based
  error: the median |j_state - j_nominal| (in hidden steps) of each demo's *true*
  states aligned directly onto the intended trajectory by the same DP, i.e. how well
  nominal time can be read off the states at all (pilot timing errors, hovers);
* how low "consensus" can go from states: the learned consensus split into nominal
  times where the intended trajectory turns (|w| > 0.5 rad/s) and the rest; the same
  metric for oracle alignments (each demo's true or observed states DP-aligned by
  ``aligned_error`` onto a known target: the intended trajectory, or the demos' own
  mean at equal nominal time on a drift-free velocity/attitude/rate cost); and, with no
  DP at all, the state lag spread: in each turning 1-s window, the shift of nominal
  time that best matches each demo's true attitude to the intended one, scored like
  "consensus" (a per-demo tracking lag that any alignment of states must follow);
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


def _state_timing_floor(demos, tens, fps_demo, factor: int = 2, band: float | None = 0.1) -> float:
    """median over demos and intended frames i of |j_state(i) - j_nominal(i)| x factor
    (hidden steps): j_state is the demo frame matched to intended frame i by aligning the
    demo's true states onto the intended trajectory (the DP of ``aligned_error``, as for
    tau_true), j_nominal the frame at which the demo flew nominal time i / fps. No
    learned alignment can be scored below this by ``_alignment_error``."""
    intended = tens["intended_state"].double()
    Ti = intended.shape[0]
    out = []
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        s = tens["time_warp"][k, :n].double().numpy()
        al = aligned_error(tens["true_state"][k, :n].double(), intended, attitude_weight_m_per_rad=20.0, band=band)
        j_state = al["tau"].double().numpy() * (n - 1) / (2 * (Ti - 1))
        j_nom = np.interp(np.arange(Ti) / fps_demo, s, np.arange(n))
        out.append(np.abs(j_state - j_nom) * factor)
    return float(np.median(np.concatenate(out)))


def _nominal_grid(demos, tens, n_grid: int = 400) -> np.ndarray:
    """``(G,)`` nominal times ``s_g`` from 0 to the shortest demo's end."""
    ends = [float(tens["time_warp"][k, int(demos.lengths[k]) - 1]) for k in range(len(demos))]
    return np.linspace(0.0, min(ends), n_grid)


def _consensus_deviation(tau: np.ndarray, demos, tens, n_grid: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """``(grid (G,), dev (K, G))``: ``dev[k, g] = tau_k(s_g) - mean_l tau_l(s_g)`` on the
    :func:`_nominal_grid`, ``tau_k(s)`` the hidden step of demo k's frame flown at
    nominal time s (``tau (K, N)`` per frame, linear in between)."""
    grid = _nominal_grid(demos, tens, n_grid)
    taus = []
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        s = tens["time_warp"][k, :n].double().numpy()
        taus.append(np.interp(grid, s, np.asarray(tau[k, :n], dtype=np.float64)))
    taus = np.stack(taus)
    return grid, taus - taus.mean(0, keepdims=True)


def _consensus_alignment_error(learned, demos, tens, fps_demo, remove_offset: bool = False, frames: np.ndarray | None = None) -> float:
    """median over demos and nominal times s of |tau_k(s) - mean_l tau_l(s)| (hidden
    steps): frames flown at the same true maneuver time should map to one hidden step,
    whatever the hidden trajectory's own time axis. ``remove_offset``: minus each demo's
    median deviation first (what is left once a constant per-demo lag is allowed).
    ``learned``: a result with ``.tau (K, N)`` or that array itself. ``frames``: a (G,)
    bool mask of the nominal times to score (:func:`_dynamic_times`), default all."""
    tau = learned.tau.double().numpy() if hasattr(learned, "tau") else np.asarray(learned, dtype=np.float64)
    _, dev = _consensus_deviation(tau, demos, tens)
    if remove_offset:
        dev = dev - np.median(dev, 1, keepdims=True)
    if frames is not None:
        dev = dev[:, frames]
    return float(np.median(np.abs(dev)))


def _dynamic_times(demos, tens, fps_demo, rate_threshold: float = 0.5) -> np.ndarray:
    """(G,) bool on the :func:`_nominal_grid`: nominal times s at which the
    intended trajectory turns at ``|w(s)| > rate_threshold`` rad/s (loops, flips, rolls;
    the rest is hover, cruise and straight acceleration, where timing hardly shows in
    the states)."""
    intended = tens["intended_state"].double()
    grid = _nominal_grid(demos, tens)
    i = np.clip(np.round(grid * fps_demo).astype(int), 0, intended.shape[0] - 1)
    return intended[i, 10:13].norm(dim=-1).numpy() > rate_threshold


def _oracle_tau(states, demos, target, T: int, band: float | None = 0.1, **weights) -> np.ndarray:
    """(K, N) hidden step of each demo frame when the demo's ``states (K, N, 13)`` are
    aligned by the DP of :func:`aligned_error` (steps 1..3 on the target resampled to
    ``2 (N_k - 1) + 1`` frames, start and end matched, ``weights`` its cost weights) onto
    a known ``target (Ti, 13)`` on the hidden time axis (``T`` steps): an oracle that
    knows the trajectory, so that only the observability of timing in the states is
    left. ``tau_k(j) = m_j (T - 1) / (2 (N_k - 1))``, ``m_j`` the matched target index.
    ``band``: of :func:`aligned_error` (widened until the path fits)."""
    out = np.zeros((len(demos), states.shape[1]))
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        al = aligned_error(target, states[k, :n].double(), band=band, **weights)
        out[k, :n] = al["tau"].double().numpy() * (T - 1) / (2 * (n - 1))
    return out


def _true_time_mean(states, demos, tens, fps_demo) -> torch.Tensor:
    """(Ti, 13) the demos' own mean at equal nominal time, ``z*(s_i) = mean_k x_k(w_k^-1(s_i))``
    on the intended trajectory's frames ``s_i = i / fps`` (each demo's state interpolated
    linearly at the frame where it flew nominal time ``s_i``; the quaternion mean
    sign-aligned and normalised; demos that end before ``s_i`` left out): the target that
    best agrees with the consensus metric, since demos flown at equal s are averaged."""
    Ti = tens["intended_state"].shape[0]
    g = np.arange(Ti) / fps_demo
    acc = torch.zeros(Ti, 13, dtype=torch.float64)
    cnt = torch.zeros(Ti, 1, dtype=torch.float64)
    q_ref = None
    for k in range(len(demos)):
        n = int(demos.lengths[k])
        s = tens["time_warp"][k, :n].double().numpy()
        x = torch.stack([torch.as_tensor(np.interp(g, s, states[k, :n, c].double().numpy())) for c in range(13)], -1)
        q = quat_normalize(x[:, 6:10])
        q_ref = q.clone() if q_ref is None else q_ref
        x[:, 6:10] = torch.where((q * q_ref).sum(-1, keepdim=True) < 0, -q, q)
        ok = torch.as_tensor((g >= s[0]) & (g <= s[-1]))
        acc[ok] += x[ok]
        cnt[ok] += 1
    z = acc / cnt.clamp(min=1)
    z[:, 6:10] = quat_normalize(z[:, 6:10])
    return z


def _local_lag_spread(states, demos, tens, fps_demo, T: int, window_s: float = 1.0, rate_threshold: float = 0.5,
                      max_lag_s: float = 0.3) -> tuple[float, float, int]:  # fmt: skip
    """How far the demos' *states* disagree in timing where timing is observable, with no DP.

    In every window ``[a, a + window_s)`` of nominal time (half-overlapping) where the
    intended trajectory turns at a mean ``|w| > rate_threshold`` rad/s, each demo's state
    lag is the shift (nominal seconds, 2 ms grid, ``|lambda| <= max_lag_s``)::

        lambda_k = argmin_lambda  mean_{j: s_kj in window} angle(q_kj, q*(s_kj - lambda))^2

    (``q*`` the intended attitude, frames where demo k flew nominal time ``s_kj``). A
    state-based alignment maps demo k's frames at s onto the hidden step of ``s -
    lambda_k``, so ``|lambda_k - mean_l lambda_l| x (T - 1) / D`` (hidden steps, ``D``
    the nominal duration) is what the consensus metric sees in that window even from a
    perfect alignment of states. Returns (median over windows and demos, fraction of
    those > 2 hidden steps, number of windows)."""
    from heli_torch.geometry import quat_angle_between

    intended = tens["intended_state"].double()
    Ti = intended.shape[0]
    D = (Ti - 1) / fps_demo
    hidden_per_s = (T - 1) / D
    rate = intended[:, 10:13].norm(dim=-1).numpy()
    fine = resample(intended, 10 * (Ti - 1) + 1)  # 0.1-frame resolution
    shifts = np.arange(-max_lag_s, max_lag_s + 1e-9, 0.002)
    devs = []
    for a in np.arange(0.5, D - 0.5 - window_s, window_s / 2):
        if rate[int(a * fps_demo) : int((a + window_s) * fps_demo)].mean() <= rate_threshold:
            continue
        lag = []
        for k in range(len(demos)):
            n = int(demos.lengths[k])
            s = tens["time_warp"][k, :n].double().numpy()
            sel = np.nonzero((s >= a) & (s < a + window_s))[0]
            f = np.clip(np.round((s[sel][None] - shifts[:, None]) * fps_demo * 10).astype(int), 0, fine.shape[0] - 1)
            q = states[k, sel, 6:10].double()
            e = quat_angle_between(q[None].expand(len(shifts), -1, -1), fine[torch.as_tensor(f)][..., 6:10]).pow(2).mean(-1)
            lag.append(shifts[int(e.argmin())])
        devs.append(np.abs(np.array(lag) - np.mean(lag)) * hidden_per_s)
    if not devs:
        return float("nan"), float("nan"), 0
    d = np.concatenate(devs)
    return float(np.median(d)), float((d > 2).mean()), len(devs)


def _consensus_floor(demos, tens, fps_demo, T: int) -> dict:
    """The consensus metric of oracle alignments and the state-lag spread (module docstring)."""
    intended = tens["intended_state"].double()
    true = tens["true_state"].double()
    dyn = _dynamic_times(demos, tens, fps_demo)
    w_truth = {"attitude_weight_m_per_rad": 20.0}  # the cost of the tau_true mapping
    # drift-free cost for the true-time mean (velocity 1 s, attitude 5 m/rad, rates 1.67 m s/rad,
    # the ratios of the learner's initial observation stds 0.5 m/s, 0.1 rad, 0.3 rad/s)
    w_nodrift = {"attitude_weight_m_per_rad": 5.0, "position_weight": 0.0, "velocity_weight_s": 1.0, "rate_weight_m_s_per_rad": 5.0 / 3.0}
    out = {}
    for label, st, target, w in (
        ("true states -> intended", true, intended, w_truth),
        ("observed states -> intended", demos.state, intended, w_truth),
        ("true states -> their true-time mean", true, _true_time_mean(true, demos, tens, fps_demo), w_nodrift),
    ):
        tau = _oracle_tau(st, demos, target, T, **w)
        out[label] = {"all": _consensus_alignment_error(tau, demos, tens, fps_demo),
                      "dynamic": _consensus_alignment_error(tau, demos, tens, fps_demo, frames=dyn),
                      "calm": _consensus_alignment_error(tau, demos, tens, fps_demo, frames=~dyn)}  # fmt: skip
    med, frac, n_win = _local_lag_spread(true, demos, tens, fps_demo, T)
    out["state lag spread"] = {"median": med, "frac_over_2": frac, "windows": n_win, "dynamic_fraction": float(dyn.mean())}
    return out


def _overrides(items: list[str]) -> dict:
    """``--set key=value`` pairs for :class:`TrajectoryLearningConfig` (values parsed as YAML)."""
    out = {}
    names = set(TrajectoryLearningConfig.__dataclass_fields__) - {"priors", "dtype"}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or key not in names:
            raise SystemExit(f"--set {item!r}: expected key=value with key one of {sorted(names)}")
        out[key] = OmegaConf.to_container(OmegaConf.create({"v": OmegaConf.create(f"v: {val}").v}))["v"]
    return out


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
    dyn = _dynamic_times(demos, tens, demos.fps)
    for label, pri in (("learned (with prior)", priors), ("learned (no prior)", [])):
        if label == "learned (with prior)" and not priors:
            continue
        cfg = TrajectoryLearningConfig(max_iters=args.iters, priors=[prior_from_dict(p) for p in pri], **_overrides(args.set))
        t0 = time.perf_counter()
        res = learn_trajectory(demos.state, demos.action, demos.lengths, demos.dt, model, cfg)
        dt_learn = time.perf_counter() - t0
        e = aligned_error(res.state, intended)
        rows[label] = {"rms_pos": e["rms_pos"], "rms_att_deg": e["rms_att_deg"], "spread": position_spread(res.state),
                       "time_s": dt_learn, "iterations": len(res.objective),
                       "align_err_median": _alignment_error(res, demos, tens, demos.fps),
                       "align_err_consensus": _consensus_alignment_error(res, demos, tens, demos.fps),
                       "align_err_consensus_offset": _consensus_alignment_error(res, demos, tens, demos.fps, remove_offset=True),
                       "align_err_consensus_dynamic": _consensus_alignment_error(res, demos, tens, demos.fps, frames=dyn),
                       "align_err_consensus_calm": _consensus_alignment_error(res, demos, tens, demos.fps, frames=~dyn)}  # fmt: skip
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
    floor = _state_timing_floor(demos, tens, demos.fps, factor=round((T - 1) / (float(demos.lengths.double().mean()) - 1)))
    return {"maneuver": maneuver, "rows": rows, "demos": demo_rows, "mean_demo_rms_pos": mean_demo, "best_demo_rms_pos": best_demo,
            "align_floor": floor, "consensus_floor": _consensus_floor(demos, tens, demos.fps, T),
            "intended_spread": position_spread(intended), "hidden_steps": T, "demo_frames": [int(v) for v in demos.lengths]}  # fmt: skip


def alignment_step(maneuver: str, args) -> None:
    """Time one alignment step three ways (module docstring) and check they agree."""
    from heli_torch.inference.alignment import hard_align
    from heli_torch.inference.em import _hard_alignment_step
    from heli_torch.inference.trajectory import Layout, alignment_cost, initial_hidden, observed_bias

    demos = load_demos(_demos(maneuver, args.n_demos, args.seed, Path(args.data)))
    model = CrudeModel(load_params(ROOT / "conf" / "identified" / "sim_crude.json"))
    K, N, _ = demos.state.shape
    cfg = TrajectoryLearningConfig()
    T = int(round(cfg.factor * (demos.lengths.double().mean().item() - 1))) + 1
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
    # the narrow band is centred on the answer, as from the second EM step on; it must find it again
    gb = lambda w: K * N * w * 9 / 1e9  # noqa: E731  cost (float64) + int8 choices
    print(f"  dense cost + banded DP   {t_dense:7.2f} s  cost+choices {gb(T):6.2f} GB   (1.00x)")
    print(f"  banded cost, same band   {t_wide:7.2f} s  cost+choices {gb(2 * band + 1):6.2f} GB   ({t_wide / t_dense:.2f}x)  same tau: {torch.equal(wide.tau, ref.tau)}")
    print(f"  banded cost, narrow band {t_narrow:7.2f} s  cost+choices {gb(2 * band_min + 1):6.2f} GB   ({t_narrow / t_dense:.2f}x)  same tau: {torch.equal(narrow.tau, ref.tau)}")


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
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="TrajectoryLearningConfig override, e.g. --set sigma_drift=0.02 (repeatable)")
    ap.add_argument("--alignment-step", action="store_true", help="time one alignment step: dense vs banded cost (see the module docstring)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.alignment_step:
        for m in args.maneuvers.split(","):
            alignment_step(m, args)
        return
    results = []
    for m in args.maneuvers.split(","):
        print(f"== {m}")
        r = run(m, args)
        results.append(r)
        print(f"  demos: {len(r['demo_frames'])} x {r['demo_frames']} frames; hidden steps {r['hidden_steps']}; intended spread {r['intended_spread']:.2f} m")
        print(f"  {'':34s} {'RMS pos (m)':>11s} {'RMS att (deg)':>13s} {'spread (m)':>10s} {'time (s)':>9s} {'align med':>9s} {'consensus':>9s} {'- offset':>9s}")
        for name, row in r["rows"].items():
            print(f"  {name:34s} {row['rms_pos']:11.2f} {row['rms_att_deg']:13.1f} {row['spread']:10.2f} "
                  f"{row.get('time_s', float('nan')):9.1f} {row.get('align_err_median', float('nan')):9.2f} {row.get('align_err_consensus', float('nan')):9.2f} "
                  f"{row.get('align_err_consensus_offset', float('nan')):9.2f}")  # fmt: skip
        print(f"  floor of 'align med' (true demo states aligned onto the intended trajectory vs nominal time): {r['align_floor']:.2f} hidden steps")
        cf = r["consensus_floor"]
        lag = cf["state lag spread"]
        print(f"  consensus (hidden steps), all / turning at |w| > 0.5 rad/s ({lag['dynamic_fraction']:.0%} of the time) / the rest:")
        for name, row in r["rows"].items():
            if "align_err_consensus_dynamic" in row:
                print(f"    {name:52s} {row['align_err_consensus']:5.2f} / {row['align_err_consensus_dynamic']:5.2f} / {row['align_err_consensus_calm']:5.2f}")
        for name, v in cf.items():
            if name != "state lag spread":
                print(f"    oracle DP, {name:41s} {v['all']:5.2f} / {v['dynamic']:5.2f} / {v['calm']:5.2f}")
        print(f"  state lag spread (no DP): median |lambda_k - mean lambda| {lag['median']:.2f} hidden steps over {lag['windows']} turning 1-s windows "
              f"({lag['frac_over_2']:.0%} of demo-windows > 2)")  # fmt: skip
        for k, row in enumerate(r["demos"]):
            print(f"  {'demo ' + str(k):34s} {row['rms_pos']:11.2f} {row['rms_att_deg']:13.1f} {row['spread']:10.2f}")
        for name, row in r["rows"].items():
            if name.startswith("learned"):
                print(f"  {name}: {row['rms_pos'] / r['mean_demo_rms_pos']:.2f} x mean demo, {row['rms_pos'] / r['best_demo_rms_pos']:.2f} x best demo")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
