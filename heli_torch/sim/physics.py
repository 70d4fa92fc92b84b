"""The simulated helicopter's physics: forces, moments and internal-state rates.

Everything here is a pure function of tensors, batched over one leading dim ``(B, .)``.
The simulator's full internal state ``Z (B, 22)`` is::

    Z[:, 0:13]   rigid body x (heli_torch.state convention)
    Z[:, 13]     Omega, rotor speed (rad/s)
    Z[:, 14]     xi, governor integral state (rad)
    Z[:, 15]     lambda_i, induced-inflow ratio v_i / (Omega R) (dynamic inflow)
    Z[:, 16:18]  b_p, b_q, tip-path-plane tilt (rad): right roll / back (nose-up) pitch
    Z[:, 18:22]  u_a, actuator (servo) positions in [-1, 1]

**Base (all effects off) = the crude model** (survey eq. 1) with the ``base``
parameters; with air-relative body velocity ``(u, v, w)``, rates ``(p, q, r)``, servo
positions ``u_1..u_4``, ``s = (Omega / Omega_0)^2``::

    a_u = A_x u                a_v = A_y v + D_0          a_w = A_z w + (C_4 u_4 + D_4) s
    pdot = B_x p + C_1 u_1 s + D_1 + E_x q r
    qdot = B_y q + C_2 u_2 s + D_2 + E_y p r
    rdot = B_z r + C_3 u_3 s + D_3 + E_z p q

Each effect replaces or adds a term (see :mod:`.config` for which):

* translational_lift: blade element + momentum, ``T = C_T rho pi R^2 (Omega R)^2``,
  ``C_T = (a sigma / 2)(theta_0/3 (1 + 3/2 mu^2) - lambda/2)``, ``lambda = lambda_i + mu_z``;
  ``lambda_i`` relaxes (``tau_lambda``) to the steady Glauert/empirical value
  :func:`steady_induced_inflow`. Replaces ``(C_4 u_4 + D_4) s`` and ``A_z w`` (the
  heave damping then comes from the inflow; fuselage drag is quadratic_drag's).
* rotor_speed: ``I_r Omegadot = Q_engine - Q_main - Q_tail``,
  ``Q_main = rho A (Omega R)^2 R C_Q``, ``C_Q = C_T lambda + sigma C_d0/8 (1 + 4.6 mu^2)``;
  governor ``Q_engine = clip(K_p (Omega_0 - Omega) + K_i xi, 0, P_max / Omega)``, 0 with
  the engine off (autorotation: upflow, ``lambda < 0``, drives the rotor).
* flapping: ``tau_f bdot = -b - tau_f (p, q) + G R(psi) u_cyc``, moments
  ``(K_beta s + T h) b``; ``G`` is chosen so that hover control power equals C_1, C_2.
* torque: tail thrust ``F_t = -k_t s (u_3 + u_3^0)`` (body y, N) at arm ``l_t``, height
  ``h_t``; main-rotor reaction ``-Q_main`` on yaw. ``u_3^0`` balances hover torque.
* quadratic_drag: ``-1/2 rho CdA |v| v`` per body axis (by default instead of ``A v``).
* wind: all aerodynamics use ``v_ned - wind_ned``.
* ground_effect: thrust times Cheeseman-Bennett ``1/(1-(R/4z)^2/(1+(V/v_h)^2))``.
* payload / set_mass: translational accelerations times ``m_0 / m``.
* cg_offset: moment ``(-c) x F_rotor``.
* cyclic_cross_coupling: the cyclic moment (or flap target) rotated by ``psi``.
* actuator_lag: ``u_a dot = (u_cmd - u_a) / tau_a``.
* rotor_speed.cyclic_torque, collective_torque: the rotor load grows by
  ``k_c (u_1^2 + u_2^2) + k_0 u_4^2`` (pitch raises the blades' profile drag, ~ alpha^2),
  so cyclic and collective droop Omega beyond the induced power.
* inertia_error: angular accelerations divided by ``scale`` (true inertia = scale x
  nominal; the crude-form moments are per nominal inertia).
* controls (in :mod:`.simulator`): servos at ``clip(scale u, -limit, limit)``.

Gravity enters in :meth:`HeliPhysics.derivative`; the ground, crashes and the
integration loop live in :mod:`.simulator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .config import SimConfig

__all__ = ["HeliPhysics", "Env", "Snapshot", "steady_induced_inflow", "axial_induced_velocity", "Z_DIM"]

Z_DIM = 22
OM, GOV, LAM = 13, 14, 15
FLAP = slice(16, 18)
ACT = slice(18, 22)
_SPLIT = (3, 3, 4, 3, 1, 1, 1, 2, 4)  # pos, vel, quat, rate, Omega, xi, lambda_i, flap, servos


def axial_induced_velocity(x: Tensor) -> Tensor:
    """Normalised induced velocity ``y = v_i / v_h`` in axial flight vs ``x = V_c / v_h``
    (climb positive): momentum theory in climb (``y = -x/2 + sqrt(x^2/4 + 1)``), the
    windmill-brake branch for ``x < -2`` (``y = -x/2 - sqrt(x^2/4 - 1)``), and in the
    vortex-ring region ``-2 <= x < 0`` Leishman's empirical quartic
    ``y = 1 - 1.125x - 1.372x^2 - 1.718x^3 - 0.656625x^4`` (deviation: last coefficient
    0.655 -> 0.656625 so the curve meets the windmill branch at x = -2, continuous).
    Momentum theory alone has no physical solution there, and without the fix an
    autorotative descent never reaches upflow through the disc."""
    h = -0.5 * x
    q = h * h
    climb = h + torch.sqrt(q + 1.0)
    wind = h - torch.sqrt((q - 1.0).clamp(min=0.0))
    xv = x.clamp(-2.0, 0.0)
    vrs = (((-0.656625 * xv - 1.718) * xv - 1.372) * xv - 1.125) * xv + 1.0
    return torch.where(x >= 0, climb, torch.where(x < -2.0, wind, vrs))


def steady_induced_inflow(ct: Tensor, mu: Tensor, mu_z: Tensor, eps: float = 1e-5) -> Tensor:
    """Steady induced-inflow ratio ``lambda_i`` for thrust coefficient ``C_T``, advance
    ratio ``mu`` and climb ratio ``mu_z`` (same shapes).

    ``lambda_h = sqrt(|C_T| / 2)``, ``x = mu_z / lambda_h``, ``m = mu / lambda_h``;
    ``lambda_i = sgn(C_T) lambda_h / sqrt(m^2 + y_ax(x)^-2)`` with ``y_ax`` from
    :func:`axial_induced_velocity`. In axial flight this is ``y_ax``; at speed it tends
    to Glauert's ``C_T / (2 mu)``. (Deviation: a closed-form blend instead of solving
    Glauert's quartic; smooth and single-valued everywhere, within ~10 % of Glauert in
    climb and forward flight.) ``|C_T|`` and ``sgn`` are smoothed with ``eps`` so
    ``C_T -> 0`` is continuous; negative thrust (inverted) mirrors the flow.
    """
    a = torch.sqrt(ct * ct + eps * eps)
    sgn = ct / a
    lam_h = torch.sqrt(0.5 * a)
    y_ax = axial_induced_velocity(sgn * mu_z / lam_h)
    m = mu / lam_h
    return sgn * lam_h / torch.sqrt(m * m + 1.0 / (y_ax * y_ax))


class _Sparse:
    """``x (B, n) @ A (n, m)`` for a small constant ``A`` as ``sum_k x[:, idx_k] * coef_k``
    over the nonzeros of each column: elementwise only, so a helicopter's result is
    bitwise independent of the batch it is flown in and of memory alignment (BLAS and
    reductions are not), and no large reduction gets multi-threaded."""

    def __init__(self, A: list[list[float]]):
        n, m = len(A), len(A[0])
        cols = [[(i, A[i][j]) for i in range(n) if A[i][j] != 0.0] for j in range(m)]
        K = max(1, max(len(c) for c in cols))
        cols = [c + [(0, 0.0)] * (K - len(c)) for c in cols]
        self.idx = [[cols[j][k][0] for j in range(m)] for k in range(K)]
        self.coef = [[cols[j][k][1] for j in range(m)] for k in range(K)]

    def to(self, dtype, device) -> "_Sparse":
        out = object.__new__(_Sparse)
        out.idx = [torch.tensor(i, dtype=torch.long, device=device) for i in self.idx]
        out.coef = [torch.tensor(c, dtype=dtype, device=device) for c in self.coef]
        return out

    def __call__(self, x: Tensor) -> Tensor:
        out = torch.index_select(x, 1, self.idx[0]) * self.coef[0]
        for i, c in zip(self.idx[1:], self.coef[1:]):
            out = torch.addcmul(out, torch.index_select(x, 1, i), c)
        return out


class _Index(list):
    """A constant index list, made a LongTensor on the simulator's device."""

    def to(self, dtype, device) -> Tensor:
        return torch.tensor(list(self), dtype=torch.long, device=device)


@dataclass
class Env:
    """Per-substep exogenous inputs: commanded controls ``u_cmd (B, 4)`` (clipped),
    wind ``(B, 3)`` NED m/s or None, mass ratio ``m_0 / m (B, 1)``, engine on ``(B, 1)``
    as 0./1."""

    u_cmd: Tensor
    wind: Tensor | None
    mass_ratio: Tensor
    engine: Tensor


@dataclass
class Snapshot:
    """Quantities held over one substep (see :meth:`HeliPhysics.snapshot`), ``(B, 1)``
    each (``m_torque (B, 3)``)."""

    s: Tensor
    thrust_scale: Tensor | None = None
    c_theta: Tensor | None = None
    mu_z: Tensor | None = None
    lam_target: Tensor | None = None
    m_torque: Tensor | None = None
    om_dot: Tensor | None = None
    xi_dot: Tensor | None = None


class HeliPhysics:
    """Constants derived from a :class:`SimConfig` and the right-hand side ``Zdot``.
    All tensors are 2-D, ``(B, n)``."""

    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        b = self.b = cfg.base
        r = cfg.rotor
        self.m0 = cfg.mass
        self.Ixx, self.Iyy, self.Izz = cfg.inertia
        self.g = cfg.gravity
        self.om0 = cfg.nominal_rotor_speed
        self.R = r.radius
        self.rhoA = r.air_density * math.pi * r.radius**2  # rho A
        self.K = 0.5 * r.lift_slope * r.solidity  # a sigma / 2
        self.theta_range = math.radians(r.collective_range_deg)
        self.profile = r.solidity * r.profile_drag / 8.0  # sigma C_d0 / 8
        self.v_h = math.sqrt(self.m0 * self.g / (2.0 * self.rhoA))  # hover induced velocity
        # Hover (level, still, nominal mass and Omega) rotor quantities.
        ct_h = self.m0 * self.g / (self.rhoA * (self.om0 * self.R) ** 2)
        self.ct_hover = ct_h
        lam_h = float(steady_induced_inflow(*torch.tensor([ct_h, 0.0, 0.0], dtype=torch.float64)))
        self.q_hover = self.rhoA * (self.om0 * self.R) ** 2 * self.R * (ct_h * lam_h + self.profile)
        # Flapping: hover stiffness K_beta + T h; gains so that hover control power = C_1, C_2.
        f = cfg.flapping
        self.stiff_hover = f.hub_stiffness + self.m0 * self.g * r.hub_height
        self.G_lat = b["C_1"] * self.Ixx / self.stiff_hover
        self.G_lon = b["C_2"] * self.Iyy / self.stiff_hover
        # Tail rotor: k_t (N per unit u_3) so that yaw control power = C_3; offset u_3^0 so
        # that u_3 = 0 balances the hover torque reaction.
        t = cfg.torque
        self.k_t = b["C_3"] * self.Izz / t.tail_arm
        self.u3_0 = self.q_hover / (t.tail_arm * self.k_t)
        self.tail_area = math.pi * t.tail_radius**2
        self._tail_k = 1.0 / (0.7 * math.sqrt(2.0 * r.air_density * self.tail_area))  # P = k |F|^1.5
        ph = math.radians(cfg.cyclic_cross_coupling.phase_deg)
        self.cph, self.sph = math.cos(ph), math.sin(ph)
        self.kd = tuple(0.5 * r.air_density * a / self.m0 for a in cfg.quadratic_drag.drag_area)
        ge = cfg.ground_effect
        self.ge_full = ge.full_below_diameters * 2 * self.R
        self.ge_none = ge.none_above_diameters * 2 * self.R
        self.ge_zmin = ge.min_height_radii * self.R
        self.cg = cfg.cg_offset.offset
        rs = cfg.rotor_speed
        self.xi_max = rs.max_power / (self.om0 * rs.governor_ki)
        self._lift, self._rspeed, self._flap = cfg.translational_lift.enabled, rs.enabled, f.enabled
        self._torq, self._drag, self._wind = t.enabled, cfg.quadratic_drag.enabled, cfg.wind.enabled
        self._ge, self._cg, self._act = ge.enabled, cfg.cg_offset.enabled, cfg.actuator_lag.enabled
        self._inertia = cfg.inertia_error.enabled
        self._build_consts()

    # ---- pieces ---------------------------------------------------------------------
    def thrust_coefficient(self, u4: Tensor, mu: Tensor, mu_z: Tensor, lam_i: Tensor) -> Tensor:
        """``C_T = (a sigma/2)(theta_0/3 (1 + 3/2 mu^2) - (lambda_i + mu_z)/2)``, ``theta_0 = u_4 range``."""
        return self.K * (self.theta_range * u4 / 3.0 * (1.0 + 1.5 * mu * mu) - 0.5 * (lam_i + mu_z))

    def solve_inflow(self, u4: Tensor, mu: Tensor, mu_z: Tensor, iters: int = 48) -> Tensor:
        """Steady ``lambda_i`` with ``C_T`` and ``lambda_i`` consistent, by bisection:
        ``h(l) = lambda_i,ss(C_T(l)) - l`` is strictly decreasing, so the root is unique."""
        lo = torch.full_like(u4, -0.4)
        hi = torch.full_like(u4, 0.4)
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            h = steady_induced_inflow(self.thrust_coefficient(u4, mu, mu_z, mid), mu, mu_z) - mid
            lo = torch.where(h > 0, mid, lo)
            hi = torch.where(h > 0, hi, mid)
        return 0.5 * (lo + hi)

    def ground_effect(self, height: Tensor, airspeed: Tensor) -> Tensor:
        """Thrust factor ``T_IGE / T_OGE`` at rotor height ``z`` (m) above ground and
        horizontal airspeed ``V`` (m/s); 1 above ``none_above`` diameters."""
        z = height.clamp(min=self.ge_zmin)
        k = (self.R / (4.0 * z)) ** 2 / (1.0 + (airspeed / self.v_h) ** 2)
        s = ((self.ge_none - height) / (self.ge_none - self.ge_full)).clamp(0.0, 1.0)
        taper = s * s * (3.0 - 2.0 * s)  # 1 below full_below, 0 above none_above, smooth
        return 1.0 + taper * (1.0 / (1.0 - k) - 1.0)

    # ---- constant tensors (cached per dtype/device) -----------------------------------
    def _consts(self, ref: Tensor) -> dict[str, Tensor]:
        key = (ref.dtype, ref.device)
        cst = self._cache.get(key)
        if cst is None:
            cst = {k: v.to(ref.dtype, ref.device) if isinstance(v, (_Sparse, _Index))
                   else torch.tensor(v, dtype=ref.dtype, device=ref.device)
                   for k, v in self._const_lists.items()}  # fmt: skip
            self._cache[key] = cst
        return cst

    def _build_consts(self) -> None:
        c, b = self.cfg, self.b
        flap, torq, cross = c.flapping.enabled, c.torque.enabled, c.cyclic_cross_coupling.enabled
        no_lin = c.quadratic_drag.enabled and c.quadratic_drag.replace_linear
        # R(q) = I + sum_ij q_i q_j M_ij, the entries of heli_torch.geometry.quat_to_rotmat
        M = [[0.0] * 9 for _ in range(16)]
        w, x, y, z = 0, 1, 2, 3
        for col, terms in enumerate((
            ((y, y, -2), (z, z, -2)), ((x, y, 2), (w, z, -2)), ((x, z, 2), (w, y, 2)),
            ((x, y, 2), (w, z, 2)), ((x, x, -2), (z, z, -2)), ((y, z, 2), (w, x, -2)),
            ((x, z, 2), (w, y, -2)), ((y, z, 2), (w, x, 2)), ((x, x, -2), (y, y, -2)),
        )):  # fmt: skip
            for i, j, v in terms:
                M[4 * i + j][col] += float(v)
        # qdot = 1/2 q * (0, omega) = sum_ik q_i omega_k Q_ik (Hamilton product)
        Q = [[0.0] * 4 for _ in range(12)]
        for i, k, out, v in (
            (x, 0, 0, -1), (y, 1, 0, -1), (z, 2, 0, -1),
            (w, 0, 1, 1), (y, 2, 1, 1), (z, 1, 1, -1),
            (w, 1, 2, 1), (x, 2, 2, -1), (z, 0, 2, 1),
            (w, 2, 3, 1), (x, 1, 3, 1), (y, 0, 3, -1),
        ):  # fmt: skip
            Q[3 * i + k][out] += 0.5 * v
        # crude control moments (rows u_1, u_2, u_3; columns pdot, qdot, rdot), times s
        Cm = [[0.0] * 3 for _ in range(3)]
        if not flap:
            c1, c2 = b["C_1"], b["C_2"]
            if cross:  # rotate the cyclic moment vector (I_xx pdot, I_yy qdot) by psi
                Cm[0][0], Cm[0][1] = self.cph * c1, self.sph * c1 * self.Ixx / self.Iyy
                Cm[1][0], Cm[1][1] = -self.sph * c2 * self.Iyy / self.Ixx, self.cph * c2
            else:
                Cm[0][0], Cm[1][1] = c1, c2
        if not torq:
            Cm[2][2] = b["C_3"]
        self._has_cm = any(v != 0.0 for row in Cm for v in row)
        cx, cy, cz = self.cg
        # moment (-c) x F = F @ [c]_x (row vectors), F = m_0 a_rot, per inertia
        cgm = [[0.0, -cz, cy], [cz, 0.0, -cx], [-cy, cx, 0.0]]
        cgm = [[self.m0 * cgm[i][j] / c.inertia[j] for j in range(3)] for i in range(3)]
        G = [[self.G_lat, 0.0], [0.0, self.G_lon]]  # flap targets b* = u_cyc @ G (rotated by psi)
        if cross:
            G = [[self.G_lat * self.cph, self.G_lat * self.sph], [-self.G_lon * self.sph, self.G_lon * self.cph]]
        self._const_lists = {
            "I9": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "Mrot": _Sparse(M), "Mq": _Sparse(Q),
            # with momentum-theory thrust the heave damping A_z w emerges from the inflow;
            # quadratic fuselage drag may replace the linear drag
            "lin_f": [0.0 if no_lin else b["A_x"], 0.0 if no_lin else b["A_y"],
                      0.0 if no_lin or c.translational_lift.enabled else b["A_z"]],  # fmt: skip
            "lin_m": [0.0 if flap else b["B_x"], 0.0 if flap else b["B_y"], b["B_z"]],
            "D_f": [0.0, 0.0 if torq else b["D_0"], 0.0], "D_m": [b["D_1"], b["D_2"], b["D_3"]],
            "E": [b["E_x"], b["E_y"], b["E_z"]], "Cm": _Sparse(Cm), "neg_kd": [-k for k in self.kd], "cg": _Sparse(cgm),
            "G": _Sparse(G), "flap_m": _Sparse([[1.0 / self.Ixx, 0.0, 0.0], [0.0, 1.0 / self.Iyy, 0.0]]),
            "down": [0.0, 0.0, -1.0], "n_sign": [-1.0, 1.0, -1.0],
            "gyro_a": _Index([1, 0, 0]), "gyro_b": _Index([2, 2, 1]), "n_a": _Index([1, 0, 2]), "n_b": _Index([4, 3, 3]),
            "tail_f": [0.0, 1.0 / self.m0, 0.0], "qm": [0.0, 0.0, -1.0 / self.Izz],
            "tail_m": [c.torque.tail_height / self.Ixx, 0.0, -c.torque.tail_arm / self.Izz],
            "g": [0.0, 0.0, self.g], "inv_inertia_scale": [1.0 / v for v in c.inertia_error.scale],
        }  # fmt: skip
        self._cache: dict = {}

    # ---- kinematics -----------------------------------------------------------------
    def rotation(self, q: Tensor) -> Tensor:
        """``R(q)`` flattened row-major ``(B, 9)``, body -> NED, as
        :func:`heli_torch.geometry.quat_to_rotmat`."""
        qq = (q.unsqueeze(2) * q.unsqueeze(1)).flatten(1)
        cst = self._consts(q)
        return cst["Mrot"](qq) + cst["I9"]

    @staticmethod
    def to_body(R9: Tensor, v: Tensor) -> Tensor:
        """``R^T v``: NED ``v (B, 3)`` in body axes."""
        return (R9.view(-1, 3, 3) * v.unsqueeze(2)).sum(1)

    @staticmethod
    def to_ned(R9: Tensor, a: Tensor) -> Tensor:
        """``R a``: body ``a (B, 3)`` in NED."""
        return (R9.view(-1, 3, 3) * a.unsqueeze(1)).sum(2)

    # ---- the right-hand side --------------------------------------------------------
    def snapshot(self, Z: Tensor, env: Env, R9: Tensor | None = None) -> Snapshot:
        """The rotor's aerodynamic coefficients at ``Z``, held over one physics substep.

        Deviation (for speed; the right-hand side is Python-overhead bound): the
        advance and climb ratios ``mu, mu_z``, the ground-effect factor, ``s``, the
        rotor-speed and governor rates, the main-rotor torque and the steady-inflow
        target are evaluated at the start of each substep and held over its RK4
        stages; every other term (crude terms, thrust as a function of ``lambda_i`` and
        ``u_4``, flapping, tail, servos, drag, kinematics) is re-evaluated at every
        stage. At the evaluation point itself (``true_accel``, trim) this is exact.
        """
        c = self.cfg
        pos, vel, q, w, om_raw, gov, lam, bfl, act = Z.split(_SPLIT, 1)
        s = (om_raw * (1.0 / self.om0)) ** 2
        snap = Snapshot(s=s)
        lift, need_q = self._lift, self._rspeed or self._torq
        if not (lift or need_q or self._ge):
            return snap
        if R9 is None:
            R9 = self.rotation(q)
        vb = self.to_body(R9, vel if env.wind is None or not self._wind else vel - env.wind)
        ub, vv, wb = vb.split(1, 1)
        vh2 = ub * ub + vv * vv
        ge = None
        if self._ge:
            height = c.rotor.hub_height - pos[:, 2:3]
            if bool((height < self.ge_none).any()):  # none above none_above diameters: skip
                ge = self.ground_effect(height, torch.sqrt(vh2))
        snap.thrust_scale = ge
        if not (lift or need_q):
            return snap
        u = act if self._act else env.u_cmd
        u3, u4 = u[:, 2:3], u[:, 3:4]
        om = om_raw.clamp(min=0.1 * self.om0)
        tip = om * self.R
        mu = torch.sqrt(vh2 + 1e-12) / tip
        mu_z = -wb / tip
        if lift:
            # C_T = c_theta u_4 - (a sigma / 4)(lambda_i + mu_z);  a_t = C_T * thrust_scale
            snap.c_theta = (1.0 + 1.5 * mu * mu) * (self.K * self.theta_range / 3.0)
            snap.mu_z = mu_z
            ts = tip * tip * (self.rhoA / self.m0)
            snap.thrust_scale = ts if ge is None else ts * ge
            lam_i = lam
            ct = snap.c_theta * u4 - (0.5 * self.K) * (lam_i + mu_z)
            snap.lam_target = steady_induced_inflow(ct, mu, mu_z)
        else:
            ct = (u4 * self.b["C_4"] + self.b["D_4"]) * (-s) * (self.m0 / self.rhoA) / (tip * tip)
            lam_i = steady_induced_inflow(ct, mu, mu_z)
        if need_q:
            q_main = (ct * (lam_i + mu_z) + (1.0 + 4.6 * mu * mu) * self.profile) * tip * tip * (self.rhoA * self.R)
            if self._torq:
                snap.m_torque = q_main * self._consts(Z)["qm"]
        if self._rspeed:
            rs = c.rotor_speed
            err = self.om0 - om_raw
            q_pi = err * rs.governor_kp + gov * rs.governor_ki
            q_max = rs.max_power / om
            q_eng = torch.minimum(q_pi.clamp(min=0.0), q_max) * env.engine
            q_load = q_main
            if self._torq:  # ideal induced power of the tail rotor (figure of merit 0.7), on the main shaft
                f_t = (u3 + self.u3_0) * s * self.k_t
                q_load = q_main + f_t.abs() ** 1.5 * self._tail_k / om
            if rs.cyclic_torque != 0.0:  # profile drag of the cyclic pitch change, ~ (theta_1c^2 + theta_1s^2)
                q_load = q_load + rs.cyclic_torque * (u[:, 0:1] ** 2 + u[:, 1:2] ** 2)
            if rs.collective_torque != 0.0:  # profile drag rising with the collective pitch, ~ theta_0^2
                q_load = q_load + rs.collective_torque * u4 * u4
            snap.om_dot = (q_eng - q_load) * (1.0 / rs.rotor_inertia)
            # conditional integration (anti-windup): hold xi while the output saturates
            sat = ((q_pi >= q_max) & (err > 0)) | ((q_pi <= 0) & (err < 0))
            snap.xi_dot = torch.where(sat, 0.0, err) * env.engine
        return snap

    def _rates(self, parts, R9: Tensor, env: Env, snap: Snapshot):
        """Specific force ``F (B, 3)``, angular accel ``M (B, 3)`` and the list of
        internal rates (Omega, xi, lambda_i (B, 1) each, flap (B, 2), servos (B, 4))."""
        c, cst = self.cfg, self._consts(R9)
        pos, vel, q, w, om, gov, lam, bfl, act = parts
        u = act if self._act else env.u_cmd
        vb = self.to_body(R9, vel if env.wind is None or not self._wind else vel - env.wind)
        s = snap.s
        F = torch.addcmul(cst["D_f"], vb, cst["lin_f"])
        if self._drag:
            F = torch.addcmul(F, vb * vb.abs(), cst["neg_kd"])
        # E_x q r, E_y p r, E_z p q
        gyro = torch.index_select(w, 1, cst["gyro_a"]) * torch.index_select(w, 1, cst["gyro_b"])
        M = torch.addcmul(torch.addcmul(cst["D_m"], w, cst["lin_m"]), gyro, cst["E"])
        if self._has_cm:
            M = M + cst["Cm"](u[:, :3] * s)
        u4 = u[:, 3:4]
        if self._lift:
            a_t = torch.sub(snap.c_theta * u4, lam + snap.mu_z, alpha=0.5 * self.K) * snap.thrust_scale
        else:
            a_t = (u4 * self.b["C_4"] + self.b["D_4"]) * (-s)
            if snap.thrust_scale is not None:
                a_t = a_t * snap.thrust_scale
        if self._flap:
            # thrust direction n = (-sin b_q, sin b_p cos b_q, -cos b_p cos b_q) in body axes
            trig = torch.cat((torch.sin(bfl), torch.cos(bfl), torch.ones_like(s)), 1)  # sbp sbq cbp cbq 1
            n = torch.index_select(trig, 1, cst["n_a"]) * torch.index_select(trig, 1, cst["n_b"])
            F_rot = (a_t * n) * cst["n_sign"]  # rotor force / m_0, body axes
            stiff = torch.add(s * c.flapping.hub_stiffness, a_t, alpha=self.m0 * c.rotor.hub_height)
            M = M + cst["flap_m"](stiff * bfl)
        else:
            F_rot = a_t * cst["down"]
        F = F + F_rot
        if self._cg:
            M = M + cst["cg"](F_rot)
        if self._torq:
            f_t = (u[:, 2:3] + self.u3_0) * s * (-self.k_t)  # tail thrust, N along body y
            F = torch.addcmul(F, f_t, cst["tail_f"])
            M = torch.addcmul(M, f_t, cst["tail_m"]) + snap.m_torque
        F = F * env.mass_ratio
        if self._inertia:  # true inertia = scale x nominal: every moment accelerates 1/scale as much
            M = M * cst["inv_inertia_scale"]

        zero = torch.zeros_like(s)
        inner = [
            snap.om_dot if self._rspeed else zero,
            snap.xi_dot if self._rspeed else zero,
            (snap.lam_target - lam) * (1.0 / c.translational_lift.inflow_time_constant) if self._lift else zero,
            ((cst["G"](u[:, :2]) - bfl) * (1.0 / c.flapping.time_constant) - w[:, :2])
            if self._flap else zero.expand(-1, 2),
            (env.u_cmd - u) * (1.0 / c.actuator_lag.time_constant) if self._act else zero.expand(-1, 4),
        ]  # fmt: skip
        return F, M, inner

    def accel_and_rates(self, Z: Tensor, env: Env, snap: Snapshot | None = None) -> tuple[Tensor, Tensor]:
        """Body accelerations ``a (B, 6)`` (specific force without gravity, angular
        accel; the DynamicsModel.accel definition) and internal-state rates ``(B, 9)``
        ``(Omegadot, xidot, lambda_i dot, bdot (2), u_a dot (4))``. ``snap`` defaults
        to :meth:`snapshot` at ``Z`` (exact)."""
        parts = Z.split(_SPLIT, 1)
        R9 = self.rotation(parts[2])
        if snap is None:
            snap = self.snapshot(Z, env, R9)
        F, M, inner = self._rates(parts, R9, env, snap)
        return torch.cat((F, M), 1), torch.cat(inner, 1)

    def derivative(self, Z: Tensor, env: Env, snap: Snapshot | None = None) -> Tensor:
        """``Zdot (B, 22)``: rigid-body kinematics (as heli_torch.dynamics.base, with this
        config's gravity), then the internal rates::

            pdot_ned = v_ned,  vdot_ned = R(q) a_uvw + g e_down,  qdot = 1/2 q * (0, w),  wdot = a_pqr
        """
        parts = Z.split(_SPLIT, 1)
        q, w = parts[2], parts[3]
        R9 = self.rotation(q)
        if snap is None:
            snap = self.snapshot(Z, env, R9)
        F, M, inner = self._rates(parts, R9, env, snap)
        cst = self._consts(Z)
        vdot = self.to_ned(R9, F) + cst["g"]
        qdot = cst["Mq"]((q.unsqueeze(2) * w.unsqueeze(1)).flatten(1))
        return torch.cat((parts[1], vdot, qdot, M, *inner), 1)

    # ---- steady internal states (reset, trim) ----------------------------------------
    def steady_internal(self, x: Tensor, u: Tensor, omega: Tensor, wind: Tensor | None) -> Tensor:
        """Full state ``Z (B, 22)`` with internal states in equilibrium with the rigid
        state ``x (B, 13)``, servo positions ``u (B, 4)`` and rotor speed ``omega (B,)``:
        inflow solved, flap tilt at its steady value, governor integral holding the
        torque balance (engine on)."""
        c = self.cfg
        zero = torch.zeros_like(omega)[:, None]
        lam = zero
        if self._lift:
            vb = self.to_body(self.rotation(x[:, 6:10]), x[:, 3:6] if wind is None or not self._wind else x[:, 3:6] - wind)
            tip = omega.clamp(min=0.1 * self.om0)[:, None] * self.R
            mu = torch.sqrt(vb[:, 0:1] ** 2 + vb[:, 1:2] ** 2 + 1e-12) / tip
            lam = self.solve_inflow(u[:, 3:4], mu, -vb[:, 2:3] / tip)
        flap = zero.expand(-1, 2)
        if self._flap:
            t = self._consts(x)["G"](u[:, :2])
            flap = t - c.flapping.time_constant * x[:, 10:12]
        Z = torch.cat((x, omega[:, None], zero, lam, flap, u), 1)
        if self._rspeed:
            # governor integral so that K_i xi = the load torque (engine on, Omega = Omega_0)
            env = Env(u, wind, torch.ones_like(zero), zero)
            snap = self.snapshot(Z, env)
            load = -snap.om_dot[:, 0] * c.rotor_speed.rotor_inertia  # Q_main + Q_tail
            Z[:, GOV] = (load / c.rotor_speed.governor_ki).clamp(0.0, self.xi_max)
        return Z
