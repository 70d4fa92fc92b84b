"""The alignment step of EM (paper section 3): tau^k = argmax_tau log P(y^k | z, tau) +
log P(tau; d^k) against the current trajectory estimate.

The cost of frame j of demo k at hidden step t, ``C[k, j, t] = 1/2 |r(y^k_j,
z_t)|^2_{Sigma^(y)}`` (:func:`alignment_cost`, or on a band around the previous
alignment, :func:`alignment_cost_banded`); the view of the trajectory it is scored
against (:func:`alignment_view`: the drift handled so that a misalignment cannot hide
in it); the banded hard step that widens its band until it holds the full DP's optimum
(:func:`hard_alignment_step`); the rounding of soft expected indices to a monotone
alignment (:func:`monotone_round`). The DP itself is :mod:`heli_torch.inference.alignment`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..state import QUAT, RATE
from .alignment import BandedCost, hard_align
from .trajectory import OBS_DIM, HiddenTrajectory, Layout

__all__ = ["alignment_cost", "alignment_cost_banded", "alignment_view", "hard_alignment_step", "monotone_round"]


def _alignment_features(z: HiddenTrajectory, demo_state, demo_action, gamma, obs_var: Tensor, layout: Layout):
    """Feature vectors ``fy (K, N, D)`` of the demo frames and ``fz (K, T, D)`` of the
    hidden steps (per demo: with its drift) with ``C = 1/2 |fy_j - fz_t|^2``
    (see :func:`alignment_cost`). ``obs_var``: ``(22,)`` variances shared by the demos, or
    ``(K, 22)`` per demo."""
    sd = obs_var.sqrt()
    sd = sd[:, None, :] if sd.ndim == 2 else sd  # (K, 1, 22) broadcasts over frames / steps
    rows = OBS_DIM if layout.bias else 16

    def feats(state, action, gam, pos):
        q = state[..., QUAT]
        qq = (q[..., :, None] * q[..., None, :]).flatten(-2)
        rot_sd = sd[..., 6:9].pow(2).mean(-1, keepdim=True).sqrt()
        parts = [
            pos / sd[..., 0:3],
            state[..., 3:6] / sd[..., 3:6],
            state[..., RATE] / sd[..., 9:12],
            action / sd[..., 12:16],
            qq * (math.sqrt(2.0) / rot_sd),
        ]
        if layout.bias:
            parts.append(gam / sd[..., 16:rows])
        return torch.cat(parts, -1)

    fy = feats(demo_state, demo_action, gamma, demo_state[..., 0:3])  # (K, N, D)
    K = demo_state.shape[0]
    pos_z = z.state[None, :, 0:3].expand(K, -1, -1)  # (K, T, 3)
    if layout.drift:
        pos_z = pos_z + z.drift
    fz = feats(z.state[None].expand(K, -1, -1), z.action[None].expand(K, -1, -1), z.bias[None].expand(K, -1, -1), pos_z)
    return fy, fz


def alignment_cost(z: HiddenTrajectory, demo_state, demo_action, gamma, obs_var: Tensor, layout: Layout) -> Tensor:
    """``C[k, j, t] = 1/2 |r(y^k_j, z_t)|^2_{Sigma^(y)}``, the negative log-likelihood (up
    to a constant per frame) of frame j of demo k at hidden step t, ``(K, N, T)``.

    Every part of the residual is a difference of feature vectors, so C is a batched
    squared distance (one matmul, like ``torch.cdist``): positions (with demo k's drift
    ``delta^k_t``), velocities, rates, controls and observed bias, each over its std;
    attitude by the chordal metric ``|q1 q1^T - q2 q2^T|_F^2 = 2 sin^2(theta/2) ~
    theta^2/2`` of the rotation angle, scaled by the mean attitude variance (the exact
    log map would not factor into a matmul). :func:`alignment_cost_banded` computes
    the same numbers on a band only.
    """
    fy, fz = _alignment_features(z, demo_state, demo_action, gamma, obs_var, layout)
    d2 = (fy * fy).sum(-1, keepdim=True) + (fz * fz).sum(-1)[:, None, :] - 2 * fy @ fz.transpose(1, 2)
    return 0.5 * d2.clamp(min=0)


def alignment_cost_banded(
    z: HiddenTrajectory, demo_state, demo_action, gamma, obs_var: Tensor, layout: Layout, start: Tensor, width: int, rows: int = 256,
    weight: Tensor | None = None,
):
    """:func:`alignment_cost` on a band: ``values[k, j, w] = C[k, j, start[k, j] + w]``,
    ``w < width``, returned as :class:`~heli_torch.inference.alignment.BandedCost`
    (memory ``K x N x W`` instead of ``K x N x T``).

    Computed ``rows`` frames at a time: one matmul ``fy[j0:j1] fz[a:b]^T`` over the union
    ``[a, b)`` of their windows (``start`` is near-monotone in j, so ``b - a`` is about
    ``W + 3 rows``), then the band is gathered out of it:
    ``C = 1/2 (|fy_j|^2 + |fz_t|^2 - 2 fy_j . fz_t)``, clamped at 0.

    Args:
        start: (K, N) long first hidden step of each row's window, ``0 <= start <= T - width``.
        width: W, cells per row.
        weight: (K,) optional factor on each demo's cost (applied in the same pass).
    """
    fy, fz = _alignment_features(z, demo_state, demo_action, gamma, obs_var, layout)
    K, N, _ = fy.shape
    T = fz.shape[1]
    if start.shape != (K, N) or not 1 <= width <= T or int(start.min()) < 0 or int(start.max()) > T - width:
        raise ValueError(f"alignment_cost_banded: start must be ({K}, {N}) in 0..T-width with 1 <= width <= T = {T}; "
                         f"got start {tuple(start.shape)}, width {width}")  # fmt: skip
    ny = (fy * fy).sum(-1)  # (K, N)
    nz = (fz * fz).sum(-1)  # (K, T)
    out = fy.new_empty(K, N, width)
    w = torch.arange(width, device=fy.device)
    lo_all, hi_all = start.cpu(), (start + width).cpu()
    half = [0.5] * K if weight is None else (0.5 * weight.detach().cpu().double()).tolist()
    for k in range(K):
        for j0 in range(0, N, rows):
            j1 = min(N, j0 + rows)
            a, b = int(lo_all[k, j0:j1].min()), int(hi_all[k, j0:j1].max())
            M = fy[k, j0:j1] @ fz[k, a:b].T  # (B, b-a)
            idx = start[k, j0:j1, None] - a + w  # (B, W)
            blk = out[k, j0:j1]
            torch.gather(M, 1, idx, out=blk)
            blk.mul_(-2.0).add_(ny[k, j0:j1, None]).add_(nz[k, a:b][idx])
            blk.clamp_(min=0).mul_(half[k])
    return BandedCost(out, start, T)


def alignment_view(z: HiddenTrajectory, obs_var: Tensor, Q: Tensor, layout: Layout, mode: str,
                   demo_state: Tensor | None = None, tau: Tensor | None = None):
    """The trajectory and observation variances the alignment step scores the demos
    against: ``(z', var')`` for :func:`alignment_cost`.

    Deviation from the paper, which aligns against z at its posterior mean, drift
    included (``mode="estimate"``). The drift estimate delta^k_t was smoothed under the
    previous alignment, so it has already absorbed whatever position error that
    alignment left: a demo flown 1 s late at 8 m/s is 8 m off, the drift walks there,
    and against ``zbar + deltabar`` the wrong alignment then looks right (and the learned
    position noise collapses to the sensor's, so positions outweigh every drift-free
    quantity). ``mode="centered"`` keeps only the part of the drift that no
    alignment can move, each demo's mean ``mean_t deltabar^k_t``, and treats the rest as
    unknown under its prior: for the random walk ``delta_{t+1} = delta_t + eps``, eps ~
    N(0, q), the deviation from its time average has variance ``q (t^2/T - t + T/3)``
    at step t, on average ``q T / 6`` (for a drift that reverts, ``a delta_t + eps``,
    :func:`centered_spread`), added to the position variance (frames treated as
    independent, as the DP needs). So positions inform the alignment only at the scale
    the drift model allows, and velocities, attitude, rates, controls and observed bias
    (drift-free) are weighed by their learned noise.

    ``mode="tracking"`` (default) is the centered view with one more term the paper's
    model lacks: the pilot's tracking error. Demo k's position variance is the larger
    of the centered one and its own tracking error per axis, measured across the path
    where a timing error does not show (:func:`cross_track_variance`; ``demo_state
    (K, N, 13)`` and ``tau (K, N)`` needed), so ``var`` is ``(K, 22)``. Frames are
    treated as independent, so a demo flown 5 m off the path, its error slow and
    correlated over seconds, would otherwise count 5 m of it at every frame against
    a prior spread of ~1 m and read it as timing (the default airshow, 4.6 m off on
    average: 2.745 m with the centered view, 2.493 with this one; the autorotation's
    steady glide, where only the altitude tells time: timing 0.98 s apart against
    0.43; README "Each demo's tracking error in the alignment"). Where the demos track
    the path to within the drift prior, it is the centered view. ``mode="none"``
    leaves positions out of the alignment cost (an ablation)."""
    if mode == "estimate" or not layout.drift:
        return z, obs_var
    var = obs_var.clone()
    if mode == "none":
        var[0:3] = math.inf
        return z, var
    if mode not in ("centered", "tracking"):
        raise ValueError(f"alignment_drift must be 'centered', 'tracking', 'estimate' or 'none', got {mode!r}")
    if mode == "tracking" and (demo_state is None or tau is None):
        raise ValueError("alignment_view: mode 'tracking' needs the demos' states and their alignment tau")
    T = z.state.shape[0]
    q = torch.diagonal(Q)[layout.D(0)]  # the drift block, shared by the demos (_tie)
    var[0:3] = var[0:3] + q * centered_spread(float(layout.drift_decay), T)
    drift = z.drift.mean(1, keepdim=True).expand_as(z.drift)
    if mode == "tracking":
        var = var.expand(z.drift.shape[0], -1).clone()
        var[:, 0:3] = torch.maximum(var[:, 0:3], cross_track_variance(z, demo_state, tau, drift)[:, None])
    return HiddenTrajectory(z.state, z.action, z.bias, drift), var


def cross_track_variance(z: HiddenTrajectory, demo_state: Tensor, tau: Tensor, drift: Tensor) -> Tensor:
    """Each demo's position tracking error, per axis, measured across the path, ``(K,)``.

    The residual ``r_j = p^k_j - p_{tau_j} - drift_k`` of frame j against the step it is
    aligned to holds the pilot's tracking error and, if the alignment is off by ds
    steps, the path's own displacement ``p_{tau_j + ds} - p_{tau_j} ~ v ds + a ds^2 / 2``
    (``v``, ``a`` the hidden path's first and second differences at ``tau_j``). With ``ds =
    r . v / |v|^2`` (the along-track part of r read as timing), what is left, ``r - v ds -
    a ds^2 / 2``, is the frame's distance from the path's local parabola: blind to the
    timing to second order (a timing error on a curve leaves only its third-order
    part), so ``sum_j |r - v ds - a ds^2 / 2|^2 / (2 N_k)`` (two axes across the path;
    frames slower than 1 m/s, where the path has no direction, use the whole residual
    over 3) estimates the variance of demo k's tracking error per axis whatever the
    alignment: a demo flown 5 m off the intended path is 5 m off in the alignment's
    view too, and its positions should not be able to pull its timing harder than that
    allows."""
    valid = tau >= 0
    T = z.state.shape[0]
    ti = tau.clamp(min=0)
    p = z.state[:, 0:3]
    r = demo_state[..., 0:3] - p[ti] - torch.gather(drift, 1, ti[..., None].expand(-1, -1, 3))
    i0, i1 = (ti - 1).clamp(min=0), (ti + 1).clamp(max=T - 1)
    span = (i1 - i0).clamp(min=1).to(r.dtype)[..., None]
    v = (p[i1] - p[i0]) / span  # per hidden step
    acc = torch.where(span > 1, p[i1] - 2 * p[ti] + p[i0], torch.zeros_like(r))
    ds = (r * v).sum(-1, keepdim=True) / (v * v).sum(-1, keepdim=True).clamp(min=1e-30)
    perp = r - v * ds - 0.5 * acc * ds * ds
    moving = z.state[:, 3:6][ti].norm(dim=-1) > 1.0
    e2 = torch.where(moving, (perp * perp).sum(-1) / 2.0, (r * r).sum(-1) / 3.0)
    w = valid.to(r.dtype)
    return (e2 * w).sum(1) / w.sum(1).clamp(min=1)


def centered_spread(a: float, T: int) -> float:
    """``mean_t Var(delta_t - mean_s delta_s) / q`` for ``delta_{t+1} = a delta_t + eps``,
    eps ~ N(0, q), from ``delta_0 = 0``, t = 0..T-1: with ``v_i = Var(delta_i) = q (1 -
    a^2i) / (1 - a^2)`` and ``Cov(delta_i, delta_j) = a^|i-j| v_min(i,j)``, it is
    ``mean_i v_i - (2 sum_i v_i g_i - sum_i v_i) / T^2``, ``g_i = sum_{j >= i} a^(j-i)``.
    ``T / 6`` for the random walk (a = 1, closed form); below ``1 / (1 - a^2)``, the
    stationary spread, however long the trajectory."""
    if a >= 1.0:
        return T / 6.0
    i = torch.arange(T, dtype=torch.float64)
    la = math.log(a)
    v = torch.expm1(2 * i * la) / math.expm1(2 * la)  # (1 - a^2i) / (1 - a^2), accurate for a near 1
    g = torch.expm1((T - i) * la) / math.expm1(la)  # (1 - a^(T-i)) / (1 - a)
    return float(v.mean() - (2 * (v * g).sum() - v.sum()) / T**2)


def hard_alignment_step(z, state, action, gamma, obs_var, layout, tau, log_d, lengths, band, weight=None):
    """The hard alignment step ``tau = argmin_tau J(tau)`` against ``z`` with the cost
    evaluated only on a band of ``W = 2 band + 1`` cells per frame around the previous
    alignment (:func:`alignment_cost_banded`; memory ``K x N x W``, not ``K x N x T``).

    The banded DP is the full DP restricted to paths inside the band, so it returns the
    full DP's optimum whenever that lies in the band. When the best banded path touches
    an edge of the band that is not an edge of the grid (where a better path might have
    left it), or holds no path at all, the band is doubled and the step redone;
    ``band=None`` is the full DP. ``weight (K,)``: each demo's cost is multiplied by it
    (``1 / s_k``, its observation noise scale).
    """
    T = z.state.shape[0]
    center = tau.cummax(1).values.clamp(min=0)  # padded frames keep their demo's last step
    valid = tau >= 0
    while True:
        if band is None or 2 * band + 1 >= T:
            C = alignment_cost(z, state, action, gamma, obs_var, layout)
            if weight is not None:
                C = C * weight[:, None, None]
            return hard_align(C, log_d, lengths, start="fixed", end="fixed")
        W = 2 * band + 1
        start = (center - band).clamp(0, T - W)
        C = alignment_cost_banded(z, state, action, gamma, obs_var, layout, start, W, weight=weight)
        try:
            res = hard_align(C, log_d, lengths, start="fixed", end="fixed")
        except ValueError:  # no path inside the band (cannot happen around a previous alignment)
            band *= 2
            continue
        off = res.tau - start
        touch = valid & (((off == 0) & (start > 0)) | ((off == W - 1) & (start + W < T)))
        if not bool(touch.any()):
            return res
        band *= 2


def monotone_round(tau_mean: Tensor, lengths: Tensor, T: int) -> Tensor:
    """Round expected indices to integers keeping ``tau_{j+1} > tau_j`` and in ``[0, T)``."""
    tau = torch.round(tau_mean).long()
    K, N = tau.shape
    for k in range(K):
        n = int(lengths[k])
        t = tau[k, :n]
        t = torch.maximum(t, torch.arange(n, device=t.device))  # room for earlier frames
        t = torch.cummax(t - torch.arange(n, device=t.device), 0).values + torch.arange(n, device=t.device)
        tau[k, :n] = t.clamp(max=T - 1)
        tau[k, n:] = -1
    return tau
