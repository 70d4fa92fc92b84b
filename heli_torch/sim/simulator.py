"""``HeliSim``: a batch of simulated helicopters, the stand-in for the real one.

The physics (:mod:`.physics`) is integrated with classical RK4 at ``physics_hz``
under a zero-order hold of the action over each ``step(action, dt)``; after every
substep the quaternion is renormalised, then ground contact, crash detection and the
frozen state of crashed helicopters are applied. Wind gusts and the mass change are
held constant over one substep. With :meth:`SimConfig.all_off` the rigid-body
trajectory equals ``CrudeModel(params=config.base).step(x, u, dt, substeps=k)``.

Ground: height ``h = -pos_d``, plane at ``h = 0`` (the c.g. rests on it). At contact
the downward velocity is removed, skid friction (Coulomb) slows horizontal motion
and yaw, roll/pitch rates stop and the attitude settles level (``level_time_constant``,
yaw kept); a contact faster than ``crash_vertical_speed`` down
or more than ``crash_tilt_deg`` from level sets ``crashed``, as does a non-finite
state. A crashed helicopter stays frozen until ``reset``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ..geometry import quat_from_euler, quat_normalize, quat_to_euler
from ..state import STATE_DIM
from .config import SimConfig
from .physics import ACT, GOV, OM, Env, HeliPhysics
from .sensors import Sensors
from .wind import Wind

__all__ = ["HeliSim", "TrimResult"]


class TrimResult(NamedTuple):
    """``state (B, 13)`` (rates zero), ``action (B, 4)``, ``residual (B, 6)`` (NED accel
    with gravity, angular accel), ``converged (B,)`` bool."""

    state: Tensor
    action: Tensor
    residual: Tensor
    converged: Tensor


class HeliSim:
    """``B`` helicopters flown at once.

    Args:
        config: the world (default :class:`SimConfig`: all effects on but payload);
            read once here (later edits of the object have no effect).
        batch_size: ``B``.
        seed: seed of the simulator's own generator (wind, sensor noise).
        dtype, device: of every tensor.

    Attributes:
        state: true state ``(B, 13)`` (ground truth, for tests only).
        rotor_speed: true ``Omega (B,)`` rad/s.
        last_action: the action ``(B, 4)`` last held.
        time: seconds since reset.
        engine_on: ``(B,)`` bool, settable (off: no engine torque, autorotation).
        crashed, landed: ``(B,)`` bool.
        mass: current mass ``(B,)`` kg (see :meth:`set_mass`).
        nominal_rotor_speed: ``Omega_0`` rad/s.
    """

    def __init__(
        self,
        config: SimConfig | None = None,
        batch_size: int = 1,
        seed: int = 0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.config = config if config is not None else SimConfig()
        self.config.validate()
        self.batch_size = int(batch_size)
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.physics = HeliPhysics(self.config)
        self.nominal_rotor_speed = float(self.config.nominal_rotor_speed)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))
        B, kw = self.batch_size, dict(dtype=dtype, device=self.device)
        self.wind = Wind(self.config.wind, B, self.generator, dtype, self.device)
        self.sensors = Sensors(self.config.sensors, B, self.generator, dtype, self.device)
        pl = self.config.payload
        m_init = pl.initial_mass if pl.enabled and pl.initial_mass > 0 else self.config.mass
        self.mass = torch.full((B,), float(m_init), **kw)
        self._engine = torch.full((B,), bool(self.config.rotor_speed.engine_on), dtype=torch.bool, device=self.device)
        g = self.config.ground
        self._cos_crash = math.cos(math.radians(g.crash_tilt_deg))
        x0 = torch.zeros(B, STATE_DIM, **kw)
        x0[:, 2] = -10.0
        x0[:, 6] = 1.0
        self.reset(x0)

    # ---- settings ------------------------------------------------------------------
    @property
    def engine_on(self) -> Tensor:
        return self._engine

    @engine_on.setter
    def engine_on(self, value: Tensor | bool) -> None:
        v = torch.as_tensor(value, dtype=torch.bool, device=self.device)
        self._engine = v.expand(self.batch_size).clone()

    def set_mass(self, mass: Tensor | float) -> None:
        """Set the current mass (kg), a float or ``(B,)``; translational accelerations
        scale with ``m_0 / m`` (payload at the c.g.; inertia unchanged)."""
        m = torch.as_tensor(mass, dtype=self.dtype, device=self.device)
        if m.ndim > 1 or (m.ndim == 1 and m.shape[0] != self.batch_size) or not bool((m > 0).all()):
            raise ValueError(f"mass must be a positive float or ({self.batch_size},) tensor, got {mass!r}")
        self.mass = m.expand(self.batch_size).clone()

    # ---- views ---------------------------------------------------------------------
    @property
    def state(self) -> Tensor:
        return self._Z[:, :STATE_DIM].clone()

    @property
    def rotor_speed(self) -> Tensor:
        return self._Z[:, OM].clone()

    @property
    def last_action(self) -> Tensor:
        """The action ``(B, 4)`` held over the last step (clipped), or the one ``reset``
        started in equilibrium with."""
        return self._u.clone()

    @property
    def internal(self) -> dict[str, Tensor]:
        """Hidden states (for tests and diagnostics): ``inflow (B,)``, ``flap (B, 2)``
        (right roll, back pitch; rad), ``actuator (B, 4)``, ``governor (B,)``, ``wind (B, 3)``."""
        Z = self._Z
        return {"inflow": Z[:, 15].clone(), "flap": Z[:, 16:18].clone(), "actuator": Z[:, ACT].clone(),
                "governor": Z[:, GOV].clone(), "wind": self.wind.velocity.clone()}  # fmt: skip

    # ---- reset / step --------------------------------------------------------------
    def _check(self, t: Tensor, n: int, name: str) -> Tensor:
        t = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        if t.ndim == 1:
            t = t.expand(self.batch_size, n)
        if t.shape != (self.batch_size, n):
            raise ValueError(f"{name} must have shape ({self.batch_size}, {n}) or ({n},), got {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite")
        return t

    def reset(self, state: Tensor, rotor_speed: Tensor | float | None = None, action: Tensor | None = None) -> None:
        """Start every helicopter at ``state (B, 13)`` (or ``(13,)``), rotor speed
        ``(B,)`` or float (default ``Omega_0``). Internal states (servos, flap tilt,
        inflow, governor) are set in equilibrium with ``action (B, 4)``, by default the
        trim action at that state (:meth:`trim` with the attitude held); gusts start at
        zero, sensor errors at a stationary draw. Mass and ``engine_on`` persist."""
        x = self._check(state, STATE_DIM, "state").clone()
        x[:, 6:10] = quat_normalize(x[:, 6:10])
        if rotor_speed is None:
            om = torch.full((self.batch_size,), self.nominal_rotor_speed, dtype=self.dtype, device=self.device)
        else:
            om = torch.as_tensor(rotor_speed, dtype=self.dtype, device=self.device).expand(self.batch_size).clone()
            if not bool((om >= 0).all()):
                raise ValueError("rotor_speed must be >= 0")
        self.wind.reset()
        if action is None:
            action = self.trim(x, rotor_speed=om, attitude=False).action
        u = self._check(action, 4, "action").clamp(-1.0, 1.0)
        self._Z = self.physics.steady_internal(x, u, om, self.wind.velocity)
        self._u = u
        self.time = 0.0
        self.crashed = torch.zeros(self.batch_size, dtype=torch.bool, device=self.device)
        self.landed = x[:, 2] >= 0
        self.sensors.reset()

    def _env(self, u: Tensor) -> Env:
        return Env(u, self.wind.velocity if self.config.wind.enabled else None,
                   (self.config.mass / self.mass)[:, None], self._engine.to(self.dtype)[:, None])  # fmt: skip

    def step(self, action: Tensor, dt: float) -> None:
        """Advance ``dt`` s with ``action (B, 4)`` (clipped to [-1, 1]; through the servo
        mapping of ``config.controls`` when enabled) held, in ``ceil(dt physics_hz)``
        equal RK4 substeps."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        u = self._check(action, 4, "action").clamp(-1.0, 1.0)
        c = self.config.controls
        if c.enabled:  # servo throw and travel limit: u_applied = clip(scale u, -limit, limit)
            lim = u.new_tensor(c.limit)
            u = torch.maximum(torch.minimum(u * u.new_tensor(c.scale), lim), -lim)
        n = max(1, math.ceil(dt * self.config.physics_hz - 1e-9))
        h = dt / n
        cfg = self.config
        Z_start = self._Z
        env = self._env(u)
        for _ in range(n):
            if cfg.wind.enabled:
                self.wind.step(h)
                env.wind = self.wind.velocity
            if cfg.payload.enabled and cfg.payload.mass_rate != 0.0:
                self.mass = (self.mass + cfg.payload.mass_rate * h).clamp(min=cfg.payload.min_mass)
                if cfg.payload.max_mass > 0:
                    self.mass = self.mass.clamp(max=cfg.payload.max_mass)
                env = self._env(u)
            Z0 = self._Z
            snap = self.physics.snapshot(Z0, env)
            Z = _rk4(lambda z: self.physics.derivative(z, env, snap), Z0, h)
            Z = self._constrain(Z, h)
            if bool(self.crashed.any()):  # crashed helicopters stay where they were
                Z = torch.where(self.crashed[:, None], Z0, Z)
                self.landed = self.landed & ~self.crashed
            self._Z = Z
        bad = ~torch.isfinite(self._Z).all(-1)  # once per step: non-finite -> crashed, back to the step's start
        if bool(bad.any()):
            self.crashed = self.crashed | bad
            self._Z = torch.where(bad[:, None], Z_start, self._Z)
        self._u = u
        self.sensors.step(dt)
        self.time += dt

    def _constrain(self, Z: Tensor, h: float) -> Tensor:
        """Rotor speed >= 0, governor integral in range, ground contact and crashes."""
        cfg = self.config
        if cfg.rotor_speed.enabled:  # (Z is the integrator's fresh output: edit in place)
            Z[:, OM].clamp_(min=0.0)
            Z[:, GOV].clamp_(0.0, self.physics.xi_max)
        contact = Z[:, 2] >= 0  # h = -pos_d <= 0
        if bool(contact.any()):
            g = cfg.ground
            vd = Z[:, 5]
            qx, qy = Z[:, 7], Z[:, 8]
            cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)  # body z . down
            impact = contact & ((vd > g.crash_vertical_speed) | (cos_tilt < self._cos_crash))
            self.crashed = self.crashed | impact
            dv = g.friction * cfg.gravity * h
            vh = Z[:, 3:5]
            speed = vh.norm(dim=-1, keepdim=True)
            vh = vh * (1.0 - dv / speed.clamp(min=dv)).clamp(min=0.0)
            r = Z[:, 12:13] * (1.0 - 50.0 * h) if h < 0.02 else Z[:, 12:13] * 0.0
            # the skids level the attitude: q -> normalize((1 - a) q + a q_yaw), a = 1 - exp(-h / tau)
            q = Z[:, 6:10]
            half = 0.5 * quat_to_euler(q)[:, 2:3]  # heading (ZYX yaw) / 2
            qyaw = torch.cat((torch.cos(half), torch.zeros_like(Z[:, 7:9]), torch.sin(half)), -1)
            qyaw = qyaw * torch.where((qyaw * q).sum(-1, keepdim=True) < 0, -1.0, 1.0)  # same hemisphere
            a = 1.0 - math.exp(-h / g.level_time_constant)
            q = quat_normalize((1.0 - a) * q + a * qyaw)
            Zc = torch.cat((Z[:, :2], torch.zeros_like(Z[:, 2:3]), vh, vd.clamp(max=0.0)[:, None], q,
                            torch.zeros_like(Z[:, 10:12]), r, Z[:, 13:]), -1)  # fmt: skip
            Z = torch.where(contact[:, None], Zc, Z)
        self.landed = contact & ~self.crashed
        return Z

    # ---- outputs -------------------------------------------------------------------
    def measure(self) -> dict[str, Tensor]:
        """Recorded (estimator-like, noisy) ``{"state": (B, 13), "rotor_speed": (B,)}``;
        the quaternion is unit."""
        return self.sensors.measure(self._Z[:, :STATE_DIM], self._Z[:, OM])

    def true_accel(self, with_rotor: bool = False) -> Tensor:
        """Body specific force (no gravity, m/s^2) and angular acceleration (rad/s^2),
        ``(B, 6)``, at the current state and last action (DynamicsModel.accel's
        definition); ``with_rotor``: ``(B, 7)`` with ``Omegadot`` (rad/s^2) appended."""
        acc, internal = self.physics.accel_and_rates(self._Z, self._env(self._u))
        return torch.cat((acc, internal[:, :1]), -1) if with_rotor else acc

    # ---- trim ----------------------------------------------------------------------
    def trim(
        self,
        state: Tensor | None = None,
        rotor_speed: Tensor | float | None = None,
        attitude: bool = True,
        iters: int = 20,
        tol: float | None = None,
    ) -> TrimResult:
        """Controls (and roll, pitch) of steady flight at ``state (B, 13)``'s position,
        NED velocity and yaw (default: the current state), rates zero, internal states
        in equilibrium, gusts zero.

        Solves ``[vdot_ned, wdot](u, roll, pitch) = 0`` (6 equations) by Newton's
        method with a central-difference Jacobian; ``attitude=False`` keeps the
        attitude of ``state`` and solves for ``u`` only, with the vertical NED
        acceleration and the three angular accelerations as the 4 equations. The
        current mass, wind and engine state count. Does not change the simulator.
        ``tol`` (max residual, default 1e-8 in float64, 1e-4 in float32) sets ``converged``.
        """
        if tol is None:
            tol = 1e-8 if self.dtype == torch.float64 else 1e-4
        x = self._Z[:, :STATE_DIM].clone() if state is None else self._check(state, STATE_DIM, "state").clone()
        x[:, 10:13] = 0.0
        om = self._Z[:, OM] if rotor_speed is None else torch.as_tensor(rotor_speed, dtype=self.dtype, device=self.device).expand(self.batch_size)
        eul = quat_to_euler(quat_normalize(x[:, 6:10]))
        B = self.batch_size
        n = 6 if attitude else 4
        rows = [0, 1, 2, 3, 4, 5] if attitude else [2, 3, 4, 5]
        z = torch.zeros(B, n, dtype=self.dtype, device=self.device)
        b = self.config.base
        z[:, 3] = -(self.config.gravity + b["D_4"]) / b["C_4"] if b["C_4"] != 0 else 0.25  # crude hover
        if attitude:
            z[:, 4:6] = eul[:, :2]
        wind = self.wind.steady if self.config.wind.enabled else None
        mass_ratio = (self.config.mass / self.mass)[:, None]
        engine = self._engine.to(self.dtype)[:, None]

        def residual(zz: Tensor) -> Tensor:  # zz (K, B, n) -> (K, B, n)
            K = zz.shape[0]
            xx = x.expand(K, B, STATE_DIM).clone()
            if attitude:
                xx[..., 6:10] = quat_from_euler(zz[..., 4], zz[..., 5], eul[:, 2].expand(K, B))
            uu = zz[..., :4]
            Zs = self.physics.steady_internal(xx.reshape(K * B, -1), uu.reshape(K * B, 4), om.repeat(K),
                                              None if wind is None else wind.repeat(K, 1))  # fmt: skip
            env = Env(uu.reshape(K * B, 4), None if wind is None else wind.repeat(K, 1), mass_ratio.repeat(K, 1), engine.repeat(K, 1))
            d = self.physics.derivative(Zs, env).reshape(K, B, -1)
            res = torch.cat((d[..., 3:6], d[..., 10:13]), -1)
            return res[..., rows]

        eps = torch.finfo(self.dtype).eps ** (1.0 / 3.0)  # central differences
        eye = torch.eye(n, dtype=self.dtype, device=self.device)
        for _ in range(iters):
            pert = torch.cat((z[None], z[None] + eps * eye[:, None, :], z[None] - eps * eye[:, None, :]), 0)
            r = residual(pert)
            r0 = r[0]
            J = ((r[1:n + 1] - r[n + 1:]) / (2 * eps)).permute(1, 2, 0)  # (B, eq, var)
            dz = _solve(J, -r0)
            dz = dz.clamp(-0.3, 0.3)
            z = z + dz
            z[:, :4] = z[:, :4].clamp(-1.0, 1.0)
            if bool((r0.abs().amax(-1) < 0.1 * tol).all()):
                break
        r0 = residual(z[None])[0]
        xs = x.clone()
        if attitude:
            xs[:, 6:10] = quat_from_euler(z[:, 4], z[:, 5], eul[:, 2])
        full = torch.zeros(B, 6, dtype=self.dtype, device=self.device)
        full[:, rows] = r0
        return TrimResult(xs, z[:, :4].clone(), full, r0.abs().amax(-1) < tol)


def _solve(A: Tensor, b: Tensor) -> Tensor:
    """``A (B, n, n) x = b (B, n)`` by Gaussian elimination with partial pivoting, in
    plain tensor ops (bitwise reproducible, unlike LAPACK for tiny systems); a zero
    pivot gives a zero step for that unknown."""
    n = A.shape[-1]
    M = torch.cat((A, b[..., None]), -1).clone()
    rows = torch.arange(M.shape[0], device=A.device)
    for k in range(n):
        piv = M[:, k:, k].abs().argmax(-1) + k
        rk, rp = M[rows, k].clone(), M[rows, piv].clone()
        M[rows, k], M[rows, piv] = rp, rk
        d = M[:, k, k]
        d = torch.where(d.abs() > 1e-300, d, torch.ones_like(d))
        f = M[:, k + 1:, k] / d[:, None]
        M[:, k + 1:] = M[:, k + 1:] - f[..., None] * M[:, k:k + 1]
    x = torch.zeros_like(b)
    for k in range(n - 1, -1, -1):
        d = M[:, k, k]
        ok = d.abs() > 1e-12 * M[:, :, :n].abs().amax((-1, -2)).clamp(min=1e-300)
        xk = (M[:, k, n] - (M[:, k, k + 1:n] * x[:, k + 1:]).sum(-1)) / torch.where(ok, d, torch.ones_like(d))
        x[:, k] = torch.where(ok, xk, torch.zeros_like(xk))
    return x


def _rk4(deriv, x: Tensor, dt: float) -> Tensor:
    """Classical RK4 (as heli_torch.dynamics.base.rk4_step), quaternion renormalised."""
    k1 = deriv(x)
    k2 = deriv(torch.add(x, k1, alpha=0.5 * dt))
    k3 = deriv(torch.add(x, k2, alpha=0.5 * dt))
    k4 = deriv(torch.add(x, k3, alpha=dt))
    xn = torch.add(x, k1.add(k2, alpha=2.0).add_(k3, alpha=2.0).add_(k4), alpha=dt / 6.0)
    q = xn[:, 6:10]
    q.div_(q.norm(dim=-1, keepdim=True))
    return xn


