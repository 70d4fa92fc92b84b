"""Unit quaternions, scalar first, batched over any leading dims.

Convention: ``q = (w, x, y, z)`` rotates body-frame vectors into the NED frame,
``v_ned = R(q) v_body``. Composition is Hamilton: ``R(q1 * q2) = R(q1) R(q2)``.

The tangent space of SO(3) is parameterised by rotation vectors ``phi`` (rad) in the
*body* frame (right perturbation): ``q_perturbed = q * exp(phi)``. ``exp`` and ``log``
are the exponential and logarithm maps, smooth through zero (Taylor branches), so
everything here is differentiable and safe under ``torch.func`` transforms.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "so3_left_jacobian_inv",
    "quat_mul",
    "quat_conj",
    "quat_rotate",
    "quat_rotate_inv",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "quat_exp",
    "quat_log",
    "quat_normalize",
    "quat_from_euler",
    "quat_to_euler",
    "quat_canonical",
    "quat_angle_between",
    "skew",
]

_SMALL = 1e-6


def quat_mul(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product ``q1 * q2``; shapes ``(..., 4)`` broadcast."""
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack(
        (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ),
        dim=-1,
    )


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate (the inverse for unit quaternions)."""
    return torch.cat((q[..., :1], -q[..., 1:]), -1)


def quat_normalize(q: Tensor) -> Tensor:
    return q / q.norm(dim=-1, keepdim=True)


def quat_canonical(q: Tensor) -> Tensor:
    """The representative with ``w >= 0`` (q and -q are the same rotation)."""
    sign = torch.where(q[..., :1] < 0, -1.0, 1.0).to(q)
    return q * sign


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """``R(q) v``: body vector ``v (..., 3)`` expressed in NED.

    Uses ``v' = v + 2 w (u x v) + 2 u x (u x v)`` with ``u = (x, y, z)``.
    """
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.linalg.cross(u, v)  # one op each: the controller's torch rollouts call this 4x per RK4 stage
    return v + w * t + torch.linalg.cross(u, t)


def quat_rotate_inv(q: Tensor, v: Tensor) -> Tensor:
    """``R(q)^T v``: NED vector ``v`` expressed in the body frame."""
    return quat_rotate(quat_conj(q), v)


def skew(v: Tensor) -> Tensor:
    """``[v]_x`` with ``[v]_x b = v x b``; ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        (torch.stack((o, -z, y), -1), torch.stack((z, o, -x), -1), torch.stack((-y, x, o), -1)),
        dim=-2,
    )


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrix ``(..., 3, 3)`` of a unit quaternion (body -> NED)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            torch.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            torch.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            torch.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        dim=-2,
    )


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Shepperd's method, ``(..., 3, 3) -> (..., 4)`` with ``w >= 0``."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = torch.stack(
        (
            torch.stack((1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1),
            torch.stack((R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]), -1),
            torch.stack((R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]), -1),
            torch.stack((R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22), -1),
        ),
        dim=-2,
    )  # (..., 4, 4); row i is 4 * q_i * q, the best-conditioned row has the largest q_i
    diag = torch.stack((1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), -1)
    idx = diag.argmax(-1, keepdim=True)
    q = torch.take_along_dim(cands, idx[..., None].expand(*idx.shape[:-1], 1, 4), dim=-2).squeeze(-2)
    return quat_canonical(quat_normalize(q))


def quat_exp(phi: Tensor) -> Tensor:
    """Exponential map: rotation vector ``phi (..., 3)`` (rad) to a unit quaternion.

    ``exp(phi) = (cos(|phi|/2), sin(|phi|/2) phi/|phi|)``, with the Taylor series
    ``(1 - th^2/8, (1/2 - th^2/48) phi)`` near zero so that the map is smooth.
    """
    th2 = (phi * phi).sum(-1, keepdim=True)
    small = th2 < _SMALL**2 * 100
    th2_safe = torch.where(small, torch.ones_like(th2), th2)
    th = torch.sqrt(th2_safe)
    half = 0.5 * th
    w = torch.where(small, 1 - th2 / 8, torch.cos(half))
    k = torch.where(small, 0.5 - th2 / 48, torch.sin(half) / th)
    return torch.cat((w, k * phi), dim=-1)


def quat_log(q: Tensor) -> Tensor:
    """Logarithm map, unit quaternion to rotation vector with ``|phi| <= pi``.

    The sign of ``q`` is chosen with ``w >= 0`` first, so ``log(q) = log(-q)``.
    ``phi = 2 atan2(|u|, w) u / |u|``, with ``phi ~ 2 u / w`` near the identity.
    """
    q = quat_canonical(q)
    w = q[..., :1]
    u = q[..., 1:]
    n2 = (u * u).sum(-1, keepdim=True)
    small = n2 < _SMALL**2 * 100
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    k = torch.where(small, 2.0 / w * (1 - n2 / (3 * w * w)), 2.0 * torch.atan2(n, w) / n)
    return k * u


def quat_from_euler(roll: Tensor, pitch: Tensor, yaw: Tensor) -> Tensor:
    """ZYX (yaw, pitch, roll) Euler angles in rad to a quaternion (body -> NED)."""
    cr, sr = torch.cos(roll / 2), torch.sin(roll / 2)
    cp, sp = torch.cos(pitch / 2), torch.sin(pitch / 2)
    cy, sy = torch.cos(yaw / 2), torch.sin(yaw / 2)
    return torch.stack(
        (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ),
        dim=-1,
    )


def quat_to_euler(q: Tensor) -> Tensor:
    """Quaternion to ZYX Euler angles ``(..., 3)`` = (roll, pitch, yaw) in rad."""
    w, x, y, z = q.unbind(-1)
    roll = torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = torch.asin(torch.clamp(2 * (w * y - z * x), -1.0, 1.0))
    yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return torch.stack((roll, pitch, yaw), dim=-1)


def quat_angle_between(q1: Tensor, q2: Tensor) -> Tensor:
    """Geodesic angle (rad) between two rotations, in ``[0, pi]``."""
    d = (q1 * q2).sum(-1).abs().clamp(max=1.0)
    return 2 * torch.acos(d)


def so3_left_jacobian_inv(e: Tensor) -> Tensor:
    """``J_l^{-1}(e) = I - 1/2 [e]x + (1/th^2 - (1 + cos th) / (2 th sin th)) [e]x^2``,
    with the series ``1/12 + th^2/720`` for the last coefficient near zero.
    ``log(exp(a) exp(e)) = e + J_l^{-1}(e) a + O(a^2)``."""
    th2 = (e * e).sum(-1)
    small = th2 < 1e-8
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    coef = torch.where(
        small,
        1.0 / 12 + th2 / 720,
        1.0 / torch.where(small, torch.ones_like(th2), th2) - (1 + torch.cos(th)) / (2 * th * torch.sin(th)),
    )
    eye = torch.eye(3, dtype=e.dtype, device=e.device)
    S2 = e[..., :, None] * e[..., None, :] - th2[..., None, None] * eye  # [e]x^2 = e e^T - |e|^2 I
    return eye - 0.5 * skew(e) + coef[..., None, None] * S2
