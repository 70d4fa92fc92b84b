"""Flying maneuvers: pilots in the simulator, recorded like real demonstrations.

:func:`fly` puts ``B`` pilots (one per demo) in one batched :class:`~.simulator.HeliSim`
and records at ``fps`` what a flight log holds: the *measured* state and rotor speed
at frame ``j`` (time ``t_j = j / fps``) and the action computed from it, held from
frame ``j`` to ``j + 1`` (physics runs inside ``HeliSim.step`` at ``physics_hz``).
Ground truth rides along (true states, the pilots' true time warps ``s_j = w(t_j)``).

:func:`intended_trajectory` is the trajectory the demonstrations are noisy, warped,
drifting observations of (the paper's hidden ``z``): the flight of the
:class:`~.pilot.PerfectPilot` with wind, turbulence and sensor noise switched off.
Being a flight, it is flyable by construction.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor

from .config import SimConfig
from .maneuvers import Maneuver, get_maneuver
from .pilot import HumanPilot, PerfectPilot, PilotBatch
from .simulator import HeliSim

__all__ = ["FlightResult", "IntendedTrajectory", "fly", "intended_trajectory", "position_rms"]


@dataclass
class FlightResult:
    """``B`` recorded flights, padded to ``N`` frames (frames ``>= lengths[b]`` are the
    pilot holding the maneuver's end, outside the demo).

    Attributes:
        states: ``(B, N, 13)`` measured states. actions: ``(B, N, 4)``, ``actions[:, j]``
            applied from frame j to j+1. rotor_speed: ``(B, N)`` measured, rad/s.
        true_states: ``(B, N, 13)``, true_rotor_speed: ``(B, N)``: ground truth.
        time_warp: ``(B, N)`` nominal maneuver time ``s`` flown at each frame (s).
        lengths: ``(B,)`` frames in each demo (cut at a crash).
        crashed: ``(B,)`` bool, crashed within its length. landed: ``(B,)`` on the ground at the end.
        fps: recording rate. maneuver: its name. pilots: per-demo parameter dicts.
    """

    states: Tensor
    actions: Tensor
    rotor_speed: Tensor
    true_states: Tensor
    true_rotor_speed: Tensor
    time_warp: Tensor
    lengths: Tensor
    crashed: Tensor
    landed: Tensor
    fps: float
    maneuver: str
    pilots: list[dict] = field(default_factory=list)

    @property
    def times(self) -> Tensor:
        """``(N,)`` frame times (s)."""
        return torch.arange(self.states.shape[1], dtype=self.states.dtype, device=self.states.device) / self.fps

    def episode(self, b: int) -> dict[str, Tensor]:
        """Demo ``b`` unpadded: ``state, action, rotor_speed, true_state, time_warp``."""
        L = int(self.lengths[b])
        return {
            "state": self.states[b, :L],
            "action": self.actions[b, :L],
            "rotor_speed": self.rotor_speed[b, :L],
            "true_state": self.true_states[b, :L],
            "time_warp": self.time_warp[b, :L],
        }


@dataclass
class IntendedTrajectory:
    """The intended trajectory on frames ``t_j = j / fps`` (``s = t``): ``states (N, 13)``,
    ``actions (N, 4)``, ``rotor_speed (N,)``, ``times (N,)`` s, ``crashed``."""

    states: Tensor
    actions: Tensor
    rotor_speed: Tensor
    times: Tensor
    crashed: bool
    fps: float
    maneuver: str


def _as_maneuver(maneuver: Maneuver | str) -> Maneuver:
    return get_maneuver(maneuver) if isinstance(maneuver, str) else maneuver


def fly(
    maneuver: Maneuver | str,
    pilots: PerfectPilot | HumanPilot | Sequence[PerfectPilot | HumanPilot],
    sim_config: SimConfig | None = None,
    fps: float = 50,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    extra_time: float = 0.0,
) -> FlightResult:
    """Fly ``maneuver`` once per pilot, all at once in one simulator.

    Args:
        maneuver: a :class:`Maneuver` or a name of :data:`~.maneuvers.MANEUVERS`.
        pilots: one pilot or a sequence (``B`` demos).
        sim_config: the world (default: every effect on, wind included).
        fps: control and recording rate (Hz); physics runs at ``sim_config.physics_hz``.
        seed: the simulator's seed (wind, sensor noise).
        extra_time: seconds recorded after the slowest demo's end.

    Returns:
        :class:`FlightResult`.
    """
    m = _as_maneuver(maneuver)
    if isinstance(pilots, (PerfectPilot, HumanPilot)):
        pilots = [pilots]
    pilots = list(pilots)
    if not pilots:
        raise ValueError("pilots must hold at least one pilot")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    plans = [p.plan(m, fps) for p in pilots]
    N = max(p.length for p in plans) + int(round(extra_time * fps))
    plans = [p.plan(m, fps, n_frames=N) for p in pilots]
    B = len(plans)
    batch = PilotBatch(m, plans, fps, dtype=dtype, device=device)
    sim = HeliSim(sim_config if sim_config is not None else SimConfig(), batch_size=B, seed=seed, dtype=dtype, device=device)
    x0 = m.initial_state(dtype=dtype, device=device).expand(B, -1)
    sim.reset(x0)
    states, actions, omegas, tstates, tomegas = [], [], [], [], []
    crash_frame = torch.full((B,), N, dtype=torch.long)
    dt = 1.0 / fps
    for j in range(N):
        meas = sim.measure()
        states.append(meas["state"])
        omegas.append(meas["rotor_speed"])
        tstates.append(sim.state)
        tomegas.append(sim.rotor_speed)
        u = batch.act(j, meas["state"], meas["rotor_speed"])
        sim.engine_on = batch.engine_on
        actions.append(u)
        sim.step(u, dt)
        newly = sim.crashed.cpu() & (crash_frame == N)
        crash_frame[newly] = j + 1
    lengths = torch.minimum(batch.lengths, crash_frame + 1).clamp(max=N)
    crashed = crash_frame < batch.lengths
    return FlightResult(
        states=torch.stack(states, 1),
        actions=torch.stack(actions, 1),
        rotor_speed=torch.stack(omegas, 1),
        true_states=torch.stack(tstates, 1),
        true_rotor_speed=torch.stack(tomegas, 1),
        time_warp=batch.s[:, :N].clone(),
        lengths=lengths,
        crashed=crashed,
        landed=sim.landed.cpu().clone(),
        fps=float(fps),
        maneuver=m.name,
        pilots=[p.params for p in plans],
    )


def quiet_config(sim_config: SimConfig | None = None) -> SimConfig:
    """A copy of ``sim_config`` with wind/turbulence and sensor noise switched off."""
    cfg = copy.deepcopy(sim_config) if sim_config is not None else SimConfig()
    cfg.wind.enabled = False
    cfg.sensors.enabled = False
    return cfg


def intended_trajectory(
    maneuver: Maneuver | str,
    sim_config: SimConfig | None = None,
    fps: float = 50,
    pilot: PerfectPilot | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> IntendedTrajectory:
    """The :class:`PerfectPilot`'s flight of ``maneuver`` in ``sim_config`` with wind,
    turbulence and sensor noise off (the other effects as configured)."""
    r = fly(maneuver, pilot or PerfectPilot(), quiet_config(sim_config), fps=fps, dtype=dtype, device=device)
    L = int(r.lengths[0])
    return IntendedTrajectory(
        states=r.true_states[0, :L],
        actions=r.actions[0, :L],
        rotor_speed=r.true_rotor_speed[0, :L],
        times=r.times[:L],
        crashed=bool(r.crashed[0]),
        fps=float(fps),
        maneuver=r.maneuver,
    )


def position_rms(result: FlightResult, intended: IntendedTrajectory, true: bool = False) -> Tensor:
    """Per-demo RMS position error (m) ``(B,)`` against the intended trajectory after
    the true time warp: ``sqrt(mean_j |p_j - p*(s_j)|^2)`` over each demo's frames, with
    ``p*`` linearly interpolated at nominal time ``s_j`` (``true``: true positions, else
    the measured ones)."""
    P = (result.true_states if true else result.states)[..., 0:3]
    ref = intended.states[:, 0:3].to(P)
    x = (result.time_warp.to(P) * intended.fps).clamp(0, ref.shape[0] - 1)
    i0 = x.floor().long().clamp(max=ref.shape[0] - 2)
    w = (x - i0.to(x.dtype))[..., None]
    p_star = ref[i0] * (1 - w) + ref[i0 + 1] * w
    err2 = ((P - p_star) ** 2).sum(-1)
    mask = torch.arange(P.shape[1], device=P.device)[None] < result.lengths.to(P.device)[:, None]
    return torch.sqrt((err2 * mask).sum(-1) / mask.sum(-1))
