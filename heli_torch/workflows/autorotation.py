"""Autorotation (survey section on autorotation; Abbeel et al. 2008): engine off, a glide
with the rotor speed held up by the collective, a flare and a touchdown, flown by the
receding-horizon DDP controller with the rotor-speed model.

Pieces, all from recordings (the demos' ground truth is used for scoring only):

* **The engine cut** in each demo, from its measured rotor speed: with the engine on,
  the governor holds ``Omega`` at its set point within the tachometer noise; the cut is
  the first frame where the rotor speed, averaged over ``smooth_s``, falls ``drop``
  rad/s below its median over the first second.
* **The rotor-speed model** (survey eq. 12 with the inflow term, :mod:`heli_torch.dynamics.crude`)::

      Omegadot = D_5 + C_5 Omega + E_5 u_4 + F_5 sqrt(u^2 + v^2) + G_5 (u_1^2 + u_2^2) + H_5 w

  identified by least squares on the engine-off frames (from the cut to ``ground_m``
  above the ground) of identification recordings (``identification``: autorotations
  with an excited collective; default the demos, whose pilot moves the collective
  because of the rotor speed). With ``rotor_fit_rows="rotor+thrust"`` the heave row
  ``a_w = A_z w + (C_4 u_4 + D_4) s`` comes from the same fit (in a descent the inflow
  damping ``A_z`` and the collective's authority differ from their engine-on values);
  the other parameters from the crude model the trajectory was learned with
  (identified with the engine on, at ``Omega_0``, where ``s = (Omega / Omega_0)^2`` is 1).
* **Local models** (paper section 4) of the 14-D form along the learned trajectory,
  fitted on the aligned demos with their measured rotor speed and regularised toward
  that model (:func:`_local_models`). They are what makes the flare work. The rotor
  equation does not hold one set of coefficients from glide to flare: the simulator's
  true ``dOmegadot/du_4`` is +20 rad/s^2 per unit collective in the glide (the
  windmilling rotor takes more power from the air with more collective) and -24 in the
  flare (medians along the demos, ``benchmarks/bench_autorotation.py``), while the
  single fit's ``E_5`` is +8.3. With the single 14-D model the controller pulls
  collective in the flare, the rotor speed collapses and the flight ends in a
  pitch-collective oscillation into the ground. Ablations (flight seed 0): local rotor
  row with every other row from the single model: lands (0.96 m/s); the single
  model's rotor row with every other row local: crashes (rotor at 51 rad/s); the
  single ``E_5`` alone in the local models: lands (0.69 m/s). So it is the rotor row
  as a whole, fitted per phase, not the collective coefficient alone (the local
  ``E_5`` only moves from +10 in the glide to +4 in the flare: the prior holds it).
* **The rotor-speed reference** along the learned trajectory: at hidden step t, the mean
  of the demos' measured rotor speeds over the frames the learned alignment maps to
  ``t`` (linear interpolation across steps no frame maps to), smoothed over
  ``rotor_reference_smooth_s`` (0.5 s, Gaussian std).
* **The flight** starts at the engine cut of the learned trajectory (the median over
  the demos of the hidden step of their cut) with the engine off, and tracks the
  14-D reference with a 14-D model (the rotor speed scales the thrust through ``s``);
  ``rotor_weight`` weighs the rotor-speed error in the cost, 0 by default: with 0.02
  per (rad/s)^2 the controller, short of rotor speed in the flare, dives for it near
  the ground (measured: a crash). ``rows`` (default all of :data:`ROWS`): ``rotor_local``
  (14-D local models), ``local_13d`` (13-D local models, no rotor speed),
  ``rotor_model`` (the single identified 14-D model), ``crude_13d`` (the crude model).
  Reported per row: crash, touchdown vertical speed (the true sink rate at the first
  frame within ``touch_m`` of the ground), rotor speed at touchdown, RMS errors.
  Outputs: ``autorotation.json`` and ``flight_<row>.pt`` (true and measured states,
  controls, rotor speed, target) in ``out_dir``.

Measured (``benchmarks/bench_autorotation.py``, three flight seeds, README): the 14-D
local models land softest and track best; the single identified 14-D model crashes.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from ..dynamics import CrudeModel
from ..dynamics.crude import ROTOR_PARAM_NAMES, crude_accel
from ..state import OMEGA

__all__ = ["ThrustScaledRotorModel", "engine_cut_frames", "identify_rotor_model", "rotor_speed_reference", "touchdown", "crash_free_episodes"]


class ThrustScaledRotorModel(CrudeModel):
    """The 14-D crude model with the rotor-speed scale ``s = (Omega / Omega_0)^2``
    on the thrust row only (``a_w = A_z w + (C_4 u_4 + D_4) s``); the cyclic and
    tail-rotor authority keep their ``Omega_0`` values. Deviation from the survey's
    eq. (12) model, which scales every control term: on the simulator the cyclic
    authority falls far less than ``Omega^2`` (hub stiffness), and the controller,
    believing it weaker, over-drives the cyclic into a pitch oscillation (measured:
    a crash 12 s into the glide with the full scaling)."""

    def accel(self, x: Tensor, u: Tensor, t=None) -> Tensor:
        th = self.theta.to(x.dtype)
        full = crude_accel(x, u, th, True, self.omega0)
        x0 = torch.cat((x[..., :OMEGA], torch.full_like(x[..., OMEGA : OMEGA + 1], self.omega0)), -1)
        nominal = crude_accel(x0, u, th, True, self.omega0)
        return torch.cat((nominal[..., 0:2], full[..., 2:3], nominal[..., 3:6], full[..., 6:]), -1)


def engine_cut_frames(rotor_speed: Tensor, lengths: Tensor, fps: float, drop: float = 5.0, smooth_s: float = 0.2) -> Tensor:
    """``(K,)`` frame of the engine cut in each recording (``-1``: none found)."""
    K, N = rotor_speed.shape
    w = max(1, int(round(smooth_s * fps)))
    kernel = torch.ones(1, 1, w, dtype=rotor_speed.dtype) / w
    sm = torch.nn.functional.conv1d(rotor_speed[:, None], kernel)[:, 0]  # (K, N - w + 1), value at the window's end
    out = torch.full((K,), -1, dtype=torch.long)
    n1 = max(1, int(fps))
    for k in range(K):
        n = int(lengths[k])
        base = rotor_speed[k, : min(n1, n)].median()
        below = (sm[k, : max(0, n - w + 1)] < base - drop).nonzero()
        if below.numel():
            out[k] = int(below[0, 0]) + w - 1
    return out


def crash_free_episodes(state: Tensor, lengths: Tensor, max_sink: float = 1.0, max_tilt_deg: float = 25.0,
                        ground_m: float = 1.0) -> list[int]:  # fmt: skip
    """Indices of the recordings that do not end in a hard ground contact: the last
    frame is not within ``ground_m`` of the ground (NED, ground at 0) sinking faster
    than ``max_sink`` m/s or tilted more than ``max_tilt_deg`` (``cos tilt = 1 - 2
    (q_x^2 + q_y^2)``). Crashed demos end where the helicopter broke."""
    import math

    keep = []
    for k in range(state.shape[0]):
        x = state[k, int(lengths[k]) - 1]
        cos_tilt = 1 - 2 * float(x[7] ** 2 + x[8] ** 2)
        hard = float(x[5]) > max_sink or cos_tilt < math.cos(math.radians(max_tilt_deg))
        if not (float(-x[2]) < ground_m and hard):
            keep.append(k)
    return keep


def identify_rotor_model(state: Tensor, action: Tensor, rotor_speed: Tensor, lengths: Tensor, fps: float, crude,
                         ground_m: float = 0.5, drop: float = 5.0, scale: str = "all", fit_rows: str = "rotor+thrust"):  # fmt: skip
    """The 14-D crude model: the rotor-speed equation fitted on the engine-off frames,
    the rest from ``crude``. ``scale``: ``"all"`` (survey eq. 12: ``s`` scales every
    control term) or ``"thrust"`` (:func:`ThrustScaledRotorModel`: the thrust row only).
    ``fit_rows``: which rows come from the engine-off fit: ``"rotor"`` (the rotor-speed
    equation only) or ``"rotor+thrust"`` (also the heave row ``a_w = A_z w + (C_4 u_4
    + D_4) s``: in an autorotative descent the inflow damping ``A_z`` and the thrust
    per unit collective differ from their engine-on values).
    Returns ``(model, IdentificationResult, cut frames)``."""
    from ..dynamics import identify

    cut = engine_cut_frames(rotor_speed, lengths, fps, drop)
    segs = []
    for k in range(state.shape[0]):
        n = int(lengths[k])
        if cut[k] < 0:
            continue
        x = torch.cat((state[k, :n], rotor_speed[k, :n, None]), -1)[int(cut[k]) :]
        airborne = (-x[:, 2] > ground_m).nonzero()
        end = int(airborne[-1, 0]) + 1 if airborne.numel() else 0
        if end > int(fps):  # at least 1 s of engine-off flight
            segs.append((x[:end], action[k, int(cut[k]) : int(cut[k]) + end]))
    if not segs:
        raise ValueError("no recording has an engine cut (a rotor-speed drop) followed by >= 1 s of flight")
    N = max(s[0].shape[0] for s in segs)
    X = torch.zeros(len(segs), N, 14, dtype=state.dtype)
    U = torch.zeros(len(segs), N, 4, dtype=state.dtype)
    L = torch.tensor([s[0].shape[0] for s in segs])
    for i, (x, u) in enumerate(segs):
        X[i, : x.shape[0]], U[i, : x.shape[0]] = x, u
        X[i, x.shape[0] :], U[i, x.shape[0] :] = x[-1], u[-1]
    res = identify(X, U, 1.0 / fps, L, rotor=True, omega0=crude.omega0)
    params = crude.params
    if scale not in ("all", "thrust"):
        raise ValueError(f"scale must be 'all' or 'thrust', got {scale!r}")
    if fit_rows not in ("rotor", "rotor+thrust"):
        raise ValueError(f"fit_rows must be 'rotor' or 'rotor+thrust', got {fit_rows!r}")
    fitted = list(ROTOR_PARAM_NAMES) + (["A_z", "C_4", "D_4"] if fit_rows == "rotor+thrust" else [])
    params.update({n: float(res.params[n]) for n in fitted})
    cls = ThrustScaledRotorModel if scale == "thrust" else CrudeModel
    return cls(params, rotor=True, omega0=crude.omega0, dtype=state.dtype), res, cut


def rotor_speed_reference(rotor_speed: Tensor, lengths: Tensor, tau: Tensor, T: int, smooth_steps: float = 0.0) -> Tensor:
    """``(T,)`` mean measured rotor speed of the demo frames aligned to each hidden step,
    then (``smooth_steps > 0``) smoothed by a Gaussian of that many hidden steps (std):
    which demos' frames land on a step changes from step to step, and the demos' rotor
    speeds differ by ~10 rad/s at the same aligned time, so the raw mean jumps; a
    controller tracking those jumps pumps the collective."""
    acc = torch.zeros(T, dtype=rotor_speed.dtype)
    cnt = torch.zeros(T, dtype=rotor_speed.dtype)
    for k in range(rotor_speed.shape[0]):
        n = int(lengths[k])
        t = tau[k, :n].long().clamp(0, T - 1)
        acc.index_add_(0, t, rotor_speed[k, :n])
        cnt.index_add_(0, t, torch.ones(n, dtype=rotor_speed.dtype))
    have = (cnt > 0).nonzero()[:, 0]
    if have.numel() == 0:
        raise ValueError("no demo frame is aligned to the trajectory")
    vals = acc[have] / cnt[have]
    grid = torch.arange(T, dtype=rotor_speed.dtype)
    # linear interpolation between steps with frames (held at the ends)
    j = torch.searchsorted(have.to(grid.dtype), grid).clamp(1, max(1, have.numel() - 1))
    if have.numel() == 1:
        return vals.expand(T).clone()
    x0, x1 = have[j - 1].to(grid.dtype), have[j].to(grid.dtype)
    w = ((grid - x0) / (x1 - x0)).clamp(0, 1)
    ref = vals[j - 1] + w * (vals[j] - vals[j - 1])
    if smooth_steps > 0:
        J = int(3 * smooth_steps)
        k = torch.exp(-0.5 * (torch.arange(-J, J + 1, dtype=ref.dtype) / smooth_steps) ** 2)
        pad = torch.nn.functional.pad(ref[None, None], (J, J), mode="replicate")[0, 0]
        ref = torch.nn.functional.conv1d(pad[None, None], (k / k.sum())[None, None])[0, 0]
    return ref


def touchdown(true_state: Tensor, rotor_speed: Tensor, touch_m: float = 0.3) -> dict:
    """Sink rate (m/s, positive down) and rotor speed at the first frame within
    ``touch_m`` of the ground; ``None`` when it never got there."""
    near = (-true_state[:, 2] < touch_m).nonzero()
    if not near.numel():
        return {"touched_down": False, "vertical_speed_m_s": None, "rotor_speed_rad_s": None, "time_index": None}
    i = int(near[0, 0])
    return {"touched_down": True, "vertical_speed_m_s": float(true_state[i, 5]), "rotor_speed_rad_s": float(rotor_speed[i]),
            "horizontal_speed_m_s": float(true_state[i, 3:5].norm()), "time_index": i}  # fmt: skip


ROWS = ("rotor_local", "local_13d", "rotor_model", "crude_13d")


def _local_models(L, demos, tau, crude, model14, t_cut: int, cfg, dims: tuple[int, ...] = (14, 13)) -> dict:
    """Local models along the learned trajectory (paper section 4, :mod:`heli_torch.models.local`)
    from the aligned demos, from the engine cut on, at the control rate: ``{14: the 14-D
    ones (rotor-speed row included, regularised toward the identified 14-D model in
    the survey's form), 13: the 13-D ones (toward the crude model)}``, those of ``dims``.
    What they are for: the rotor equation's coefficients change from glide to flare
    (the simulator's ``dOmegadot/du_4`` changes sign), and one set cannot follow them
    (module docstring: measured, with ablations)."""
    from ..dynamics.crude import TimeVaryingCrudeModel
    from ..models.local import fit_local_models

    out = {}
    for n in dims:
        if n == 14:
            X = torch.cat((demos.state, demos.rotor_speed.to(demos.state.dtype)[..., None]), -1)
            prior = CrudeModel(model14.params, rotor=True, omega0=model14.omega0, dtype=demos.state.dtype)
        else:
            X, prior = demos.state, crude
        lm = fit_local_models(X, demos.action, demos.lengths, tau, 1.0 / demos.fps, L.dt_hidden, L.x.shape[0], prior, cfg)
        th = lm.theta[:: L.stride][t_cut:].contiguous()
        out[n] = TimeVaryingCrudeModel(th, rotor=n == 14, omega0=prior.omega0)
    return out


def run_autorotation(cfg: dict) -> dict:
    """Fly a learned autorotation (a train.py output learned from autorotation demos
    that record the rotor speed) from the engine cut, one flight per row of ``rows``
    (module docstring), and score the demos' touchdowns.

    ``cfg``: ``learned`` (dir), ``out_dir``, ``overwrite``, ``seed``, ``control`` (as
    eval.py's), ``rows``, ``rotor_weight`` (cost per (rad/s)^2 of rotor-speed error, 0),
    ``rotor_scale`` (``all``: the survey's form, that of the local models; ``thrust``:
    :class:`ThrustScaledRotorModel`, torch only and ~20x slower), ``rotor_fit_rows`` (``rotor+thrust``),
    ``local_models`` (:class:`~heli_torch.models.local.LocalModelConfig` fields), ``env``,
    ``identification`` (recordings with rotor speed to identify the rotor model on,
    default the demos: engine-off flights with an excited collective identify it far
    better than demos, whose pilot moves the collective *because of* the rotor speed)."""
    import math
    from dataclasses import asdict

    from ..data import load_demos, read_ground_truth, truth_paths
    from ..models.local import LocalModelConfig
    from .common import CommandError, prepare_out_dir, write_json
    from .config import AutorotationConfig, typed
    from .evaluate import _weights, fly, load_learned, make_env, make_controller, score_flight

    cfg = asdict(typed(AutorotationConfig, cfg, "autorotation"))  # every key present: no fallbacks below
    for key in ("learned", "out_dir"):
        if cfg[key] is None:
            raise CommandError(f"autorotation: {key}=DIR is required")
    want = list(cfg["rows"] or ROWS)
    bad = [r for r in want if r not in ROWS]
    if bad:
        raise CommandError(f"rows: unknown {bad}; expected some of {list(ROWS)}")
    lm_cfg = dict(cfg["local_models"])
    fields = sorted(LocalModelConfig.__dataclass_fields__)
    if set(lm_cfg) - set(fields):
        raise CommandError(f"local_models: unknown {sorted(set(lm_cfg) - set(fields))}; expected some of {fields}")
    dtype = torch.float64
    torch.set_num_threads(int(cfg["threads"] or 1))
    out = prepare_out_dir(cfg["out_dir"], bool(cfg["overwrite"]))
    dt_c = float(cfg["control"]["dt"])
    L = load_learned(Path(cfg["learned"]).expanduser().resolve(), dt_c, dtype)
    demos, tau = L.aligned_demos(dtype)
    root = L.demos_root()
    if demos.rotor_speed is None:
        raise CommandError(f"{root}: the demos record no observation.rotor_speed; the rotor-speed model needs it")
    crude = L.crude_model(dtype)
    ident_root = cfg["identification"]
    sysid = demos if ident_root is None else load_demos(Path(ident_root).expanduser(), dtype=dtype)
    if sysid.rotor_speed is None:
        raise CommandError(f"identification={ident_root}: the recordings hold no observation.rotor_speed")
    model14, ident, _ = identify_rotor_model(sysid.state, sysid.action, sysid.rotor_speed.double(), sysid.lengths, sysid.fps, crude,
                                             scale=str(cfg["rotor_scale"]), fit_rows=str(cfg["rotor_fit_rows"]))  # fmt: skip
    cut = engine_cut_frames(demos.rotor_speed.double(), demos.lengths, demos.fps)
    T = L.x.shape[0]
    om_ref = rotor_speed_reference(demos.rotor_speed.double(), demos.lengths, tau, T,
                                   smooth_steps=float(cfg["rotor_reference_smooth_s"]) / L.dt_hidden)  # fmt: skip
    cut_steps = torch.stack([tau[k, int(c)] for k, c in enumerate(cut) if c >= 0])
    t_cut = int(math.ceil(float(cut_steps.median()) / L.stride))  # control step of the cut
    x14 = torch.cat((L.x, om_ref[:, None]), -1)[:: L.stride][t_cut:]
    xr13, ur = L.xr[t_cut:], L.ur[t_cut:]
    env = make_env(dict(cfg["env"]))
    seed = int(cfg["seed"])
    intended = None
    if truth_paths(root)[0].exists():
        truth, meta = read_ground_truth(root)
        intended = truth["intended_state"].double()
        # the intended trajectory from its engine cut on (its rotor speed is in the sidecar too)
        ci = engine_cut_frames(truth["intended_rotor_speed"].double()[None], torch.tensor([intended.shape[0]]), demos.fps)[0]
        intended = intended[max(0, int(ci)) :]
    rows = {}
    w = _weights(cfg, dtype)
    rw = float(cfg["rotor_weight"])
    Q14 = torch.block_diag(w["Q"], torch.tensor([[rw]], dtype=dtype))
    w14 = {**w, "Q": Q14, "Q_terminal": 10 * Q14}
    dur = (x14.shape[0] - 1) * dt_c
    dims = tuple(n for n, r in ((14, "rotor_local"), (13, "local_13d")) if r in want)
    local = _local_models(L, demos, tau, crude, model14, t_cut, LocalModelConfig(**lm_cfg), dims) if dims else {}
    for name in want:
        rotor_state = name in ("rotor_local", "rotor_model")
        model = {"rotor_local": local.get(14), "rotor_model": model14, "local_13d": local.get(13), "crude_13d": crude}[name]
        rhc = make_controller(model, x14, ur, cfg, weights=w14) if rotor_state else make_controller(model, xr13, ur, cfg)
        x0 = x14[0]
        f = fly(env, rhc, x0 if rotor_state else x0[:13], dur, seed,
                reset_options={"engine_on": False, "rotor_speed": float(x14[0, 13])}, rotor_state=rotor_state)  # fmt: skip
        r = score_flight(f, x14 if rotor_state else xr13, dt_c, intended)
        r["touchdown"] = touchdown(f.true, f.rotor_speed)
        r["min_rotor_speed_rad_s"] = float(f.rotor_speed.min())
        rows[name] = r
        torch.save({"true": f.true, "measured": f.measured, "actions": f.actions, "rotor_speed": f.rotor_speed, "target": x14}, out / f"flight_{name}.pt")
        td = r["touchdown"]
        print(f"autorotation: {name}: crashed={r['crashed']}, touchdown sink {td['vertical_speed_m_s']} m/s at rotor speed "
              f"{td['rotor_speed_rad_s']} rad/s, RMS pos vs target {r['vs_target']['rms_pos_m']:.2f} m")  # fmt: skip
    if intended is not None:
        touch = []
        for k in range(truth["true_state"].shape[0]):
            n = int(truth["lengths"][k])
            touch.append(touchdown(truth["true_state"][k, :n].double(), truth["true_rotor_speed"][k, :n].double()))
        rows["demos"] = {"touchdowns": touch, "crashed": [bool(c) for c in meta.get("crashed", [])]}
    result = {
        "learned": str(L.root),
        "engine_cut_control_step": t_cut,
        "engine_cut_frames": cut,
        "identification": str(ident_root) if ident_root else str(root),
        "rotor_params": {n: float(ident.params[n]) for n in ROTOR_PARAM_NAMES},
        "rotor_stderr": {n: float(ident.stderr[n]) for n in ROTOR_PARAM_NAMES},
        "rotor_weight": rw,
        "rotor_scale": str(cfg["rotor_scale"]),
        "rotor_fit_rows": str(cfg["rotor_fit_rows"]),
        "rows": rows,
    }
    if 14 in local:  # the local models' collective coefficient, by phase of the reference
        e5 = local[14].theta[:, local[14].param_names.index("E_5")]
        alt = -x14[: e5.shape[0], 2]
        pick = lambda m: float(e5[m].median()) if bool(m.any()) else float("nan")  # noqa: E731
        result["local_E_5"] = {"glide": pick(alt > 10), "flare": pick((alt < 5) & (alt > 0.3))}
    write_json(out / "autorotation.json", result)
    return result
