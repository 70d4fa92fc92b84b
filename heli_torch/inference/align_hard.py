"""Hard alignment: the exact dynamic program of the paper's tau-step (section 3).

``J(tau) = b0[tau_0] + sum_j C[j, tau_j] - sum_{j>=1} log d_{tau_j - tau_{j-1}} + bend[tau_{N-1}]``
is minimised by dynamic time warping on the step set ``1..S`` (see
:mod:`heli_torch.inference.alignment`)::

    R[0, t] = b0[t] + C[0, t]
    R[j, t] = C[j, t] + min_{s=1..S} (R[j-1, t-s] - log d_s)
    cost    = min_t R[N-1, t] + bend[t],  then backtrack the minimising s.

The C kernel (:mod:`._align_kernels`) runs it on CPU; the torch code here (dense and
banded storage) is the reference and runs everywhere else.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from . import _align_kernels
from ._align_problem import (
    _INF,
    BandedCost,
    _check_feasible,
    _masked_cost,
    _prepare,
    _Problem,
    _shifted,
    _step_counts,
    _use_kernel,
)

__all__ = ["AlignResult", "hard_align"]


class AlignResult(NamedTuple):
    """Hard alignment of K demos.

    tau: (K, N_max) long, hidden step ``tau_j`` of each frame, -1 on padding.
    cost: (K,) ``J(tau)`` of the best alignment (nats when C is a negative log-likelihood).
    step_counts: (K, S) number of steps of each size ``s = 1..S`` along ``tau`` (dtype of C).
    """

    tau: Tensor
    cost: Tensor
    step_counts: Tensor


def hard_align(
    C: Tensor | BandedCost,
    log_step: Tensor,
    lengths: Tensor | None = None,
    *,
    start: str | int | Tensor = "fixed",
    end: str | int | Tensor = "free",
    band: int | None = None,
    band_center: Tensor | None = None,
    backend: str = "auto",
) -> AlignResult:
    """Best alignment ``tau = argmin J(tau)`` of each demo, by exact dynamic programming.

    Recursion over frames ``j``, vectorised over hidden steps ``t`` and demos::

        R[0, t] = b0[t] + C[0, t],   R[j, t] = C[j, t] + min_s (R[j-1, t-s] - log d_s)

    Ties go to the smaller step ``s`` and the earlier end ``t``.

    Args:
        C: (K, N_max, T) cost of frame j at hidden step t, e.g. ``-log N(y_j | z_t)``
            (float32 or float64, any device), or the same in banded storage,
            :class:`BandedCost` (cells off the band are +inf; memory K x N_max x W).
            Frames ``j >= lengths[k]`` are ignored.
        log_step: (K, S) or (S,) ``log d_s`` for steps ``s = 1..S`` (-inf forbids a step).
        lengths: (K,) frames per demo ``N_k`` in ``1..N_max``; default all ``N_max``.
        start: constraint on ``tau_0``: ``"fixed"`` (``tau_0 = 0``, eq. 4), ``"free"``,
            an int ``W`` (``tau_0 < W``), or a (T,) / (K, T) cost ``-log P(tau_0 = t)``.
        end: constraint on ``tau_{N-1}``: ``"free"``, ``"fixed"`` (``= T-1``), an int ``W``
            (``tau_{N-1} >= T-W``), or a (T,) / (K, T) cost.
        band: optional half-width (hidden steps) of a Sakoe-Chiba-like band: only cells
            with ``|t - band_center[k, j]| <= band`` are admissible.
        band_center: (K, N_max) centre of the band, e.g. the previous alignment ``tau``;
            default the line from ``t = 0`` at ``j = 0`` to ``t = T-1`` at ``j = N_k-1``.
        backend: ``"auto"`` (compiled kernel on CPU when available, else torch),
            ``"kernel"`` or ``"torch"``.

    Returns:
        :class:`AlignResult` ``(tau (K, N_max), cost (K,), step_counts (K, S))``.

    Raises:
        ValueError: on malformed inputs, or naming the demos that have no admissible
            alignment (e.g. ``N_k > T``, or a fixed end beyond ``(N_k-1) S`` steps).
    """
    prob = _prepare(C, log_step, lengths, start, end, band, band_center, "hard_align")
    with torch.no_grad():
        if _use_kernel(prob.C, backend):
            tau, cost = _align_kernels.hard_dp(prob)
        else:
            tau, cost = _hard_torch(prob)
    _check_feasible(cost, prob, "hard_align")
    counts = _step_counts(tau, prob.lengths, prob.log_step.shape[-1]).to(prob.C.dtype)
    return AlignResult(tau, cost, counts)


def _hard_torch(prob: _Problem) -> tuple[Tensor, Tensor]:
    if prob.coff is not None:
        return _hard_torch_banded(prob)
    C = _masked_cost(prob)
    K, N, T = C.shape
    nl = -prob.log_step.detach()
    S = nl.shape[1]
    lengths = prob.lengths
    R = C[:, 0] + prob.b0.detach()
    pad = C.new_full((K, S), _INF)
    choice = torch.zeros((K, N, T), dtype=torch.int8, device=C.device)
    for j in range(1, N):
        m, arg = _shifted(torch.cat((pad, R), dim=1), S, T, nl).min(dim=1)  # first min: smallest s
        choice[:, j] = (arg + 1).to(torch.int8)
        R = torch.where((j < lengths)[:, None], C[:, j] + m, R)  # a finished demo keeps its last row
    cost, cur = (R + prob.bend.detach()).min(dim=-1)
    tau = torch.full((K, N), -1, dtype=torch.long, device=C.device)
    for j in range(N - 1, -1, -1):
        active = j < lengths
        tau[:, j] = torch.where(active, cur, -1)
        if j > 0:
            step = choice[:, j].gather(1, cur[:, None].clamp(min=0)).squeeze(1).long()  # (no path: any index)
            cur = torch.where(active, cur - step, cur)
    tau = torch.where(torch.isfinite(cost)[:, None], tau, -1)
    return tau, cost


def _hard_torch_banded(prob: _Problem) -> tuple[Tensor, Tensor]:
    """:func:`_hard_torch` on banded storage: row j holds ``t = coff[j] + w``, ``w < W``;
    ``R[j-1, t-s]`` sits at ``w + coff[j] - coff[j-1] - s`` of the previous row.
    Memory O(K N W) (the int8 choices) instead of O(K N T)."""
    V = prob.C.detach()
    K, N, W = V.shape
    nl = -prob.log_step.detach()
    S = nl.shape[1]
    lengths, coff = prob.lengths, prob.coff
    w = torch.arange(W, device=V.device)[None]  # (1, W)
    kk = torch.arange(K, device=V.device)[:, None]

    def inside(j):
        t = coff[:, j, None] + w
        return (t >= prob.lo[:, j, None]) & (t < prob.hi[:, j, None])

    inf = V.new_full((), _INF)
    b0 = prob.b0.detach()[kk, coff[:, 0, None] + w]
    R = torch.where(inside(0), V[:, 0] + b0, inf)
    off = coff[:, 0].clone()  # offset of the row held in R (a finished demo keeps its last row)
    choice = torch.zeros((K, N, W), dtype=torch.int8, device=V.device)
    for j in range(1, N):
        shift = (coff[:, j] - coff[:, j - 1])[:, None]
        cands = []
        for s in range(1, S + 1):
            idx = w + shift - s
            ok = (idx >= 0) & (idx < W)
            cands.append(torch.where(ok, R.gather(1, idx.clamp(0, W - 1)), inf) + nl[:, s - 1, None])
        m, arg = torch.stack(cands, 1).min(dim=1)  # first min: smallest s
        choice[:, j] = (arg + 1).to(torch.int8)
        active = (j < lengths)[:, None]
        R = torch.where(active, torch.where(inside(j), V[:, j] + m, inf), R)
        off = torch.where(active[:, 0], coff[:, j], off)
    bend = prob.bend.detach()[kk, off[:, None] + w]
    cost, cur = (R + bend).min(dim=-1)
    cur = cur + off  # hidden step
    tau = torch.full((K, N), -1, dtype=torch.long, device=V.device)
    for j in range(N - 1, -1, -1):
        active = j < lengths
        tau[:, j] = torch.where(active, cur, -1)
        if j > 0:
            wi = (cur - coff[:, j]).clamp(0, W - 1)
            step = choice[:, j].gather(1, wi[:, None]).squeeze(1).long()
            cur = torch.where(active, cur - step, cur)
    tau = torch.where(torch.isfinite(cost)[:, None], tau, -1)
    return tau, cost
