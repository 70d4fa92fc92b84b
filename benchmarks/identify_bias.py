"""Bias, spread and calibration of crude-model identification, peers side by side.

    python benchmarks/identify_bias.py [--seeds 8] [--episodes 16] [--duration 20]

Data: the crude model itself (nonzero trims) flies the excitation of
:func:`heli_torch.dynamics.excitation.excitation_flights` at 50 Hz with realistic
measurement noise (5 cm, 5 cm/s, 0.3 deg, 0.01 rad/s; ``--corr`` colors it). Every
seed is an independent group of episodes from one batched simulation.

Peers, all in this process on the same data:

* ``naive-fd``: forward difference ``(x_{t+1} - x_t) / h`` regressed on features at
  frame t (the textbook recipe);
* ``pysindy-sfd``: pysindy's ``SmoothedFiniteDifference`` (Savitzky-Golay smoothing,
  then centred differences) for the derivatives, features at the frames;
* ``ours``: :func:`heli_torch.dynamics.identify.identify` with its options.

Printed per method: the worst |mean relative error| over the significant parameters
(bias, with how many standard errors of the mean it is), the RMS relative error
averaged over those parameters and its geometric-mean ratio to the default, the std
of the z-scores (pooled, and the smallest and largest per parameter; 1 = calibrated
standard errors) and the time per fit.
"""

from __future__ import annotations

import argparse
import math
import time
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch.dynamics import CrudeModel
from heli_torch.dynamics.crude import AXIS_TERMS, DEFAULT_PARAMS, PARAM_NAMES, crude_features
from heli_torch.dynamics.excitation import MeasurementNoise, excitation_flights
from heli_torch.dynamics.identify import identify
from heli_torch.geometry import quat_rotate_inv
from heli_torch.state import GRAVITY

TRUTH = dict(DEFAULT_PARAMS, D_1=0.5, D_2=-0.4, D_3=0.3)
SIGNIFICANT = [k for k, v in TRUTH.items() if abs(v) >= 0.1]


def _per_axis_lstsq(acc_b: torch.Tensor, xs: torch.Tensor, us: torch.Tensor) -> dict:
    """Per-axis least squares of body accelerations ``(M, 6)`` on features at ``xs, us``."""
    feats = crude_features(xs, us)
    out = {}
    for j, terms in enumerate(AXIS_TERMS):
        th = torch.linalg.lstsq(feats[j], acc_b[:, j : j + 1]).solution[:, 0]
        out.update(zip(terms, th.tolist()))
    return out


def naive_fd(states, actions, dt):
    """Forward differences, features at the left frame, control u_t."""
    x0, x1, u = states[:, :-1].reshape(-1, 13), states[:, 1:].reshape(-1, 13), actions[:, :-1].reshape(-1, 4)
    vdot = (x1[:, 3:6] - x0[:, 3:6]) / dt - x0.new_tensor([0, 0, GRAVITY])
    acc = torch.cat((quat_rotate_inv(x0[:, 6:10], vdot), (x1[:, 10:13] - x0[:, 10:13]) / dt), -1)
    return _per_axis_lstsq(acc, x0, u)


def pysindy_sfd(states, actions, dt, window=11):
    """pysindy's smoothed finite differences for vdot, wdot at the frames."""
    from pysindy.differentiation import SmoothedFiniteDifference

    sfd = SmoothedFiniteDifference(smoother_kws={"window_length": window, "polyorder": 2})
    accs, xs, us = [], [], []
    for k in range(states.shape[0]):
        x = states[k].numpy()
        d = sfd._differentiate(x[:, np.r_[3:6, 10:13]], dt)
        xk = torch.from_numpy(x)
        vdot = torch.from_numpy(d[:, :3]) - xk.new_tensor([0, 0, GRAVITY])
        accs.append(torch.cat((quat_rotate_inv(xk[:, 6:10], vdot), torch.from_numpy(d[:, 3:])), -1)[2:-2])
        xs.append(xk[2:-2])
        us.append(actions[k, 2:-2])
    return _per_axis_lstsq(torch.cat(accs), torch.cat(xs), torch.cat(us))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--corr", type=float, default=0.0, help="AR(1) coefficient of the measurement noise")
    ap.add_argument("--dt", type=float, default=0.02)
    ap.add_argument("--sim", action="store_true", help="also: held-out 1 s prediction error on HeliSim flights by window")
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(1)  # elementwise work; two threads only contend on a shared machine
    S, E, dt = args.seeds, args.episodes, args.dt
    t0 = time.perf_counter()
    fl = excitation_flights(CrudeModel(TRUTH), S * E, args.duration, dt, seed=123, noise=MeasurementNoise(corr=args.corr))
    print(f"simulated {S} x {E} episodes x {args.duration:.0f} s at {1 / dt:.0f} Hz in {time.perf_counter() - t0:.1f} s")
    groups = [(fl.states[s * E : (s + 1) * E], fl.actions[s * E : (s + 1) * E]) for s in range(S)]

    methods = {
        "naive-fd": lambda x, u: (naive_fd(x, u, dt), None),
        "pysindy-sfd(11)": lambda x, u: (pysindy_sfd(x, u, dt), None),
    }
    configs = [
        ("finite_difference k=2", dict(method="finite_difference", window=2)),
        ("finite_difference k=10", dict(method="finite_difference", window=10)),
        ("trapezoid k=1 (iterations=0)", dict(window=1, iterations=0)),
        ("trapezoid k=10 (iterations=0)", dict(window=10, iterations=0)),
        ("rk4_consistent box k=1", dict(window=1)),
        ("rk4_consistent box k=5", dict(window=5)),
        ("rk4_consistent box k=10", dict(window=10)),
        ("rk4_consistent box k=25 [default]", dict()),
        ("rk4_consistent box k=50", dict(window=50)),
        ("rk4_consistent savgol k=10", dict(window=10, kernel="savgol")),
        ("rk4_consistent savgol k=25", dict(window=25, kernel="savgol")),
        ("rk4_consistent box k=25 stderr=hac", dict(stderr="hac")),
        ("rk4_consistent box k=25 hac lag 0 (iid)", dict(stderr="hac", hac_lag=0)),
    ]
    for name, kw in configs:
        methods["ours: " + name] = lambda x, u, kw=kw: (lambda r: (r.params, r.stderr))(identify(x, u, dt, **kw))

    rows = {}
    for name, fn in methods.items():
        errs, zs, secs = [], [], 0.0
        for x, u in groups:
            t1 = time.perf_counter()
            p, se = fn(x, u)
            secs += time.perf_counter() - t1
            errs.append([(p[k] - TRUTH[k]) / abs(TRUTH[k]) for k in SIGNIFICANT])
            if se is not None:
                zs.append([(p[k] - TRUTH[k]) / se[k] for k in PARAM_NAMES])
        e = torch.tensor(errs)
        bias = e.mean(0)
        bias_se = e.std(0) / math.sqrt(S) if S > 1 else torch.full_like(bias, float("nan"))
        i = int(bias.abs().argmax())
        rmse = e.pow(2).mean(0).sqrt()
        z = torch.tensor(zs) if zs else None  # (S, P)
        zstat = None if z is None else (float(z.std()), float(z.std(0).min()), float(z.std(0).max()))
        rows[name] = (SIGNIFICANT[i], float(bias[i]), float(bias[i] / bias_se[i]), float(rmse.mean()), rmse, zstat, secs / S)
    ref = rows["ours: rk4_consistent box k=25 [default]"][4]
    print(f"\n{'method':42s} {'worst bias (param, %, /se)':>30s} {'mean RMSE %':>12s} {'RMSE/default':>13s} "
          f"{'z std (pooled [min, max] per param)':>36s} {'s/fit':>7s}")  # fmt: skip
    for name, (pn, b, bz, rm, rmse, zstat, sec) in rows.items():
        ratio = float((rmse / ref).log().mean().exp())
        zs = "-" if zstat is None else f"{zstat[0]:.2f} [{zstat[1]:.2f}, {zstat[2]:.2f}]"
        print(f"{name:42s} {pn:>8s} {100 * b:+8.3f} {bz:+7.1f}     {100 * rm:10.3f} {ratio:13.2f} {zs:>36s} {sec:7.2f}")
    print("\nper-parameter RMSE % of the default:")
    print("  " + "  ".join(f"{k}:{100 * float(v):.3f}" for k, v in zip(SIGNIFICANT, ref)))
    if args.sim:
        simulator_prediction(dt)


def simulator_prediction(dt: float, episodes: int = 16, duration: float = 30.0) -> None:
    """The crude model identified on HeliSim flights (a richer world than the model):
    held-out open-loop 1 s prediction error by window, against the default parameters."""
    from heli_torch.dynamics.excitation import SimulatorPlant
    from heli_torch.dynamics.identify import fit_and_score
    from heli_torch.dynamics.prediction import multistep_prediction_error
    from heli_torch.sim import HeliSim

    t0 = time.perf_counter()
    fl = excitation_flights(SimulatorPlant(HeliSim(batch_size=episodes, seed=0)), episodes, duration, dt, seed=0)
    print(f"\nHeliSim: {episodes} x {duration:.0f} s flown in {time.perf_counter() - t0:.1f} s; 1 s prediction on the last 25 %")
    keys = ("pos_m", "vel_m_s", "att_deg", "rate_rad_s")
    n_test = episodes // 4
    ref = multistep_prediction_error(CrudeModel(), fl.states[-n_test:], fl.actions[-n_test:], dt)
    print(f"  {'XCell defaults':28s} " + "  ".join(f"{k} {ref[k]:7.3f}" for k in keys))
    for k in (5, 10, 25, 50, 100):
        _, fit = fit_and_score(fl.states, fl.actions, dt, holdout=0.25, window=k)
        p = fit["prediction"]
        print(f"  {f'identified, window {k} ({k * dt:.2f} s)':28s} " + "  ".join(f"{kk} {p[kk]:7.3f}" for kk in keys))


if __name__ == "__main__":
    main()
