"""Time alignment of the demonstrations to the hidden trajectory (paper sections 2.1, 3).

Frame ``j = 0..N_k-1`` of demo ``k`` observes hidden step ``tau_j`` of the hidden
trajectory ``z_0..z_{T-1}``. The steps ``tau_j - tau_{j-1} = s`` take values in
``1..S`` (``S = 3`` in the paper) with per-demo probabilities ``d^k_s`` (eq. 3); the
first index follows eq. 4 (``tau_0 = 0``, our ``start="fixed"``). With ``z`` fixed, the
alignment of each demo is independent of the others, and an alignment ``tau`` costs

    J(tau) = b0[tau_0] + sum_j C[j, tau_j] - sum_{j>=1} log d_{tau_j - tau_{j-1}} + bend[tau_{N-1}]

with ``C[k, j, t] = -log N(y^k_j | z_t, Sigma)`` (see :func:`gaussian_nll_cost`) and
``b0, bend`` the start and end costs (0 where allowed, +inf where forbidden, or any
``-log`` prior).

* :func:`hard_align` finds ``min_tau J`` exactly by dynamic programming (dynamic time
  warping / Needleman-Wunsch, the paper's E-step for ``tau``)::

      R[0, t] = b0[t] + C[0, t]
      R[j, t] = C[j, t] + min_{s=1..S} (R[j-1, t-s] - log d_s)
      cost    = min_t R[N-1, t] + bend[t],  then backtrack the minimising s.

* :func:`soft_align` replaces ``min`` by ``softmin_gamma(a) = -gamma log sum exp(-a/gamma)``
  (soft-DTW, Cuturi & Blondel 2017, on this step set): ``value = -gamma log sum_tau
  exp(-J(tau)/gamma)``. Its gradient ``d value / d C[j, t] = P_gamma(tau_j = t)`` is the
  expected alignment, computed by the backward recursion (the E matrix) from the saved
  ``R`` alone. At ``gamma = 1`` with ``C`` a negative log-likelihood, ``exp(-value)`` is
  the marginal likelihood of the explicit HMM (hidden state ``t``, transitions
  ``t -> t+s`` with probability ``d_s``) and the occupancy its forward-backward
  posterior; as ``gamma -> 0`` it tends to the hard DP (``0 <= cost - value <= gamma
  log #paths``). Deviation from the paper: the paper uses the hard alignment only; the
  soft one is offered for EM variants that marginalise ``tau`` and for gradients.
* :func:`estimate_step_probs` is the closed-form M-step for ``d`` (normalised counts).

Every row ``R[j, :]`` depends on row ``j-1`` only, so each recursion is vectorised over
``t`` and the demos. On CPU a small compiled C kernel runs it, demos in up to
``torch.get_num_threads()`` threads (see ``_align_kernels``); elsewhere, or with
``backend="torch"``, a pure-torch path computes the same numbers (the tests check
both). Cells that no alignment can reach (from the start and end constraints, steps in
``1..S``) and cells outside an optional band are skipped. :func:`hard_align` also takes
the cost in banded storage, :class:`BandedCost` (row ``j`` holds only
``t in [start_j, start_j + W)``), so that a caller with a band never builds the
``K x N x T`` matrix: memory ``K x N x W``. The banded DP equals the full DP whenever
the optimal path lies inside the stored cells (it minimises over a subset of paths
that contains it).

Precision: the soft table stores each row shifted by its minimum, so float32 keeps the
local precision of long demos; the hard DP accumulates costs in the dtype of ``C``
(in float32, near-ties within the rounding of the running cost are broken arbitrarily).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from . import _align_kernels

__all__ = [
    "AlignResult",
    "BandedCost",
    "SoftAlignPosterior",
    "hard_align",
    "soft_align",
    "soft_alignment_posterior",
    "estimate_step_probs",
    "gaussian_nll_cost",
]

_INF = math.inf


class AlignResult(NamedTuple):
    """Hard alignment of K demos.

    tau: (K, N_max) long, hidden step ``tau_j`` of each frame, -1 on padding.
    cost: (K,) ``J(tau)`` of the best alignment (nats when C is a negative log-likelihood).
    step_counts: (K, S) number of steps of each size ``s = 1..S`` along ``tau`` (dtype of C).
    """

    tau: Tensor
    cost: Tensor
    step_counts: Tensor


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


class BandedCost(NamedTuple):
    """A cost matrix ``C (K, N, T)`` stored on a band of ``W`` cells per row::

        C[k, j, t] = values[k, j, t - start[k, j]]   for start[k, j] <= t < start[k, j] + W
                   = +inf                            elsewhere

    values: (K, N, W) float32/float64. start: (K, N) long, ``0 <= start <= T - W``.
    T: the number of hidden steps.
    """

    values: Tensor
    start: Tensor
    T: int

    def dense(self) -> Tensor:
        """The full ``(K, N, T)`` matrix (+inf off the band)."""
        K, N, W = self.values.shape
        out = self.values.new_full((K, N, self.T), _INF)
        idx = self.start[..., None] + torch.arange(W, device=self.values.device)
        return out.scatter_(-1, idx, self.values)


class _Problem(NamedTuple):
    C: Tensor  # (K, N, T), or (K, N, W) banded values when coff is given
    log_step: Tensor  # (K, S)
    b0: Tensor  # (K, T) start cost
    bend: Tensor  # (K, T) end cost
    lengths: Tensor  # (K,) long
    lo: Tensor  # (K, N) long, first admissible t of row j
    hi: Tensor  # (K, N) long, one past the last admissible t
    desc: str  # the constraints, for error messages
    coff: Tensor | None = None  # (K, N) long: banded storage, C[k, j, t] = C[k, j, t - coff[k, j]]
    T: int = 0  # hidden steps


# ----------------------------------------------------------------------------- public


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
            tau, cost = _hard_kernel(prob)
        else:
            tau, cost = _hard_torch(prob)
    _check_feasible(cost, prob, "hard_align")
    counts = _step_counts(tau, prob.lengths, prob.log_step.shape[-1]).to(prob.C.dtype)
    return AlignResult(tau, cost, counts)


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


def estimate_step_probs(
    steps: Tensor, lengths: Tensor | None = None, *, num_steps: int = 3, pseudocount: float = 1.0
) -> Tensor:
    """Closed-form M-step for the step probabilities ``d^k`` (paper section 3).

    ``d_s = (n_s + c) / sum_s' (n_s' + c)``, with ``n_s`` the number (or expected
    number) of steps of size ``s`` and ``c`` the pseudocount. Deviation: the paper uses
    plain normalised counts (``c = 0``); the default ``c = 1`` (Laplace) keeps a step
    size that was unused in one E-step available to the next (a count of 0 would set
    ``log d_s = -inf`` for good). A demo without steps (``N_k = 1``, ``c = 0``) gets
    uniform ``d``.

    Args:
        steps: either an alignment ``tau`` (K, N_max) integer, -1 on padding (as in
            :class:`AlignResult`), or expected step counts (K, S) floating (as in
            :class:`SoftAlignPosterior`).
        lengths: (K,) frames per demo, for ``tau`` only; default the non-negative entries.
        num_steps: S, for ``tau`` only.
        pseudocount: c >= 0.

    Returns:
        log_step: (K, S) ``log d_s`` (float64 for ``tau``, else the dtype of the counts).

    Raises:
        ValueError: on malformed input, or a step in ``tau`` outside ``1..num_steps``.
    """
    if not isinstance(steps, Tensor) or steps.ndim != 2:
        raise ValueError(f"estimate_step_probs: steps must be a 2-D tensor (tau (K, N) or counts (K, S)); got {_desc(steps)}")
    if not (pseudocount >= 0 and math.isfinite(pseudocount)):
        raise ValueError(f"estimate_step_probs: pseudocount must be finite and >= 0; got {pseudocount}")
    if steps.is_floating_point():
        counts = steps
        if (counts < 0).any() or not torch.isfinite(counts).all():
            raise ValueError("estimate_step_probs: step counts must be finite and >= 0")
    else:
        if num_steps < 1:
            raise ValueError(f"estimate_step_probs: num_steps must be >= 1; got {num_steps}")
        tau = steps.long()
        if lengths is None:
            lengths = (tau >= 0).sum(-1)
        lengths = _check_lengths(lengths, tau.shape[0], tau.shape[1], tau.device, "estimate_step_probs")
        diff = tau[:, 1:] - tau[:, :-1]
        valid = _frame_mask(lengths, tau.shape[1])[:, 1:]
        bad = valid & ((diff < 1) | (diff > num_steps))
        if bad.any():
            k = int(bad.any(-1).nonzero()[0, 0])
            raise ValueError(f"estimate_step_probs: tau of demo {k} has a step outside 1..{num_steps}")
        counts = _step_counts(tau, lengths, num_steps).to(torch.float64)
    counts = counts + pseudocount
    total = counts.sum(-1, keepdim=True)
    S = counts.shape[-1]
    uniform = torch.full_like(counts, 1.0 / S)
    d = torch.where(total > 0, counts / total.clamp_min(torch.finfo(counts.dtype).tiny), uniform)
    return torch.log(d)


def gaussian_nll_cost(
    y: Tensor,
    mean: Tensor,
    *,
    var: Tensor | None = None,
    cov: Tensor | None = None,
    lengths: Tensor | None = None,
    mask: Tensor | None = None,
) -> Tensor:
    """Alignment cost ``C[k, j, t] = -log N(y^k_j | mean_t, Sigma_t)`` (nats).

    ``C = 1/2 (y - mu)^T Sigma^-1 (y - mu) + 1/2 log det(2 pi Sigma)``, computed like
    ``torch.cdist``'s matmul mode: the quadratic form is expanded so that all (j, t)
    pairs come from one batched matmul of per-frame features ``[y^2, y, 1]`` (or
    ``[vec(y y^T), y, 1]`` for a full covariance per step) with per-step weights; ``y``
    and ``mu`` are first centred on the mean of ``mu`` to limit cancellation. Pass as
    ``Sigma`` the observation noise ``Sigma^(y)`` or, to account for the hidden state's
    posterior covariance ``P_t``, the marginal ``Sigma^(y) + P_t``.

    Args:
        y: (K, N_max, D) demo observations (any units; consistent with mean).
        mean: (T, D) or (K, T, D) hidden means ``z_t`` (per demo, e.g. with its drift).
        var: diagonal variances (D,), (T, D) or (K, T, D).
        cov: full covariances (D, D), (T, D, D) or (K, T, D, D), positive definite.
            At most one of var / cov; neither means unit variance.
        lengths: (K,) frames per demo; padded frames get cost 0.
        mask: (K, N_max, D) bool, observed features (diagonal ``var`` only): a missing
            feature is marginalised out (drops from the sum).

    Returns:
        C: (K, N_max, T), dtype of the promoted inputs.

    Raises:
        ValueError: on shapes that do not match, both var and cov, mask with cov.
    """
    if not isinstance(y, Tensor) or y.ndim != 3:
        raise ValueError(f"gaussian_nll_cost: y must be a (K, N, D) tensor; got {_desc(y)}")
    K, N, D = y.shape
    if not isinstance(mean, Tensor) or mean.ndim not in (2, 3) or mean.shape[-1] != D or (mean.ndim == 3 and mean.shape[0] != K):
        raise ValueError(f"gaussian_nll_cost: mean must be (T, {D}) or ({K}, T, {D}); got {_desc(mean)}")
    if var is not None and cov is not None:
        raise ValueError("gaussian_nll_cost: give var (diagonal) or cov (full), not both")
    if mask is not None and cov is not None:
        raise ValueError("gaussian_nll_cost: mask needs a diagonal var (marginalising a full cov per pattern is not supported)")
    dtype = torch.promote_types(y.dtype, mean.dtype)
    for extra in (var, cov):
        if extra is not None:
            dtype = torch.promote_types(dtype, extra.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    y, mean = y.to(dtype), mean.to(dtype)
    T = mean.shape[-2]
    frames = _frame_mask(_check_lengths(lengths, K, N, y.device, "gaussian_nll_cost"), N) if lengths is not None else None
    keep = frames[..., None] if frames is not None else None
    if mask is not None:
        if not isinstance(mask, Tensor) or mask.shape != (K, N, D):
            raise ValueError(f"gaussian_nll_cost: mask must be ({K}, {N}, {D}) bool; got {_desc(mask)}")
        keep = mask.bool() if keep is None else keep & mask.bool()
    offset = mean.mean(dim=-2, keepdim=True)  # (1, D) or (K, 1, D)
    yc, mc = y - offset, mean - offset
    if keep is not None:
        yc = torch.where(keep, yc, torch.zeros((), dtype=dtype, device=y.device))
    log2pi = math.log(2 * math.pi)

    if cov is not None and cov.ndim == 2:  # one shared Sigma = L L^T: whiten, then unit variance
        if cov.shape != (D, D):
            raise ValueError(f"gaussian_nll_cost: cov must be ({D}, {D}), (T, {D}, {D}) or (K, T, {D}, {D}); got {_desc(cov)}")
        L = _cholesky(cov.to(dtype))
        yc = torch.linalg.solve_triangular(L, yc.unsqueeze(-1), upper=False).squeeze(-1)
        mc = torch.linalg.solve_triangular(L, mc.unsqueeze(-1), upper=False).squeeze(-1)
        cov, var = None, None
        extra_const = torch.log(torch.diagonal(L)).sum()  # 1/2 log det Sigma; 2 pi comes below
    else:
        extra_const = None

    if cov is None:
        if var is None:
            var = torch.ones((), dtype=dtype, device=y.device)
        var = torch.as_tensor(var, dtype=dtype, device=y.device)
        if not (var > 0).all():
            raise ValueError("gaussian_nll_cost: var must be > 0")
        if var.ndim not in (0, 1, 2, 3) or (var.ndim >= 1 and var.shape[-1] != D) or (var.ndim == 3 and var.shape[0] != K) or (var.ndim >= 2 and var.shape[-2] != T):
            raise ValueError(f"gaussian_nll_cost: var must be ({D},), ({T}, {D}) or ({K}, {T}, {D}); got {_desc(var)}")
        w, mcb, logvar = torch.broadcast_tensors(1.0 / var, mc, torch.log(var))  # (T, D) or (K, T, D)
        lin = -(w * mcb)
        const = 0.5 * (w * mcb * mcb + logvar + log2pi)  # per (t, d)
        if mask is None:
            feats = torch.cat((yc * yc, yc, torch.ones_like(yc[..., :1])), dim=-1)
            weights = torch.cat((0.5 * w, lin, const.sum(-1, keepdim=True)), dim=-1)
        else:
            feats = torch.cat((yc * yc, yc, keep.to(dtype)), dim=-1)
            weights = torch.cat((0.5 * w, lin, const), dim=-1)
    else:
        if cov.ndim not in (3, 4) or cov.shape[-2:] != (D, D) or cov.shape[-3] != T or (cov.ndim == 4 and cov.shape[0] != K):
            raise ValueError(f"gaussian_nll_cost: cov must be ({D}, {D}), ({T}, {D}, {D}) or ({K}, {T}, {D}, {D}); got {_desc(cov)}")
        L = _cholesky(cov.to(dtype))
        batch = torch.broadcast_shapes(mc.shape[:-1], cov.shape[:-2])  # (T,) or (K, T)
        P = torch.cholesky_inverse(L).expand(*batch, D, D)  # Sigma_t^-1
        mc_full = mc.expand(*batch, D)
        L = L.expand(*batch, D, D)
        Pm = (P @ mc_full.unsqueeze(-1)).squeeze(-1)
        logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        const = 0.5 * ((mc_full * Pm).sum(-1) + logdet + D * log2pi)
        outer = (yc.unsqueeze(-1) * yc.unsqueeze(-2)).flatten(-2)
        feats = torch.cat((outer, yc, torch.ones_like(yc[..., :1])), dim=-1)
        weights = torch.cat((0.5 * P.flatten(-2), -Pm, const.unsqueeze(-1)), dim=-1)
    Cost = feats @ weights.mT  # (K, N, T)
    if extra_const is not None:
        Cost = Cost + extra_const
    if frames is not None:
        Cost = Cost.masked_fill(~frames[..., None], 0.0)
    return Cost


# ----------------------------------------------------------------------------- checks


def _desc(x) -> str:
    if isinstance(x, Tensor):
        return f"tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    return f"{type(x).__name__} {x!r}"


def _cholesky(cov: Tensor) -> Tensor:
    L, info = torch.linalg.cholesky_ex(cov)
    if (info != 0).any():
        raise ValueError("gaussian_nll_cost: cov must be symmetric positive definite")
    return L


def _check_gamma(gamma) -> float:
    gamma = float(gamma)
    if not (gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"gamma must be finite and > 0; got {gamma}")
    return gamma


def _check_lengths(lengths, K: int, N: int, device, name: str) -> Tensor:
    if lengths is None:
        return torch.full((K,), N, dtype=torch.long, device=device)
    lengths = torch.as_tensor(lengths, device=device)
    if lengths.shape != (K,) or lengths.is_floating_point() or lengths.is_complex():
        raise ValueError(f"{name}: lengths must be an integer tensor of shape ({K},); got {_desc(lengths)}")
    lengths = lengths.long()
    if K and (int(lengths.min()) < 1 or int(lengths.max()) > N):
        raise ValueError(f"{name}: lengths must lie in 1..{N}; got {lengths.tolist()}")
    return lengths


def _frame_mask(lengths: Tensor, N: int) -> Tensor:
    """(K, N) bool, True for frames j < N_k."""
    return torch.arange(N, device=lengths.device) < lengths[:, None]


def _boundary(spec, K: int, T: int, C: Tensor, which: str, name: str) -> Tensor:
    """(K, T) start or end cost from a spec (see hard_align)."""
    if isinstance(spec, Tensor):
        cost = spec.to(device=C.device, dtype=C.dtype)
        if cost.shape not in ((T,), (K, T)):
            raise ValueError(f"{name}: {which} cost must have shape ({T},) or ({K}, {T}); got {_desc(spec)}")
        if torch.isnan(cost).any() or (cost == -_INF).any():
            raise ValueError(f"{name}: {which} cost must not contain NaN or -inf")
        return cost.expand(K, T)
    cost = torch.zeros((K, T), dtype=C.dtype, device=C.device)
    t = torch.arange(T, device=C.device)
    if isinstance(spec, str) and spec == "free":
        return cost
    if isinstance(spec, str) and spec == "fixed":
        allowed = t == (0 if which == "start" else T - 1)
    elif isinstance(spec, int) and not isinstance(spec, bool) and spec >= 1:
        allowed = t < spec if which == "start" else t >= T - spec
    else:
        raise ValueError(f"{name}: {which} must be 'fixed', 'free', an int window >= 1 or a cost tensor; got {spec!r}")
    return cost.masked_fill(~allowed, _INF)


def _support(cost: Tensor) -> tuple[Tensor, Tensor]:
    """First and last t with finite cost, (K,) each (first = T when none)."""
    T = cost.shape[-1]
    fin = torch.isfinite(cost)
    first = torch.where(fin.any(-1), fin.int().argmax(-1), T)
    last = T - 1 - fin.flip(-1).int().argmax(-1)
    return first, last


def _floor(x: Tensor) -> Tensor:
    """floor as long. (torch.floor / ceil of a small tensor can take milliseconds when
    torch runs several threads on a busy machine; truncation does not.)"""
    i = x.long()
    return i - (i > x).long()


def _prepare(C, log_step, lengths, start, end, band, band_center, name: str) -> _Problem:
    coff = None
    if isinstance(C, BandedCost):
        V, coff, T = C.values, C.start, int(C.T)
        if not isinstance(V, Tensor) or V.ndim != 3 or V.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name}: BandedCost.values must be a float32/float64 tensor (K, N_max, W); got {_desc(V)}")
        K, N, W = V.shape
        if min(K, N, W) < 1 or W > T:
            raise ValueError(f"{name}: BandedCost.values must be non-empty with W <= T = {T}; got shape {tuple(V.shape)}")
        if not isinstance(coff, Tensor) or coff.shape != (K, N) or coff.is_floating_point():
            raise ValueError(f"{name}: BandedCost.start must be an integer tensor ({K}, {N}); got {_desc(coff)}")
        coff = coff.to(device=V.device, dtype=torch.long).contiguous()
        if K and (int(coff.min()) < 0 or int(coff.max()) > T - W):
            raise ValueError(f"{name}: BandedCost.start must lie in 0..T-W = {T - W}; got {int(coff.min())}..{int(coff.max())}")
        C = V
    else:
        if not isinstance(C, Tensor) or C.ndim != 3 or C.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name}: C must be a float32/float64 tensor (K, N_max, T); got {_desc(C)}")
        K, N, T = C.shape
        if min(K, N, T) < 1:
            raise ValueError(f"{name}: C must be non-empty; got shape {tuple(C.shape)}")
    log_step = torch.as_tensor(log_step, dtype=C.dtype, device=C.device)
    if log_step.ndim == 1:
        log_step = log_step.expand(K, -1)
    if log_step.ndim != 2 or log_step.shape[0] != K or not 1 <= log_step.shape[1] <= 127:
        raise ValueError(f"{name}: log_step must be (S,) or ({K}, S) with 1 <= S <= 127; got {_desc(log_step)}")
    if torch.isnan(log_step).any() or (log_step == _INF).any():
        raise ValueError(f"{name}: log_step must not contain NaN or +inf")
    S = log_step.shape[1]
    lengths = _check_lengths(lengths, K, N, C.device, name)
    b0 = _boundary(start, K, T, C, "start", name)
    bend = _boundary(end, K, T, C, "end", name)

    # Admissible rows: reachable from the start support with steps 1..S, able to reach
    # the end support, inside the band. A superset of the cells of finite R is enough.
    j = torch.arange(N, device=C.device)[None, :]
    n = lengths[:, None]
    a0, e0 = _support(b0.detach())
    a1, e1 = _support(bend.detach())
    lo = torch.maximum(a0[:, None] + j, a1[:, None] - (n - 1 - j) * S)
    hi = torch.minimum(e0[:, None] + j * S, e1[:, None] - (n - 1 - j)) + 1
    if band is not None:
        if isinstance(band, bool) or not isinstance(band, int) or band < 0:
            raise ValueError(f"{name}: band must be an int >= 0 (half-width in hidden steps); got {band!r}")
        if band_center is None:
            center = j * ((T - 1) / (n - 1).clamp_min(1).to(torch.float64))
        else:
            if not isinstance(band_center, Tensor) or band_center.shape != (K, N):
                raise ValueError(f"{name}: band_center must be a ({K}, {N}) tensor; got {_desc(band_center)}")
            center = band_center.to(device=C.device, dtype=torch.float64)
        lo = torch.maximum(lo, -_floor(band - center))  # ceil(center - band)
        hi = torch.minimum(hi, _floor(center + band) + 1)
    elif band_center is not None:
        raise ValueError(f"{name}: band_center given without band")
    if coff is not None:  # only the stored cells
        lo = torch.maximum(lo, coff)
        hi = torch.minimum(hi, coff + C.shape[-1])
    rows = j < n
    lo = torch.where(rows, lo.clamp(0, T), 0)
    hi = torch.where(rows, hi.clamp(0, T), 0)
    spec = lambda v: "tensor" if isinstance(v, Tensor) else repr(v)  # noqa: E731
    desc = f"T = {T} hidden steps, steps 1..{S}, start={spec(start)}, end={spec(end)}, band={band}"
    if coff is not None:
        desc += f", banded storage of {C.shape[-1]} cells per row"
    prob = _Problem(C, log_step, b0, bend, lengths, lo.contiguous(), hi.contiguous(), desc, coff, T)
    empty = (rows & (hi <= lo)).any(-1)
    if empty.any():
        _raise_infeasible(empty, prob, name)
    return prob


def _raise_infeasible(bad: Tensor, prob: _Problem, name: str):
    ks = bad.nonzero().flatten().tolist()
    raise ValueError(
        f"{name}: demo(s) {ks} (N_k = {prob.lengths[bad].tolist()}) have no admissible alignment with {prob.desc} "
        f"(e.g. N_k > T, a fixed end beyond (N_k - 1) * S steps, forbidden steps or infinite costs)"
    )


def _check_feasible(cost: Tensor, prob: _Problem, name: str) -> None:
    if torch.isnan(cost).any():
        ks = torch.isnan(cost).nonzero().flatten().tolist()
        raise ValueError(f"{name}: the cost of demo(s) {ks} is NaN: C or the boundary costs contain NaN")
    bad = torch.isinf(cost)
    if bad.any():
        _raise_infeasible(bad.to(prob.lengths.device), prob, name)


def _step_counts(tau: Tensor, lengths: Tensor, S: int) -> Tensor:
    """(K, S) long, number of steps tau_j - tau_{j-1} = s within each demo."""
    diff = tau[:, 1:] - tau[:, :-1]
    valid = _frame_mask(lengths, tau.shape[1])[:, 1:]
    s = torch.arange(1, S + 1, device=tau.device)
    return ((diff[..., None] == s) & valid[..., None]).sum(1)


def _use_kernel(C: Tensor, backend: str) -> bool:
    if backend not in ("auto", "kernel", "torch"):
        raise ValueError(f"backend must be 'auto', 'kernel' or 'torch'; got {backend!r}")
    if backend == "torch":
        return False
    ok = C.device.type == "cpu" and _align_kernels.load() is not None
    if backend == "kernel" and not ok:
        raise ValueError("backend='kernel' needs CPU tensors and a working C compiler (see heli_torch.inference._align_kernels)")
    return ok


# ----------------------------------------------------------------------------- torch path


def _masked_cost(prob: _Problem) -> Tensor:
    """C with +inf outside the admissible rows [lo, hi) (and on padded frames)."""
    T = prob.C.shape[-1]
    t = torch.arange(T, device=prob.C.device)
    inside = (t >= prob.lo[..., None]) & (t < prob.hi[..., None])
    return prob.C.detach().masked_fill(~inside, _INF)


def _shifted(Rpad: Tensor, S: int, T: int, nl: Tensor) -> Tensor:
    """(K, S, T) candidates ``R[j-1, t-s] - log d_s`` from a left-padded row (K, S+T...)."""
    return torch.stack([Rpad[:, S - s : S - s + T] + nl[:, s - 1, None] for s in range(1, S + 1)], dim=1)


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
    T = prob.T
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


# ----------------------------------------------------------------------------- kernel path


def _ptr(x: Tensor, k: int) -> int:
    return x.data_ptr() + k * x.stride(0) * x.element_size()


_POOL: ThreadPoolExecutor | None = None


def _per_demo(fn, prob: _Problem) -> list:
    """fn(k) for every demo, in up to torch.get_num_threads() threads (ctypes releases the GIL)."""
    global _POOL
    K = prob.C.shape[0]
    workers = min(K, max(1, torch.get_num_threads()))
    if workers == 1 or prob.C[0].numel() * K < 100_000:  # small: threads cost more than they give
        return [fn(k) for k in range(K)]
    if _POOL is None or _POOL._max_workers < workers:
        _POOL = ThreadPoolExecutor(max(workers, os.cpu_count() or 1), thread_name_prefix="heli_align")
    groups = [range(i, K, workers) for i in range(workers)]  # demo k runs in group k % workers
    parts = list(_POOL.map(lambda g: [fn(k) for k in g], groups))
    return [parts[k % workers][k // workers] for k in range(K)]


def _kernel_inputs(prob: _Problem):
    C = prob.C.detach()
    C = C if C.stride(-1) == 1 else C.contiguous()
    nl = (-prob.log_step.detach()).contiguous()
    lib = _align_kernels.load()
    sfx = "f64" if C.dtype == torch.float64 else "f32"
    return lib, sfx, C, nl, [int(n) for n in prob.lengths.tolist()]


def _hard_kernel(prob: _Problem) -> tuple[Tensor, Tensor]:
    lib, sfx, C, nl, ns = _kernel_inputs(prob)
    fn = getattr(lib, f"hard_dp_{sfx}")
    K, N, W = C.shape  # W = T for dense storage
    T = prob.T
    S = nl.shape[1]
    b0, bend = prob.b0.detach().contiguous(), prob.bend.detach().contiguous()
    tau = torch.full((K, N), -1, dtype=torch.long, device=C.device)
    choice = torch.empty((K, N, W), dtype=torch.int8, device=C.device)
    buf = C.new_empty((K, 2 * (S + T)))
    lo, hi = prob.lo, prob.hi
    coff = prob.coff

    def run(k):
        return fn(_ptr(C, k), C.stride(1), 0 if coff is None else _ptr(coff, k), ns[k], T, S, _ptr(nl, k),
                  _ptr(b0, k), _ptr(bend, k), _ptr(lo, k), _ptr(hi, k), _ptr(buf, k), _ptr(choice, k), W,
                  _ptr(tau, k))  # fmt: skip

    cost = torch.tensor(_per_demo(run, prob), dtype=C.dtype, device=C.device)
    return tau, cost


def _soft_forward(prob: _Problem, gamma: float, use_kernel: bool) -> tuple[Tensor, Tensor]:
    """Rs (K, N, T + 2S): the soft-DP table, each row shifted by its minimum,
    ``Rs[j] = R[j] - O_j`` with ``O_j = sum_{i<=j} delta[i]`` (float32 keeps the local
    precision of long demos), data at [..., S:S+T], +inf elsewhere; delta (K, N)."""
    if not use_kernel:
        return _soft_forward_torch(prob, gamma)
    lib, sfx, C, nl, ns = _kernel_inputs(prob)
    fn = getattr(lib, f"soft_forward_{sfx}")
    K, N, T = C.shape
    S = nl.shape[1]
    b0 = prob.b0.detach().contiguous()
    R = C.new_full((K, N, T + 2 * S), _INF)
    delta = C.new_zeros((K, N))
    work = C.new_empty((K, 2 * T))
    lo, hi = prob.lo, prob.hi
    _per_demo(lambda k: fn(_ptr(C, k), C.stride(1), ns[k], T, S, _ptr(nl, k), _ptr(b0, k), gamma,
                           _ptr(lo, k), _ptr(hi, k), _ptr(R, k), R.stride(1), _ptr(delta, k), _ptr(work, k)), prob)  # fmt: skip
    return R, delta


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
    lib, sfx, C, nl, ns = _kernel_inputs(prob)
    fn = getattr(lib, f"soft_backward_{sfx}")
    K, N, T = C.shape
    S = nl.shape[1]
    E = C.new_zeros((K, N, T + 2 * S))
    E[torch.arange(K, device=E.device), prob.lengths - 1, S : S + T] = p_end
    counts = C.new_zeros((K, S))
    work = C.new_empty((K, T + S))
    lo, hi = prob.lo, prob.hi
    _per_demo(lambda k: fn(_ptr(C, k), C.stride(1), ns[k], T, S, _ptr(nl, k), gamma, _ptr(lo, k), _ptr(hi, k),
                           _ptr(R, k), _ptr(delta, k), _ptr(E, k), R.stride(1), _ptr(counts, k), _ptr(work, k)), prob)  # fmt: skip
    return E, counts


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
