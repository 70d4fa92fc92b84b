"""The one state convention of heli_torch, and its tangent (error-state) space.

State ``x``, 13 values, batched as ``(..., 13)``:

====== ======== ==============================================================
slice  name     meaning
====== ======== ==============================================================
0:3    pos      position NED (m): north, east, down (height above ground = -down)
3:6    vel      velocity NED (m/s)
6:10   quat     attitude quaternion body -> NED, scalar first (w, x, y, z)
10:13  rate     body angular rates p, q, r (rad/s)
====== ======== ==============================================================

Models with rotor speed (the autorotation extension) append ``Omega`` (rad/s) as
value 13, giving 14 values; their tangent has 13.

Body axes: x forward (nose), y right, z down. Controls ``u``, 4 values in [-1, 1]:
lateral cyclic, longitudinal cyclic, tail rotor, collective. ``action[t]`` is held
(zero-order hold) from frame t to frame t+1.

Tangent ``dx``, 12 values: ``(dp, dv, dphi, dw)`` with ``dphi`` a body-frame rotation
vector, right perturbation. ``boxplus(x, dx)`` moves ``x`` by ``dx``;
``boxminus(x1, x0)`` is the ``dx`` with ``boxplus(x0, dx) = x1``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .geometry import quat_exp, quat_log, quat_mul, quat_conj, quat_normalize, so3_left_jacobian_inv

GRAVITY = 9.80665  # m/s^2, standard gravity, +down in NED

STATE_DIM = 13
TANGENT_DIM = 12
CONTROL_DIM = 4
ROTOR_STATE_DIM = 14

POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
RATE = slice(10, 13)
OMEGA = 13  # rotor speed index in 14-D states

# tangent slices
T_POS = slice(0, 3)
T_VEL = slice(3, 6)
T_ROT = slice(6, 9)
T_RATE = slice(9, 12)

STATE_NAMES = (
    "pos_n", "pos_e", "pos_d",
    "vel_n", "vel_e", "vel_d",
    "quat_w", "quat_x", "quat_y", "quat_z",
    "rate_p", "rate_q", "rate_r",
)  # fmt: skip
TANGENT_NAMES = (
    "pos_n", "pos_e", "pos_d",
    "vel_n", "vel_e", "vel_d",
    "rot_x", "rot_y", "rot_z",
    "rate_p", "rate_q", "rate_r",
)  # fmt: skip
CONTROL_NAMES = ("cyclic_lat", "cyclic_lon", "tail_rotor", "collective")
# Body-frame accelerations predicted by the crude model (the bias beta lives here).
ACCEL_NAMES = ("acc_u", "acc_v", "acc_w", "acc_p", "acc_q", "acc_r")

__all__ = [
    "GRAVITY", "STATE_DIM", "TANGENT_DIM", "CONTROL_DIM", "ROTOR_STATE_DIM",
    "POS", "VEL", "QUAT", "RATE", "OMEGA", "T_POS", "T_VEL", "T_ROT", "T_RATE",
    "STATE_NAMES", "TANGENT_NAMES", "CONTROL_NAMES", "ACCEL_NAMES",
    "boxplus", "boxminus", "retraction_jacobian", "step_residual_rows", "make_state", "hover_state", "split_state", "tangent_dim",
]  # fmt: skip


def tangent_dim(state_dim: int) -> int:
    """Tangent size for a state of ``state_dim`` values (one less: quaternion -> 3)."""
    return state_dim - 1


def split_state(x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(pos, vel, quat, rate)`` views of ``x (..., >=13)``."""
    return x[..., POS], x[..., VEL], x[..., QUAT], x[..., RATE]


def make_state(pos: Tensor, vel: Tensor, quat: Tensor, rate: Tensor, *extra: Tensor) -> Tensor:
    """Concatenate the parts (each ``(..., k)``) into a state."""
    return torch.cat((pos, vel, quat, rate, *extra), dim=-1)


def hover_state(
    batch_shape: tuple[int, ...] = (),
    altitude: float = 10.0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """Level, motionless state at ``altitude`` m above the origin (pos_d = -altitude)."""
    x = torch.zeros(*batch_shape, STATE_DIM, dtype=dtype, device=device)
    x[..., 2] = -altitude
    x[..., 6] = 1.0
    return x


def boxplus(x: Tensor, dx: Tensor) -> Tensor:
    """``x [+] dx``: add a tangent vector ``dx (..., n-1)`` to a state ``x (..., n)``.

    Vector parts add; attitude moves by ``q * exp(dphi)`` (body-frame rotation vector).
    """
    q = quat_mul(x[..., QUAT], quat_exp(dx[..., T_ROT]))
    return torch.cat((x[..., :6] + dx[..., :6], q, x[..., 10:] + dx[..., 9:]), dim=-1)


def boxminus(x1: Tensor, x0: Tensor) -> Tensor:
    """``x1 [-] x0``: the tangent vector ``dx`` with ``x0 [+] dx = x1``.

    The rotation part is ``log(q0^-1 * q1)``, in ``[-pi, pi]`` (sign of q ignored).
    """
    dphi = quat_log(quat_mul(quat_conj(x0[..., QUAT]), x1[..., QUAT]))
    return torch.cat((x1[..., :6] - x0[..., :6], dphi, x1[..., 10:] - x0[..., 10:]), dim=-1)


def retraction_jacobian(a: Tensor, b: Tensor) -> Tensor:
    """``d[(a [+] d) [-] b] / dd`` at d = 0 on the attitude block ``(..., 3, 3)``:
    with ``phi = log(q_b^-1 q_a)``, ``log(exp(phi) exp(d)) = phi + J_r^{-1}(phi) d +
    O(d^2)`` and ``J_r^{-1}(phi) = J_l^{-1}(-phi)``. Every other entry of the
    Jacobian is the identity (vector parts add), so this block is all of it."""
    phi = quat_log(quat_mul(quat_conj(b[..., QUAT]), a[..., QUAT]))
    return so3_left_jacobian_inv(-phi)


def step_residual_rows(J: Tensor, phi: Tensor) -> Tensor:
    """Rows ``(..., 12, m)`` of ``d[x_b [-] (f [+] e)]`` when the step moves by ``e = J d``
    (``J (..., 12, m)``, e.g. central differences of ``f(x [+] dx, u + du) [-] f(x, u)``):
    ``-J`` off the attitude, ``-J_l^{-1}(phi) J`` on it, with ``phi`` the attitude of
    ``x_b [-] f`` (``log(exp(-e) exp(phi)) = phi - J_l^{-1}(phi) e + O(e^2)``). Non-finite
    where ``|phi| = pi`` exactly (callers fall back to forward mode there)."""
    M = -so3_left_jacobian_inv(phi)
    return torch.cat((-J[..., : T_ROT.start, :], M @ J[..., T_ROT, :], -J[..., T_ROT.stop :, :]), -2)


def normalize_state(x: Tensor) -> Tensor:
    """Renormalise the quaternion part of ``x``."""
    return torch.cat((x[..., :6], quat_normalize(x[..., QUAT]), x[..., 10:]), dim=-1)
