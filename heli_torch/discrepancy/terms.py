r"""The library of candidate physical effects: each a named term of physical form.

A term adds body-frame accelerations to the crude model (same six axes as
:data:`heli_torch.state.ACCEL_NAMES`, then three kinematic rows, below), *linear in
its coefficients* ``c``::

    Delta a(x, u, z) = Phi_term(x, u, z; eta) c            Phi (..., 9, J)

``eta`` is the term's one hyper-parameter (a time constant, a rotor radius, a
reference speed), chosen by a 1-D grid search in :mod:`.select`; ``z`` are hidden
states (servo positions, the rotor-speed deficit, a clock) that a few terms need,
each a linear filter of a held input ``v(x_t, u_t)``::

    zdot = A z + B v               (exact under the zero-order hold of v_t, :func:`hidden_path`)

(servos: first-order lags ``zdot = (u - z) / tau``; ``rotor_speed_droop``: the rotor
inertia under its governor, :func:`_droop_ss`: the deficit lags the rotor's loads, the
induced + climb power ``P = T^ (v_i + V_c)`` and the profile loads of collective and
cyclic pitch ``u_4^2``, ``u_1^2 + u_2^2``, first order, recovering through the
governor's integral if it has one), so discovery estimates them by filtering the recorded controls and states;
nothing needs a recorded rotor speed or servo position. ``recording_latency`` reads
the recorded controls shifted in time instead (:func:`shifted_controls`). Quantities the terms share (paper-free notation, baseline
crude parameters ``theta_0`` plugged in, which keeps every term linear: first the values
identified before discovery, then re-linearised at the joint model, ``theta_0`` the crude
parameters fitted beside the terms and the effects composed, :func:`rotor_input` and
``heli_torch.discrepancy.discover._relinearise``):

    T^ = -(C_4 u_4 + D_4)            thrust per unit mass (m/s^2, up > 0)
    V  = sqrt(u_b^2 + v_b^2)         horizontal body speed (m/s), ground-relative
    z_r = -p_d + hub                 rotor height above ground (m)
    V_c = -w_b                       climb speed along the shaft (m/s)
    P  = T^ (v_i + V_c)              induced + climb power per unit mass (momentum
                                     theory, Glauert's v_i, :func:`induced_velocity`);
                                     main-rotor torque Q = m P / Omega

=========================  =====================================  ============================
effect                     Phi (rows: columns)                    eta
=========================  =====================================  ============================
translational_lift         w: v_i(T^, V, V_c) - v_h(T^)           v_h0 (m/s), hover induced v.
ground_effect              w: -T^ (k/(1-k)), k=(R/4z_r)^2         R (m), rotor radius
rotor_speed_droop          w,p,q,r: (T^, -C_i u_i) d_j            tau, omega_i: governor lag,
                           d_j = H(s) (P, u_4^2, u_1^2 + u_2^2)   integral
quadratic_drag             u,v,w: -|u_b|u_b, -|v_b|v_b, -|w_b|w_b
wind                       u,v,w: -A R^T e_n, -A R^T e_e           (c = wind NED m/s)
changing_wind              wind's columns per flight x time hat    knot spacing (s) or one per
                           (refines wind; replaces it)            flight
actuator_lag               p,q,r,w: C_i (z_i - u_i)               tau (s); z servo positions
recording_latency          p,q,r,w: C_i (u_i(t - delta) - u_i)    delta (s), either sign
collective_yaw_coupling    r: P;  v: u_3;  p: u_3                 v_h0 (m/s); P = T^(v_i+V_c)
cyclic_cross_coupling      p: u_2;  q: u_1
mass_change                u,v,w: a^_b r(t), r = ramp of time     (t_on, duration) s
cg_offset                  p: -T^;  q: -T^
gyro_bias                  p,q,r: -B_i;  kinematics: -1           (c = bias, rad/s)
attitude_offset            u,v,w: -e_i x a^_b (+ drag of e_i x v_b)  (c = roll, pitch offset rad)
                           kinematics: -e_i x w
control_scaling            p,q,r,w: C_i u_i                       (c = relative gain error)
control_saturation         p,q,r,w: C_i (clip(u_i, -s, s) - u_i)  s, servo travel limit
mass_offset                u,v,w: a^_b                            (c = m_0/m - 1)
inertia_offset             p,q,r: B_i w_i + C_i u_i + D_i         (c = I_0/I - 1 per axis)
=========================  =====================================  ============================

Rows: the six body accelerations ``acc_u .. acc_r`` (the dynamics) and three
*kinematic* rows ``kin_p, kin_q, kin_r``: the attitude change between frames minus the
recorded rates, ``log(q_t^-1 q_{t+1}) / h - (w_t + w_{t+1}) / 2`` (zero for a consistent
estimator; a gyro bias shows there directly). Terms of ``kind`` ``"dynamics"`` are
physics of the helicopter; ``"sensor"`` terms are errors of the recorded state
(the augmented model works in the recorded coordinates, so they enter its
accelerations and, :meth:`Term.kinematic_rates`, its attitude kinematics);
``"recording"`` terms are properties of the log (an action-timing offset): the
augmented model applies them to recorded actions only, never to its own dynamics.
Quantities marked ``^`` use the baseline constants; ``a^_b = (A_x u, A_y v + D_0,
A_z w + C_4 u_4 + D_4)`` is the crude model's specific force. The parameter terms
(``control_scaling``, ``mass_offset``, ``inertia_offset``) lie in the span of the
crude columns: when the baseline is refitted (``model.source=identify``) they can never
explain anything, by construction; against a fixed simulation model they name what is
wrong with its parameters.

``unexplained`` is not a term: it is what :mod:`.select` reports when a significant
structured residual remains.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import torch
from torch import Tensor

from ..geometry import quat_rotate_inv, quat_to_rotmat
from ..state import GRAVITY, QUAT, VEL

__all__ = ["Term", "TERMS", "EFFECTS", "TermConsts", "term_features", "hidden_path", "get_term", "AXES",
           "N_ROWS", "shifted_controls"]  # fmt: skip

AXES = ("acc_u", "acc_v", "acc_w", "acc_p", "acc_q", "acc_r", "kin_p", "kin_q", "kin_r")
N_ROWS = len(AXES)
U, V_, W, P_, Q_, R_, KP, KQ, KR = range(N_ROWS)
_CONST_NAMES = ("C_4", "D_4", "A_x", "A_y", "A_z", "D_0", "C_1", "C_2", "C_3", "B_x", "B_y", "B_z", "D_1", "D_2", "D_3")
HUB_HEIGHT = 0.25  # m, rotor hub above the recorded position (a typical small helicopter)
V_H0 = 3.0  # m/s, hover induced velocity sqrt(m g / (2 rho A)) of a typical small helicopter (~25 N/m^2 disc loading)


@dataclass(frozen=True)
class TermConsts:
    """Baseline crude-model constants the terms use (from the model before discovery)."""

    C_4: float
    D_4: float
    A_x: float
    A_y: float
    A_z: float
    D_0: float = 0.0
    C_1: float = 0.0
    C_2: float = 0.0
    C_3: float = 0.0
    B_x: float = 0.0
    B_y: float = 0.0
    B_z: float = 0.0
    D_1: float = 0.0
    D_2: float = 0.0
    D_3: float = 0.0

    @classmethod
    def from_params(cls, p: Mapping[str, float]) -> "TermConsts":
        return cls(**{k: float(p[k]) for k in _CONST_NAMES if k in p})

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in _CONST_NAMES}


def _thrust(u: Tensor, c: TermConsts) -> Tensor:
    """``T^ = -(C_4 u_4 + D_4)`` (m/s^2, up positive)."""
    return -(c.C_4 * u[..., 3] + c.D_4)


def _crude_force(x: Tensor, u: Tensor, c: TermConsts) -> Tensor:
    """The crude model's body specific force ``a^_b (..., 3)`` with the baseline constants."""
    vb = _body_vel(x)
    return torch.stack((c.A_x * vb[..., 0], c.A_y * vb[..., 1] + c.D_0, c.A_z * vb[..., 2] - _thrust(u, c)), -1)


def induced_velocity(T: Tensor, V: Tensor, Vc: Tensor, v_h0: float, iters: int = 8) -> Tensor:
    r"""Momentum-theory (Glauert) induced velocity ``v_i`` (m/s) of a rotor with thrust per
    unit mass ``T`` (m/s^2), horizontal speed ``V`` and climb speed ``V_c`` (m/s, up > 0)::

        v_i sqrt(V^2 + (V_c + v_i)^2) = v_h^2,      v_h = v_h0 sqrt(|T| / g)

    ``v_h0`` is the hover induced velocity at ``T = g`` (``sqrt(m g / (2 rho A))``).
    Newton from ``v_h + max(0, -V_c)`` (above the root, where the left side is increasing
    and convex, so the iterates decrease monotonically to it); ``v_i >= 0``.
    """
    vh2 = (float(v_h0) ** 2) * T.abs() / GRAVITY
    v = vh2.sqrt() + (-Vc).clamp(min=0.0)
    V2 = V * V
    for _ in range(iters):
        s = torch.sqrt(V2 + (Vc + v) ** 2 + 1e-9)
        f = v * s - vh2
        df = s + v * (Vc + v) / s
        v = (v - f / df.clamp(min=1e-6)).clamp(min=0.0)
    return v


def induced_power(x: Tensor, u: Tensor, c: TermConsts, v_h0: float) -> Tensor:
    r"""Induced plus climb power per unit mass ``P = T^ (v_i + V_c)`` (W/kg, m^2/s^3):
    momentum theory, ``V_c = -w_b`` (body z is down), ``V`` the horizontal body speed,
    ``v_i`` from :func:`induced_velocity` (ground-relative velocities: no air data)."""
    vb = _body_vel(x)
    T = _thrust(u, c)
    Vc = -vb[..., 2]
    V = torch.sqrt(vb[..., 0] ** 2 + vb[..., 1] ** 2)
    return T * (induced_velocity(T, V, Vc, v_h0) + Vc)


@dataclass(frozen=True)
class Term:
    """One candidate effect.

    Attributes:
        name: effect id. explanation: one sentence of physics.
        axes: rows (0..8, :data:`AXES`) the term enters.
        coef_names: names of the J coefficients. grid: hyper-parameter values
            (``(None,)`` without one). hyper_name: its name and unit.
        phi: ``phi(x (..., 13), u (..., 4), z (..., nh) or None, t (...,) s, consts,
            eta) -> (..., 9, J)`` body-frame columns (rows :data:`AXES`).
        hidden: number of hidden states ``nh``.
        source: ``source(x (..., 13), u (..., 4), consts) -> (..., nv)`` the held input
            ``v`` the hidden states follow (``None`` with ``clock``).
        ss: ``ss(eta) -> (A (nh x nh), B (nh x nv))`` nested lists, the hidden states'
            linear dynamics ``zdot = A z + B v``; ``None``: ``nh = nv`` first-order lags
            ``A = -diag(1/tau)``, ``B = diag(1/tau)`` with ``tau`` from :meth:`taus`.
        init: ``init(eta, v (..., nv)) -> z (..., nh)`` the hidden state in equilibrium
            with a held ``v`` (default ``-A^-1 B v``; needed where ``A`` is singular).
        clock: the hidden state is time since the episode start (``zdot = 1``).
        signs: physical sign of each coefficient (+1, -1, 0 free); () all free.
        kind: ``"dynamics"``, ``"sensor"`` or ``"recording"`` (module docstring).
        sequence: the term reads the recorded controls shifted in time, ``z`` being
            :func:`shifted_controls` (``recording_latency``), not a hidden state.
        per_episode: the coefficients are fitted per flight (and per time knot, ``eta``
            the knot spacing in s, ``None``: one per flight); columns are made in
            :func:`heli_torch.discrepancy.design.build_design`.
        refines: a candidate only once this term is in the model, which it then replaces
            (it contains it: a steady wind is a changing wind that does not change).
        primary_axis: the prediction axis (``u .. r``, ``att``) it corrects, where its
            largest contribution is not (a gyro bias: the attitude, its rate rows being
            the crude offsets' when refitted).
        on_input: the effect changes the controls the rotor acts on (a servo lag, a
            logging delay): ``u_r = u + f (z - u)``, ``f`` its one coefficient and ``z`` its
            delayed controls (:func:`rotor_input`). Every other term reads ``u_r``: the
            effects compose as they do in the helicopter, where the rotor, its torque and
            its thrust see the servo positions, not the stick.
    """

    name: str
    explanation: str
    axes: tuple[int, ...]
    coef_names: tuple[str, ...]
    phi: Callable
    grid: tuple = (None,)
    hyper_name: str | None = None
    hidden: int = 0
    source: Callable | None = None
    clock: bool = False
    signs: tuple[int, ...] = ()
    ss: Callable | None = None
    init: Callable | None = None
    kind: str = "dynamics"
    sequence: bool = False
    per_episode: bool = False
    refines: str | None = None
    primary_axis: str | None = None  # the prediction axis it corrects (default: its largest contribution)
    on_input: bool = False

    @property
    def composes(self) -> bool:
        """It is the composition, so it reads the recorded state and controls even when the
        effects compose: a servo lag, a logging delay (``on_input``), the wind (the air
        velocity the others read)."""
        return self.on_input or self.name in WIND_TERMS

    def taus(self, eta) -> tuple[float, ...]:
        """Time constants (s) of first-order hidden filters for hyper value ``eta``:
        ``eta`` itself (one for all hidden states) or a tuple, one per hidden state."""
        if self.hidden == 0 or self.clock or self.ss is not None:
            return ()
        if isinstance(eta, (tuple, list)):
            return tuple(float(e) for e in eta)
        return (float(eta),) * self.hidden

    def hidden_ss(self, eta, ref: Tensor) -> tuple[Tensor, Tensor]:
        """``(A (nh, nh), B (nh, nv))`` of ``zdot = A z + B v`` (dtype/device of ``ref``)."""
        if self.ss is not None:
            A, B = self.ss(eta)
            return ref.new_tensor(A), ref.new_tensor(B)
        inv = 1.0 / ref.new_tensor(self.taus(eta))
        return -torch.diag(inv), torch.diag(inv)

    def hidden_rate(self, z: Tensor, x: Tensor, u: Tensor, consts: TermConsts, eta) -> Tensor:
        """``zdot = A z + B v(x, u) (..., nh)`` for the augmented model's integration."""
        if self.clock:
            return torch.ones_like(z)
        A, B = self.hidden_ss(eta, z)
        return z @ A.T + self.source(x, u, consts).to(z.dtype) @ B.T

    def equilibrium(self, v: Tensor, eta) -> Tensor:
        """Hidden state in equilibrium with a held input ``v (..., nv)``."""
        if self.init is not None:
            return self.init(eta, v)
        A, B = self.hidden_ss(eta, v)
        return v @ (-torch.linalg.solve(A, B)).T

    def hidden_init(self, x: Tensor, u: Tensor, consts: TermConsts, eta) -> Tensor:
        """Hidden state at an episode start in equilibrium with ``x (..., 13)``, ``u (..., 4)``
        (the clock at 0)."""
        if self.clock:
            return torch.zeros_like(u[..., :1])
        return self.equilibrium(self.source(x, u, consts), eta)

    def kinematic_rates(self, x: Tensor, c: Tensor) -> Tensor | None:
        """For ``"sensor"`` terms with coefficients ``c``: the body rates the attitude
        kinematics integrate, in recorded coordinates (``None``: the recorded rates)."""
        if self.name == "gyro_bias":  # w_true = w_meas - b
            return x[..., 10:13] - c.to(x)
        if self.name == "attitude_offset":  # q_m = q exp(d): q_m' = 1/2 q_m (w - d x w)
            d = torch.zeros_like(x[..., 10:13])
            d[..., 0], d[..., 1] = c[0], c[1]
            w = x[..., 10:13]
            return w - torch.linalg.cross(d, w)
        return None


def _cols(shape_ref: Tensor, J: int) -> Tensor:
    return shape_ref.new_zeros(*shape_ref.shape[:-1], N_ROWS, J)


def _body_vel(x: Tensor) -> Tensor:
    return quat_rotate_inv(x[..., QUAT], x[..., VEL])


def _phi_tl(x, u, z, t, c, v_h0):
    r"""Blade-element + momentum thrust ``T = k_1 theta - k_2 (v_i + V_c)``: at a given
    collective, thrust falls with the induced velocity. The crude model is linear in
    ``u_4`` and ``w`` and holds the hover thrust; what it misses is the inflow's change
    away from hover: its drop with airspeed (translational lift) and its nonlinear change
    with climb, ``a_w += k_2 (v_i(T^, V, V_c; v_h0) - v_h(T^))``, zero in hover (``v_h =
    v_h0 sqrt(T^/g)``), ``k_2 = rho A Omega R a sigma / (4 m) > 0`` (1/s). (Measured, the
    form with ``v_i`` alone: against a fixed model its hover part, ``k_2 v_h``, ~20 % of
    the hover thrust, had to be cancelled by a spurious collective ``control_scaling``.)"""
    vb = _body_vel(x)
    T = _thrust(u, c)
    V = torch.sqrt(vb[..., 0] ** 2 + vb[..., 1] ** 2)
    out = _cols(x, 1)
    out[..., W, 0] = induced_velocity(T, V, -vb[..., 2], v_h0) - float(v_h0) * torch.sqrt(T.abs() / GRAVITY)
    return out


def _phi_ge(x, u, z, t, c, radius):
    R = float(radius)
    zr = (-x[..., 2] + HUB_HEIGHT).clamp(min=0.5 * R)
    k = (R / (4.0 * zr)) ** 2
    out = _cols(x, 1)
    out[..., W, 0] = -_thrust(u, c) * k / (1.0 - k)
    return out


def _droop_source(x, u, c):
    """The rotor's loads ``(..., 3)``: induced plus climb power per unit mass
    (:func:`induced_power` at the typical hover induced velocity :data:`V_H0`, W/kg), and
    the profile loads of collective and cyclic pitch, ``u_4^2`` and ``u_1^2 + u_2^2``
    (blade profile drag grows with the square of the angle of attack)."""
    return torch.stack((induced_power(x, u, c, V_H0), u[..., 3] ** 2, u[..., 0] ** 2 + u[..., 1] ** 2), -1)


_N_LOADS = 3


def _droop_block(tau: float, wi: float):
    """Per load: the deficit ``d`` and the governor's integral action ``g``::

        d' = (v - d) / tau - g,      g' = omega_i^2 d

    the linearised ``I_r dOmega' = -K_p dOmega - K_i int dOmega - dQ`` with
    ``tau = I_r / K_p`` (the lag of rotor speed behind its load), ``omega_i^2 = K_i / I_r``
    and the load ``v`` in deficit units: ``d/v = (s/tau) / (s^2 + s/tau + omega_i^2)``, a
    first-order lag ``1 / (tau s + 1)`` for a proportional governor (``omega_i = 0``: the
    deficit persists while the load does), a band-pass with an integral (it recovers)."""
    return [[-1.0 / tau, -1.0], [wi * wi, 0.0]], [1.0 / tau, 0.0]


def _droop_ss(eta):
    """The loads through the same rotor + governor: states ``(d_1, g_1, d_2, g_2, ...)``
    (:func:`_droop_block`)."""
    A1, B1 = _droop_block(float(eta[0]), float(eta[1]))
    n = 2 * _N_LOADS
    A = [[0.0] * n for _ in range(n)]
    B = [[0.0] * _N_LOADS for _ in range(n)]
    for blk in range(_N_LOADS):
        for i in range(2):
            B[2 * blk + i][blk] = B1[i]
            for j in range(2):
                A[2 * blk + i][2 * blk + j] = A1[i][j]
    return A, B


def _droop_init(eta, v):
    """Equilibrium with a held load: ``d = v, g = 0`` without an integral; ``d = 0,
    g = v / tau`` with one."""
    tau, wi = float(eta[0]), float(eta[1])
    z = v.new_zeros(*v.shape[:-1], 2 * _N_LOADS)
    for j in range(_N_LOADS):
        if wi > 0:
            z[..., 2 * j + 1] = v[..., j] / tau
        else:
            z[..., 2 * j] = v[..., j]
    return z


def _phi_droop(x, u, z, t, c, eta):
    out = _cols(x, _N_LOADS)
    for j in range(_N_LOADS):  # rotor-speed deficit per load; s - 1 ~ -2 deficit
        d = z[..., 2 * j]
        out[..., W, j] = _thrust(u, c) * d
        out[..., P_, j] = -c.C_1 * u[..., 0] * d
        out[..., Q_, j] = -c.C_2 * u[..., 1] * d
        out[..., R_, j] = -c.C_3 * u[..., 2] * d
    return out


def _phi_drag(x, u, z, t, c, _):
    vb = _body_vel(x)
    out = _cols(x, 3)
    for i in range(3):
        out[..., i, i] = -vb[..., i].abs() * vb[..., i]
    return out


def _phi_wind(x, u, z, t, c, _):
    Rt = quat_to_rotmat(x[..., QUAT]).transpose(-1, -2)  # NED -> body
    A = x.new_tensor([c.A_x, c.A_y, c.A_z])
    out = _cols(x, 2)
    out[..., 0:3, :] = -A[:, None] * Rt[..., :, 0:2]  # a = A (v_b - R^T w): columns w_n, w_e
    return out


def _phi_lag(x, u, z, t, c, tau):
    out = _cols(x, 1)
    d = z - u
    for j, (row, gain) in enumerate(((P_, c.C_1), (Q_, c.C_2), (R_, c.C_3), (W, c.C_4))):
        out[..., row, 0] = gain * d[..., j]
    return out


def shifted_controls(u: Tensor, dt: float, delta: float, lengths: Tensor | None = None) -> Tensor:
    r"""The controls applied over each interval when the recorded ones are offset by
    ``delta`` seconds (``delta > 0``: the action logged at frame ``t`` acts from
    ``t + delta``): the exact interval average under the zero-order hold,
    ``delta = (n + f) dt``::

        u~_t = (1 - f) u_{t-n} + f u_{t-n-1}            (indices clamped to the episode)

    ``u (K, N, 4)``; ``lengths (K,)`` (frames past an episode's end hold its last one)."""
    K, N = u.shape[:2]
    s = float(delta) / float(dt)
    n = int(torch.floor(torch.tensor(s)))
    f = s - n
    idx = torch.arange(N, device=u.device)
    hi = (torch.full((K,), N, device=u.device) if lengths is None else lengths.to(u.device)) - 1
    take = lambda j: torch.take_along_dim(u, torch.minimum((idx[None] - j).clamp(min=0), hi[:, None])[..., None], 1)  # noqa: E731
    return (1.0 - f) * take(n) + f * take(n + 1)


WIND_TERMS = ("wind", "changing_wind")


def wind_ned(c: Tensor) -> Tensor:
    """A wind term's coefficients ``(wind_n, wind_e)`` as the NED wind ``(3,)`` (m/s)."""
    return torch.cat((c[:2], c.new_zeros(1)))


def air_relative(x: Tensor, wind: Tensor) -> Tensor:
    """States ``x (..., 13)`` with the velocity relative to the air, ``v - wind`` (NED)."""
    return torch.cat((x[..., :3], x[..., 3:6] - wind.to(x), x[..., 6:]), -1)


def rotor_input(u: Tensor, dt: float, effects, consts: "TermConsts", x: Tensor | None = None,
                lengths: Tensor | None = None) -> Tensor:
    r"""The controls the rotor acts on over each recorded interval ``(K, N, 4)``, with the
    ``on_input`` effects ``[(term, eta, f)]`` (a servo lag, a logging delay)::

        u_r = u + sum_I f_I (z_I - u)

    ``z_I``: a logging delay's shifted controls (:func:`shifted_controls`, their interval
    value), a servo lag's positions averaged over the interval by Simpson's rule (its
    hidden path, :func:`hidden_path`). ``f = 1`` is the effect itself; the term's
    columns ``C_i (z_i - u_i)`` are this change through the crude model's gains."""
    out = u
    for term, eta, f in effects:
        if term.sequence:
            z = shifted_controls(u, dt, eta, lengths)
        else:
            zf, zm = hidden_path(term, u, dt, consts, eta, x)
            z = torch.cat(((zf[:, :-1] + 4.0 * zm + zf[:, 1:]) / 6.0, zf[:, -1:]), 1)
        out = out + float(f) * (z - u)
    return out


def _phi_latency(x, u, z, t, c, delta):
    return _phi_lag(x, u, z, t, c, delta)


def _phi_cyy(x, u, z, t, c, v_h0):
    out = _cols(x, 3)
    out[..., R_, 0] = induced_power(x, u, c, v_h0)
    out[..., V_, 1] = u[..., 2]
    out[..., P_, 2] = u[..., 2]
    return out


def _phi_ccc(x, u, z, t, c, _):
    out = _cols(x, 2)
    out[..., P_, 0] = u[..., 1]
    out[..., Q_, 1] = u[..., 0]
    return out


def _mass_ramp(z: Tensor, eta) -> Tensor:
    """``r(t) = clip(t - t_on, 0, duration)`` (s) of the clock ``z``."""
    t_on, dur = float(eta[0]), float(eta[1])
    return (z[..., 0] - t_on).clamp(min=0.0, max=dur)


def _phi_mass(x, u, z, t, c, eta):
    r"""Mass ``m(t) = m_0 + mdot r(t)`` changing from ``t_on`` for ``duration`` s (a payload
    picked up, fuel burnt), then constant: ``a = (m_0/m) F/m_0 ~ a^_b (1 + c r(t))``,
    ``c = d(m_0/m)/dt`` (1/s; first order in the change: 20 % more mass gives
    ``m_0/m = 0.833`` against the linear 0.80)."""
    out = _cols(x, 1)
    out[..., 0:3, 0] = _mass_ramp(z, eta)[..., None] * _crude_force(x, u, c)
    return out


def _phi_cg(x, u, z, t, c, _):
    out = _cols(x, 2)
    out[..., P_, 0] = -_thrust(u, c)
    out[..., Q_, 1] = -_thrust(u, c)
    return out


def _phi_gyro(x, u, z, t, c, _):
    r"""Recorded rates ``w_m = w + b``: the model reads ``B w_m`` where the helicopter
    feels ``B w``, so ``dw/dt = crude(w_m) - B b``; the attitude turns with ``w_m - b``,
    so the kinematic rows see ``-b`` (the cross terms ``E b w`` are left out: second
    order)."""
    out = _cols(x, 3)
    for j, (row, B) in enumerate(((P_, c.B_x), (Q_, c.B_y), (R_, c.B_z))):
        out[..., row, j] = -B
        out[..., KP + j, j] = -1.0
    return out


def _phi_att(x, u, z, t, c, _):
    r"""Recorded attitude ``q_m = q exp(d)`` (a body rotation vector, roll and pitch
    offsets): the true body axes are the recorded ones turned by ``-d``, so the crude force
    in recorded axes is ``a^_b - d x a^_b``, and the body velocity the drag feels is
    ``v_b + d x v_b``; the attitude change seen by the rates is turned too (kinematic
    rows ``-d x w``)."""
    a = _crude_force(x, u, c)
    vb = _body_vel(x)
    A = x.new_tensor([c.A_x, c.A_y, c.A_z])
    w = x[..., 10:13]
    out = _cols(x, 2)
    for j in range(2):
        e = torch.zeros_like(a)
        e[..., j] = 1.0
        out[..., 0:3, j] = -torch.linalg.cross(e, a) + A * torch.linalg.cross(e, vb)
        out[..., KP:KR + 1, j] = -torch.linalg.cross(e, w)
    return out


_GAINS = ((P_, "C_1", 0), (Q_, "C_2", 1), (R_, "C_3", 2), (W, "C_4", 3))


def _phi_scale(x, u, z, t, c, _):
    out = _cols(x, 4)
    for j, (row, g, i) in enumerate(_GAINS):
        out[..., row, j] = getattr(c, g) * u[..., i]
    return out


def _phi_sat(x, u, z, t, c, s):
    out = _cols(x, 1)
    for row, g, i in _GAINS:
        out[..., row, 0] = getattr(c, g) * (u[..., i].clamp(-float(s), float(s)) - u[..., i])
    return out


def _phi_mass_offset(x, u, z, t, c, _):
    out = _cols(x, 1)
    out[..., 0:3, 0] = _crude_force(x, u, c)
    return out


def _phi_inertia(x, u, z, t, c, _):
    w = x[..., 10:13]
    out = _cols(x, 3)
    for j, (B, C, D) in enumerate(((c.B_x, c.C_1, c.D_1), (c.B_y, c.C_2, c.D_2), (c.B_z, c.C_3, c.D_3))):
        out[..., P_ + j, j] = B * w[..., j] + C * u[..., j] + D
    return out


_DROOP_GRID = tuple((tau, wi) for tau in (0.15, 0.4, 1.0, 2.5) for wi in (0.0, 0.3, 1.0))
_MASS_GRID = tuple((t_on, dur) for t_on in (0.0, 30.0, 60.0) for dur in (30.0, 60.0, 120.0, float("inf")))

TERMS: dict[str, Term] = {
    t.name: t
    for t in (
        Term("translational_lift", "Forward speed brings fresh air into the rotor, lowering the induced "
             "velocity (momentum theory), so thrust per unit collective rises with airspeed; climb and "
             "descent change the inflow, and thrust, nonlinearly too.", (W,), ("thrust_loss_per_inflow",),
             _phi_tl, (2.0, 3.0, 4.5), "hover_induced_velocity_m_s", signs=(1,)),
        Term("ground_effect", "Near the ground the rotor wake is blocked and the induced velocity drops, "
             "so thrust rises as (R/4z)^2/(1-(R/4z)^2) (Cheeseman-Bennett) with height z.", (W,),
             ("thrust_gain",), _phi_ge, (0.5, 0.8, 1.1), "rotor_radius_m", signs=(1,)),
        Term("rotor_speed_droop", "The rotor's load (collective's induced and climb power, cyclic's profile drag) "
             "slows the rotor, which the governor restores only with a lag, so rotor speed sags behind the load "
             "and thrust and control power, proportional to its square, drop.", (W, P_, Q_, R_),
             ("thrust_loss_per_power", "thrust_loss_per_collective_load", "thrust_loss_per_cyclic_load"), _phi_droop,
             _DROOP_GRID, "governor_lag_s_and_integral_rad_s", 6, _droop_source, signs=(1, 1, 1), ss=_droop_ss,
             init=_droop_init),
        Term("quadratic_drag", "Fuselage pressure drag grows with the square of the airspeed, beyond the "
             "linear damping of the crude model.", (U, V_, W), ("cda_u", "cda_v", "cda_w"), _phi_drag, signs=(1, 1, 1)),
        Term("wind", "A steady wind shifts the air velocity the fuselage and rotor feel, so drag acts on the "
             "velocity relative to the air, not the ground.", (U, V_, W), ("wind_n_m_s", "wind_e_m_s"), _phi_wind),
        Term("changing_wind", "The wind is not the same in every flight, or changes during one: drag acts on the "
             "velocity relative to an air mass that moves differently in different parts of the data.",
             (U, V_, W), ("wind_n_m_s", "wind_e_m_s"), _phi_wind, (None, 30.0), "knot_spacing_s",
             per_episode=True, refines="wind"),
        Term("actuator_lag", "The servos reach commanded positions with a first-order lag, so the rotor "
             "responds to a delayed, smoothed version of the stick.", (P_, Q_, R_, W),
             ("lag_fraction",), _phi_lag, (0.015, 0.03, 0.05, 0.08),
             "servo_tau_s", 4, lambda x, u, c: u, signs=(1,), on_input=True),
        Term("recording_latency", "The actions in the log are offset in time from the state (logged ahead of it: "
             "delta > 0, or behind: delta < 0), so the state answers each logged action a fixed time early or late.",
             (P_, Q_, R_, W), ("latency_fraction",), _phi_latency, (-0.08, -0.06, -0.04, -0.02, 0.02, 0.04, 0.06, 0.08, 0.12),
             "latency_s", signs=(1,), kind="recording", sequence=True, on_input=True),
        Term("collective_yaw_coupling", "The main rotor's drag torque grows with collective (induced power) and "
             "yaws the fuselage; the tail rotor thrust that balances it also pushes and rolls it sideways.",
             (R_, V_, P_), ("yaw_per_power", "side_force_per_tail", "roll_per_tail"), _phi_cyy, (2.0, 3.0, 4.5),
             "hover_induced_velocity_m_s"),
        Term("cyclic_cross_coupling", "Rotor phase lag turns part of each cyclic input into the other axis: "
             "longitudinal cyclic also rolls and lateral cyclic also pitches.", (P_, Q_),
             ("roll_per_lon", "pitch_per_lat"), _phi_ccc),
        Term("mass_change", "The mass changes during the flight (fuel burn, a payload picked up), so the same "
             "forces give translational accelerations scaled by m_0/m(t), changing at the times it changes.",
             (U, V_, W), ("d_mass_ratio_dt",), _phi_mass, _MASS_GRID, "ramp_start_and_duration_s", hidden=1, clock=True),
        Term("cg_offset", "The centre of gravity sits off the rotor shaft, so thrust makes a pitching and "
             "rolling moment proportional to thrust.", (P_, Q_), ("roll_per_thrust", "pitch_per_thrust"), _phi_cg),
        Term("gyro_bias", "The rate gyros read a constant offset: the attitude turns at the recorded rate minus "
             "the bias, and the rate damping acts on the true rate.", (P_, Q_, R_, KP, KQ, KR),
             ("bias_p_rad_s", "bias_q_rad_s", "bias_r_rad_s"), _phi_gyro, kind="sensor", primary_axis="att"),
        Term("attitude_offset", "The recorded attitude is turned by a constant roll and pitch offset (a misaligned "
             "IMU or estimator): the thrust, level in the recorded axes in hover, pushes sideways and forwards.",
             (U, V_, W, KP, KQ, KR), ("roll_offset_rad", "pitch_offset_rad"), _phi_att, kind="sensor"),
        Term("control_scaling", "A control's effect is a different fraction of the model's (a servo throw or gain "
             "calibrated differently), so each input moves the helicopter more or less than predicted.",
             (P_, Q_, R_, W), ("scale_error_lat", "scale_error_lon", "scale_error_tail", "scale_error_coll"), _phi_scale),
        Term("control_saturation", "The servos stop at a travel limit short of the commanded range, so inputs "
             "beyond it have no further effect.", (P_, Q_, R_, W), ("saturated_fraction",), _phi_sat,
             (0.4, 0.55, 0.7, 0.85), "servo_limit", signs=(1,)),
        Term("mass_offset", "The helicopter is heavier or lighter than the model: every force gives m_0/m times "
             "the model's translational acceleration.", (U, V_, W), ("mass_ratio_error",), _phi_mass_offset),
        Term("inertia_offset", "The moments of inertia differ from the model's, so every moment (damping, control, "
             "trim) gives I_0/I times the model's angular acceleration on that axis.", (P_, Q_, R_),
             ("inertia_ratio_error_x", "inertia_ratio_error_y", "inertia_ratio_error_z"), _phi_inertia),
    )
}  # fmt: skip
EFFECTS: tuple[str, ...] = tuple(TERMS) + ("unexplained",)


def get_term(name: str) -> Term:
    if name not in TERMS:
        raise ValueError(f"unknown effect {name!r}; expected one of {list(TERMS)}")
    return TERMS[name]


def hidden_path(term: Term, u: Tensor, dt: float, consts: TermConsts, eta, x: Tensor | None = None) -> tuple[Tensor, Tensor]:
    r"""Hidden states along recorded episodes, exact under the zero-order hold of ``v_t``.

    ``zdot = A z + B v`` with ``v_t = v(x_t, u_t)`` held over ``[t, t+dt]``::

        z_{t+1} = A_d z_t + B_d v_t,   [[A_d, B_d], [0, I]] = expm([[A, B], [0, 0]] dt)

    (and ``dt/2`` for the midpoints), from the equilibrium with ``v_0``
    (:meth:`Term.equilibrium`). With a state-dependent source ``v`` the hold is an
    approximation.

    Args:
        u: ``(K, N, 4)`` recorded controls, ``u_t`` held over ``[t, t+dt]``.
        x: ``(K, N, 13)`` recorded states (needed when the source reads the state).

    Returns:
        ``(z (K, N, nh), z_mid (K, N-1, nh))``: at the frames and at interval midpoints.
    """
    K, N = u.shape[:2]
    if term.clock:
        t = torch.arange(N, dtype=u.dtype, device=u.device)[None, :, None].expand(K, N, 1)
        return t * dt, (t[:, :-1] + 0.5) * dt
    import numpy as np
    from scipy.linalg import expm

    if x is None:
        x = u.new_zeros(*u.shape[:-1], 13)
        x[..., 6] = 1.0
    v = term.source(x[..., :13], u, consts)  # (K, N, nv)
    A, B = (m.double().cpu().numpy() for m in term.hidden_ss(eta, u))
    nh, nv = B.shape
    aug = np.zeros((nh + nv, nh + nv))
    aug[:nh, :nh], aug[:nh, nh:] = A, B
    E, Em = expm(aug * dt), expm(aug * (0.5 * dt))
    Ad, Bd, Amd, Bmd = E[:nh, :nh], E[:nh, nh:], Em[:nh, :nh], Em[:nh, nh:]
    vv = v.detach().double().cpu().numpy()
    z0 = term.equilibrium(torch.as_tensor(vv[:, 0]), eta).numpy()  # (K, nh)
    zs = np.empty((K, N, nh))
    zs[:, 0] = z0
    if np.allclose(Ad, np.diag(np.diag(Ad))) and np.allclose(Bd, np.diag(np.diag(Bd))) and nh == nv:
        from scipy.signal import lfilter

        # diagonal (independent first-order lags): z_{t+1} - z_0 = a (z_t - z_0) + b (v_t - v_0)
        for j in range(nh):
            a, b = Ad[j, j], Bd[j, j]
            zs[:, :, j] = lfilter([0.0, b], [1.0, -a], vv[..., j] - vv[:, :1, j], axis=1) + z0[:, None, j]
    else:
        AdT, BdT = Ad.T, Bd.T
        for t in range(N - 1):
            zs[:, t + 1] = zs[:, t] @ AdT + vv[:, t] @ BdT
    zm = zs[:, :-1] @ Amd.T + vv[:, :-1] @ Bmd.T
    return torch.as_tensor(zs, dtype=u.dtype, device=u.device), torch.as_tensor(zm, dtype=u.dtype, device=u.device)


def term_features(term: Term, x: Tensor, u: Tensor, dt: float, consts: TermConsts, eta, lengths: Tensor | None = None) -> Tensor:
    """Interval-average body-frame columns ``(K, N-1, 9, J)`` of ``term`` by Simpson's
    rule on ``[t, t+dt]`` with ``u_t`` held: ``(phi_t + 4 phi_mid + phi_{t+1}) / 6``;
    the midpoint state is the normalised mean of the two recorded ends, hidden states
    at their exact values (:func:`hidden_path`), the shifted controls of a ``sequence``
    term their interval value (:func:`shifted_controls`).

    The linear rows (0:3) are rotated to NED at each node (``R(q) phi``), as the
    integral equations of :mod:`heli_torch.dynamics.identify` need; rows 3:9 stay.
    """
    K, N = x.shape[:2]
    tt = torch.arange(N, dtype=x.dtype, device=x.device) * dt
    zs = [None, None, None]
    if term.sequence:
        zi = shifted_controls(u, dt, eta, lengths)[:, :-1]
        zs = [zi, zi, zi]
    elif term.hidden:
        z, zm = hidden_path(term, u, dt, consts, eta, x)
        zs = [z[:, :-1], zm, z[:, 1:]]
    u0 = u[:, :-1]
    x0, x1 = x[:, :-1], x[:, 1:]
    xm = 0.5 * (x0 + x1)
    xm = torch.cat((xm[..., :6], xm[..., 6:10] / xm[..., 6:10].norm(dim=-1, keepdim=True), xm[..., 10:]), -1)
    out = 0.0
    for xx, zz, w, ts in ((x0, zs[0], 1.0, tt[:-1]), (xm, zs[1], 4.0, tt[:-1] + 0.5 * dt), (x1, zs[2], 1.0, tt[1:])):
        f = term.phi(xx, u0, zz, ts, consts, eta)
        Rm = quat_to_rotmat(xx[..., QUAT])
        f = torch.cat((Rm @ f[..., 0:3, :], f[..., 3:, :]), -2)
        out = out + (w / 6.0) * f
    return out
