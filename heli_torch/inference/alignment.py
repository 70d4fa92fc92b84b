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

import torch
from torch import Tensor

from ._align_problem import (
    BandedCost as BandedCost,
    _check_lengths,
    _desc,
    _frame_mask,
    _prepare as _prepare,
    _step_counts,
)
from .align_cost import gaussian_nll_cost as gaussian_nll_cost
from .align_hard import AlignResult as AlignResult, hard_align as hard_align
from .align_soft import (
    SoftAlignPosterior as SoftAlignPosterior,
    soft_align as soft_align,
    soft_alignment_posterior as soft_alignment_posterior,
)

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
