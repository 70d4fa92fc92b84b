"""Trajectory error metrics shared by scoring, evaluation and benchmarks.

:func:`aligned_error` compares two trajectories of the same maneuver that may run at
different rates and timings: the reference is time-aligned onto the estimate by the
same dynamic programming as trajectory learning (steps 1..3 on an estimate resampled
to twice the reference's resolution), then the RMS position error (m) and the RMS
attitude angle (deg) are taken over the aligned pairs.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .geometry import quat_angle_between, quat_normalize
from .state import QUAT

__all__ = ["resample", "aligned_error", "rms_position_error", "position_spread"]


def resample(x: Tensor, n: int) -> Tensor:
    """Resample ``x (N, 13+)`` to ``n`` frames, linear in the frame index (normalised
    lerp for the quaternion, with sign continuity)."""
    N = x.shape[0]
    s = torch.linspace(0, N - 1, n, dtype=torch.float64, device=x.device)
    i0 = s.floor().long().clamp(max=max(N - 2, 0))
    i1 = (i0 + 1).clamp(max=N - 1)
    w = (s - i0).to(x.dtype)[:, None]
    a, b = x[i0], x[i1]
    out = a + w * (b - a)
    if x.shape[-1] >= 10:
        qa, qb = a[:, QUAT], b[:, QUAT]
        qb = torch.where((qa * qb).sum(-1, keepdim=True) < 0, -qb, qb)
        out[:, QUAT] = quat_normalize(qa + w * (qb - qa))
    return out


def aligned_error(estimate: Tensor, reference: Tensor, attitude_weight_m_per_rad: float = 1.0) -> dict:
    """RMS errors of ``estimate (T1, 13)`` against ``reference (T2, 13)`` after the best
    time alignment (start and end matched).

    Returns ``{"rms_pos": m, "rms_att_deg": deg, "tau": (T2,) indices into the resampled
    estimate, "per_frame_pos": (T2,)}``.
    """
    from .inference.alignment import hard_align

    est = resample(estimate.to(torch.float64), 2 * (reference.shape[0] - 1) + 1)
    ref = reference.to(torch.float64)
    d2 = ((ref[:, None, 0:3] - est[None, :, 0:3]) ** 2).sum(-1)
    dots = (ref[:, None, QUAT] * est[None, :, QUAT]).sum(-1).abs().clamp(max=1.0)
    ang2 = (2 * torch.acos(dots)) ** 2
    C = 0.5 * (d2 + attitude_weight_m_per_rad**2 * ang2)
    log_step = torch.log(torch.full((3,), 1 / 3, dtype=torch.float64))
    res = hard_align(C[None], log_step, torch.tensor([ref.shape[0]]), start="fixed", end="fixed")
    tau = res.tau[0]
    e_pos = (est[tau, 0:3] - ref[:, 0:3]).norm(dim=-1)
    e_att = quat_angle_between(est[tau, QUAT], ref[:, QUAT])
    return {
        "rms_pos": float(e_pos.pow(2).mean().sqrt()),
        "rms_att_deg": float(e_att.pow(2).mean().sqrt() * 180 / math.pi),
        "tau": tau,
        "per_frame_pos": e_pos,
    }


def rms_position_error(a: Tensor, b: Tensor) -> float:
    """Frame-by-frame RMS position distance of equal-length trajectories (m)."""
    return float((a[..., 0:3] - b[..., 0:3]).norm(dim=-1).pow(2).mean().sqrt())


def position_spread(x: Tensor) -> float:
    """RMS distance of the positions from their mean (m): how 'in place' a maneuver is."""
    p = x[..., 0:3]
    return float((p - p.mean(-2, keepdim=True)).norm(dim=-1).pow(2).mean().sqrt())
