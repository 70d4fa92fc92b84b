r"""Recordings with concealed effects, made in the simulator (the demo, the tests and the
benchmark of discrepancy discovery).

Scoring only: discovery never reads anything here but the recordings. The world is
the crude model (``SimConfig.all_off``) plus sensor noise, gusts (turbulence, no
steady wind) and the effects named, at sizes where each is visible only in its regime.

Two kinds of flights:

* ``"excitation"``: closed-loop identification flights
  (:func:`heli_torch.dynamics.excitation.excitation_flights`, a feedback pilot whose
  corrections partly cancel the effect) at 30 m and, with ``low_hover``, a human-like
  pilot (:func:`heli_torch.sim.fly.fly`) hovering about a metre above the ground;
* ``"missions"``: flights of the kind real recordings have (and the foreign packs of
  ``/work/shared/foreign``): a low hover within a metre of the ground, a climb, hovers,
  forward legs at 3-13 m/s with hard stick inputs, yaw turns, climbs and descents, flown
  by a cascaded tracking pilot (:func:`mission_flights`, position -> velocity -> tilt
  -> rates, with small colored stick noise).

An effect is named by its discovery id (:data:`SIM_EFFECT`), optionally with a variant,
``"rotor_speed_droop@lag"`` (:data:`VARIANTS`). Two mismatches are made from the
recordings rather than the physics: ``recording_latency`` (actions logged ``n`` frames
ahead of, or behind, the state) and ``changing_wind`` (a wind in some flights and not
in others, turning slowly during a flight).

:func:`scenario_env` is the scenario world as a gymnasium env (``HeliTorch-v0`` with the
scenario's config), for flying controllers in it (``eval.py env.id=HeliScenario-v0
env.entry_point=heli_torch.workflows.scenarios:scenario_env +env.kwargs.effects=[wind]``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["SIM_EFFECT", "VARIANTS", "Recordings", "scenario_config", "make_recordings", "mission_flights",
           "parse_effects", "scenario_env", "scenario_vector_env"]  # fmt: skip

# discrepancy effect id -> how the simulator switches it on (section, overrides)
SIM_EFFECT: dict[str, tuple[str, dict]] = {
    "translational_lift": ("translational_lift", {}),
    "ground_effect": ("ground_effect", {}),
    "rotor_speed_droop": ("rotor_speed", {"max_power": 900.0, "governor_kp": 0.08, "governor_ki": 0.08}),
    "quadratic_drag": ("quadratic_drag", {"drag_area": (0.15, 0.3, 0.3)}),
    "wind": ("wind", {"steady": (3.0, -2.0, 0.0)}),
    "actuator_lag": ("actuator_lag", {"time_constant": 0.05}),
    "collective_yaw_coupling": ("torque", {}),
    "cyclic_cross_coupling": ("cyclic_cross_coupling", {"phase_deg": 10.0}),
    "mass_change": ("payload", {"mass_rate": -0.03}),
    "cg_offset": ("cg_offset", {"offset": (0.02, 0.015, 0.0)}),
    # recording mismatches and parameter errors
    "gyro_bias": ("sensors", {"rate_bias": (0.02, -0.015, 0.012)}),
    "attitude_offset": ("sensors", {"att_offset_deg": (1.2, -1.5, 0.0)}),
    "control_scaling": ("controls", {"scale": (0.85, 1.12, 1.0, 0.9)}),
    "control_saturation": ("controls", {"limit": (0.45, 0.45, 1.0, 1.0)}),
    "mass_offset": ("payload", {"initial_mass": 5.75}),
    "inertia_offset": ("inertia_error", {"scale": (1.35, 1.25, 1.0)}),
    "recording_latency": ("", {"frames": 3}),  # made from the recordings
    "changing_wind": ("", {"steady": (3.0, -2.0, 0.0), "later": (0.5, 1.5, 0.0)}),  # made per flight
}

# (effect, variant) -> overrides of SIM_EFFECT's (the held-out kinds of the foreign packs)
VARIANTS: dict[tuple[str, str], dict] = {
    # a first-order lag (1 s) of rotor speed behind collective and cyclic load: a proportional
    # governor (its integral recovers over minutes), profile loads of both pitches, thrust ~ Omega^2
    ("rotor_speed_droop", "lag"): {"max_power": 5000.0, "governor_kp": 0.1, "governor_ki": 1e-4, "cyclic_torque": 3.0,
                                   "collective_torque": 20.0},
    # a payload growing 20 % over the first 60 s, then constant
    ("mass_change", "ramp"): {"mass_rate": 5.0 * 0.2 / 60.0, "max_mass": 6.0},
    ("recording_latency", "behind"): {"frames": -2},
}


def parse_effects(spec) -> list[tuple[str, str | None]]:
    """``"a+b@v"`` (or a list of such ids) -> ``[(effect, variant or None)]``; unknown ids
    raise ValueError naming them."""
    items = spec.split("+") if isinstance(spec, str) else list(spec)
    out = []
    for it in items:
        it = str(it).strip()
        if not it or it == "none":
            continue
        name, _, var = it.partition("@")
        if name not in SIM_EFFECT:
            raise ValueError(f"unknown effect {name!r}; expected one of {list(SIM_EFFECT)} (optionally @variant)")
        if var and (name, var) not in VARIANTS:
            raise ValueError(f"unknown variant {it!r}; expected one of {[f'{a}@{b}' for a, b in VARIANTS]}")
        out.append((name, var or None))
    return out


def _overrides(name: str, var: str | None) -> dict:
    return {**SIM_EFFECT[name][1], **(VARIANTS[(name, var)] if var else {})}


@dataclass
class Recordings:
    """``states (K, N, 13)``, ``actions (K, N, 4)``, ``lengths (K,)``, ``dt`` s, and the
    effects switched on (truth, for scoring)."""

    states: Tensor
    actions: Tensor
    lengths: Tensor
    dt: float
    effects: tuple[str, ...]
    meta: dict


def scenario_config(effects=(), gusts: float = 1.0, sensors: bool = True, physics_hz: float = 100.0):
    """``SimConfig``: the crude model with ``effects`` on (ids of :data:`SIM_EFFECT`, with
    ``@variant``), sensor noise and gusts (turbulence scaled by ``gusts``; 0 switches wind
    off)."""
    from ..sim import SimConfig

    cfg = SimConfig.all_off(physics_hz=physics_hz)
    cfg.sensors.enabled = bool(sensors)
    cfg.wind.enabled = gusts > 0
    cfg.wind.steady = (0.0, 0.0, 0.0)
    cfg.wind.turbulence_std = tuple(gusts * s for s in cfg.wind.turbulence_std)
    for name, var in parse_effects(effects):
        section, _ = SIM_EFFECT[name]
        if not section:
            continue  # made from the recordings (make_recordings)
        sec = getattr(cfg, section)
        if section != "sensors":
            sec.enabled = True
        for k, v in _overrides(name, var).items():
            setattr(sec, k, v)
        if name == "wind":
            cfg.wind.enabled = True
            cfg.wind.turbulence_std = tuple(gusts * s for s in (0.3, 0.3, 0.15))
    cfg.validate()
    return cfg


class _ScheduledPlant:
    """A :class:`~heli_torch.dynamics.excitation.SimulatorPlant` whose steady wind follows
    ``wind(t) -> (B, 3)`` (a world property set between frames, never read by discovery)."""

    def __init__(self, plant, wind_at):
        self.plant, self.wind_at, self.t = plant, wind_at, 0.0
        self.state_dim = plant.state_dim

    def reset(self, n, gen):
        self.t = 0.0
        self.plant.reset(n, gen)
        self.plant.sim.wind.steady = self.wind_at(0.0).to(self.plant.sim.wind.steady)

    def measure(self):
        return self.plant.measure()

    @property
    def true_state(self):
        return self.plant.true_state

    def step(self, u, dt):
        self.plant.sim.wind.steady = self.wind_at(self.t).to(self.plant.sim.wind.steady)
        self.plant.step(u, dt)
        self.t += dt


def _changing_wind(K: int, duration_s: float, over: dict):
    """Wind of flight k at time t: even flights ``steady`` at the start, turning
    linearly to ``later`` by the end; odd flights calm (present in part of the data,
    changing during a flight)."""
    w1, w2 = torch.tensor(over["steady"], dtype=torch.float64), torch.tensor(over["later"], dtype=torch.float64)
    windy = (torch.arange(K) % 2 == 0).to(torch.float64)[:, None]

    def wind_at(t: float) -> Tensor:
        a = min(max(t / duration_s, 0.0), 1.0)
        return windy * ((1.0 - a) * w1 + a * w2)

    return wind_at


# --------------------------------------------------------------------------- missions


def _min_jerk(a: Tensor, b: Tensor, n: int, dt: float):
    """``n`` frames from ``a`` to ``b`` (``(3,)``) along the minimum-jerk profile:
    positions, velocities, accelerations ``(n, 3)``."""
    T = max(n, 1) * dt
    s = (torch.arange(n, dtype=torch.float64) + 1) / max(n, 1)
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    v = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    acc = (60 * s - 180 * s**2 + 120 * s**3) / (T * T)
    d = (b - a)[None]
    return a[None] + p[:, None] * d, v[:, None] * d, acc[:, None] * d


def _mission_reference(gen: torch.Generator, duration_s: float, dt: float, low_frac: float = 0.22):
    """One mission's reference ``pos, vel, acc (N, 3)`` NED and ``yaw (N,)``: a low hover
    (0.7-1.0 m, slow height and position wander) for ``low_frac`` of the flight, a climb
    to 12 m, then repeated [leg at 4-13 m/s, hover, yaw turn, climb or descent] pieces."""
    N = int(round(duration_s / dt))
    r = lambda lo, hi: lo + (hi - lo) * float(torch.rand((), generator=gen, dtype=torch.float64))  # noqa: E731
    P, V, A, Y = [], [], [], []
    n_low = int(low_frac * N)
    t = torch.arange(n_low, dtype=torch.float64) * dt
    h0 = r(0.85, 1.1)
    ph = r(0, 2 * math.pi)
    h = h0 + 0.25 * torch.sin(2 * math.pi * t / r(7, 11) + ph) + 0.08 * torch.sin(2 * math.pi * t / r(2.5, 4))
    wn = 0.3 * torch.sin(2 * math.pi * t / r(6, 10) + r(0, 6))
    we = 0.3 * torch.sin(2 * math.pi * t / r(6, 10) + r(0, 6))
    pos = torch.stack((wn, we, -h), -1)
    vel = torch.cat((torch.zeros(1, 3, dtype=torch.float64), (pos[1:] - pos[:-1]) / dt), 0)
    P.append(pos), V.append(vel), A.append(torch.zeros_like(pos)), Y.append(torch.zeros(n_low, dtype=torch.float64))
    cur, yaw = pos[-1].clone(), 0.0

    def go(target: Tensor, speed: float, yaw_to: float | None = None):
        nonlocal cur, yaw
        dist = float((target - cur).norm())
        n = max(int(round(1.875 * dist / max(speed, 0.1) / dt)), int(round(2.0 / dt)))
        p, v, a = _min_jerk(cur, target, n, dt)
        y0, y1 = yaw, yaw if yaw_to is None else yaw_to
        s = (torch.arange(n, dtype=torch.float64) + 1) / n
        P.append(p), V.append(v), A.append(a), Y.append(y0 + (y1 - y0) * (10 * s**3 - 15 * s**4 + 6 * s**5))
        cur, yaw = target.clone(), y1

    def hold(seconds: float):
        n = int(round(seconds / dt))
        P.append(cur[None].expand(n, 3).clone()), V.append(torch.zeros(n, 3, dtype=torch.float64))
        A.append(torch.zeros(n, 3, dtype=torch.float64)), Y.append(torch.full((n,), yaw, dtype=torch.float64))

    go(cur + torch.tensor([0.0, 0.0, -(12.0 - h0)], dtype=torch.float64), r(3.0, 4.5))
    hold(r(3, 6))
    while sum(p.shape[0] for p in P) < N:
        heading = r(-math.pi, math.pi)
        d = r(25, 70)
        go(cur + d * torch.tensor([math.cos(heading), math.sin(heading), 0.0], dtype=torch.float64), r(5, 16))
        hold(r(2, 5))
        go(cur.clone(), 1.0, yaw + (1 if r(0, 1) > 0.5 else -1) * r(0.8, 1.6))  # a yaw turn in place
        alt = r(8, 25)
        go(torch.tensor([float(cur[0]), float(cur[1]), -alt], dtype=torch.float64), r(2.5, 5))
        hold(r(2, 4))
    cat = lambda L: torch.cat(L, 0)[:N]  # noqa: E731
    return cat(P), cat(V), cat(A), cat(Y)


def mission_flights(config, n_episodes: int, duration_s: float, dt: float, seed: int = 0, wind_at=None,
                    stick_noise: float = 0.025):  # fmt: skip
    """Fly ``n_episodes`` missions (:func:`_mission_reference`, each its own) in one
    batched simulator with ``config``; the pilot sees only the measured state.

    Pilot (cascaded, gains fixed, authority of the crude-model defaults)::

        a_d   = a_ref + k_v (v_ref - v) + k_p (p_ref - p) (+ integral on the vertical)
        tilt  = the roll / pitch pointing the thrust along a_d at the current heading
        u_1,2 = k_w (k_att (tilt_d - tilt) - (p, q)) / (C_1, C_2),  u_3 = k_r (k_y dyaw - r) / C_3
        u_4   = (a_d,down - g) / (cos roll cos pitch) / C_4        (+ colored stick noise)

    Returns :class:`~heli_torch.dynamics.excitation.Flights`-like ``(states, actions,
    true_states)`` tensors ``(K, N, .)``.
    """
    from ..dynamics.crude import DEFAULT_PARAMS
    from ..geometry import quat_from_euler, quat_to_euler
    from ..sim import HeliSim
    from ..state import GRAVITY

    K, N = int(n_episodes), int(round(duration_s / dt))
    gen = torch.Generator().manual_seed(int(seed) * 7919 + 17)
    refs = [_mission_reference(gen, duration_s, dt) for _ in range(K)]
    pr, vr, ar, yr = (torch.stack([r[i] for r in refs]) for i in range(4))
    C1, C2, C3, C4 = (DEFAULT_PARAMS[k] for k in ("C_1", "C_2", "C_3", "C_4"))
    sim = HeliSim(config, batch_size=K, seed=int(seed))
    x0 = torch.zeros(K, 13, dtype=torch.float64)
    x0[:, 0:3] = pr[:, 0]
    x0[:, 6:10] = quat_from_euler(torch.zeros(K), torch.zeros(K), yr[:, 0]).double()
    if wind_at is not None:
        sim.wind.steady = wind_at(0.0).to(sim.wind.steady)
    sim.reset(x0)
    a = math.exp(-2 * math.pi * 2.0 * dt)  # stick noise: first-order low-pass, 2 Hz
    noise = torch.zeros(K, 4, dtype=torch.float64)
    scale = torch.tensor([1.0, 1.0, 0.6, 0.5], dtype=torch.float64) * stick_noise
    kp_h, kv_h, kp_z, kv_z, ki_z = 0.5, 1.1, 1.2, 2.2, 0.6
    k_att, k_w, k_y, k_r, max_tilt = 4.5, 11.0, 2.5, 6.0, math.radians(40.0)
    zint = torch.zeros(K, dtype=torch.float64)
    ys, us, xs = [], [], []
    with torch.no_grad():
        for k in range(N):
            t = k * dt
            if wind_at is not None:
                sim.wind.steady = wind_at(t).to(sim.wind.steady)
            y = sim.measure()["state"].to(torch.float64)
            pos, vel, rate = y[:, 0:3], y[:, 3:6], y[:, 10:13]
            roll, pitch, yaw = quat_to_euler(y[:, 6:10]).unbind(-1)
            e_p, e_v = pr[:, k] - pos, vr[:, k] - vel
            a_h = ar[:, k, :2] + kv_h * e_v[:, :2] + kp_h * e_p[:, :2]
            a_h = a_h * (6.0 / a_h.norm(dim=-1, keepdim=True).clamp(min=6.0))  # at most 6 m/s^2 demanded
            zint = (zint + e_p[:, 2] * dt).clamp(-2.0, 2.0)
            a_z = ar[:, k, 2] + kv_z * e_v[:, 2] + kp_z * e_p[:, 2] + ki_z * zint
            cy, sy = torch.cos(yaw), torch.sin(yaw)
            pitch_d = (-(cy * a_h[:, 0] + sy * a_h[:, 1]) / GRAVITY).clamp(-max_tilt, max_tilt)
            roll_d = ((-sy * a_h[:, 0] + cy * a_h[:, 1]) / GRAVITY).clamp(-max_tilt, max_tilt)
            dyaw = torch.remainder(yr[:, k] - yaw + math.pi, 2 * math.pi) - math.pi
            u1 = k_w * (k_att * (roll_d - roll) - rate[:, 0]) / C1
            u2 = k_w * (k_att * (pitch_d - pitch) - rate[:, 1]) / C2
            u3 = k_r * (k_y * dyaw - rate[:, 2]) / C3
            a_w = (a_z - GRAVITY) / (torch.cos(roll) * torch.cos(pitch)).clamp(min=0.5)
            noise = a * noise + math.sqrt(1 - a * a) * torch.randn(K, 4, generator=gen, dtype=torch.float64) * scale
            u = (torch.stack((u1, u2, u3, a_w / C4), -1) + noise).clamp(-1.0, 1.0)
            ys.append(y)
            us.append(u)
            xs.append(sim.state.to(torch.float64))
            sim.step(u, dt)
    return torch.stack(ys, 1), torch.stack(us, 1), torch.stack(xs, 1)


# ------------------------------------------------------------------------- recordings


def make_recordings(
    effects=(),
    seed: int = 0,
    episodes: int = 6,
    duration_s: float = 30.0,
    low_hover: int = 2,
    fps: float = 50.0,
    gusts: float = 1.0,
    flights: str = "excitation",
) -> Recordings:
    """Recordings of the scenario world with ``effects`` (ids of :data:`SIM_EFFECT`, a list
    or ``"a+b@variant"``).

    ``flights="excitation"``: ``episodes`` identification flights (30 m up) and
    ``low_hover`` hovers about 1 m up; ``"missions"``: ``episodes`` missions of
    ``duration_s`` (``low_hover`` unused: every mission starts with a low hover). All
    padded to one length.
    """
    if flights not in ("excitation", "missions"):
        raise ValueError(f"flights must be 'excitation' or 'missions', got {flights!r}")
    from ..dynamics.excitation import SimulatorPlant, excitation_flights
    from ..sim import HeliSim

    eff = parse_effects(effects)
    names = tuple(n for n, _ in eff)
    cfg = scenario_config(effects, gusts)
    dt = 1.0 / fps
    K_all = episodes + (low_hover if flights == "excitation" else 0)
    wind_at = None
    if "changing_wind" in names:
        over = _overrides("changing_wind", dict(eff)["changing_wind"])
        wind_at = _changing_wind(K_all, duration_s, over)
        cfg.wind.enabled = True
        cfg.wind.turbulence_std = tuple(gusts * s for s in (0.3, 0.3, 0.15))
    if flights == "missions":
        states, actions, _ = mission_flights(cfg, episodes, duration_s, dt, seed=seed, wind_at=wind_at)
        lengths = torch.full((episodes,), states.shape[1], dtype=torch.long)
    else:
        sim = HeliSim(cfg, batch_size=episodes, seed=seed)
        plant = SimulatorPlant(sim, altitude=30.0)
        if wind_at is not None:
            plant = _ScheduledPlant(plant, lambda t: wind_at(t)[:episodes])
        fl = excitation_flights(plant, episodes, duration_s, dt, seed=seed)
        states, actions, lengths = [fl.states], [fl.actions], [fl.lengths]
        if low_hover > 0:
            from ..sim.fly import fly
            from ..sim.maneuvers import get_maneuver
            from ..sim.pilot import HumanPilot

            if wind_at is not None:  # the low hovers fly in the wind of their episode numbers (steady part)
                cfg.wind.steady = tuple(float(v) for v in wind_at(0.0)[episodes])
            m = get_maneuver("hover", duration=duration_s, altitude=1.0)
            r = fly(m, [HumanPilot(seed=1000 * seed + i, drift=0.5) for i in range(low_hover)], cfg, fps=fps, seed=seed + 7)
            N = fl.states.shape[1]
            n = min(N, r.states.shape[1])
            pad = lambda a: torch.cat((a[:, :n], a[:, n - 1 : n].expand(-1, N - n, *a.shape[2:])), 1) if n < N else a[:, :N]  # noqa: E731
            states.append(pad(r.states.to(fl.states)))
            actions.append(pad(r.actions.to(fl.actions)))
            lengths.append(r.lengths.clamp(max=N))
        states, actions, lengths = torch.cat(states), torch.cat(actions), torch.cat(lengths)
    if "recording_latency" in names:
        n = int(_overrides("recording_latency", dict(eff)["recording_latency"])["frames"])
        # n > 0: the action logged at frame t was applied at frame t + n (logged ahead of the state)
        if n > 0:
            states, actions = states[:, :-n], actions[:, n:]
        elif n < 0:
            states, actions = states[:, -n:], actions[:, :n]
        lengths = (lengths - abs(n)).clamp(min=2)
    return Recordings(states, actions, lengths, dt, names,
                      {"seed": seed, "flights": flights, "effects": [f"{a}@{b}" if b else a for a, b in eff],
                       "sim_config": cfg.to_dict()})  # fmt: skip


def scenario_env(effects=(), gusts: float = 1.0, sensors: bool = True, dt: float = 0.02, max_episode_steps: int = 100000):
    """The scenario world (:func:`scenario_config`) as a ``HeliTorch-v0`` env, e.g. the
    "real helicopter" of a closed-loop test: ``eval.py env.id=HeliScenario-v0
    env.entry_point=heli_torch.workflows.scenarios:scenario_env +env.kwargs.effects=[wind]``."""
    from ..sim.env import HeliEnv

    return HeliEnv(scenario_config(effects, gusts, sensors), dt=dt, max_episode_steps=max_episode_steps)


def scenario_vector_env(num_envs: int = 1, effects=(), gusts: float = 1.0, sensors: bool = True, dt: float = 0.02,
                        max_episode_steps: int = 100000):  # fmt: skip
    """:func:`scenario_env` as a vector env (``vector_entry_point``: the replay of
    ``diagnose.py model.source=env`` runs batched)."""
    from ..sim.vector_env import HeliVectorEnv

    return HeliVectorEnv(num_envs, scenario_config(effects, gusts, sensors), dt=dt, max_episode_steps=max_episode_steps)
