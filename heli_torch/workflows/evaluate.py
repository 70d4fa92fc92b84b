"""``eval.py``: fly a learned trajectory in the simulator (or any gymnasium env of the
project's conventions) with the receding-horizon DDP controller (paper section 5.3).

The controller re-solves a 2 s horizon at 20 Hz (``control.dt``, ``control.horizon``)
with the local models (or the crude model), warm-started, with the full-horizon
solution's cost-to-go as terminal cost. The environment steps at its own ``dt``
(default 0.02 s); between re-solves the current plan's feedback gains are applied.

Outputs in ``out_dir``: ``metrics.json`` (RMS position / attitude error against the
learned trajectory on the clock, against the intended trajectory after the best time
alignment when the demos' ground-truth sidecar is there, control effort, crash),
``flight/`` (the flown trajectory as a LeRobot dataset, same features as the demos) and
``tb/`` (figures: flown against learned, intended and demos).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from .common import CommandError, prepare_out_dir, write_json

__all__ = ["run_eval", "make_env"]


def make_env(spec: dict):
    """``gymnasium.make`` the environment: ``{"id", "entry_point" (optional,
    "module:Class", registered on the fly), "kwargs"}``."""
    import gymnasium as gym

    import heli_torch.sim  # noqa: F401  (registers HeliTorch-v0)

    env_id = spec.get("id", "HeliTorch-v0")
    if spec.get("entry_point"):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=spec["entry_point"])
    elif env_id not in gym.registry:
        raise CommandError(f"env.id {env_id!r} is not registered; give env.entry_point=MODULE:CLASS")
    return gym.make(env_id, **dict(spec.get("kwargs") or {})).unwrapped


def _controller(learned_dir: Path, cfg: dict, dtype):
    from ..control import RecedingHorizonController
    from ..data import load_demos
    from ..dynamics import CrudeModel, TimeVaryingCrudeModel
    from ..models.local import load_local_models
    from .train import load_dynamics

    traj = load_demos(learned_dir / "trajectory", dtype=dtype)
    x = traj.state[0, : int(traj.lengths[0])]
    u = traj.action[0, : int(traj.lengths[0])]
    ctl = dict(cfg.get("control") or {})
    dt_c = float(ctl.get("dt", 0.05))
    stride = max(1, int(round(dt_c * traj.fps)))
    xr, ur = x[::stride], u[::stride].clamp(-1, 1)
    kind = cfg.get("model", "local")
    if kind == "local" and (learned_dir / "local_models.json").exists():
        lm = load_local_models(learned_dir / "local_models", dtype)
        model = TimeVaryingCrudeModel(lm.theta[::stride].contiguous(), rotor=False)
    elif kind in ("local", "crude"):
        import json

        summ = json.loads((learned_dir / "summary.json").read_text())
        params = (summ.get("model") or {}).get("params")
        model = load_dynamics({"params": params}, dtype) if params else CrudeModel(dtype=dtype)
        kind = "crude"
    else:
        raise CommandError(f"model must be 'local' or 'crude', got {kind!r}")
    w = dict(ctl.get("weights") or {})
    Q = torch.tensor([w.get("pos", 1.0)] * 3 + [w.get("vel", 0.3)] * 3 + [w.get("att", 5.0)] * 3 + [w.get("rate", 0.3)] * 3, dtype=dtype)
    rhc = RecedingHorizonController(
        model, xr, ur, Q=torch.diag(Q), R=float(w.get("control", 0.5)), S=float(w.get("control_rate", 2.0)),
        Q_terminal=torch.diag(10 * Q), dt_control=dt_c, horizon=int(ctl.get("horizon", 40)),
        iters_per_step=int(ctl.get("iters_per_step", 1)),
    )  # fmt: skip
    return rhc, xr, ur, kind, traj


def run_eval(cfg: dict) -> dict:
    from ..data import read_ground_truth, truth_paths, write_dataset
    from ..metrics import aligned_error
    from ..state import QUAT
    from ..geometry import quat_angle_between

    dtype = torch.float64
    torch.set_num_threads(int(cfg.get("threads") or 1))
    out = prepare_out_dir(cfg["out_dir"], bool(cfg.get("overwrite", False)))
    learned_dir = cfg.get("learned")
    if learned_dir is None:
        from .train import run_train

        learned_dir = out / "learned"
        if not (learned_dir / "trajectory" / "meta" / "info.json").exists():
            print(f"eval: no learned= given: learning a flip first into {learned_dir}")
            tcfg = dict(cfg.get("train") or {})
            tcfg.update(out_dir=str(learned_dir), resume=True)
            run_train(tcfg)
    learned_dir = Path(learned_dir).expanduser().resolve()
    if not (learned_dir / "trajectory" / "meta" / "info.json").exists():
        raise CommandError(f"learned={learned_dir}: expected a train.py output directory with trajectory/")
    rhc, xr, ur, kind, traj = _controller(learned_dir, cfg, dtype)
    env = make_env(dict(cfg.get("env") or {}))
    dt_env = float(getattr(env, "dt", 0.02))
    dt_c = rhc.dt
    duration = (xr.shape[0] - 1) * dt_c
    obs, info = env.reset(seed=int(cfg.get("seed", 0)), options={"state": xr[0].numpy()})
    t0 = time.perf_counter()
    rhc.full_horizon_solve(xr[:1])
    t_full = time.perf_counter() - t0
    n_steps = int(math.floor(duration / dt_env + 1e-9)) + 1
    states, actions, true_states = [], [], []
    next_solve, crashed, solve_times = 0.0, False, []
    for k in range(n_steps):
        t_now = k * dt_env
        x = torch.as_tensor(np.asarray(obs, dtype=np.float64))[None]
        if t_now + 1e-9 >= next_solve:
            ts = time.perf_counter()
            u = rhc.act(x, int(round(t_now / dt_c)))
            solve_times.append(time.perf_counter() - ts)
            next_solve += dt_c
            t_solve = t_now
        else:
            u = rhc.feedback(x, t_now - t_solve)
        states.append(x[0])
        actions.append(u[0])
        if "true_state" in info:
            true_states.append(torch.as_tensor(np.asarray(info["true_state"], dtype=np.float64)))
        obs, _, terminated, truncated, info = env.step(u[0].numpy().astype(np.float32))
        if terminated:
            crashed = bool(info.get("crashed", True))
            break
    S = torch.stack(states)
    A = torch.stack(actions)
    flown = torch.stack(true_states) if len(true_states) == len(states) else S
    # against the learned reference on the clock
    t_flown = torch.arange(S.shape[0], dtype=dtype) * dt_env
    idx = (t_flown / dt_c).round().long().clamp(max=xr.shape[0] - 1)
    e_pos = (flown[:, 0:3] - xr[idx, 0:3]).norm(dim=-1)
    e_att = quat_angle_between(flown[:, QUAT], xr[idx, QUAT])
    metrics = {
        "model": kind,
        "env": dict(cfg.get("env") or {"id": "HeliTorch-v0"}),
        "env_dt_s": dt_env,
        "control_dt_s": dt_c,
        "horizon_steps": rhc.horizon,
        "duration_s": float(S.shape[0] * dt_env),
        "crashed": crashed,
        "vs_learned": {"rms_pos_m": float(e_pos.pow(2).mean().sqrt()), "rms_att_deg": float(e_att.pow(2).mean().sqrt() * 180 / math.pi)},
        "control_effort": {"rms_u": float(A.pow(2).mean().sqrt()), "rms_du_per_s": float((A[1:] - A[:-1]).pow(2).mean().sqrt() / dt_env),
                           "mean_collective": float(A[:, 3].mean())},  # fmt: skip
        "timing_s": {"full_horizon_solve": t_full, "median_resolve": float(np.median(solve_times)), "real_time_factor": float(dt_c / np.median(solve_times))},
    }
    demos_root = _demos_root(learned_dir)
    if demos_root is not None and truth_paths(demos_root)[0].exists():
        tens, _ = read_ground_truth(demos_root)
        e = aligned_error(flown, tens["intended_state"].double())
        metrics["vs_intended"] = {"rms_pos_m": e["rms_pos"], "rms_att_deg": e["rms_att_deg"]}
    fps = 1.0 / dt_env
    if abs(fps - round(fps)) < 1e-6:
        write_dataset(out / "flight", [{"state": S.float().numpy(), "action": A.float().numpy(), "task": traj.tasks[0]}],
                      fps=int(round(fps)), repo_id="heli_torch/flight", overwrite=True)  # fmt: skip
    write_json(out / "metrics.json", metrics)
    _figures(out, flown, xr, dt_env, dt_c, demos_root)
    print(f"eval: flew {metrics['duration_s']:.1f} s with the {kind} model(s): crashed={crashed}, "
          f"RMS position vs learned {metrics['vs_learned']['rms_pos_m']:.2f} m"
          + (f", vs intended {metrics['vs_intended']['rms_pos_m']:.2f} m" if "vs_intended" in metrics else "")
          + f"; re-solve {metrics['timing_s']['median_resolve'] * 1e3:.0f} ms ({metrics['timing_s']['real_time_factor']:.2f}x real time)")  # fmt: skip
    print(f"eval: outputs in {out} (metrics.json, flight/, tb/)")
    return metrics


def _demos_root(learned_dir: Path) -> Path | None:
    import json

    p = learned_dir / "summary.json"
    if not p.exists():
        return None
    d = json.loads(p.read_text()).get("dataset")
    return Path(d) if d else None


def _figures(out: Path, flown, xr, dt_env, dt_c, demos_root) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from torch.utils.tensorboard import SummaryWriter

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    if demos_root is not None and (demos_root / "meta" / "info.json").exists():
        from ..data import load_demos

        d = load_demos(demos_root)
        for k in range(len(d)):
            p = d.state[k, : int(d.lengths[k])]
            a.plot(p[:, 0], -p[:, 2], linewidth=0.7, alpha=0.6)
            b.plot(p[:, 1], p[:, 0], linewidth=0.7, alpha=0.6)
    a.plot(xr[:, 0], -xr[:, 2], "k:", linewidth=2, label="learned")
    a.plot(flown[:, 0], -flown[:, 2], "r", linewidth=1.5, label="flown")
    b.plot(xr[:, 1], xr[:, 0], "k:", linewidth=2)
    b.plot(flown[:, 1], flown[:, 0], "r", linewidth=1.5)
    a.set_xlabel("north (m)"), a.set_ylabel("altitude (m)"), b.set_xlabel("east (m)"), b.set_ylabel("north (m)")
    a.legend()
    fig.tight_layout()
    w = SummaryWriter(str(out / "tb"))
    w.add_figure("flight/paths", fig, 0)
    w.close()
