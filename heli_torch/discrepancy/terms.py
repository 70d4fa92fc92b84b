r"""The library of candidate physical effects: each a named term of physical form.

A term adds body-frame accelerations to the crude model (same six axes as
:data:`heli_torch.state.ACCEL_NAMES`), *linear in its coefficients* ``c``::

    Delta a(x, u, z) = Phi_term(x, u, z; eta) c            Phi (..., 6, J)

``eta`` is the term's one hyper-parameter (a time constant, a rotor radius, a
reference speed), chosen by a 1-D grid search in :mod:`.select`; ``z`` are hidden
states (servo positions, the rotor-speed deficit, a clock) that a few terms need,
each a linear filter of a held input ``v(x_t, u_t)``::

    zdot = A z + B v               (exact under the zero-order hold of v_t, :func:`hidden_path`)

(servos: first-order lags ``zdot = (u - z) / tau``; ``rotor_speed_droop``: the rotor
inertia with a PI governor, a second-order band-pass of the rotor's induced + climb
power ``P = T^ (v_i + V_c)``), so discovery estimates them by filtering the recorded
controls and states; nothing needs a recorded rotor speed. Quantities the terms share (paper-free notation, baseline
crude parameters ``theta_0`` fixed at the values identified before discovery, a
plug-in that keeps every term linear; deviation from a joint nonlinear fit):

    T^ = -(C_4 u_4 + D_4)            thrust per unit mass (m/s^2, up > 0)
    V  = sqrt(u_b^2 + v_b^2)         horizontal body speed (m/s), ground-relative
    z_r = -p_d + hub                 rotor height above ground (m)
    V_c = -w_b                       climb speed along the shaft (m/s)
    P  = T^ (v_i + V_c)              induced + climb power per unit mass (momentum
                                     theory, Glauert's v_i, :func:`induced_velocity`);
                                     main-rotor torque Q = m P / Omega

=========================  ============================  ===============================
effect                     Phi (rows: columns)           eta
=========================  ============================  ===============================
translational_lift         w: v_i(T^, V, V_c)            v_h0 (m/s), hover induced vel.
ground_effect              w: -T^ (k/(1-k)), k=(R/4z_r)^2 R (m), rotor radius
rotor_speed_droop          w,p,q,r: (T^, -C_i u_i) d     omega, zeta; d = z_2 (band-pass of P)
quadratic_drag             u,v,w: -|u_b|u_b, -|v_b|v_b, -|w_b|w_b
wind                       u,v,w: -A R^T e_n, -A R^T e_e   (c = wind NED m/s)
actuator_lag               p,q,r,w: C_i (z_i - u_i)      tau (s); z servo positions
collective_yaw_coupling    r: P;  v: u_3;  p: u_3          v_h0 (m/s); P = T^ (v_i + V_c)
cyclic_cross_coupling      p: u_2;  q: u_1
mass_change                u,v,w: t a^_b (a^_b crude force)  (c = d(m_0/m)/dt, 1/s)
cg_offset                  p: -T^;  q: -T^
=========================  ============================  ===============================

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

__all__ = ["Term", "TERMS", "EFFECTS", "TermConsts", "term_features", "hidden_path", "get_term"]

AXES = ("acc_u", "acc_v", "acc_w", "acc_p", "acc_q", "acc_r")
U, V_, W, P_, Q_, R_ = range(6)
_CONST_NAMES = ("C_4", "D_4", "A_x", "A_y", "A_z", "D_0", "C_1", "C_2", "C_3")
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

    @classmethod
    def from_params(cls, p: Mapping[str, float]) -> "TermConsts":
        return cls(**{k: float(p[k]) for k in _CONST_NAMES})

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in _CONST_NAMES}


def _thrust(u: Tensor, c: TermConsts) -> Tensor:
    """``T^ = -(C_4 u_4 + D_4)`` (m/s^2, up positive)."""
    return -(c.C_4 * u[..., 3] + c.D_4)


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
        axes: acceleration axes (0..5, :data:`AXES`) the term enters.
        coef_names: names of the J coefficients. grid: hyper-parameter values
            (``(None,)`` without one). hyper_name: its name and unit.
        phi: ``phi(x (..., 13), u (..., 4), z (..., nh) or None, t (...,) s, consts,
            eta) -> (..., 6, J)`` body-frame columns.
        hidden: number of hidden states ``nh``.
        source: ``source(x (..., 13), u (..., 4), consts) -> (..., nv)`` the held input
            ``v`` the hidden states follow (``None`` with ``clock``).
        ss: ``ss(eta) -> (A (nh x nh), B (nh x nv))`` nested lists, the hidden states'
            linear dynamics ``zdot = A z + B v``; ``None``: ``nh = nv`` first-order lags
            ``A = -diag(1/tau)``, ``B = diag(1/tau)`` with ``tau`` from :meth:`taus`.
        clock: the hidden state is time since the episode start (``zdot = 1``).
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
    signs: tuple[int, ...] = ()  # physical sign of each coefficient (+1, -1, 0 free); () all free
    ss: Callable | None = None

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

    def hidden_init(self, x: Tensor, u: Tensor, consts: TermConsts, eta) -> Tensor:
        """Hidden state at an episode start in equilibrium with ``x (..., 13)``, ``u (..., 4)``:
        ``z = -A^-1 B v`` (the clock at 0)."""
        if self.clock:
            return torch.zeros_like(u[..., :1])
        v = self.source(x, u, consts)
        A, B = self.hidden_ss(eta, v)
        return v @ (-torch.linalg.solve(A, B)).T


def _cols(shape_ref: Tensor, J: int) -> Tensor:
    return shape_ref.new_zeros(*shape_ref.shape[:-1], 6, J)


def _body_vel(x: Tensor) -> Tensor:
    return quat_rotate_inv(x[..., QUAT], x[..., VEL])


def _phi_tl(x, u, z, t, c, v_h0):
    r"""Blade-element + momentum thrust ``T = k_1 theta - k_2 (v_i + V_c)``: at a given
    collective, thrust falls with the induced velocity. The crude model is linear in
    ``u_4`` and ``w``; what it misses is the inflow's drop with airspeed (translational
    lift) and its nonlinear change with climb: ``a_w += k_2 v_i(T^, V, V_c; v_h0)``,
    ``k_2 = rho A Omega R a sigma / (4 m) > 0`` (1/s)."""
    vb = _body_vel(x)
    T = _thrust(u, c)
    V = torch.sqrt(vb[..., 0] ** 2 + vb[..., 1] ** 2)
    out = _cols(x, 1)
    out[..., W, 0] = induced_velocity(T, V, -vb[..., 2], v_h0)
    return out


def _phi_ge(x, u, z, t, c, radius):
    R = float(radius)
    zr = (-x[..., 2] + HUB_HEIGHT).clamp(min=0.5 * R)
    k = (R / (4.0 * zr)) ** 2
    out = _cols(x, 1)
    out[..., W, 0] = -_thrust(u, c) * k / (1.0 - k)
    return out


def _droop_source(x, u, c):
    """The rotor's load: induced plus climb power per unit mass (:func:`induced_power`)
    at the typical hover induced velocity :data:`V_H0`, ``(..., 1)``."""
    return induced_power(x, u, c, V_H0)[..., None]


def _droop_ss(eta):
    r"""Rotor + PI governor, linearised: ``I_r dOmega' = -c dOmega - K_i int dOmega - dQ``,
    i.e. the deficit ``d = -dOmega`` follows the load ``P`` through the band-pass
    ``d/P = omega s / (s^2 + 2 zeta omega s + omega^2)`` (``omega^2 = K_i/I_r``,
    ``2 zeta omega = c/I_r``); states ``z_1`` (governor integral), ``z_2 = d``::

        z_1' = z_2,     z_2' = -omega^2 z_1 - 2 zeta omega z_2 + omega P
    """
    w, zeta = float(eta[0]), float(eta[1])
    return [[0.0, 1.0], [-w * w, -2.0 * zeta * w]], [[0.0], [w]]


def _phi_droop(x, u, z, t, c, eta):
    out = _cols(x, 1)
    d = z[..., 1]  # rotor-speed deficit proxy; s - 1 ~ -2 deficit scales every rotor term
    out[..., W, 0] = _thrust(u, c) * d
    out[..., P_, 0] = -c.C_1 * u[..., 0] * d
    out[..., Q_, 0] = -c.C_2 * u[..., 1] * d
    out[..., R_, 0] = -c.C_3 * u[..., 2] * d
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


def _phi_mass(x, u, z, t, c, _):
    vb = _body_vel(x)
    a = torch.stack((c.A_x * vb[..., 0], c.A_y * vb[..., 1] + c.D_0, c.A_z * vb[..., 2] - _thrust(u, c)), -1)
    out = _cols(x, 1)
    out[..., 0:3, 0] = z[..., 0:1] * a
    return out


def _phi_cg(x, u, z, t, c, _):
    out = _cols(x, 2)
    out[..., P_, 0] = -_thrust(u, c)
    out[..., Q_, 1] = -_thrust(u, c)
    return out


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
        Term("rotor_speed_droop", "Collective raises the rotor's induced power faster than the engine governor "
             "responds, so rotor speed sags for a while and thrust and control power, proportional to its square, drop.", (W, P_, Q_, R_),
             ("thrust_loss_per_load",), _phi_droop, tuple((w, zt) for w in (0.5, 1.0, 2.0) for zt in (0.5, 1.0)),
             "governor_omega_rad_s_and_damping", 2, _droop_source, signs=(1,), ss=_droop_ss),
        Term("quadratic_drag", "Fuselage pressure drag grows with the square of the airspeed, beyond the "
             "linear damping of the crude model.", (U, V_, W), ("cda_u", "cda_v", "cda_w"), _phi_drag, signs=(1, 1, 1)),
        Term("wind", "A steady wind shifts the air velocity the fuselage and rotor feel, so drag acts on the "
             "velocity relative to the air, not the ground.", (U, V_, W), ("wind_n_m_s", "wind_e_m_s"), _phi_wind),
        Term("actuator_lag", "The servos reach commanded positions with a first-order lag, so the rotor "
             "responds to a delayed, smoothed version of the stick.", (P_, Q_, R_, W),
             ("lag_fraction",), _phi_lag, (0.015, 0.03, 0.05, 0.08),
             "servo_tau_s", 4, lambda x, u, c: u, signs=(1,)),
        Term("collective_yaw_coupling", "The main rotor's drag torque grows with collective (induced power) and "
             "yaws the fuselage; the tail rotor thrust that balances it also pushes and rolls it sideways.",
             (R_, V_, P_), ("yaw_per_power", "side_force_per_tail", "roll_per_tail"), _phi_cyy, (2.0, 3.0, 4.5),
             "hover_induced_velocity_m_s"),
        Term("cyclic_cross_coupling", "Rotor phase lag turns part of each cyclic input into the other axis: "
             "longitudinal cyclic also rolls and lateral cyclic also pitches.", (P_, Q_),
             ("roll_per_lon", "pitch_per_lat"), _phi_ccc),
        Term("mass_change", "The mass changes during the flight (fuel burn, payload), so the same forces "
             "give translational accelerations scaled by m_0/m(t).", (U, V_, W), ("d_mass_ratio_dt",),
             _phi_mass, hidden=1, clock=True),
        Term("cg_offset", "The centre of gravity sits off the rotor shaft, so thrust makes a pitching and "
             "rolling moment proportional to thrust.", (P_, Q_), ("roll_per_thrust", "pitch_per_thrust"), _phi_cg),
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

    (and ``dt/2`` for the midpoints), from ``z_0 = -A^-1 B v_0`` (equilibrium). With a
    state-dependent source ``v`` the hold is an approximation.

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
    z0 = vv[:, 0] @ (-np.linalg.solve(A, B)).T  # (K, nh)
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


def term_features(term: Term, x: Tensor, u: Tensor, dt: float, consts: TermConsts, eta) -> Tensor:
    """Interval-average body-frame columns ``(K, N-1, 6, J)`` of ``term`` by Simpson's
    rule on ``[t, t+dt]`` with ``u_t`` held: ``(phi_t + 4 phi_mid + phi_{t+1}) / 6``;
    the midpoint state is the normalised mean of the two recorded ends, hidden states
    at their exact values (:func:`hidden_path`).

    The linear rows (0:3) are rotated to NED at each node (``R(q) phi``), as the
    integral equations of :mod:`heli_torch.dynamics.identify` need; rows 3:6 stay.
    """
    K, N = x.shape[:2]
    tt = torch.arange(N, dtype=x.dtype, device=x.device) * dt
    if term.hidden:
        z, zm = hidden_path(term, u, dt, consts, eta, x)
    else:
        z = zm = None
    u0 = u[:, :-1]
    x0, x1 = x[:, :-1], x[:, 1:]
    xm = 0.5 * (x0 + x1)
    xm = torch.cat((xm[..., :6], xm[..., 6:10] / xm[..., 6:10].norm(dim=-1, keepdim=True), xm[..., 10:]), -1)
    out = 0.0
    for xx, zz, w, ts in ((x0, None if z is None else z[:, :-1], 1.0, tt[:-1]),
                          (xm, zm, 4.0, tt[:-1] + 0.5 * dt),
                          (x1, None if z is None else z[:, 1:], 1.0, tt[1:])):  # fmt: skip
        f = term.phi(xx, u0, zz, ts, consts, eta)
        Rm = quat_to_rotmat(xx[..., QUAT])
        f = torch.cat((Rm @ f[..., 0:3, :], f[..., 3:6, :]), -2)
        out = out + (w / 6.0) * f
    return out
