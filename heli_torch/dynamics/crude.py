"""The crude helicopter model of Abbeel, Ganapathi & Ng (2006), survey eq. (1).

Body-frame accelerations, *linear in the parameters* theta (so identification is
least squares). With body velocity ``(u, v, w) = R(q)^T v_ned``, rates ``(p, q, r)``
and controls ``u_1..u_4`` (lateral cyclic, longitudinal cyclic, tail rotor,
collective)::

    a_u = A_x u
    a_v = A_y v + D_0                       (D_0: tail-rotor side thrust)
    a_w = A_z w + C_4 u_4 s + D_4 s
    pdot = B_x p + C_1 u_1 s + D_1 + E_x q r
    qdot = B_y q + C_2 u_2 s + D_2 + E_y p r
    rdot = B_z r + C_3 u_3 s + D_3 + E_z p q

``E_x = (I_yy - I_zz)/I_xx``, ``E_y = (I_zz - I_xx)/I_yy``, ``E_z = (I_xx - I_yy)/I_zz``
are the inertia-coupling terms, kept as free coefficients so they stay linear.
The survey's transport terms ``vr - wq`` etc. and gravity ``g_x, g_y, g_z`` are not
parameters: they come from the rigid-body kinematics in :mod:`.base`.

Rotor-speed extension (survey eq. 12, for autorotation), state value 13 is Omega::

    Omegadot = D_5 + C_5 Omega + E_5 u_4 + F_5 sqrt(u^2 + v^2) + G_5 (u_1^2 + u_2^2)
               + H_5 w

and ``s = (Omega / Omega_0)^2`` scales thrust and control authority (``s = 1`` without
the extension). Deviation from the survey: the ``H_5 w`` term (inflow through the
disc, which is what drives the rotor in an autorotative descent) is added; eq. 12
alone cannot spin the rotor up in a descent. ``H_5 = 0`` recovers eq. 12.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch
from torch import Tensor, nn

from ..geometry import quat_rotate_inv
from ..state import OMEGA, QUAT, RATE, VEL, ROTOR_STATE_DIM, STATE_DIM
from .base import DynamicsModel

__all__ = [
    "PARAM_NAMES",
    "ROTOR_PARAM_NAMES",
    "DEFAULT_PARAMS",
    "DEFAULT_ROTOR_PARAMS",
    "AXIS_TERMS",
    "NOMINAL_ROTOR_SPEED",
    "CrudeModel",
    "TimeVaryingCrudeModel",
    "crude_features",
    "axis_param_index",
    "crude_accel",
    "params_to_tensor",
    "params_to_dict",
]

PARAM_NAMES: tuple[str, ...] = (
    "A_x", "A_y", "A_z",
    "B_x", "B_y", "B_z",
    "C_1", "C_2", "C_3", "C_4",
    "D_0", "D_1", "D_2", "D_3", "D_4",
    "E_x", "E_y", "E_z",
)  # fmt: skip
ROTOR_PARAM_NAMES: tuple[str, ...] = ("D_5", "C_5", "E_5", "F_5", "G_5", "H_5")

# Which parameters enter which acceleration (the regression is block-diagonal).
AXIS_TERMS: tuple[tuple[str, ...], ...] = (
    ("A_x",),
    ("A_y", "D_0"),
    ("A_z", "C_4", "D_4"),
    ("B_x", "C_1", "D_1", "E_x"),
    ("B_y", "C_2", "D_2", "E_y"),
    ("B_z", "C_3", "D_3", "E_z"),
)
ROTOR_AXIS_TERMS: tuple[str, ...] = ROTOR_PARAM_NAMES

NOMINAL_ROTOR_SPEED = 1600.0 * 2 * math.pi / 60.0  # rad/s, XCell Tempest headspeed

# XCell-Tempest-class defaults (the RL-Glue helicopter domain, Abbeel et al. 2006);
# inertia coupling from I = diag(0.18, 0.34, 0.28) kg m^2 of a 5 kg machine.
_I = (0.18, 0.34, 0.28)
DEFAULT_PARAMS: dict[str, float] = {
    "A_x": -0.18, "A_y": -0.43, "A_z": -0.49,
    "B_x": -12.78, "B_y": -10.12, "B_z": -8.16,
    "C_1": 33.04, "C_2": -33.32, "C_3": 70.54, "C_4": -42.15,
    "D_0": -0.54, "D_1": 0.0, "D_2": 0.0, "D_3": 0.0, "D_4": 0.0,
    "E_x": (_I[1] - _I[2]) / _I[0],
    "E_y": (_I[2] - _I[0]) / _I[1],
    "E_z": (_I[0] - _I[1]) / _I[2],
}  # fmt: skip
# Powered flight under a governor: Omega relaxes to Omega_0 with a 2 s time constant
# and droops by about 6 % at full collective.
DEFAULT_ROTOR_PARAMS: dict[str, float] = {
    "D_5": 0.5 * NOMINAL_ROTOR_SPEED,
    "C_5": -0.5,
    "E_5": -5.0,
    "F_5": 0.0,
    "G_5": -2.0,
    "H_5": 0.0,
}


def params_to_tensor(
    params: Mapping[str, float] | None,
    names: Sequence[str],
    defaults: Mapping[str, float],
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Parameter dict -> tensor ordered as ``names``; missing names take ``defaults``;
    unknown names raise."""
    params = dict(params or {})
    unknown = set(params) - set(names)
    if unknown:
        raise ValueError(
            f"unknown crude-model parameter(s) {sorted(unknown)}; expected names among {list(names)}"
        )
    return torch.tensor([float(params.get(k, defaults[k])) for k in names], dtype=dtype)


def params_to_dict(theta: Tensor, names: Sequence[str]) -> dict[str, float]:
    return {k: float(v) for k, v in zip(names, theta.detach().cpu().tolist())}


def _rotor_scale(x: Tensor, rotor: bool, omega0: float) -> Tensor:
    if not rotor:
        return torch.ones_like(x[..., 0])
    return (x[..., OMEGA] / omega0) ** 2


def crude_features(x: Tensor, u: Tensor, rotor: bool = False, omega0: float = NOMINAL_ROTOR_SPEED) -> list[Tensor]:
    """Regressors of each acceleration axis, ``[Phi_axis (..., k_axis)]`` in the order
    of :data:`AXIS_TERMS` (plus the rotor axis when ``rotor``), so that
    ``a_axis = Phi_axis @ theta_axis``."""
    vb = quat_rotate_inv(x[..., QUAT], x[..., VEL])
    ub, vbv, wb = vb.unbind(-1)
    p, q, r = x[..., RATE].unbind(-1)
    u1, u2, u3, u4 = u.unbind(-1)
    s = _rotor_scale(x, rotor, omega0)
    one = torch.ones_like(ub)
    feats = [
        ub[..., None],
        torch.stack((vbv, one), -1),
        torch.stack((wb, u4 * s, s), -1),
        torch.stack((p, u1 * s, one, q * r), -1),
        torch.stack((q, u2 * s, one, p * r), -1),
        torch.stack((r, u3 * s, one, p * q), -1),
    ]
    if rotor:
        om = x[..., OMEGA]
        feats.append(
            torch.stack((one, om, u4, torch.sqrt(ub * ub + vbv * vbv + 1e-12), u1 * u1 + u2 * u2, wb), -1)
        )
    return feats


def axis_param_index(rotor: bool) -> list[list[int]]:
    """Positions in theta (ordered as :meth:`CrudeModel.param_names_for`) of each
    axis's parameters, in the order of :data:`AXIS_TERMS` (and the rotor axis)."""
    names = PARAM_NAMES + (ROTOR_PARAM_NAMES if rotor else ())
    axes = list(AXIS_TERMS) + ([ROTOR_AXIS_TERMS] if rotor else [])
    return [[names.index(k) for k in terms] for terms in axes]


def _split_theta(theta: Tensor, rotor: bool) -> list[Tensor]:
    return [theta[..., idx] for idx in axis_param_index(rotor)]


# Dense form of the same equations, for speed (one matmul instead of ~50 small ops):
# a = phi(x, u) @ M(theta), phi = (u_b, v_b, w_b, p, q, r, u1 s, u2 s, u3 s, u4 s, s, 1, qr, pr, pq).
_DENSE_FEATURES = ("ub", "vb", "wb", "p", "q", "r", "u1s", "u2s", "u3s", "u4s", "s", "one", "qr", "pr", "pq")
_DENSE_ENTRIES = (  # (parameter, feature, axis)
    ("A_x", "ub", 0), ("A_y", "vb", 1), ("D_0", "one", 1), ("A_z", "wb", 2), ("C_4", "u4s", 2), ("D_4", "s", 2),
    ("B_x", "p", 3), ("C_1", "u1s", 3), ("D_1", "one", 3), ("E_x", "qr", 3),
    ("B_y", "q", 4), ("C_2", "u2s", 4), ("D_2", "one", 4), ("E_y", "pr", 4),
    ("B_z", "r", 5), ("C_3", "u3s", 5), ("D_3", "one", 5), ("E_z", "pq", 5),
)  # fmt: skip
_SELECT_CACHE: dict = {}


def _selection(dtype, device) -> Tensor:
    key = (dtype, device)
    if key not in _SELECT_CACHE:
        S = torch.zeros(len(PARAM_NAMES), len(_DENSE_FEATURES) * 6, dtype=dtype, device=device)
        for name, feat, axis in _DENSE_ENTRIES:
            S[PARAM_NAMES.index(name), _DENSE_FEATURES.index(feat) * 6 + axis] = 1.0
        _SELECT_CACHE[key] = S
    return _SELECT_CACHE[key]


def crude_accel(
    x: Tensor, u: Tensor, theta: Tensor, rotor: bool = False, omega0: float = NOMINAL_ROTOR_SPEED
) -> Tensor:
    """Accelerations ``(..., 6 or 7)`` of the crude model with parameters ``theta``
    (``(..., 18)`` or ``(..., 24)`` with the rotor terms, broadcast over the batch).

    Computed as ``phi(x, u) @ M(theta)`` with the 15 distinct regressors of
    :func:`crude_features` and ``M`` the (15, 6) matrix that places every parameter;
    the tests check it against the per-axis features."""
    vb = quat_rotate_inv(x[..., QUAT], x[..., VEL])
    w = x[..., RATE]
    s = _rotor_scale(x, rotor, omega0)[..., None]
    one = torch.ones_like(s)
    p_, q_, r_ = w.unbind(-1)
    prods = torch.stack((q_ * r_, p_ * r_, p_ * q_), -1)  # qr, pr, pq (no advanced indexing: it costs a tensor per call)
    phi = torch.cat((vb, w, u * s, s, one, prods), -1)
    M = (theta[..., : len(PARAM_NAMES)] @ _selection(theta.dtype, theta.device)).unflatten(-1, (len(_DENSE_FEATURES), 6))
    a = (phi[..., None, :] @ M)[..., 0, :]
    if rotor:
        th_r = theta[..., len(PARAM_NAMES) :]
        ub, vbv, wb = vb.unbind(-1)
        om = x[..., OMEGA]
        fr = torch.stack((torch.ones_like(om), om, u[..., 3], torch.sqrt(ub * ub + vbv * vbv + 1e-12), u[..., 0] ** 2 + u[..., 1] ** 2, wb), -1)
        a = torch.cat((a, (fr * th_r).sum(-1, keepdim=True)), -1)
    return a


class CrudeModel(DynamicsModel):
    """The crude model with one parameter vector for all time.

    Args:
        params: parameter dict by name (missing names take the XCell defaults).
        rotor: include rotor speed (14-D state) and eq. (12).
        omega0: nominal rotor speed (rad/s) for the thrust scale ``s``.
        learnable: register ``theta`` as an ``nn.Parameter`` (else a buffer).
    """

    def __init__(
        self,
        params: Mapping[str, float] | None = None,
        rotor: bool = False,
        omega0: float = NOMINAL_ROTOR_SPEED,
        learnable: bool = False,
        dtype: torch.dtype = torch.float64,
    ):
        super().__init__()
        self.rotor = bool(rotor)
        self.omega0 = float(omega0)
        self.state_dim = ROTOR_STATE_DIM if rotor else STATE_DIM
        names = self.param_names_for(rotor)
        defaults = {**DEFAULT_PARAMS, **DEFAULT_ROTOR_PARAMS}
        theta = params_to_tensor(params, names, defaults, dtype)
        if learnable:
            self.theta = nn.Parameter(theta)
        else:
            self.register_buffer("theta", theta)

    @staticmethod
    def param_names_for(rotor: bool) -> tuple[str, ...]:
        return PARAM_NAMES + (ROTOR_PARAM_NAMES if rotor else ())

    @property
    def param_names(self) -> tuple[str, ...]:
        return self.param_names_for(self.rotor)

    @property
    def params(self) -> dict[str, float]:
        return params_to_dict(self.theta, self.param_names)

    def accel(self, x: Tensor, u: Tensor, t: Tensor | int | None = None) -> Tensor:
        return crude_accel(x, u, self.theta.to(x.dtype), self.rotor, self.omega0)

    def hover_collective(self) -> float:
        """Collective that balances gravity level and still: ``C_4 u_4 + D_4 = -g``."""
        from ..state import GRAVITY

        p = self.params
        return (-GRAVITY - p["D_4"]) / p["C_4"]

    def extra_repr(self) -> str:
        return f"rotor={self.rotor}, params={len(self.param_names)}"


class TimeVaryingCrudeModel(DynamicsModel):
    """A crude-form model with its own parameters at every time index t (the local
    models of paper section 4): ``theta (T, P)``; ``accel(x, u, t)`` uses ``theta[t]``
    (t clamped to ``[0, T-1]``, so a receding horizon can run past the end)."""

    def __init__(self, theta: Tensor, rotor: bool = False, omega0: float = NOMINAL_ROTOR_SPEED):
        super().__init__()
        names = CrudeModel.param_names_for(rotor)
        if theta.ndim != 2 or theta.shape[-1] != len(names):
            raise ValueError(f"theta must have shape (T, {len(names)}), got {tuple(theta.shape)}")
        self.rotor = bool(rotor)
        self.omega0 = float(omega0)
        self.state_dim = ROTOR_STATE_DIM if rotor else STATE_DIM
        self.register_buffer("theta", theta)

    @property
    def param_names(self) -> tuple[str, ...]:
        return CrudeModel.param_names_for(self.rotor)

    @property
    def horizon(self) -> int:
        return self.theta.shape[0]

    def accel(self, x: Tensor, u: Tensor, t: Tensor | int | None = None) -> Tensor:
        if t is None:
            raise ValueError("TimeVaryingCrudeModel.accel needs the time index t")
        t = torch.as_tensor(t, device=self.theta.device).clamp(0, self.horizon - 1)
        # index_select, not theta[t]: a 0-d tensor index is read with .item(), which
        # breaks vmap (linearize with a time index)
        th = self.theta.index_select(0, t.reshape(-1)).reshape(*t.shape, self.theta.shape[-1])
        return crude_accel(x, u, th.to(x.dtype), self.rotor, self.omega0)
