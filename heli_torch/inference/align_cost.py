"""Alignment costs: the Gaussian negative log-likelihood of every demo frame at every
hidden step, ``C[k, j, t] = -log N(y^k_j | mean_t, Sigma_t)``, as one batched matmul.

(The trajectory learner's own cost, with the drift and the chordal attitude metric, is
:func:`heli_torch.inference.alignment_cost.alignment_cost`.)
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._align_problem import _check_lengths, _desc, _frame_mask

__all__ = ["gaussian_nll_cost"]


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


def _cholesky(cov: Tensor) -> Tensor:
    L, info = torch.linalg.cholesky_ex(cov)
    if (info != 0).any():
        raise ValueError("gaussian_nll_cost: cov must be symmetric positive definite")
    return L
