"""Recordings with concealed effects, made in the simulator (the demo and the benchmark).

Scoring only: discovery never reads anything here but the recordings. The world is
the crude model (``SimConfig.all_off``) plus sensor noise, gusts (turbulence, no
steady wind) and the effects named, at sizes where each is visible only in its regime.
Flights: closed-loop identification flights (:func:`heli_torch.dynamics.excitation.excitation_flights`,
a feedback pilot whose corrections partly cancel the effect) at altitude, and, when
``low_hover`` episodes are asked for, a human-like pilot (:func:`heli_torch.sim.fly.fly`)
hovering about a metre above the ground (where ground effect lives).

The simulator is imported inside the functions: :mod:`heli_torch.discrepancy` itself
knows only recordings.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["SIM_EFFECT", "Recordings", "scenario_config", "make_recordings"]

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
}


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


def scenario_config(effects: tuple[str, ...] | list[str] = (), gusts: float = 1.0, sensors: bool = True):
    """``SimConfig``: the crude model with ``effects`` on (ids of :data:`SIM_EFFECT`),
    sensor noise and gusts (turbulence scaled by ``gusts``; 0 switches wind off)."""
    from ..sim import SimConfig

    cfg = SimConfig.all_off(physics_hz=100.0)
    cfg.sensors.enabled = bool(sensors)
    cfg.wind.enabled = gusts > 0
    cfg.wind.steady = (0.0, 0.0, 0.0)
    cfg.wind.turbulence_std = tuple(gusts * s for s in cfg.wind.turbulence_std)
    for e in effects:
        if e not in SIM_EFFECT:
            raise ValueError(f"unknown effect {e!r}; expected one of {list(SIM_EFFECT)}")
        section, over = SIM_EFFECT[e]
        sec = getattr(cfg, section)
        sec.enabled = True
        for k, v in over.items():
            setattr(sec, k, v)
        if e == "wind":
            cfg.wind.enabled = True
            cfg.wind.turbulence_std = tuple(gusts * s for s in (0.3, 0.3, 0.15))
    cfg.validate()
    return cfg


def make_recordings(
    effects: tuple[str, ...] | list[str] = (),
    seed: int = 0,
    episodes: int = 6,
    duration_s: float = 30.0,
    low_hover: int = 2,
    fps: float = 50.0,
    gusts: float = 1.0,
) -> Recordings:
    """Fly ``episodes`` identification flights (30 m up) and ``low_hover`` hovers about
    1 m up in the scenario world; recordings padded to one length."""
    from ..dynamics.excitation import SimulatorPlant, excitation_flights
    from ..sim import HeliSim

    cfg = scenario_config(tuple(effects), gusts)
    dt = 1.0 / fps
    sim = HeliSim(cfg, batch_size=episodes, seed=seed)
    fl = excitation_flights(SimulatorPlant(sim, altitude=30.0), episodes, duration_s, dt, seed=seed)
    states, actions = [fl.states], [fl.actions]
    lengths = [fl.lengths]
    if low_hover > 0:
        from ..sim.fly import fly
        from ..sim.maneuvers import get_maneuver
        from ..sim.pilot import HumanPilot

        m = get_maneuver("hover", duration=duration_s, altitude=1.0)
        r = fly(m, [HumanPilot(seed=1000 * seed + i, drift=0.5) for i in range(low_hover)], cfg, fps=fps, seed=seed + 7)
        N = fl.states.shape[1]
        n = min(N, r.states.shape[1])
        pad = lambda a: torch.cat((a[:, :n], a[:, n - 1 : n].expand(-1, N - n, *a.shape[2:])), 1) if n < N else a[:, :N]  # noqa: E731
        states.append(pad(r.states.to(fl.states)))
        actions.append(pad(r.actions.to(fl.actions)))
        lengths.append(r.lengths.clamp(max=N))
    return Recordings(torch.cat(states), torch.cat(actions), torch.cat(lengths), dt, tuple(effects),
                      {"seed": seed, "sim_config": cfg.to_dict()})  # fmt: skip
