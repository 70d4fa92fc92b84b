"""Trajectory error metrics shared by scoring, evaluation and benchmarks.

:func:`aligned_error` compares two trajectories of the same maneuver that may run at
different rates and timings: the reference is time-aligned onto the estimate by the
same dynamic programming as trajectory learning (steps 1..3 on an estimate resampled
to twice the reference's resolution), then the RMS position error (m), velocity
error (m/s) and attitude angle (deg) are taken over the aligned pairs.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .geometry import quat_angle_between, quat_normalize
from .state import QUAT

__all__ = ["resample", "aligned_error", "timing_disagreement", "rms_position_error", "position_spread"]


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


def aligned_error(
    estimate: Tensor,
    reference: Tensor,
    attitude_weight_m_per_rad: float = 1.0,
    *,
    position_weight: float = 1.0,
    velocity_weight_s: float = 0.0,
    rate_weight_m_s_per_rad: float = 0.0,
    band: float | None = None,
    rows: int = 512,
) -> dict:
    """RMS errors of ``estimate (T1, 13)`` against ``reference (T2, 13)`` after the best
    time alignment (start and end matched).

    The estimate is resampled to ``M = 2 (T2 - 1) + 1`` frames, ``x_m``, and reference
    frame ``i`` (state ``r_i``) is matched to ``x_{tau_i}`` by the hard DP of
    :func:`~heli_torch.inference.alignment.hard_align` (``tau_0 = 0``,
    ``tau_{T2-1} = M - 1``, steps ``tau_i - tau_{i-1}`` in 1..3, uniform step
    probabilities) on the cost (m^2)::

        C[i, m] = 1/2 (w_p^2 |p_i - p_m|^2 + w_v^2 |v_i - v_m|^2
                       + w_a^2 angle(q_i, q_m)^2 + w_w^2 |w_i - w_m|^2)

    with ``w_p = position_weight``, ``w_v = velocity_weight_s`` (s),
    ``w_a = attitude_weight_m_per_rad`` and ``w_w = rate_weight_m_s_per_rad``; terms
    with weight 0 are skipped. The cost is built ``rows`` reference frames at a time
    (memory ``T2 x M`` for ``C``, not ``T2 x M x 4``). The RMS errors are always the
    position, velocity and attitude errors over the aligned pairs, whatever the weights.

    ``band``: optional half-width ``W = band x M`` of a band around the diagonal
    ``m = 2 i``: the cost is computed, and the DP run, only on ``|m - 2 i| <= W``; when
    the best path comes within a cell of the band's edge, ``W`` is doubled and the
    alignment redone (as in trajectory learning's banded alignment step), so the result
    is the full DP's unless a better path leaves the band and comes back.

    Returns ``{"rms_pos": m, "rms_vel": m/s, "rms_att_deg": deg, "tau": (T2,) indices
    into the resampled estimate, "per_frame_pos": (T2,)}``.

    Raises:
        ValueError: a weight is negative, or all are 0.
    """
    from .inference.alignment import hard_align

    weights = {"attitude_weight_m_per_rad": attitude_weight_m_per_rad, "position_weight": position_weight,
               "velocity_weight_s": velocity_weight_s, "rate_weight_m_s_per_rad": rate_weight_m_s_per_rad}  # fmt: skip
    bad = {k: v for k, v in weights.items() if not v >= 0}
    if bad or not any(weights.values()):
        raise ValueError(f"aligned_error: weights must be >= 0 and not all 0, got {bad or weights}")
    if band is not None and not band > 0:
        raise ValueError(f"aligned_error: band must be None or a fraction > 0 of the estimate's length, got {band}")
    est = resample(estimate.to(torch.float64), 2 * (reference.shape[0] - 1) + 1)
    ref = reference.to(torch.float64)
    N, M = ref.shape[0], est.shape[0]
    log_step = torch.log(torch.full((3,), 1 / 3, dtype=torch.float64))
    W = M if band is None else max(int(math.ceil(band * M)), 4)
    while True:
        C = ref.new_full((N, M), math.inf) if W < M else ref.new_zeros(N, M)
        for i0 in range(0, N, rows):
            i1 = min(N, i0 + rows)
            a, b = max(0, 2 * i0 - W), min(M, 2 * (i1 - 1) + W + 1)  # columns of these rows' band
            r, e = ref[i0:i1, None], est[None, a:b]
            c = ref.new_zeros(i1 - i0, b - a)
            if position_weight:
                c += position_weight**2 * ((r[..., 0:3] - e[..., 0:3]) ** 2).sum(-1)
            if velocity_weight_s:
                c += velocity_weight_s**2 * ((r[..., 3:6] - e[..., 3:6]) ** 2).sum(-1)
            if attitude_weight_m_per_rad:
                dots = (r[..., QUAT] * e[..., QUAT]).sum(-1).abs().clamp(max=1.0)
                c += attitude_weight_m_per_rad**2 * (2 * torch.acos(dots)) ** 2
            if rate_weight_m_s_per_rad:
                c += rate_weight_m_s_per_rad**2 * ((r[..., 10:13] - e[..., 10:13]) ** 2).sum(-1)
            C[i0:i1, a:b] = 0.5 * c
        res = hard_align(C[None], log_step, torch.tensor([N]), start="fixed", end="fixed", band=W if W < M else None)
        tau = res.tau[0]
        if W >= M or int((tau - 2 * torch.arange(N)).abs().max()) < W - 1:
            break
        W = min(2 * W, M)
    e_pos = (est[tau, 0:3] - ref[:, 0:3]).norm(dim=-1)
    e_att = quat_angle_between(est[tau, QUAT], ref[:, QUAT])
    e_vel = (est[tau, 3:6] - ref[:, 3:6]).norm(dim=-1)
    return {
        "rms_pos": float(e_pos.pow(2).mean().sqrt()),
        "rms_vel": float(e_vel.pow(2).mean().sqrt()),
        "rms_att_deg": float(e_att.pow(2).mean().sqrt() * 180 / math.pi),
        "tau": tau,
        "per_frame_pos": e_pos,
    }


def timing_disagreement(times: list, true_times: list, margin_s: float = 0.5, n_grid: int = 400) -> tuple[float, float]:
    """How far apart frames flown at the same true maneuver time land on an estimated
    time axis: ``(median, worst)`` in seconds.

    ``times[k] (N_k,)`` is the estimated time (s) of every frame of demo k (e.g. its
    ``tau / hidden_fps``), ``true_times[k] (N_k,)`` the true nominal maneuver time each
    frame was flown at (monotone). On a grid of ``n_grid`` true times ``s_g`` from the
    latest start + ``margin_s`` to the earliest end - ``margin_s``, ``T_k(s_g)`` is
    interpolated linearly and the deviations ``|T_k(s_g) - mean_l T_l(s_g)|`` over demos
    and grid points are summarised. Whatever the estimated axis's own clock, frames of
    equal true time should map to one point of it; a constant per-demo offset counts
    (a pilot's lag is part of what an alignment must find)."""
    import numpy as np

    ts = [np.asarray(t, dtype=np.float64) for t in times]
    ss = [np.asarray(s, dtype=np.float64) for s in true_times]
    if len(ts) != len(ss) or len(ts) < 2 or any(t.shape != s.shape for t, s in zip(ts, ss)):
        raise ValueError("timing_disagreement: need >= 2 demos, with one time per frame in both lists")
    lo, hi = max(s[0] for s in ss) + margin_s, min(s[-1] for s in ss) - margin_s
    if not hi > lo:
        raise ValueError(f"timing_disagreement: the demos share no true time beyond the margins ({lo:.2f} >= {hi:.2f} s)")
    g = np.linspace(lo, hi, n_grid)
    T = np.stack([np.interp(g, s, t) for s, t in zip(ss, ts)])
    dev = np.abs(T - T.mean(0, keepdims=True))
    return float(np.median(dev)), float(dev.max())


def rms_position_error(a: Tensor, b: Tensor) -> float:
    """Frame-by-frame RMS position distance of equal-length trajectories (m)."""
    return float((a[..., 0:3] - b[..., 0:3]).norm(dim=-1).pow(2).mean().sqrt())


def position_spread(x: Tensor) -> float:
    """RMS distance of the positions from their mean (m): how 'in place' a maneuver is."""
    p = x[..., 0:3]
    return float((p - p.mean(-2, keepdim=True)).norm(dim=-1).pow(2).mean().sqrt())
