"""Soft alignment: soft-DTW on the paper's step set (Cuturi & Blondel 2017).

``value = -gamma log sum_tau exp(-J(tau)/gamma)``, the recursion of the hard DP with
``min_s`` replaced by ``softmin_gamma``; its gradient ``d value / d C[j, t] = P_gamma(tau_j
= t)`` by the backward (E matrix) recursion from the saved table alone (see
:mod:`heli_torch.inference.alignment`). Deviation from the paper, which aligns hard
only: offered for EM variants that marginalise tau and for gradients.

The C kernels (:mod:`._align_kernels`) run both recursions on CPU; the torch code here
is the reference and runs everywhere else.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from . import _align_kernels
from ._align_problem import (
    _INF,
    BandedCost,
    _check_feasible,
    _check_gamma,
    _frame_mask,
    _masked_cost,
    _prepare,
    _Problem,
    _shifted,
    _use_kernel,
)

__all__ = ["SoftAlignPosterior", "soft_align", "soft_alignment_posterior"]


class SoftAlignPosterior(NamedTuple):
    """Soft alignment of K demos at temperature gamma.

    value: (K,) ``-gamma log sum_tau exp(-J(tau)/gamma)``.
    occupancy: (K, N_max, T) ``P_gamma(tau_j = t)``, rows sum to 1, zero on padding.
    tau_mean: (K, N_max) expected hidden step ``E[tau_j]``, -1 on padding.
    step_counts: (K, S) expected number of steps of each size ``s = 1..S``.
    """

    value: Tensor
    occupancy: Tensor
    tau_mean: Tensor
    step_counts: Tensor


def soft_align(
    C: Tensor,
    log_step: Tensor,
    lengths: Tensor | None = None,
    *,
    gamma: float = 1.0,
    start: str | int | Tensor = "fixed",
    end: str | int | Tensor = "free",
    band: int | None = None,
    band_center: Tensor | None = None,
    backend: str = "auto",
) -> Tensor:
    """Soft-min over all alignments, ``value = -gamma log sum_tau exp(-J(tau)/gamma)``.

    Same recursion as :func:`hard_align` with ``min_s`` replaced by
    ``softmin_gamma(a) = m - gamma log sum_s exp(-(a_s - m)/gamma)``, ``m = min_s a_s``.
    Differentiable in ``C``, ``log_step`` and tensor ``start`` / ``end`` costs, through
    a custom backward recursion that keeps only ``R`` (K, N, T) from the forward pass:
    ``d value / d C[j, t] = P_gamma(tau_j = t)``, ``d value / d log d_s = -E[#steps s]``.

    Args: as :func:`hard_align`, plus ``gamma > 0`` the temperature (``gamma = 1`` with
        a negative log-likelihood ``C`` gives ``value = -log p(y^k)`` of the HMM).

    Returns:
        value: (K,) dtype of C.

    Raises:
        ValueError: as :func:`hard_align`.
    """
    if isinstance(C, BandedCost):  # the soft recursions keep dense tables anyway
        C = C.dense()
    prob = _prepare(C, log_step, lengths, start, end, band, band_center, "soft_align")
    gamma = _check_gamma(gamma)
    use_kernel = _use_kernel(prob.C, backend)
    value = _SoftAlign.apply(prob.C, prob.log_step, prob.b0, prob.bend, prob, gamma, use_kernel)
    _check_feasible(value.detach(), prob, "soft_align")
    return value


def soft_alignment_posterior(
    C: Tensor,
    log_step: Tensor,
    lengths: Tensor | None = None,
    *,
    gamma: float = 1.0,
    start: str | int | Tensor = "fixed",
    end: str | int | Tensor = "free",
    band: int | None = None,
    band_center: Tensor | None = None,
    backend: str = "auto",
) -> SoftAlignPosterior:
    """Occupancy ``P_gamma(tau_j = t)``, ``E[tau_j]`` and expected step counts.

    The quantities the gradient of :func:`soft_align` is made of (computed without
    autograd): at ``gamma = 1`` the forward-backward posteriors of the alignment HMM,
    as ``gamma -> 0`` the one-hot of the hard alignment. Arguments as :func:`soft_align`.

    Returns:
        :class:`SoftAlignPosterior` ``(value (K,), occupancy (K, N_max, T),
        tau_mean (K, N_max), step_counts (K, S))``.
    """
    if isinstance(C, BandedCost):  # the soft recursions keep dense tables anyway
        C = C.dense()
    prob = _prepare(C, log_step, lengths, start, end, band, band_center, "soft_alignment_posterior")
    gamma = _check_gamma(gamma)
    use_kernel = _use_kernel(prob.C, backend)
    with torch.no_grad():
        R, delta = _soft_forward(prob, gamma, use_kernel)
        value, p_end = _soft_end(R, delta, prob, gamma)
        _check_feasible(value, prob, "soft_alignment_posterior")
        E, counts = _soft_backward(prob, R, delta, p_end, gamma, use_kernel)
    K, N, T = prob.C.shape
    S = prob.log_step.shape[-1]
    occupancy = E[..., S : S + T]
    t = torch.arange(T, device=E.device, dtype=E.dtype)
    tau_mean = (occupancy @ t).masked_fill(~_frame_mask(prob.lengths, N), -1.0)
    return SoftAlignPosterior(value, occupancy, tau_mean, counts)


def _soft_forward_torch(prob: _Problem, gamma: float) -> tuple[Tensor, Tensor]:
    C = _masked_cost(prob)
    K, N, T = C.shape
    nl = -prob.log_step.detach()
    S = nl.shape[1]
    ig = 1.0 / gamma
    R = C.new_full((K, N, T + 2 * S), _INF)
    delta = C.new_zeros((K, N))
    for j in range(N):
        if j == 0:
            row = C[:, 0] + prob.b0.detach()
        else:
            a = _shifted(R[:, j - 1], S, T, nl)
            m = a.amin(dim=1)
            m = m.masked_fill(m == _INF, 0.0)  # unreachable: sum = 0, R = C + inf
            row = C[:, j] + m - gamma * torch.log(torch.exp((m[:, None] - a) * ig).sum(1))
        mn = row.amin(-1)
        delta[:, j] = mn.masked_fill(mn == _INF, 0.0)
        R[:, j, S : S + T] = row - delta[:, j, None]
    return R, delta


def _soft_backward_torch(prob: _Problem, R: Tensor, delta: Tensor, p_end: Tensor, gamma: float) -> tuple[Tensor, Tensor]:
    C = _masked_cost(prob)
    K, N, T = C.shape
    nl = -prob.log_step.detach()
    S = nl.shape[1]
    ig = 1.0 / gamma
    E = C.new_zeros((K, N, T + 2 * S))
    counts = C.new_zeros((K, S))
    last = prob.lengths - 1
    Erow = C.new_zeros((K, T + 2 * S))
    v = C.new_zeros((K, T + 2 * S))
    for j in range(N - 1, -1, -1):
        Erow[:, S : S + T] += torch.where((last == j)[:, None], p_end, 0.0)
        E[:, j] = Erow
        if j == 0:
            break
        v[:, S : S + T] = R[:, j, S : S + T] + delta[:, j, None] - C[:, j]  # softmin value at (j, t) - O_{j-1}
        Rp = R[:, j - 1, S : S + T]
        Ep = torch.zeros_like(Erow)
        for s in range(1, S + 1):
            e = Erow[:, S + s : S + s + T]  # E[j, t+s]
            x = (v[:, S + s : S + s + T] - Rp - nl[:, s - 1, None]) * ig
            term = torch.where(e > 0, e * torch.exp(x), 0.0)
            Ep[:, S : S + T] += term
            counts[:, s - 1] += term.sum(-1)
        Erow = Ep
    return E, counts


def _soft_forward(prob: _Problem, gamma: float, use_kernel: bool) -> tuple[Tensor, Tensor]:
    """Rs (K, N, T + 2S): the soft-DP table, each row shifted by its minimum,
    ``Rs[j] = R[j] - O_j`` with ``O_j = sum_{i<=j} delta[i]`` (float32 keeps the local
    precision of long demos), data at [..., S:S+T], +inf elsewhere; delta (K, N)."""
    if not use_kernel:
        return _soft_forward_torch(prob, gamma)
    return _align_kernels.soft_forward(prob, gamma)


def _soft_end(R: Tensor, delta: Tensor, prob: _Problem, gamma: float) -> tuple[Tensor, Tensor]:
    """value (K,) = softmin_gamma_t (R[N_k-1, t] + bend[t]) and p_end (K, T) = P(tau_{N-1} = t)."""
    K, N, W = R.shape
    S = prob.log_step.shape[-1]
    last = R[torch.arange(K, device=R.device), prob.lengths - 1, S : W - S]
    z = -(last + prob.bend.detach()) / gamma
    offset = torch.where(_frame_mask(prob.lengths, N), delta, 0.0).double().sum(-1)  # O_{N_k-1}
    return (offset - gamma * torch.logsumexp(z, dim=-1).double()).to(R.dtype), torch.softmax(z, dim=-1)


def _soft_backward(prob: _Problem, R: Tensor, delta: Tensor, p_end: Tensor, gamma: float, use_kernel: bool) -> tuple[Tensor, Tensor]:
    """E (K, N, T + 2S) occupancy (data at [..., S:S+T], 0 elsewhere) and step counts (K, S)."""
    if not use_kernel:
        return _soft_backward_torch(prob, R, delta, p_end, gamma)
    return _align_kernels.soft_backward(prob, R, delta, p_end, gamma)


class _SoftAlign(torch.autograd.Function):
    """value = softmin over alignments; backward by the E-matrix recursion (saves R only)."""

    @staticmethod
    def forward(ctx, C, log_step, b0, bend, prob, gamma, use_kernel):
        R, delta = _soft_forward(prob, gamma, use_kernel)
        value, p_end = _soft_end(R, delta, prob, gamma)
        ctx.prob, ctx.gamma, ctx.use_kernel = prob, gamma, use_kernel
        ctx.save_for_backward(R, delta, p_end)
        return value

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_value):
        R, delta, p_end = ctx.saved_tensors
        prob = ctx.prob
        E, counts = _soft_backward(prob, R, delta, p_end, ctx.gamma, ctx.use_kernel)
        K, N, T = prob.C.shape
        S = prob.log_step.shape[-1]
        g = grad_value.to(R.dtype)
        gC = gls = gb0 = gend = None
        if ctx.needs_input_grad[2]:
            gb0 = E[:, 0, S : S + T] * g[:, None]
        if ctx.needs_input_grad[0]:
            gC = E.mul_(g[:, None, None])[..., S : S + T]  # E is ours: scale in place, no copy
        if ctx.needs_input_grad[1]:
            gls = -counts * g[:, None]
        if ctx.needs_input_grad[3]:
            gend = p_end * g[:, None]
        return gC, gls, gb0, gend, None, None, None
