"""``eval.py``: fly a learned trajectory in the simulator (or any gymnasium env of the
project's conventions) with the receding-horizon DDP controller (paper section 5.3),
and the paper's comparison side by side (paper section 6, Table/Fig. 5).

The controller re-solves a 2 s horizon at 20 Hz (``control.dt``, ``control.horizon``)
with the local models (or the crude model), warm-started, with the full-horizon
solution's cost-to-go as terminal cost. The environment steps at its own ``dt``
(default 0.02 s); between re-solves the current plan's feedback gains are applied.

The comparison (``compare``, rows in this order; every flight starts from the same
state with the same seed, so the same wind and sensor noise):

* ``demos``  (a) the expert's demonstrations (needs the demos' ground-truth sidecar:
  their error against the intended trajectory is a score, never an input);
* ``hand``   (b) the hand-specified target, the maneuver program the pilot flies from
  (positions, attitudes, rates of the table; feedforward controls by inverting the
  crude model, :func:`heli_torch.control.feedforward.maneuver_reference`), flown with
  the single crude model: the Abbeel et al. (2007) baseline;
* ``crude``  (c) the learned trajectory with the crude model;
* ``local``  (d) the learned trajectory with the local models of section 4;
* ``refit``  (e) (d) after ``refits`` rounds of refitting the local models with the
  controller's own flights pooled with the demos (paper section 6: "the data from the
  autonomous flights"), the flights aligned on the clock (``tau = t / dt_hidden``).

``model.params`` (optional) replaces the crude model of rows (b) and (c): a crude-parameter
JSON or ``diagnose.py``'s ``augmented_model.json`` (the crude model plus discovered
terms), to fly the same target with a model that knows what discovery found.

The env: ``env.id`` (``HeliTorch-v0`` by default, or any gymnasium env of the project's
conventions, ``env.entry_point=MODULE:CLASS`` to register it); ``HeliTorch-v0`` gets
its ``dt`` default (:data:`PROJECT_ENV_DEFAULTS`), any other env only the ``env.kwargs``
given.

Outputs in ``out_dir``: ``metrics.json`` (per row: RMS position / attitude error against
the row's target on the clock and against the intended trajectory after the best time
alignment when the sidecar is there, position spread, control effort, crash, timings;
``final`` names the last row flown and its keys are repeated at the top level),
``flights/<row>/`` every flight as a LeRobot dataset (same features as the demos),
``flight/`` the last row's, ``local_models_refit<k>.*`` the refitted local models,
``tb/`` (figures: flown against learned, intended and demos) and the table printed.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .common import CommandError, prepare_out_dir, write_json
from .config import CONTROL_WEIGHTS, ControlOptions

__all__ = ["run_eval", "make_env", "Flight", "fly", "score_flight", "ROWS", "format_table", "PROJECT_ENV_DEFAULTS"]

ROWS = ("demos", "hand", "crude", "local", "refit")
ROW_LABELS = {
    "demos": "(a) expert demos (mean / best)",
    "hand": "(b) hand target + crude model",
    "crude": "(c) learned + crude model",
    "local": "(d) learned + local models",
}


# kwargs the project's own env gets unless the user gives them; any other env gets only
# the user's env.kwargs (a foreign env need not know dt). (max_episode_steps is not one:
# gymnasium.make takes it for its TimeLimit wrapper, and eval flies the unwrapped env for
# the flight's duration, ignoring truncation.)
PROJECT_ENV_DEFAULTS = {"HeliTorch-v0": {"dt": 0.02}}


def make_env(spec: dict):
    """``gymnasium.make`` the environment: ``{"id", "entry_point" (optional,
    "module:Class", registered on the fly), "kwargs"}``. ``HeliTorch-v0`` gets
    :data:`PROJECT_ENV_DEFAULTS` under the given kwargs; another env only the given ones.
    A constructor that rejects them is named in one line."""
    import gymnasium as gym

    import heli_torch.sim  # noqa: F401  (registers HeliTorch-v0)

    env_id = spec.get("id") or "HeliTorch-v0"
    if spec.get("entry_point"):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=spec["entry_point"])
    elif env_id not in gym.registry:
        raise CommandError(f"env.id {env_id!r} is not registered; give env.entry_point=MODULE:CLASS")
    kwargs = {**PROJECT_ENV_DEFAULTS.get(env_id, {}), **dict(spec.get("kwargs") or {})}
    try:
        return gym.make(env_id, **kwargs).unwrapped
    except TypeError as e:
        raise CommandError(f"env {env_id!r} cannot be made with env.kwargs {sorted(kwargs)}: {e}") from None


# ----------------------------------------------------------------------------- flying


@dataclass
class Flight:
    """One closed-loop flight: ``measured`` (what the env observed, what a recording
    holds), ``actions`` applied, ``true`` states when the env reports them (scoring
    only), at the env's ``dt``."""

    measured: Tensor  # (N, 13), or (N, 14) with the rotor speed
    actions: Tensor  # (N, 4)
    true: Tensor  # (N, 13): info["true_state"] when given, else measured
    rotor_speed: Tensor  # (N,) info["rotor_speed"] when given, else NaN
    crashed: bool
    dt: float
    dt_control: float = 0.05
    solve_times: list = field(default_factory=list)
    t_full: float = 0.0
    controller_failed: bool = False  # the solver returned a non-finite control (counted as a crash)


class HiddenStateObserver:
    r"""The hidden states of a model with more state than the env measures (an augmented
    model's servo positions, filtered load, clock: ``x = (x_13, z)``), for the controller.

    An open-loop observer: ``z`` is carried by the model itself from the measured state
    and the control applied over each env step,

        z_{k+1} = [f((y_k, z_k), u_k, dt_env)]_z,

    from the target's hidden state at the start. Exact for hidden states driven by the
    controls alone (a servo lag: ``zdot = (u - z) / tau``; a clock), the model's own
    estimate otherwise (a rotor speed behind the load it reads from the measured state)."""

    def __init__(self, model, z0: Tensor, n_measured: int = 13):
        self.model, self.z, self.n = model, z0.clone(), int(n_measured)

    def extend(self, y: Tensor) -> Tensor:
        """The controller's state ``(B, state_dim)`` from the measured ``y (B, n)``."""
        return torch.cat((y, self.z.expand(y.shape[0], -1).to(y)), -1)

    def advance(self, x: Tensor, u: Tensor, dt: float) -> None:
        with torch.no_grad():
            self.z = self.model.step(x.to(self.z), u.to(self.z), float(dt))[..., self.n :]


def with_hidden_states(model, xr: Tensor, ur: Tensor, dt: float, weights: dict) -> tuple[Tensor, dict]:
    """A 13-D target ``(xr (T, 13), ur (T, 4))`` for a model with hidden states: the
    target's hidden states filtered along its controls
    (:meth:`~heli_torch.discrepancy.AugmentedModel.hidden_from_recording`, from equilibrium),
    and the cost weights with zero weight on them (the controller tracks the measured
    state; the hidden ones are what the model needs to predict it). Returns
    ``(x_ext (T, state_dim), weights)``."""
    n = xr.shape[-1]
    z = model.hidden_from_recording(xr[None], ur[None], dt)[0].to(xr)
    pad = model.state_dim - n

    def _pad(W):
        out = W.new_zeros(W.shape[-1] + pad, W.shape[-1] + pad)
        out[: W.shape[-1], : W.shape[-1]] = W
        return out

    w = {k: (_pad(v) if k in ("Q", "Q_terminal") and isinstance(v, Tensor) else v) for k, v in weights.items()}
    return torch.cat((xr, z), -1), w


def fly(env, rhc, x0: Tensor, duration: float, seed: int, reset_options: dict | None = None, rotor_state: bool = False,
        observer: HiddenStateObserver | None = None) -> Flight:  # fmt: skip
    """Fly ``rhc`` (a :class:`~heli_torch.control.RecedingHorizonController`) in ``env``
    for ``duration`` s from ``x0`` (13-D, or 14-D with rotor speed): re-solve every
    ``rhc.dt``, its plan's feedback at the env steps between. ``rotor_state``: the
    controller's state is the observation plus ``info["rotor_speed"]`` (14-D, for the
    rotor-speed model of autorotation). ``observer``: a model with hidden states
    (:class:`HiddenStateObserver`); ``x0`` is then the controller's full start state."""
    dt_env = float(getattr(env, "dt", 0.02))
    dt_c = rhc.dt
    rhc.reset()
    n_meas = 14 if rotor_state else 13
    with_rotor = x0.shape[0] > 13 and observer is None  # else x0's entries past 13 are the model's hidden states
    opts = {"state": x0[:13].numpy(), **({"rotor_speed": float(x0[13])} if with_rotor else {}), **(reset_options or {})}
    obs, info = env.reset(seed=int(seed), options=opts)
    t0 = time.perf_counter()
    rhc.full_horizon_solve(x0[None])
    t_full = time.perf_counter() - t0
    n_steps = int(math.floor(duration / dt_env + 1e-9)) + 1
    states, actions, true_states, rotor = [], [], [], []
    next_solve, crashed, solve_times, t_solve, controller_failed = 0.0, False, [], 0.0, False
    for k in range(n_steps):
        t_now = k * dt_env
        x = torch.as_tensor(np.asarray(obs, dtype=np.float64))[None]
        if rotor_state:
            x = torch.cat((x, x.new_tensor([[float(info["rotor_speed"])]])), -1)
        if observer is not None:
            x = observer.extend(x[:, :n_meas])
        if t_now + 1e-9 >= next_solve:
            ts = time.perf_counter()
            u = rhc.act(x, int(round(t_now / dt_c)))
            solve_times.append(time.perf_counter() - ts)
            next_solve += dt_c
            t_solve = t_now
        else:
            u = rhc.feedback(x, t_now - t_solve)
        if not bool(torch.isfinite(u).all()):  # the solver failed: the flight ends as a crash would
            controller_failed = True
            break
        if observer is not None:
            observer.advance(x, u, dt_env)
            x = x[:, :n_meas]
        states.append(x[0])
        actions.append(u[0])
        if "true_state" in info:
            true_states.append(torch.as_tensor(np.asarray(info["true_state"], dtype=np.float64)))
        rotor.append(float(info.get("rotor_speed", float("nan"))))
        obs, _, terminated, truncated, info = env.step(u[0].numpy().astype(np.float32))
        if terminated:
            crashed = bool(info.get("crashed", True))
            break
    S = torch.stack(states)
    true = torch.stack(true_states)[:, :13] if len(true_states) == len(states) else S[:, :13]
    return Flight(S, torch.stack(actions), true, torch.tensor(rotor, dtype=torch.float64), crashed or controller_failed,
                  dt_env, dt_c, solve_times, t_full, controller_failed)  # fmt: skip


def score_flight(flight: Flight, xr: Tensor, dt_ref: float, intended: Tensor | None = None, in_place: bool = False) -> dict:
    """Metrics of a flight against its target ``xr`` (one state per ``dt_ref`` s, on the
    clock) and, when given, the ``intended`` trajectory (after the best time alignment:
    :func:`heli_torch.metrics.aligned_error`)."""
    from ..geometry import quat_angle_between
    from ..metrics import aligned_error, position_spread
    from ..state import QUAT

    x, A = flight.true, flight.actions
    t = torch.arange(x.shape[0], dtype=x.dtype) * flight.dt
    idx = (t / dt_ref).round().long().clamp(max=xr.shape[0] - 1)
    e_pos = (x[:, 0:3] - xr[idx, 0:3]).norm(dim=-1)
    e_att = quat_angle_between(x[:, QUAT], xr[idx, QUAT])
    m = {
        "crashed": flight.crashed,
        "controller_failed": flight.controller_failed,
        "duration_s": float(x.shape[0] * flight.dt),
        "vs_target": {"rms_pos_m": float(e_pos.pow(2).mean().sqrt()), "rms_att_deg": float(e_att.pow(2).mean().sqrt() * 180 / math.pi)},
        "control_effort": {"rms_u": float(A.pow(2).mean().sqrt()), "rms_du_per_s": float((A[1:] - A[:-1]).pow(2).mean().sqrt() / flight.dt),
                           "mean_collective": float(A[:, 3].mean())},  # fmt: skip
    }
    if in_place:
        m["position_spread_m"] = position_spread(x)
    if flight.solve_times:
        med = float(np.median(flight.solve_times))
        m["timing_s"] = {"full_horizon_solve": flight.t_full, "median_resolve": med, "real_time_factor": float(flight.dt_control / med) if med > 0 else None}
    if intended is not None:
        e = aligned_error(x, intended.double())
        m["vs_intended"] = {"rms_pos_m": e["rms_pos"], "rms_att_deg": e["rms_att_deg"]}
    return m


# ------------------------------------------------------------------------- controllers


def _weights(cfg: dict, dtype) -> dict:
    """The cost weights of ``cfg["control"]["weights"]``, the rest from
    :data:`~heli_torch.workflows.config.CONTROL_WEIGHTS` (ControlOptions' defaults)."""
    w = {**CONTROL_WEIGHTS, **dict((cfg.get("control") or {}).get("weights") or {})}
    Q = torch.tensor([w["pos"]] * 3 + [w["vel"]] * 3 + [w["att"]] * 3 + [w["rate"]] * 3, dtype=dtype)
    return dict(Q=torch.diag(Q), R=float(w["control"]), S=float(w["control_rate"]), Q_terminal=torch.diag(10 * Q))


def make_controller(model, xr: Tensor, ur: Tensor, cfg: dict, weights: dict | None = None):
    """The receding-horizon controller of ``cfg["control"]`` tracking ``(xr, ur)``;
    ``weights`` (``Q, R, S, Q_terminal``) replaces the configured ones (e.g. with a
    rotor-speed row)."""
    from ..control import RecedingHorizonController

    d = ControlOptions
    ctl = dict(cfg.get("control") or {})
    return RecedingHorizonController(
        model, xr, ur, **(weights or _weights(cfg, xr.dtype)), dt_control=float(ctl.get("dt", d.dt)),
        horizon=int(ctl.get("horizon", d.horizon)), iters_per_step=int(ctl.get("iters_per_step", d.iters_per_step)),
    )  # fmt: skip


@dataclass
class Learned:
    """A train.py output directory, read: the trajectory at the control rate and what
    eval needs of the rest."""

    root: Path
    traj: object  # Demos of the one learned episode
    x: Tensor  # (T, 13) hidden steps
    u: Tensor  # (T, 4)
    dt_hidden: float
    stride: int  # hidden steps per control step
    summary: dict

    @property
    def xr(self) -> Tensor:
        return self.x[:: self.stride]

    @property
    def ur(self) -> Tensor:
        return self.u[:: self.stride].clamp(-1, 1)

    @property
    def task(self) -> str:
        return self.traj.tasks[0]

    def crude_model(self, dtype):
        from ..dynamics import CrudeModel
        from .train import load_dynamics

        m = self.summary.get("model") or {}
        params = m.get("used", m.get("params"))  # the parameter file train.py learned with (model.params=auto: resolved)
        if params and not Path(params).is_absolute():
            params = str(self.root / params)
        return load_dynamics({"params": params}, dtype) if params else CrudeModel(dtype=dtype)

    def demos_root(self) -> Path | None:
        d = self.summary.get("dataset")
        return Path(d) if d else None

    def aligned_demos(self, dtype=torch.float64):
        """The demos the trajectory was learned from, in ``alignment.json``'s order, and
        the hidden step of every frame ``tau (K, N)`` (held at its last value past each
        demo's end)."""
        from ..data import load_demos

        root = self.demos_root()
        if root is None or not (root / "meta" / "info.json").exists():
            raise CommandError(f"{self.root}/summary.json names the demos {root}, which are not there; refits and autorotation need them")
        al = json.loads((self.root / "alignment.json").read_text())["demos"]
        demos = load_demos(root, episodes=[int(a["episode_index"]) for a in al], dtype=dtype)
        tau = torch.zeros(demos.state.shape[:2], dtype=dtype)
        for k, a in enumerate(al):
            t = torch.as_tensor(a["tau"], dtype=dtype)
            tau[k, : t.shape[0]] = t
            tau[k, t.shape[0] :] = t[-1]
        return demos, tau


def load_learned(learned_dir: Path, dt_control: float, dtype=torch.float64) -> Learned:
    from ..data import load_demos

    if not (learned_dir / "trajectory" / "meta" / "info.json").exists():
        raise CommandError(f"learned={learned_dir}: expected a train.py output directory with trajectory/")
    traj = load_demos(learned_dir / "trajectory", dtype=dtype)
    n = int(traj.lengths[0])
    stride = max(1, int(round(dt_control * traj.fps)))
    if abs(stride / traj.fps - dt_control) > 1e-9:
        raise CommandError(f"control.dt={dt_control} s is not a whole number of the learned trajectory's steps (1/{traj.fps} s)")
    p = learned_dir / "summary.json"
    summary = json.loads(p.read_text()) if p.exists() else {}
    return Learned(learned_dir, traj, traj.state[0, :n], traj.action[0, :n], 1.0 / traj.fps, stride, summary)


def _demo_recording(learned: Learned, dtype):
    """The demos with the learned alignment, as :class:`~heli_torch.models.local.AlignedRecording`."""
    from ..models.local import AlignedRecording

    demos, tau = learned.aligned_demos(dtype)
    return AlignedRecording(demos.state, demos.action, demos.lengths, tau.clamp(min=0), demos.dt)


def _flight_recording(flight: Flight, dt_hidden: float):
    from ..models.local import AlignedRecording

    n = flight.measured.shape[0]
    tau = (torch.arange(n, dtype=flight.measured.dtype) * flight.dt / dt_hidden)[None]
    return AlignedRecording(flight.measured[None], flight.actions[None], torch.tensor([n]), tau, flight.dt)


# ------------------------------------------------------------------------------ eval


def run_eval(cfg: dict) -> dict:
    """Run eval.py as configured (conf/eval.yaml, schema :class:`heli_torch.workflows.config.EvalConfig`:
    an unknown key or a value of the wrong type is a one-line error); returns the metrics."""
    from dataclasses import asdict

    from ..data import read_ground_truth, truth_paths, write_dataset
    from ..dynamics import TimeVaryingCrudeModel
    from ..models.local import LocalModelConfig, fit_local_models, load_local_models, save_local_models
    from .config import EvalConfig, typed

    cfg = asdict(typed(EvalConfig, cfg, "eval"))  # every key present, at the schema's defaults: no fallbacks below
    dtype = torch.float64
    torch.set_num_threads(int(cfg["threads"] or 1))
    rows = _rows(cfg)
    refits = int(cfg["refits"] or 0)
    out = prepare_out_dir(cfg["out_dir"], bool(cfg["overwrite"]))
    learned_dir = cfg["learned"]
    if learned_dir is None:
        from .train import run_train

        learned_dir = out / "learned"
        if not (learned_dir / "trajectory" / "meta" / "info.json").exists():
            print(f"eval: no learned= given: learning a flip first into {learned_dir}")
            tcfg = dict(cfg["train"] or {})
            tcfg.update(out_dir=str(learned_dir), resume=True)
            run_train(tcfg)
    learned_dir = Path(learned_dir).expanduser().resolve()
    dt_c = float(cfg["control"]["dt"])
    L = load_learned(learned_dir, dt_c, dtype)
    env = make_env(dict(cfg["env"]))
    seed = int(cfg["seed"])
    crude = L.crude_model(dtype)
    if cfg["model"]["params"]:  # e.g. diagnose.py's augmented model, against the learned dir's crude one
        from .train import load_dynamics

        crude = load_dynamics({"params": cfg["model"]["params"]}, dtype, hidden_states=True)
        print(f"eval: rows hand/crude fly with {type(crude).__name__} from {cfg['model']['params']}")

    demos_root = L.demos_root()
    all_demos = None  # every demo of the dataset, for row (a) and the figures: read once
    if demos_root is not None and (demos_root / "meta" / "info.json").exists():
        from ..data import load_demos

        all_demos = load_demos(demos_root)
    intended, truth = None, None
    if all_demos is not None and truth_paths(demos_root)[0].exists():
        truth, truth_meta = read_ground_truth(demos_root)
        intended = truth["intended_state"].double()
    in_place = _in_place(L.task)

    results: dict[str, dict] = {}
    flights: dict[str, Flight] = {}

    def run_row(name: str, model, xr, ur) -> None:
        observer, weights, xc = None, None, xr
        if model.state_dim > xr.shape[-1]:  # an augmented model with hidden states (a servo lag): observed
            xc, weights = with_hidden_states(model, xr, ur, dt_c, _weights(cfg, xr.dtype))
            observer = HiddenStateObserver(model, xc[0, xr.shape[-1] :], xr.shape[-1])
        rhc = make_controller(model, xc, ur, cfg, weights)
        f = fly(env, rhc, xc[0], (xr.shape[0] - 1) * dt_c, seed, observer=observer)
        flights[name] = f
        results[name] = score_flight(f, xr, dt_c, intended, in_place)
        r = results[name]
        print(f"eval: {name:8s} flew {r['duration_s']:.1f} s, crashed={r['crashed']}, RMS pos vs target {r['vs_target']['rms_pos_m']:.2f} m"
              + (f", vs intended {r['vs_intended']['rms_pos_m']:.2f} m" if "vs_intended" in r else "")
              + f"; re-solve {r['timing_s']['median_resolve'] * 1e3:.0f} ms ({r['timing_s']['real_time_factor']:.2f}x real time)")  # fmt: skip

    if "demos" in rows:
        if truth is None:
            print("eval: row 'demos' skipped: the demos have no ground-truth sidecar to score them against")
        else:
            results["demos"] = _score_demos(truth, truth_meta, all_demos, in_place)
    if "hand" in rows:
        man = _maneuver(L.task)
        if man is None:
            print(f"eval: row 'hand' skipped: task {L.task!r} is not a maneuver of heli_torch.sim.maneuvers")
        else:
            from ..control.feedforward import maneuver_reference

            xh, uh = maneuver_reference(man, crude, dt_c, dtype)
            run_row("hand", crude, xh, uh)
    if "crude" in rows:
        run_row("crude", crude, L.xr, L.ur)
    has_local = (learned_dir / "local_models.json").exists()
    if ("local" in rows or "refit" in rows) and not has_local:
        print(f"eval: rows 'local'/'refit' skipped: {learned_dir} has no local_models.json")
    if "local" in rows and has_local:
        lm = load_local_models(learned_dir / "local_models", dtype)
        run_row("local", TimeVaryingCrudeModel(lm.theta[:: L.stride].contiguous(), rotor=False), L.xr, L.ur)
        if "refit" in rows and refits > 0:
            lm_cfg = dict(L.summary.get("local_models") or {})
            # the learned dir's own local-model options (its summary), the library's defaults where it has none;
            # ridge: a number, or the per-block choice of ridge="cv": choose again
            d0 = LocalModelConfig()
            r0 = lm_cfg.get("ridge", d0.ridge)
            lcfg = LocalModelConfig(sigma_s=float(lm_cfg.get("sigma_s", d0.sigma_s)), ridge=float(r0) if isinstance(r0, (int, float)) else "cv")
            demo_rec = _demo_recording(L, dtype)
            own = [flights["local"]]
            for k in range(1, refits + 1):
                t0 = time.perf_counter()
                usable = [_flight_recording(f, L.dt_hidden) for f in own if not f.crashed]
                lm = fit_local_models(demo_rec.state, demo_rec.action, demo_rec.lengths, demo_rec.tau, demo_rec.dt,
                                      L.dt_hidden, L.x.shape[0], crude, lcfg, extra=usable)  # fmt: skip
                save_local_models(out / f"local_models_refit{k}", lm)
                print(f"eval: refit {k}: local models refitted with {len(usable)} own flight(s) in {time.perf_counter() - t0:.1f} s")
                name = f"refit{k}"
                run_row(name, TimeVaryingCrudeModel(lm.theta[:: L.stride].contiguous(), rotor=False), L.xr, L.ur)
                own.append(flights[name])
    if not flights:
        raise CommandError(f"compare={rows}: nothing was flown")
    final = list(flights)[-1]
    for name, f in flights.items():
        _write_flight(out / "flights" / name, f, L.task, write_dataset)
    _write_flight(out / "flight", flights[final], L.task, write_dataset)
    metrics = {
        "learned": str(learned_dir),
        "task": L.task,
        "env": dict(cfg["env"]),
        "env_dt_s": flights[final].dt,
        "control_dt_s": dt_c,
        "horizon_steps": int(cfg["control"]["horizon"]),
        "seed": seed,
        "rows": results,
        "final": final,
        **results[final],
    }
    write_json(out / "metrics.json", metrics)
    _figures(out, flights, L.xr, intended, all_demos)
    print(format_table({L.task: results}))
    print(f"eval: outputs in {out} (metrics.json, flight/, flights/, tb/)")
    return metrics


def _rows(cfg: dict) -> list[str]:
    rows = cfg.get("compare")
    if rows is None:
        rows = ["local"]
    if isinstance(rows, str):
        rows = [r.strip() for r in rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        raise CommandError(f"compare: unknown row(s) {bad}; expected among {list(ROWS)}")
    return list(rows)


def _maneuver(task: str):
    from ..sim.maneuvers import MANEUVERS, get_maneuver

    return get_maneuver(task) if task in MANEUVERS else None


def _in_place(task: str) -> bool:
    """The maneuver is flown in place (stay-in-place windows cover 90 % of it): its
    position spread is reported."""
    man = _maneuver(task)
    if man is None or not man.stay_in_place:
        return False
    return sum(b - a for a, b in man.stay_in_place) >= 0.9 * man.duration


def _score_demos(truth: dict, meta: dict, demos, in_place: bool) -> dict:
    """Row (a): every demo's error against the intended trajectory; mean and best."""
    from ..metrics import aligned_error, position_spread

    intended = truth["intended_state"].double()
    true = truth["true_state"].double()
    lengths = truth["lengths"].long() if "lengths" in truth else torch.full((true.shape[0],), true.shape[1])
    per = []
    for k in range(true.shape[0]):
        n = int(lengths[k])
        e = aligned_error(true[k, :n], intended)
        a = demos.action[k, : int(demos.lengths[k])].double()
        d = {"rms_pos_m": e["rms_pos"], "rms_att_deg": e["rms_att_deg"], "rms_u": float(a.pow(2).mean().sqrt()),
             "rms_du_per_s": float((a[1:] - a[:-1]).pow(2).mean().sqrt() * demos.fps)}  # fmt: skip
        if in_place:
            d["position_spread_m"] = position_spread(true[k, :n])
        per.append(d)
    mean = {k: float(np.mean([p[k] for p in per])) for k in per[0]}
    best = min(per, key=lambda p: p["rms_pos_m"])
    crashed = int(sum(bool(c) for c in (meta.get("crashed") or [])))
    return {"per_demo": per, "mean": mean, "best": best, "crashed": crashed, "n": len(per)}


def _write_flight(path: Path, f: Flight, task: str, write_dataset) -> None:
    fps = 1.0 / f.dt
    if abs(fps - round(fps)) < 1e-6:
        ep = {"state": f.measured[:, :13].float().numpy(), "action": f.actions.float().numpy(), "task": task}
        if bool(torch.isfinite(f.rotor_speed).all()):
            ep["rotor_speed"] = f.rotor_speed.float().numpy()
        write_dataset(path, [ep], fps=int(round(fps)), repo_id="heli_torch/flight", overwrite=True)


def _fmt(v, spec="{:.2f}"):
    return "-" if v is None else spec.format(v)


def format_table(by_task: dict[str, dict]) -> str:
    """The comparison as a markdown table: one line per (maneuver, row)."""
    lines = ["| maneuver | controller | RMS pos vs intended (m) | RMS att vs intended (deg) | RMS pos vs target (m) | spread (m) | rms u | rms du/dt (1/s) | crashed | real time |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for task, res in by_task.items():
        spread = _in_place(task)
        for name, r in res.items():
            if name == "demos":
                m, b = r["mean"], r["best"]
                lines.append(f"| {task} | {ROW_LABELS['demos']} | {m['rms_pos_m']:.2f} / {b['rms_pos_m']:.2f} | {m['rms_att_deg']:.1f} / {b['rms_att_deg']:.1f} | - | "
                             f"{_fmt(m.get('position_spread_m') if spread else None)} | {m['rms_u']:.2f} | {m['rms_du_per_s']:.1f} | {r['crashed']}/{r['n']} | - |")  # fmt: skip
                continue
            label = ROW_LABELS.get(name) or f"(e) learned + local, refit {name[5:]}x on own flights"
            vi = r.get("vs_intended") or {}
            ce = r["control_effort"]
            tm = r.get("timing_s") or {}
            lines.append(f"| {task} | {label} | {_fmt(vi.get('rms_pos_m'))} | {_fmt(vi.get('rms_att_deg'), '{:.1f}')} | {r['vs_target']['rms_pos_m']:.2f} | "
                         f"{_fmt(r.get('position_spread_m') if spread else None)} | {ce['rms_u']:.2f} | {ce['rms_du_per_s']:.1f} | {'yes' if r['crashed'] else 'no'} | "
                         f"{_fmt(tm.get('real_time_factor'), '{:.2f}x')} |")  # fmt: skip
    return "\n".join(lines)


def _figures(out: Path, flights: dict, xr, intended, demos) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from torch.utils.tensorboard import SummaryWriter

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    if demos is not None:
        for k in range(len(demos)):
            p = demos.state[k, : int(demos.lengths[k])]
            a.plot(p[:, 0], -p[:, 2], linewidth=0.6, alpha=0.4, color="0.5")
            b.plot(p[:, 1], p[:, 0], linewidth=0.6, alpha=0.4, color="0.5")
    if intended is not None:
        a.plot(intended[:, 0], -intended[:, 2], "g--", linewidth=1.2, label="intended")
        b.plot(intended[:, 1], intended[:, 0], "g--", linewidth=1.2)
    a.plot(xr[:, 0], -xr[:, 2], "k:", linewidth=2, label="learned")
    b.plot(xr[:, 1], xr[:, 0], "k:", linewidth=2)
    for name, f in flights.items():
        a.plot(f.true[:, 0], -f.true[:, 2], linewidth=1.2, label=f"flown: {name}")
        b.plot(f.true[:, 1], f.true[:, 0], linewidth=1.2)
    a.set_xlabel("north (m)"), a.set_ylabel("altitude (m)"), b.set_xlabel("east (m)"), b.set_ylabel("north (m)")
    a.legend(fontsize=7)
    fig.tight_layout()
    w = SummaryWriter(str(out / "tb"))
    w.add_figure("flight/paths", fig, 0)
    w.close()
    plt.close(fig)
