"""Receding-horizon control step: heli_torch vs mpc.pytorch vs crocoddyl, same process.

One control step = one re-solve over a 40-step (2 s at 20 Hz) horizon with one
iLQR/DDP iteration, warm-started from the previous step. Real-time factor = control
period (0.05 s) / time per step.

- heli_torch: RecedingHorizonController (defaults: fd linearisation, the crude model's
  fast kernel of heli_torch.dynamics.fast with its native forward pass and the native
  LQ backward pass) on the crude model and on time-varying local models
  (TimeVaryingCrudeModel, as eval.py flies them), 13-D state (quaternion tangent 12-D),
  box-constrained controls, flying a climbing turn in closed loop on the exact model
  with small process noise. Also: 2 intra-op threads, 8 flights batched, float32, the
  14-D rotor-speed model, and ``fast=False`` (every op in torch, the model's generic
  ``step``: the controller before the fast paths).
- mpc.pytorch (pip ``mpc``): MPC(lqr_iter=1, AUTO_DIFF) on the same crude-model step
  (it treats the 13 values as Euclidean), quadratic tracking cost, box bounds.
- crocoddyl (pip ``crocoddyl``): FDDP, maxiter=1, on a 13-D free-flyer (pinocchio free
  flyer, 5 kg, the crude model's inertia) with 4 thrusters, RK4, the same horizon.

The floor rows time 41 sequential model steps (torch ``CrudeModel.step``). Methods run
round robin, so that a busy machine slows each alike; medians and minima are printed.

Rows ``native [x86-64-v2]`` etc.: the local models with the native kernels built for that
target (``--targets``), in the same round robin.

Run: ``.venv/bin/python benchmarks/bench_control.py [--steps 30] [--slow-steps 4] [--skip-peers]
[--targets x86-64-v2 x86-64-v3 native]``
Missing peers are reported and skipped.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import platform
import statistics
import time
import warnings
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch import native
from heli_torch.control import RecedingHorizonController
from heli_torch.dynamics import NOMINAL_ROTOR_SPEED, CrudeModel, TimeVaryingCrudeModel
from heli_torch.dynamics.fast import native_available
from heli_torch.state import boxplus, hover_state

DT, H = 0.05, 40
Q = torch.tensor([1.0] * 3 + [0.1] * 3 + [1.0] * 3 + [0.1] * 3, dtype=torch.float64)


def _bump(t, t0, t1):
    s = ((t - t0) / (t1 - t0)).clamp(0, 1)
    return 0.5 - 0.5 * torch.cos(2 * math.pi * s)


def reference(model, T: int, x0=None):
    """A climbing turn of T steps from hover (feasible for the model: its own rollout)."""
    t = torch.arange(T, dtype=torch.float64) * DT
    u = torch.zeros(T, 4, dtype=torch.float64)
    u[:, 3] = CrudeModel().hover_collective() + 0.08 * _bump(t, 0.0, T * DT)
    u[:, 0] = 0.03 * _bump(t, 0.2, T * DT * 0.8)
    u[:, 1] = -0.02 * _bump(t, 0.1, T * DT * 0.5)
    u[:, 2] = 0.06 * _bump(t, 0.3, T * DT)
    x = model.rollout(hover_state() if x0 is None else x0, u[:-1], DT)
    return x, u


def local_models(T: int) -> TimeVaryingCrudeModel:
    """Local models along the trajectory: the crude parameters varying smoothly in time
    (+-10 % control authority and damping, a drifting vertical force), one set per step."""
    base = CrudeModel().theta
    s = torch.sin(torch.arange(T, dtype=torch.float64) * 0.15)[:, None]
    theta = base * (1.0 + 0.1 * s * torch.linspace(-1.0, 1.0, base.shape[0], dtype=torch.float64))
    theta[:, 14] = 0.3 * s[:, 0]  # D_4
    return TimeVaryingCrudeModel(theta.contiguous())


SIGMA = torch.tensor([1e-3] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-2] * 3, dtype=torch.float64)


def make_ours(model, xr, ur, batch, threads, dtype=torch.float64, **options):
    """One closed-loop control step per call (process noise on the exact model);
    returns the seconds of the re-solve."""
    xr, ur = xr.to(dtype), ur.to(dtype)
    n = xr.shape[-1]
    mpc = RecedingHorizonController(model, xr, ur, Q=torch.ones(n - 1, dtype=dtype) if n == 14 else Q.to(dtype),
                                    R=0.1, S=1.0, horizon=H, iters_per_step=1, **options)  # fmt: skip
    mpc.full_horizon_solve()
    gen = torch.Generator().manual_seed(0)
    state = {"x": xr[0].expand(batch, -1).clone()}
    sigma = torch.cat((SIGMA, torch.full((n - 13,), 1e-2, dtype=torch.float64))).to(dtype)

    def step(t):
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        u = mpc.act(state["x"], t)
        dt = time.perf_counter() - t0
        noise = torch.randn(batch, n - 1, generator=gen, dtype=torch.float64).to(dtype) * sigma
        state["x"] = boxplus(model.step(state["x"], u, DT, torch.full((batch,), t)), noise)
        return dt

    return step


def make_floor(model, xr, ur):
    """The model's own sequential rollout over the horizon: the floor of a forward pass."""
    x, u = xr[None, 0], ur[None, 0]

    def step(t):
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        for _ in range(H + 1):
            model.step(x, u, DT)
        return time.perf_counter() - t0

    return step


def make_mpc_pytorch(model, xr, ur):
    warnings.filterwarnings("ignore", category=UserWarning)  # its deprecated torch.lu calls
    from mpc import mpc as mpcp

    n, m = 13, 4

    class Dyn(torch.nn.Module):
        def forward(self, x, u):
            return model.step(x, u, DT)

    w = torch.cat((torch.tensor([1.0] * 3 + [0.1] * 3 + [1.0] * 4 + [0.1] * 3, dtype=torch.float64),
                   torch.full((m,), 0.1, dtype=torch.float64)))  # fmt: skip
    C = torch.diag(w).expand(H, 1, n + m, n + m)
    dyn = Dyn()
    state = {"x": xr[0][None].clone(), "u": ur[:H, None].clone()}
    ones = torch.ones(H, 1, m, dtype=torch.float64)

    def step(t):
        torch.set_num_threads(1)
        tau = torch.arange(t, t + H).clamp(max=xr.shape[0] - 1)
        target = torch.cat((xr[tau], ur[tau]), -1)[:, None]  # (H, 1, n+m)
        c = -(C @ target[..., None])[..., 0]
        ctrl = mpcp.MPC(n, m, H, u_lower=-ones, u_upper=ones, u_init=state["u"], lqr_iter=1,
                        grad_method=mpcp.GradMethods.AUTO_DIFF, exit_unconverged=False, backprop=False,
                        verbose=-1, n_batch=1)  # fmt: skip
        t0 = time.perf_counter()
        _, u_sol, _ = ctrl(state["x"], mpcp.QuadCost(C, c), dyn)
        dt = time.perf_counter() - t0
        state["x"] = model.step(state["x"], u_sol[0], DT)
        state["u"] = torch.cat((u_sol[1:], u_sol[-1:]), 0).detach()
        return dt

    return step


def make_crocoddyl():
    import crocoddyl
    import numpy as np
    import pinocchio as pin

    pm = pin.Model()
    jid = pm.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root_joint")
    pm.appendBodyToJoint(jid, pin.Inertia(5.0, np.zeros(3), np.diag([0.18, 0.34, 0.28])), pin.SE3.Identity())
    state = crocoddyl.StateMultibody(pm)
    thrusters = []
    for i, (px, py) in enumerate(((0.3, 0.0), (0.0, 0.3), (-0.3, 0.0), (0.0, -0.3))):
        M = pin.SE3(np.eye(3), np.array([px, py, 0.0]))
        kind = crocoddyl.ThrusterType.CW if i % 2 == 0 else crocoddyl.ThrusterType.CCW
        thrusters.append(crocoddyl.Thruster(M, 0.02, kind, -40.0, 40.0))
    act = crocoddyl.ActuationModelFloatingBaseThrusters(state, thrusters)
    nu = act.nu
    x_goal = state.zero()
    x_goal[:3] = [1.0, 0.5, 1.0]
    u_hover = np.full(nu, 5.0 * 9.81 / 4)

    def node():
        costs = crocoddyl.CostModelSum(state, nu)
        costs.addCost("x", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelState(state, x_goal, nu)), 1.0)
        costs.addCost("u", crocoddyl.CostModelResidual(state, crocoddyl.ResidualModelControl(state, u_hover)), 0.1)
        dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, act, costs)
        return crocoddyl.IntegratedActionModelRK(dam, crocoddyl.RKType.four, DT)

    problem = crocoddyl.ShootingProblem(state.zero(), [node() for _ in range(H)], node())
    solver = crocoddyl.SolverFDDP(problem)
    warm = {"xs": [state.zero()] * (H + 1), "us": [u_hover] * H, "x": state.zero()}

    def step(t):
        problem.x0 = warm["x"]
        t0 = time.perf_counter()
        solver.solve(warm["xs"], warm["us"], 1, False)
        dt = time.perf_counter() - t0
        warm["x"] = np.array(solver.xs[1])
        warm["xs"] = list(solver.xs[1:]) + [solver.xs[-1]]
        warm["us"] = list(solver.us[1:]) + [solver.us[-1]]
        return dt

    return step


def on_target(step, tgt):
    """``step`` with the native kernels built for ``tgt`` (used unconditionally)."""

    def run(t):
        with native.override(target=tgt, mode="on"):
            return step(t)

    return run


def _row(name, times, base=None):
    """Median and minimum time per step (the minimum is robust to preemption on a busy
    machine), real-time factors, and the ratio to ours (median)."""
    med, best = statistics.median(times), min(times)
    ratio = "" if base is None else f"{med / base:.2f}x"
    print(f"{name:58s} {1e3 * med:9.2f} {1e3 * best:9.2f} {DT / med:8.2f}x {DT / best:8.2f}x {ratio:>9s}")
    return med


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30, help="timed control steps per method")
    ap.add_argument("--slow-steps", type=int, default=4, help="timed steps for mpc.pytorch (seconds each)")
    ap.add_argument("--skip-peers", action="store_true")
    ap.add_argument("--targets", nargs="*", default=None,
                    help="native build targets timed side by side on the local models (default: x86-64-v2 x86-64-v3 "
                         "native on x86-64); the other rows use the one in force with the dispatcher's pick")  # fmt: skip
    args = ap.parse_args()
    targets = args.targets
    if targets is None:
        targets = ["x86-64-v2", "x86-64-v3", "native"] if platform.machine() in ("x86_64", "AMD64") else ["native"]

    model = CrudeModel()
    T = args.steps + H + 10
    xr, ur = reference(model, T)
    local = local_models(T)
    xl, ul = reference(local, T)
    rotor = CrudeModel(rotor=True)
    xo, uo = reference(rotor, T, torch.cat((hover_state(), torch.tensor([NOMINAL_ROTOR_SPEED], dtype=torch.float64))))
    t0 = time.perf_counter()
    RecedingHorizonController(model, xr, ur, Q=Q, R=0.1, S=1.0, horizon=H).full_horizon_solve()
    t_full = time.perf_counter() - t0

    runners = {}  # name -> (step function, number of timed steps)
    runners["heli_torch crude model, 1 flight, 1 thread"] = (make_ours(model, xr, ur, 1, 1), args.steps)
    runners["heli_torch local models (time-varying), 1 flight"] = (make_ours(local, xl, ul, 1, 1), args.steps)
    for tgt in targets:
        runners[f"heli_torch local models, native [{tgt}]"] = (on_target(make_ours(local, xl, ul, 1, 1), tgt), args.steps)
    runners["heli_torch crude model, 1 flight, 2 threads"] = (make_ours(model, xr, ur, 1, 2), args.steps)
    runners["heli_torch crude model, 8 flights batched"] = (make_ours(model, xr, ur, 8, 1), args.steps)
    runners["heli_torch local models, 8 flights batched"] = (make_ours(local, xl, ul, 8, 1), args.steps)
    runners["heli_torch crude model, float32"] = (make_ours(model, xr, ur, 1, 1, torch.float32), args.steps)
    runners["heli_torch rotor-speed model (14-D)"] = (make_ours(rotor, xo, uo, 1, 1), args.steps)
    runners["heli_torch crude model, fast=False (all torch)"] = (make_ours(model, xr, ur, 1, 1, fast=False), args.steps)
    runners["heli_torch local models, fast=False (all torch)"] = (make_ours(local, xl, ul, 1, 1, fast=False), args.steps)
    runners[f"  floor: {H + 1} sequential CrudeModel.step (torch)"] = (make_floor(model, xr, ur), args.steps)
    if not args.skip_peers:
        try:
            name = "mpc.pytorch MPC lqr_iter=1 AUTO_DIFF, 13 states"
            runners[name] = (make_mpc_pytorch(model, xr, ur), args.slow_steps)
        except ImportError as e:
            print(f"mpc.pytorch not available ({e}); pip install mpc")
        try:
            runners["crocoddyl FDDP maxiter=1, 13-D free flyer, 4 thrusters"] = (make_crocoddyl(), args.steps)
        except ImportError as e:
            print(f"crocoddyl not available ({e}); pip install crocoddyl")

    # round robin, so that a busy machine slows every method alike; 2 warm-up steps each
    times = {name: [] for name in runners}
    for t in range(args.steps + 2):
        for name, (step, n) in runners.items():
            if t < n + 2:
                gc.collect()  # no collector pause of another method's garbage inside a timing
                dt = step(t)
                if t >= 2:
                    times[name].append(dt)
    torch.set_num_threads(1)

    print(f"horizon {H} steps x {DT} s, 1 iteration per step, 13-D state, float64 unless noted; torch {torch.__version__}; "
          f"{args.steps} timed steps, round robin; native code: {native_available()} (target {native.target()}, "
          f"dispatcher: crude {native.choice('crude')['use']}, lqr {native.choice('lqr')['use']})")  # fmt: skip
    print(f"full-horizon solve over {T - 1} steps (crude model, fd): {t_full:.2f} s; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")  # fmt: skip
    print(f"{'method':58s} {'ms med':>9s} {'ms min':>9s} {'RT med':>9s} {'RT min':>9s} {'vs ours':>9s}")
    base = None
    for name, v in times.items():
        med = _row(name, v, base)
        base = med if base is None else base
    print("RT = real-time factor, control period 0.05 s / time per step; 'vs ours' = median / first row")


if __name__ == "__main__":
    main()
