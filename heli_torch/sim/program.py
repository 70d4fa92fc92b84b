"""Building a :class:`~.reference.Maneuver` from pieces (hover, accelerate, arcs,
rotations about a body axis, ballistic segments, ...) that continue from where the last
one ended; :mod:`.maneuvers` describes the construction and names the maneuvers built
with it."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..geometry import quat_exp, quat_log, quat_mul, quat_conj, quat_rotate, rotmat_to_quat
from ..state import GRAVITY
from .reference import _BLEND, _DT, _EZ, _G, _SMOOTH, _UP, K_INV, K_UP, NOMINAL_DRAG, THRUST_MAX, THRUST_MIN, Maneuver, Plane

# --------------------------------------------------------------------------- building


def _smoothstep(x: Tensor) -> Tensor:
    """Quintic ``S(x) = 10x^3 - 15x^4 + 6x^5`` on [0, 1] (zero 1st and 2nd derivatives
    at both ends)."""
    x = x.clamp(0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x * x)


def _plateau_fraction(n: int, ramp: float, dt: float, with_rate: bool = False):
    """Fraction ``(n,)`` in (0, 1] of a rotation done at samples ``tau_i = i dt``,
    i = 1..n, for a rate that ramps up (quintic, over ``ramp`` s), holds, ramps down
    (and, ``with_rate``, that rate relative to its peak)."""
    T = n * dt
    tau = torch.arange(0, n + 1, dtype=torch.float64) * dt
    r = min(ramp, T / 2)
    rate = torch.minimum(_smoothstep(tau / r), _smoothstep((T - tau) / r))
    cum = torch.cat((rate.new_zeros(1), torch.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt, 0)))
    if with_rate:
        return (cum / cum[-1])[1:], rate[1:]
    return (cum / cum[-1])[1:]


def _axis(name: str) -> Tensor:
    return {"roll": torch.tensor([1.0, 0, 0]), "pitch": torch.tensor([0, 1.0, 0]), "yaw": torch.tensor([0, 0, 1.0])}[
        name
    ].to(torch.float64)


def _yaw_quat(psi: Tensor) -> Tensor:
    return torch.stack((torch.cos(psi / 2), 0 * psi, 0 * psi, torch.sin(psi / 2)), -1)


def _heading_dirs(psi: float) -> tuple[Tensor, Tensor]:
    """Forward and right unit vectors (NED, horizontal) at heading ``psi``."""
    fwd = torch.tensor([math.cos(psi), math.sin(psi), 0.0], dtype=torch.float64)
    right = torch.tensor([-math.sin(psi), math.cos(psi), 0.0], dtype=torch.float64)
    return fwd, right


def _drag_ned(v: Tensor, psi: Tensor) -> Tensor:
    """Nominal drag (NED, m/s^2) of a helicopter level at heading ``psi`` moving at
    ``v (..., 3)``: ``R_psi A v_h`` with ``v_h = R_psi^T v``."""
    c, s = torch.cos(psi), torch.sin(psi)
    vf = c * v[..., 0] + s * v[..., 1]
    vr = -s * v[..., 0] + c * v[..., 1]
    ax, ay, az = NOMINAL_DRAG
    df, dr = ax * vf, ay * vr  # (the tail side force is left to the pilot's feedback)
    return torch.stack((c * df - s * dr, s * df + c * dr, az * v[..., 2]), -1)


def _flat_attitude(f: Tensor, psi: Tensor) -> Tensor:
    """Attitude ``(..., 4)`` with body up axis ``-z_b`` along ``f (..., 3)`` (f pointing
    upward) and the nose in the vertical plane of heading ``psi``."""
    zb = -f / f.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    xc = torch.stack((torch.cos(psi), torch.sin(psi), torch.zeros_like(psi)), -1)
    yb = torch.linalg.cross(zb, xc)
    yb = yb / yb.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    xb = torch.linalg.cross(yb, zb)
    return rotmat_to_quat(torch.stack((xb, yb, zb), -1))


def _slerp(q0: Tensor, q1: Tensor, lam: Tensor) -> Tensor:
    """``q0 exp(lam log(q0^-1 q1))`` for ``lam (...,)`` in [0, 1]."""
    d = quat_log(quat_mul(quat_conj(q0), q1))
    return quat_mul(q0, quat_exp(lam[..., None] * d))


class _Program:
    """Accumulates pieces sample by sample (velocity, prescribed attitude, heading,
    flags). Explicit attitudes are ``q_yaw(psi) * q_rel``, ``q_rel`` carried between
    consecutive aerobatic pieces."""

    def __init__(self, pos=(0.0, 0.0, -25.0), heading: float = 0.0, dt: float = _DT):
        self.dt = dt
        self.p0 = torch.tensor(pos, dtype=torch.float64)
        self.v = torch.zeros(3, dtype=torch.float64)
        self.psi = float(heading)
        self.q_rel: Tensor | None = None  # None: flat attitude
        self.vel = [self.v[None]]
        self.qexp = [torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)]
        self.explicit = [torch.zeros(1, dtype=torch.bool)]
        self.psis = [torch.tensor([self.psi], dtype=torch.float64)]
        self.engine = [torch.ones(1, dtype=torch.bool)]
        self.auto = [torch.zeros(1, dtype=torch.bool)]
        self.land = [torch.zeros(1, dtype=torch.bool)]
        self.thrust = [torch.full((1,), float("nan"), dtype=torch.float64)]  # nan: f . n
        self.segments: list[tuple[str, float, float]] = []
        self.in_place: list[tuple[float, float]] = []
        self.plane_windows: list[tuple[float, float, tuple[float, float, float], int]] = []
        self.engine_on = True
        self.autorotation = False
        self.landing = False

    @property
    def s(self) -> float:
        return (sum(v.shape[0] for v in self.vel) - 1) * self.dt

    def _n(self, T: float) -> int:
        return max(1, int(round(T / self.dt)))

    def _tau(self, n: int) -> Tensor:
        return torch.arange(1, n + 1, dtype=torch.float64) * self.dt

    def _push(self, name, vel, q_rel=None, psi=None, in_place=False, thrust=None):
        n = vel.shape[0]
        s0 = self.s
        self.vel.append(vel)
        self.thrust.append(torch.full((n,), float("nan"), dtype=torch.float64) if thrust is None else thrust)
        if q_rel is None:
            self.qexp.append(torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).expand(n, 4))
            self.explicit.append(torch.zeros(n, dtype=torch.bool))
        else:
            self.qexp.append(quat_mul(_yaw_quat(torch.tensor(self.psi, dtype=torch.float64)), q_rel))
            self.explicit.append(torch.ones(n, dtype=torch.bool))
        psi_arr = torch.full((n,), self.psi, dtype=torch.float64) if psi is None else psi
        self.psis.append(psi_arr)
        self.psi = float(psi_arr[-1])
        self.engine.append(torch.full((n,), self.engine_on))
        self.auto.append(torch.full((n,), self.autorotation))
        self.land.append(torch.full((n,), self.landing))
        self.v = vel[-1].clone()
        self.segments.append((name, s0, self.s))
        if in_place:
            self.in_place.append((s0, self.s))
        return s0, self.s

    # -- translational pieces (flat attitude unless a prescribed one is held)
    def hover(self, T: float, name: str = "hover"):
        n = self._n(T)
        return self._push(name, torch.zeros(n, 3, dtype=torch.float64), self._held(n), in_place=True)

    def _held(self, n):
        return None if self.q_rel is None else self.q_rel.expand(n, 4)

    def accelerate(self, T: float, speed: float, climb: float = 0.0, name: str = "accelerate"):
        """Velocity to ``speed`` m/s along the heading (and ``climb`` m/s up), smoothly."""
        n = self._n(T)
        fwd, _ = _heading_dirs(self.psi)
        target = speed * fwd + climb * _UP
        S = _smoothstep(self._tau(n) / (n * self.dt))[:, None]
        return self._push(name, self.v + S * (target - self.v), self._held(n))

    def cruise(self, T: float, name: str = "cruise"):
        n = self._n(T)
        return self._push(name, self.v.expand(n, 3).clone(), self._held(n))

    def position(self) -> Tensor:
        """Current position (3,) m NED, integrated from the (unsmoothed) velocities."""
        vel = torch.cat(self.vel)
        return self.p0 + (0.5 * (vel[1:] + vel[:-1]) * self.dt).sum(0)

    def move_to(self, T: float, target: tuple[float, float, float], name: str = "move"):
        """Rest-to-rest move to ``target`` (m NED), quintic profile, heading held."""
        n = self._n(T)
        d = torch.tensor(target, dtype=torch.float64) - self.position()
        x = self._tau(n) / (n * self.dt)
        Sd = (30 * x * x * (1 - x) ** 2 / (n * self.dt))[:, None]
        return self._push(name, Sd * d, self._held(n))

    def turn(self, T: float, angle: float, climb: float = 0.0, name: str = "turn"):
        """Level-speed turn of ``angle`` rad (positive: to the right) over ``T`` s in
        forward flight: the heading and the horizontal velocity turn together,
        ``psi(tau) = psi_0 + angle S(tau)`` (the smooth rate profile of
        :func:`_plateau_fraction`), at the current horizontal speed; the vertical speed
        follows a smooth bump ``climb sin^2(pi tau / T)`` (m/s up), so the turn climbs
        (or dips) and ends at the height rate it started with. The flat attitude banks
        into the turn (it points the rotor along the needed force)."""
        fwd, _ = _heading_dirs(self.psi)
        V = float(self.v @ fwd)
        if V < 0.5:
            raise ValueError(f"turn '{name}' needs forward speed, got {V:.2f} m/s")
        n = self._n(T)
        tau = self._tau(n)
        psi = self.psi + angle * _plateau_fraction(n, T / 2, self.dt)
        vz = self.v[2] - climb * torch.sin(math.pi * tau / (n * self.dt)) ** 2
        vel = torch.stack((V * torch.cos(psi), V * torch.sin(psi), vz), -1)
        return self._push(name, vel, self._held(n), psi=psi)

    def pirouette(self, T: float, turns: float = 1.0, name: str = "pirouette"):
        """Yaw ``turns`` x 360 deg in hover (flat attitude follows the heading)."""
        n = self._n(T)
        psi = self.psi + 2 * math.pi * turns * _plateau_fraction(n, 0.5, self.dt)
        return self._push(name, torch.zeros(n, 3, dtype=torch.float64), None, psi=psi, in_place=True)

    # -- aerobatic pieces (prescribed attitude)
    def rotate(self, axis: str, angle: float, rate: float, name: str, in_place: bool = True, ramp: float = 0.4):
        """Rotate ``angle`` rad about a body axis at a peak ``rate`` rad/s (rate ramps
        over ``ramp`` s); the velocity is held (zero: in place)."""
        T = abs(angle) / rate + ramp
        n = self._n(T)
        base = self.q_rel if self.q_rel is not None else torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
        frac, rho = _plateau_fraction(n, ramp, self.dt, with_rate=True)
        q = quat_mul(base, quat_exp((angle * frac)[:, None] * _axis(axis)))
        self.q_rel = q[-1].clone()
        thrust = None
        if in_place:  # designed thrust T = g c (1 + (k - 1) rho), see the module docstring
            c = -quat_rotate(self._world(q), -_EZ.expand(n, 3))[:, 2]
            k = torch.where(c > 0, K_UP, K_INV)
            thrust = GRAVITY * c * (1 + (k - 1) * rho)
        return self._push(name, self.v.expand(n, 3).clone(), q, in_place=in_place, thrust=thrust)

    def _world(self, q_rel: Tensor) -> Tensor:
        return quat_mul(_yaw_quat(torch.tensor(self.psi, dtype=torch.float64)), q_rel)

    def tictoc(self, cycles: int, amplitude: float, period: float, name: str = "tictoc"):
        """Tail-down tic-toc, in place: the nose swings up from level through vertical
        (tail down) to ``2 amplitude`` rad and back, ``cycles`` times,
        ``theta = A (1 - cos(2 pi tau / P))``. Thrust ``T = g k c`` with ``c = n . e_up``
        and ``k`` (upright side, inverted side) solving mean vertical force = g and
        mean horizontal force = 0 (falling back to the vertical balance alone where that
        has no positive solution), blended from hover thrust over the first and last
        half period.

        Deviation from a textbook tic-toc (rocking +-40 deg about vertical): the rotor
        must push both ways in the pitch plane, and in this simulator's helicopter
        negative thrust beyond ~1.5 g costs the cyclic its authority (hub moment ~
        K_beta + T h), so the swing is wide and centred below vertical."""
        n = self._n(cycles * period)
        tau = self._tau(n)
        th = amplitude * (1 - torch.cos(2 * math.pi * tau / period))
        base = self.q_rel if self.q_rel is not None else torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
        q = quat_mul(base, quat_exp(th[:, None] * _axis("pitch")))
        nvec = quat_rotate(self._world(q), -_EZ.expand(n, 3))
        fwd, _ = _heading_dirs(self.psi)
        c, h = -nvec[:, 2], nvec @ fwd  # up and forward components of the rotor axis
        up = c > 0
        M = torch.stack((torch.stack(((c * c * up).mean(), (c * c * ~up).mean())),
                         torch.stack(((c * h * up).mean(), (c * h * ~up).mean()))))  # fmt: skip
        k = torch.linalg.solve(M, torch.tensor([GRAVITY, 0.0], dtype=torch.float64))
        if not bool((k > 0).all()):
            k = torch.full((2,), GRAVITY / float((c * c).mean()), dtype=torch.float64)
        T = n * self.dt
        blend = torch.minimum(_smoothstep(tau / (0.5 * period)), _smoothstep((T - tau) / (0.5 * period)))
        design = c * torch.where(up, k[0], k[1])
        thrust = (GRAVITY * c + blend * (design - GRAVITY * c)).clamp(THRUST_MIN, THRUST_MAX)
        self.q_rel = q[-1].clone()
        return self._push(name, self.v.expand(n, 3).clone(), q, in_place=True, thrust=thrust)

    def arc(
        self,
        angle: float,
        radius: float,
        eta: float = 0.3,
        name: str = "arc",
        path_angle: float | None = None,
        lead_ramp: float = 0.4,
    ):
        """Fly ``angle`` rad along a circle of ``radius`` m in the vertical plane of the
        heading, turning toward the body up axis (a loop from upright flight turns up,
        from inverted flight turns down). Speed follows ``V^2 = V0^2 - 2 g eta dh``
        (``eta = 1``: gravity alone, thrust normal to the path); the body pitches with
        the path, leaning ``delta = atan(F_t F_n / (F_n^2 + c^2))`` ahead of it so
        the rotor also supplies the tangential force ``F_t`` (normal ``F_n``)."""
        fwd, right = _heading_dirs(self.psi)
        V0 = float(self.v.norm())
        if V0 < 0.5:
            raise ValueError(f"arc '{name}' needs forward speed, got {V0:.2f} m/s")
        vf, vu = float(self.v @ fwd), float(self.v @ _UP)
        g0 = math.atan2(vu, vf) if path_angle is None else path_angle
        base = self.q_rel if self.q_rel is not None else torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
        qw = quat_mul(_yaw_quat(torch.tensor(self.psi, dtype=torch.float64)), base)
        up_body = quat_rotate(qw, -torch.tensor([0.0, 0, 1.0], dtype=torch.float64))
        # center direction at the start: +/-(-sin g fwd + cos g up) toward the body up axis
        nc0 = -math.sin(g0) * fwd + math.cos(g0) * _UP
        sigma = 1.0 if float(up_body @ nc0) >= 0 else -1.0
        # path angle gamma on a fine grid; dt/dgamma = R / V(gamma)
        m = 4000
        gam = g0 + sigma * torch.linspace(0.0, abs(angle), m + 1, dtype=torch.float64)
        dh = (radius / sigma) * (math.cos(g0) - torch.cos(gam))
        V2 = V0 * V0 - 2 * GRAVITY * eta * dh
        if float(V2.min()) < 1.0:
            raise ValueError(f"arc '{name}': speed {V0:.1f} m/s too low for radius {radius} m")
        V = V2.sqrt()
        tg = torch.cat((V.new_zeros(1), torch.cumsum(0.5 * (radius / V[1:] + radius / V[:-1]) * (abs(angle) / m), 0)))
        n = self._n(float(tg[-1]))
        tau = self._tau(n) * float(tg[-1]) / (n * self.dt)
        idx = torch.searchsorted(tg, tau).clamp(1, m)
        wgt = (tau - tg[idx - 1]) / (tg[idx] - tg[idx - 1])
        g = gam[idx - 1] + wgt * (gam[idx] - gam[idx - 1])
        Vs = V[idx - 1] + wgt * (V[idx] - V[idx - 1])
        that = torch.cos(g)[:, None] * fwd + torch.sin(g)[:, None] * _UP
        nc = sigma * (-torch.sin(g)[:, None] * fwd + torch.cos(g)[:, None] * _UP)
        acc = (-GRAVITY * eta * torch.sin(g))[:, None] * that + (Vs * Vs / radius)[:, None] * nc
        f = acc - _G + (-NOMINAL_DRAG[0]) * Vs[:, None] * that
        Ft, Fn = (f * that).sum(-1), (f * nc).sum(-1)
        delta = torch.atan(Ft * Fn / (Fn * Fn + 25.0))
        T = float(tau[-1])
        delta = delta * torch.minimum(_smoothstep(tau / lead_ramp), _smoothstep((T - tau) / lead_ramp))
        th = (g - g0).abs() - delta
        q = quat_mul(base, quat_exp(th[:, None] * _axis("pitch")))
        self.q_rel = q[-1].clone()
        # the vertical plane of the arc: normal = right of the heading, offset = N . p
        s0, s1 = self._push(name, Vs[:, None] * that, q)
        self.plane_windows.append((s0, s1, tuple(float(c) for c in right), len(self.vel) - 1))
        return s0, s1

    def ballistic(self, T: float, pivot: float = 0.0, name: str = "ballistic"):
        """Free fall under gravity (thrust ~ 0, the rotor edge-on to the path), optionally
        pivoting ``pivot`` rad about the body z axis (the stall-turn pedal turn)."""
        n = self._n(T)
        vel = self.v + self._tau(n)[:, None] * _G
        base = self.q_rel if self.q_rel is not None else torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
        ang = pivot * _plateau_fraction(n, 0.25, self.dt)
        q = quat_mul(base, quat_exp(ang[:, None] * _axis("yaw")))
        self.q_rel = q[-1].clone()
        return self._push(name, vel, q)

    def level_out(self):
        """End of an aerobatic run: the prescribed attitude must be level; its yaw
        becomes the heading and the attitude goes back to flat."""
        if self.q_rel is None:
            return
        qw = quat_mul(_yaw_quat(torch.tensor(self.psi, dtype=torch.float64)), self.q_rel)
        up = quat_rotate(qw, -torch.tensor([0.0, 0, 1.0], dtype=torch.float64))
        if float(up[2]) > -0.97:
            raise ValueError(f"aerobatic run must end level; up axis {up.tolist()}")
        xb = quat_rotate(qw, torch.tensor([1.0, 0, 0], dtype=torch.float64))
        self.psi = math.atan2(float(xb[1]), float(xb[0]))
        self.q_rel = None

    def set_engine(self, on: bool):
        self.engine_on = bool(on)

    def set_autorotation(self, on: bool):
        self.autorotation = bool(on)

    def set_landing(self, on: bool):
        self.landing = bool(on)

    # -- assembly
    def build(self, name: str, description: str = "") -> Maneuver:
        if self.q_rel is not None:
            self.level_out()
        dt = self.dt
        vel = torch.cat(self.vel)
        explicit = torch.cat(self.explicit)
        psi = torch.cat(self.psis)
        qexp = torch.cat(self.qexp)
        K = vel.shape[0]
        # smooth the velocity (C2 joins), integrate to position, differentiate to acc
        k = int(math.ceil(3 * _SMOOTH / dt))
        ker = torch.exp(-0.5 * (torch.arange(-k, k + 1, dtype=torch.float64) * dt / _SMOOTH) ** 2)
        ker = ker / ker.sum()
        vp = torch.cat((vel[:1].expand(k, 3), vel, vel[-1:].expand(k, 3)))
        vel = torch.nn.functional.conv1d(vp.T[:, None], ker[None, None]).squeeze(1).T
        pos = self.p0 + torch.cat((vel.new_zeros(1, 3), torch.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, 0)))
        acc = torch.gradient(vel, spacing=dt, dim=0)[0]
        # attitude: flat where not prescribed, blended at the ends of each aerobatic run
        # heading of prescribed attitudes (nose direction), for the blends
        xb = quat_rotate(qexp, torch.tensor([1.0, 0, 0], dtype=torch.float64).expand(K, 3))
        psi = torch.where(explicit, torch.atan2(xb[:, 1], xb[:, 0]), psi)
        f = acc - _G - _drag_ned(vel, psi)
        qflat = _flat_attitude(f, psi)
        lam = explicit.to(torch.float64)
        nb = int(round(_BLEND / dt))
        idx = torch.arange(K)
        edges = torch.nonzero(explicit[1:] != explicit[:-1]).flatten() + 1
        for e in edges.tolist():
            ramp = _smoothstep((idx - e).abs().to(torch.float64) / nb)
            if explicit[e]:  # run starts at e: ramp up over [e, e + nb)
                m = (idx >= e) & (idx < e + nb)
            else:  # run ended at e - 1: ramp down over (e - nb, e - 1]
                m = (idx < e) & (idx >= e - nb)
                ramp = _smoothstep((e - 1 - idx).abs().to(torch.float64) / nb)
            lam[m] = torch.minimum(lam[m], ramp[m])
        q = _slerp(qflat, qexp, lam)
        # sign continuity, then rates by differences: w_{k+1/2} = log(q_k^-1 q_{k+1}) / dt
        sgn = torch.ones(K, dtype=torch.float64)
        dots = (q[1:] * q[:-1]).sum(-1)
        sgn[1:] = torch.cumprod(torch.where(dots < 0, -1.0, 1.0), 0)
        q = q * sgn[:, None]
        wh = quat_log(quat_mul(quat_conj(q[:-1]), q[1:])) / dt
        rate = torch.cat((wh[:1], 0.5 * (wh[1:] + wh[:-1]), wh[-1:]))
        ang_acc = torch.gradient(rate, spacing=dt, dim=0)[0]
        up = quat_rotate(q, -torch.tensor([0.0, 0, 1.0], dtype=torch.float64).expand(K, 3))
        design = torch.cat(self.thrust)
        thrust = torch.where(torch.isnan(design), (f * up).sum(-1), design)
        planes = []
        for s0, s1, normal, _ in self.plane_windows:
            i0 = int(round(s0 / dt))
            planes.append(Plane(s0, s1, normal, float(torch.tensor(normal, dtype=torch.float64) @ pos[i0])))
        # merge adjacent in-place windows
        merged: list[list[float]] = []
        for a, b in self.in_place:
            if merged and abs(merged[-1][1] - a) < 1e-9:
                merged[-1][1] = b
            else:
                merged.append([a, b])
        return Maneuver(
            name=name,
            dt=dt,
            pos=pos,
            vel=vel,
            acc=acc,
            quat=q,
            rate=rate,
            ang_acc=ang_acc,
            thrust=thrust,
            engine_on=torch.cat(self.engine),
            autorotation=torch.cat(self.auto),
            landing=torch.cat(self.land),
            segments=tuple(self.segments),
            stay_in_place=tuple((a, b) for a, b in merged),
            planes=tuple(planes),
            description=description,
        )

