"""Identification flights: a stabilising hover feedback plus rich random excitation.

The same flights are flown in any plant answering the batched :class:`Plant` protocol
(``reset / measure / step``): a :class:`~heli_torch.dynamics.base.DynamicsModel` or a
bare step function wrapped in :class:`ModelPlant`, or a simulator wrapped in
:class:`SimulatorPlant` (anything with ``reset(state)``, ``step(action, dt)``,
``measure()``, like ``heli_torch.sim.HeliSim``; nothing here imports the simulator).
The feedback sees only the plant's *measurement* (a noisy state estimate), as on the
real helicopter, so the recordings carry the closed-loop correlations that
identification has to live with.

Every frame ``t`` (``dt`` seconds apart)::

    y_t = plant.measure()                            (noisy state estimate)
    u_t = clip(K(y_t; ref_t) + e_t, -1, 1)           (feedback + excitation)
    record (y_t, u_t);  plant.step(u_t, dt)          (u_t held over [t, t+dt])

``K`` is a cascaded PD around hover (velocity -> tilt -> body rates -> cyclic / tail;
vertical velocity -> collective, with integral action for an unknown trim). The
references ``ref_t`` (velocity NED, yaw rate, tilt offsets, roll/pitch-rate offsets) are
random multisines; the excitation ``e_t`` on every control is a fast random multisine
plus low-pass filtered white noise. Together they excite every regressor of the crude
model: body velocities of several m/s, rates of 1-3 rad/s (so the inertia-coupling
products ``q r`` etc. are visible), thrust changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import torch
from torch import Tensor

from ..geometry import quat_exp, quat_mul, quat_to_euler
from ..state import GRAVITY, QUAT, RATE, ROTOR_STATE_DIM, STATE_DIM, VEL, hover_state
from .base import DynamicsModel
from .crude import DEFAULT_PARAMS, NOMINAL_ROTOR_SPEED

__all__ = [
    "MeasurementNoise",
    "Plant",
    "ModelPlant",
    "SimulatorPlant",
    "Flights",
    "excitation_flights",
    "add_measurement_noise",
]


@dataclass(frozen=True)
class MeasurementNoise:
    """Noise of the state estimate: stationary standard deviations per component and an
    AR(1) coefficient ``corr`` per frame (0 = white, 0.5 = lightly colored).

    Attitude noise is a body-frame rotation vector, ``q_meas = q * exp(e_att)``.
    """

    pos: float = 0.05  # m
    vel: float = 0.05  # m/s
    att_deg: float = 0.3  # deg
    rate: float = 0.01  # rad/s
    rotor: float = 0.2  # rad/s (rotor tachometer, about 2 rpm)
    corr: float = 0.0

    @staticmethod
    def none() -> "MeasurementNoise":
        return MeasurementNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _noise_step(e: Tensor | None, x: Tensor, nz: MeasurementNoise, gen: torch.Generator) -> Tensor:
    """Next AR(1) noise ``e_t = rho e_{t-1} + sqrt(1 - rho^2) xi_t`` (stationary std per
    component), tangent-shaped ``(..., n-1)``; ``e = None`` draws from stationarity."""
    sig = [nz.pos] * 3 + [nz.vel] * 3 + [math.radians(nz.att_deg)] * 3 + [nz.rate] * 3
    sig = x.new_tensor(sig + [nz.rotor] * (x.shape[-1] - STATE_DIM))
    xi = torch.randn(x.shape[:-1] + sig.shape, generator=gen, dtype=x.dtype).to(x.device) * sig
    rho = nz.corr
    return xi if e is None else rho * e + math.sqrt(1 - rho * rho) * xi


def _apply_noise(x: Tensor, e: Tensor) -> Tensor:
    """``x [+] e``, the attitude part as ``q * exp(e_att)``."""
    q = quat_mul(x[..., QUAT], quat_exp(e[..., 6:9]))
    return torch.cat((x[..., :6] + e[..., :6], q, x[..., RATE] + e[..., 9:12], x[..., 13:] + e[..., 12:]), -1)


def add_measurement_noise(states: Tensor, noise: MeasurementNoise, seed: int = 0) -> Tensor:
    """Noisy copy of true states ``(K, N, n)`` with the noise of :class:`ModelPlant`,
    drawn afresh (open loop: the recorded controls never saw this noise)."""
    gen = torch.Generator().manual_seed(int(seed))
    e, out = None, []
    for t in range(states.shape[1]):
        e = _noise_step(e, states[:, t], noise, gen)
        out.append(_apply_noise(states[:, t], e))
    return torch.stack(out, 1)


@runtime_checkable
class Plant(Protocol):
    """What :func:`excitation_flights` flies: a batch of ``K`` helicopters.

    ``state_dim`` is 13 (or 14 with rotor speed last). ``reset`` starts ``K`` episodes
    in hover; ``measure`` returns the state estimate ``(K, state_dim)`` the controller
    sees and the dataset records; ``step`` advances every episode by ``dt`` seconds
    holding ``u (K, 4)``. ``true_state (K, state_dim)`` (or ``None``) is recorded for
    tests, never used by the controller.
    """

    state_dim: int
    true_state: Tensor | None

    def reset(self, n_episodes: int, generator: torch.Generator) -> None: ...

    def measure(self) -> Tensor: ...

    def step(self, u: Tensor, dt: float) -> None: ...


class ModelPlant:
    """A :class:`DynamicsModel` (or ``step_fn(x, u, dt) -> x_next``) as a :class:`Plant`.

    Args:
        model: the plant dynamics.
        noise: measurement noise of :meth:`measure` (default :class:`MeasurementNoise`).
        state_dim: for a bare step function (13 or 14).
        substeps: RK4 substeps per frame of a ``DynamicsModel``.
        process_noise: std (m/s^2, rad/s^2) of white acceleration noise held over each
            frame (0: deterministic plant).
        altitude: start altitude (m).
    """

    def __init__(
        self,
        model: DynamicsModel | Callable[[Tensor, Tensor, float], Tensor],
        noise: MeasurementNoise | None = None,
        state_dim: int | None = None,
        substeps: int = 1,
        process_noise: float = 0.0,
        altitude: float = 50.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ):
        if isinstance(model, DynamicsModel):
            self.state_dim = model.state_dim
            self._step = lambda x, u, dt: model.step(x, u, dt, substeps=substeps)
        elif callable(model):
            self.state_dim = STATE_DIM if state_dim is None else int(state_dim)
            self._step = model
        else:
            raise ValueError(f"model must be a DynamicsModel or a step function, got {type(model).__name__}")
        if self.state_dim not in (STATE_DIM, ROTOR_STATE_DIM):
            raise ValueError(f"state_dim must be 13 or 14, got {self.state_dim}")
        self.noise = MeasurementNoise() if noise is None else noise
        self.process_noise = float(process_noise)
        self.altitude = float(altitude)
        self.dtype, self.device = dtype, device
        self.true_state: Tensor | None = None

    def reset(self, n_episodes: int, generator: torch.Generator) -> None:
        self._gen = generator
        x = hover_state((n_episodes,), self.altitude, self.dtype, self.device)
        if self.state_dim == ROTOR_STATE_DIM:
            x = torch.cat((x, x.new_full((n_episodes, 1), NOMINAL_ROTOR_SPEED)), -1)
        self.true_state = x
        self._e = None  # AR(1) noise state (K, n-1)

    def measure(self) -> Tensor:
        self._e = _noise_step(self._e, self.true_state, self.noise, self._gen)
        return _apply_noise(self.true_state, self._e)

    def step(self, u: Tensor, dt: float) -> None:
        x = self._step(self.true_state, u, dt)
        if self.process_noise > 0:
            w = torch.randn(x.shape[0], 6, generator=self._gen, dtype=x.dtype).to(x.device)
            w = w * (self.process_noise * dt)  # held over the frame: velocity change of one frame
            x = torch.cat((x[..., :3], x[..., VEL] + w[..., :3], x[..., QUAT], x[..., RATE] + w[..., 3:], x[..., 13:]), -1)
        self.true_state = x


class SimulatorPlant:
    """A batched simulator as a :class:`Plant` (duck-typed: ``heli_torch.sim.HeliSim``).

    The simulator needs ``batch_size``, ``reset(state (B, 13), rotor_speed=None)``,
    ``step(action (B, 4), dt)``, ``measure() -> {"state": (B, 13), "rotor_speed": (B,)}``
    (or a ``(B, 13)`` tensor) and, for recording the truth, ``state`` / ``rotor_speed``.
    The episodes start level and still at ``altitude``; ``rotor`` records rotor speed
    as state value 13. The crude model identified on the simulator, and its held-out
    1 s prediction error::

        fl = excitation_flights(SimulatorPlant(HeliSim(batch_size=20)), 20, 60.0, 0.02)
        result, fit = fit_and_score(fl.states, fl.actions, fl.dt, holdout=0.25)
        fit["prediction"]        # heli_torch.dynamics.identify.fit_and_score
    """

    def __init__(self, sim, rotor: bool = False, altitude: float = 50.0):
        self.sim = sim
        self.rotor = bool(rotor)
        self.state_dim = ROTOR_STATE_DIM if rotor else STATE_DIM
        self.altitude = float(altitude)

    def reset(self, n_episodes: int, generator: torch.Generator) -> None:
        if n_episodes != self.sim.batch_size:
            raise ValueError(f"n_episodes ({n_episodes}) must equal the simulator's batch_size ({self.sim.batch_size})")
        self.sim.reset(hover_state((n_episodes,), self.altitude, dtype=torch.float64))

    def _with_rotor(self, state: Tensor, omega) -> Tensor:
        if not self.rotor:
            return state
        return torch.cat((state, torch.as_tensor(omega).to(state).reshape(-1, 1)), -1)

    def measure(self) -> Tensor:
        m = self.sim.measure()
        if isinstance(m, dict):
            return self._with_rotor(m["state"], m.get("rotor_speed"))
        return m[..., : self.state_dim]

    @property
    def true_state(self) -> Tensor | None:
        s = getattr(self.sim, "state", None)
        if s is None:
            return None
        return self._with_rotor(s, getattr(self.sim, "rotor_speed", None)) if self.rotor else s

    def step(self, u: Tensor, dt: float) -> None:
        self.sim.step(u, dt)


@dataclass
class Flights:
    """Recorded identification flights.

    Attributes:
        states: measured states ``(K, N, 13 or 14)`` (the plant's estimate).
        actions: applied controls ``(K, N, 4)``, ``actions[:, t]`` held over [t, t+dt].
        dt: frame period (s).
        lengths: ``(K,)`` valid frames per episode (all ``N``).
        true_states: ``(K, N, n)`` when the plant exposes them, else ``None``.
    """

    states: Tensor
    actions: Tensor
    dt: float
    lengths: Tensor
    true_states: Tensor | None = None
    meta: dict = field(default_factory=dict)


def _multisine(gen, K: int, t: Tensor, n: int, f_lo: float, f_hi: float, rms: float) -> Tensor:
    """``(K, N)`` sum of ``n`` sines, log-uniform random frequencies in ``[f_lo, f_hi]`` Hz,
    random phases, scaled to the RMS ``rms``."""
    if rms == 0:
        return t.new_zeros(K, t.numel())
    f = f_lo * (f_hi / f_lo) ** torch.rand(K, n, 1, generator=gen, dtype=t.dtype)
    ph = 2 * math.pi * torch.rand(K, n, 1, generator=gen, dtype=t.dtype)
    return torch.sin(2 * math.pi * f * t + ph).sum(1) * (rms * math.sqrt(2.0 / n))


def _filtered_noise(gen, K: int, N: int, dt: float, cutoff_hz: float, rms: float, dtype) -> Tensor:
    """``(K, N)`` first-order low-pass white noise, stationary std ``rms``."""
    a = math.exp(-2 * math.pi * cutoff_hz * dt)
    xi = torch.randn(K, N, generator=gen, dtype=dtype) * (rms * math.sqrt(1 - a * a))
    out = torch.empty_like(xi)
    s = torch.randn(K, generator=gen, dtype=dtype) * rms
    for k in range(N):
        s = a * s + xi[:, k]
        out[:, k] = s
    return out


@dataclass(frozen=True)
class _Gains:
    vel: float = 0.8  # 1/s, velocity error -> desired acceleration
    pos: float = 0.05  # 1/s, weak position hold (keeps a simulator off the ground)
    vz: float = 1.5  # 1/s
    vz_int: float = 0.5  # 1/s^2, integral of the vertical velocity error (unknown trim)
    att: float = 4.0  # 1/s, attitude error -> desired rate
    rate: float = 10.0  # 1/s, rate error -> angular acceleration (roll, pitch)
    yaw_rate: float = 6.0  # 1/s
    max_tilt: float = math.radians(35.0)


def excitation_flights(
    plant: Plant | DynamicsModel | Callable[[Tensor, Tensor, float], Tensor],
    n_episodes: int,
    duration_s: float,
    dt: float,
    seed: int = 0,
    noise: MeasurementNoise | None = None,
    amplitude: float = 1.0,
    authority: tuple[float, float, float, float] | None = None,
    process_noise: float = 0.0,
) -> Flights:
    """Fly ``n_episodes`` closed-loop identification flights of ``duration_s`` seconds.

    Args:
        plant: a :class:`Plant`, or a ``DynamicsModel`` / ``step_fn(x, u, dt)`` wrapped
            in :class:`ModelPlant` with ``noise`` and ``process_noise``.
        n_episodes, duration_s, dt: ``K`` episodes of ``N = round(duration_s / dt)``
            frames ``dt`` s apart.
        seed: seeds references, excitation and (wrapped models) the noise.
        noise: measurement noise of a wrapped model; must be ``None`` for a
            :class:`Plant`, which measures itself.
        amplitude: scales every reference and excitation amplitude.
        authority: control authority ``(C_1, C_2, C_3, C_4)`` (rad/s^2, m/s^2 per unit
            control) the feedback divides by; its signs fix the control conventions.
            Default: the crude-model defaults; hover collective starts at ``-g / C_4``.
        process_noise: of a wrapped model (see :class:`ModelPlant`).

    Returns:
        :class:`Flights`: measured states, applied controls, true states if exposed.
    """
    if n_episodes < 1 or not duration_s > 0 or not dt > 0:
        raise ValueError(f"need n_episodes >= 1, duration_s > 0, dt > 0; got {n_episodes}, {duration_s}, {dt}")
    if isinstance(plant, DynamicsModel) or not isinstance(plant, Plant):
        plant = ModelPlant(plant, noise=noise, process_noise=process_noise)
    elif noise is not None or process_noise:
        raise ValueError("noise and process_noise apply to a wrapped model; a Plant measures itself")
    if authority is None:
        authority = tuple(DEFAULT_PARAMS[k] for k in ("C_1", "C_2", "C_3", "C_4"))
    C1, C2, C3, C4 = (float(c) for c in authority)
    if min(abs(C1), abs(C2), abs(C3), abs(C4)) == 0:
        raise ValueError(f"authority must be nonzero, got {authority}")

    K, N = int(n_episodes), int(round(duration_s / dt))
    gen = torch.Generator().manual_seed(int(seed))
    dtype = torch.float64
    t = torch.arange(N, dtype=dtype) * dt
    A = float(amplitude)
    v_ref = torch.stack([_multisine(gen, K, t, 6, 0.02, 0.15, 3.0 * A) for _ in range(2)], -1)
    vz_ref = _multisine(gen, K, t, 6, 0.03, 0.3, 1.5 * A)
    r_ref = _multisine(gen, K, t, 8, 0.05, 1.0, 2.5 * A)
    tilt_ref = torch.stack([_multisine(gen, K, t, 8, 0.1, 1.0, 0.2 * A) for _ in range(2)], -1)
    pq_ref = torch.stack([_multisine(gen, K, t, 8, 0.3, 2.5, 1.5 * A) for _ in range(2)], -1)  # above attitude bandwidth
    exc = torch.stack(
        [
            _multisine(gen, K, t, 10, 0.2, 6.0, r * A) + _filtered_noise(gen, K, N, dt, 3.0, r * A, dtype)
            for r in (0.06, 0.06, 0.05, 0.08)
        ],
        -1,
    )  # (K, N, 4)
    g = _Gains()
    plant.reset(K, gen)
    ys, us, xs = [], [], []
    vz_int = torch.zeros(K, dtype=dtype)
    with torch.no_grad():
        for k in range(N):
            y = plant.measure()
            yd = y.to(dtype).cpu()
            if k == 0:
                p0 = yd[:, :3].clone()
            pos, vel, rate = yd[:, :3], yd[:, VEL], yd[:, RATE]
            roll, pitch, yaw = quat_to_euler(yd[:, QUAT]).unbind(-1)
            # outer loop: velocity (+ weak position hold) -> desired acceleration -> tilt
            a_n, a_e = (g.vel * (v_ref[:, k] + g.pos * (p0[:, :2] - pos[:, :2]) - vel[:, :2])).unbind(-1)
            cy, sy = torch.cos(yaw), torch.sin(yaw)
            pitch_d = (-(cy * a_n + sy * a_e) / GRAVITY + tilt_ref[:, k, 1]).clamp(-g.max_tilt, g.max_tilt)
            roll_d = ((-sy * a_n + cy * a_e) / GRAVITY + tilt_ref[:, k, 0]).clamp(-g.max_tilt, g.max_tilt)
            # inner loop: attitude -> rates -> cyclic / tail, divided by the authority
            u1 = g.rate * (g.att * (roll_d - roll) + pq_ref[:, k, 0] - rate[:, 0]) / C1
            u2 = g.rate * (g.att * (pitch_d - pitch) + pq_ref[:, k, 1] - rate[:, 1]) / C2
            u3 = g.yaw_rate * (r_ref[:, k] - rate[:, 2]) / C3
            # vertical: down-acceleration demand -> thrust along body z, tilt-compensated
            e_vz = vz_ref[:, k] + g.pos * (p0[:, 2] - pos[:, 2]) - vel[:, 2]
            vz_int = vz_int + e_vz * dt
            a_w = (g.vz * e_vz + g.vz_int * vz_int - GRAVITY) / (torch.cos(roll) * torch.cos(pitch)).clamp(min=0.5)
            u = (torch.stack((u1, u2, u3, a_w / C4), -1) + exc[:, k]).clamp(-1.0, 1.0)
            ys.append(yd)
            us.append(u)
            if plant.true_state is not None:
                xs.append(plant.true_state.to(dtype).cpu())
            plant.step(u.to(y), dt)
    return Flights(
        states=torch.stack(ys, 1),
        actions=torch.stack(us, 1),
        dt=float(dt),
        lengths=torch.full((K,), N, dtype=torch.long),
        true_states=torch.stack(xs, 1) if len(xs) == N else None,
        meta={"seed": int(seed), "amplitude": A, "authority": (C1, C2, C3, C4)},
    )
