"""M-step helpers: closed-form noise-covariance updates from smoothed moments.

Section 3 of the paper: with the time alignment tau fixed, the covariances Sigma^(.)
are learned by EM, the E-step being the (extended) Kalman smoother. With the
smoothed moments mu_t = E[dx_t | y], P_t = Cov(dx_t | y) and the cross-covariances
C_t = Cov(dx_{t+1}, dx_t | y) of a (linearised) :class:`LinearGaussianSSM`, the
expected sufficient statistics are

    E[w_t w_t^T] = D_t ( (mu_{t+1} - F_t mu_t - c_t)(mu_{t+1} - F_t mu_t - c_t)^T
                         + P_{t+1} - F_t C_t^T - C_t F_t^T + F_t P_t F_t^T ) D_t^T
    E[v_t v_t^T] = (y_t - H_t mu_t - e_t)(y_t - H_t mu_t - e_t)^T + H_t P_t H_t^T
    E[u u^T]     = (mu_0 - m0)(mu_0 - m0)^T + P_0

(w_t = D_t (dx_{t+1} - F_t dx_t - c_t) the process noise, D_t = I unless the
extended smoother gives its ``noise_map``; v_t the observation noise, its masked rows
and columns zero). The expected complete-data log-likelihood is

    E[log p(dx, y)] = -1/2 sum_t [tr(Q^{-1} E[w_t w_t^T]) + log|2 pi Q|]
                      -1/2 sum_t [tr(R_t^{-1} E[v_t v_t^T]) + log|2 pi R_t|]   (observed rows)
                      -1/2 [tr(P0^{-1} E[u u^T]) + log|2 pi P0|]

and its maximisers over a time-shared Q and R are the time averages of the
statistics (per observed row for R). Diagonal by default; ``groups`` ties entries
(e.g. one Sigma^(delta) for every demo's drift, one Sigma^(y) for every demo).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .kalman import LinearGaussianSSM, SmootherResult, _cholesky, _prepare

__all__ = [
    "NoiseStatistics",
    "noise_statistics",
    "update_process_noise",
    "update_observation_noise",
    "expected_log_likelihood",
]

_LOG_2PI = math.log(2.0 * math.pi)


class NoiseStatistics(NamedTuple):
    """Expected outer products of the noise terms under the smoothed posterior.

    Attributes:
        process: (*B, T-1, n, n) E[w_t w_t^T].
        observation: (*B, T, K, K) E[v_t v_t^T], zero in unobserved rows/columns.
        observed: (*B, T, K) 1.0 where observed, else 0.0.
        initial: (*B, n, n) E[(dx_0 - m0)(dx_0 - m0)^T].
    """

    process: Tensor
    observation: Tensor
    observed: Tensor
    initial: Tensor


def noise_statistics(
    result: SmootherResult,
    model: LinearGaussianSSM,
    y: Tensor,
    mask: Tensor | None = None,
    noise_map: Tensor | None = None,
) -> NoiseStatistics:
    """Expected sufficient statistics (module docstring), batched over t.

    Args:
        result: the smoother's posterior for ``model``, ``y``, ``mask``.
        model: the (linearised) model that was smoothed.
        y: (*B, T, K) observations; mask: optional (*B, T, K) bool.
        noise_map: optional (*B, T-1, n, n) D_t (``ExtendedSmootherResult.noise_map``).

    Returns:
        :class:`NoiseStatistics`.
    """
    p = _prepare(model, y, mask)
    mu = result.mean.unsqueeze(-1)
    P = result.cov
    n = mu.shape[-2]
    Fmu = p.F @ mu[..., :-1, :, :]
    d = mu[..., 1:, :, :] - Fmu - p.c
    FC = p.F @ result.cross_cov.mT  # F C^T
    FPF = p.F @ P[..., :-1, :, :] @ p.F.mT
    Sw = d @ d.mT + P[..., 1:, :, :] - FC - FC.mT + FPF
    if noise_map is not None:
        Sw = noise_map @ Sw @ noise_map.mT
    r = p.y - p.H @ mu - p.e  # masked rows: y, H, e are zero there -> r = 0
    Sv = r @ r.mT + p.H @ P @ p.H.mT
    if mask is None:
        observed = torch.ones_like(p.y.squeeze(-1))
    else:
        observed = mask.to(p.y.dtype).expand(p.y.shape[:-1])
    u = mu[..., 0, :, :] - p.m0
    S0 = u @ u.mT + P[..., 0, :, :]
    sym = lambda X: 0.5 * (X + X.mT)  # noqa: E731
    return NoiseStatistics(sym(Sw), sym(Sv), observed, sym(S0.expand(*mu.shape[:-3], n, n)))


def _diag_update(num: Tensor, den: Tensor, groups: Tensor | None, previous: Tensor | None, floor: float) -> Tensor:
    """Diagonal ``num / den`` per entry (summed within ``groups``), floored; entries
    with no data keep ``previous`` (or 1)."""
    if groups is not None:
        if groups.ndim != 1 or groups.shape[0] != num.shape[-1]:
            raise ValueError(f"groups: expected shape ({num.shape[-1]},) of group ids, got {tuple(groups.shape)}")
        g = int(groups.max()) + 1
        zeros = num.new_zeros(*num.shape[:-1], g)
        num = zeros.index_add(-1, groups, num).index_select(-1, groups)
        den = zeros.index_add(-1, groups, den.expand(num.shape)).index_select(-1, groups)
    val = num / den.clamp_min(torch.finfo(num.dtype).tiny)
    fallback = torch.ones_like(val) if previous is None else torch.diagonal(previous, dim1=-2, dim2=-1).expand(val.shape)
    val = torch.where(den > 0, val, fallback)
    return torch.diag_embed(val.clamp_min(floor))


def _full_update(S: Tensor, shrinkage: float, floor: float) -> Tensor:
    """Shrink towards the diagonal, ``(1 - s) S + s diag(S)``, then floor the
    eigenvalues at ``floor``."""
    if not 0.0 <= shrinkage <= 1.0:
        raise ValueError(f"shrinkage: expected a value in [0, 1], got {shrinkage}")
    diag = torch.diag_embed(torch.diagonal(S, dim1=-2, dim2=-1))
    S = (1.0 - shrinkage) * S + shrinkage * diag
    if floor > 0:
        lam, V = torch.linalg.eigh(S)
        S = V @ torch.diag_embed(lam.clamp_min(floor)) @ V.mT
    return 0.5 * (S + S.mT)


def update_process_noise(
    stats: NoiseStatistics,
    diagonal: bool = True,
    groups: Tensor | None = None,
    floor: float = 0.0,
    shrinkage: float = 0.0,
) -> Tensor:
    """Closed-form M-step for a time-shared process noise:
    ``Q = 1/(T-1) sum_t E[w_t w_t^T]`` (its diagonal when ``diagonal``).

    Args:
        stats: from :func:`noise_statistics`.
        diagonal: keep only the diagonal (the paper's diagonal Sigma's).
        groups: optional (n,) int64 group id per tangent entry; entries sharing an id
            share one variance (the average over the group). Diagonal only.
        floor: lower bound on the variances (diagonal) or eigenvalues (full).
        shrinkage: full only, weight in [0, 1] of the diagonal target.

    Returns:
        Q: (*B, 1, n, n), ready for :class:`LinearGaussianSSM` (time dim 1).
    """
    Sw = stats.process
    if Sw.shape[-3] == 0:
        raise ValueError("stats: process statistics are empty (T = 1)")
    if diagonal:
        num = torch.diagonal(Sw, dim1=-2, dim2=-1).sum(-2)
        den = torch.full_like(num[..., :1], float(Sw.shape[-3]))
        return _diag_update(num, den, groups, None, floor).unsqueeze(-3)
    if groups is not None:
        raise ValueError("groups: only supported with diagonal=True")
    return _full_update(Sw.mean(-3), shrinkage, floor).unsqueeze(-3)


def update_observation_noise(
    stats: NoiseStatistics,
    diagonal: bool = True,
    groups: Tensor | None = None,
    floor: float = 0.0,
    shrinkage: float = 0.0,
    previous: Tensor | None = None,
) -> Tensor:
    """Closed-form M-step for a time-shared observation noise, per observed row:
    ``R_jj = sum_t o_tj E[v_tj^2] / sum_t o_tj`` (o the observed mask).

    Full R uses the pairwise available-case average
    ``R_ij = sum_t o_ti o_tj E[v_ti v_tj] / sum_t o_ti o_tj`` (deviation: the exact
    M-step for a full R with missing rows would also impute the missing rows; this
    equals it when nothing is masked).

    Args:
        stats: from :func:`noise_statistics`.
        diagonal, groups, floor, shrinkage: as :func:`update_process_noise` (groups
            tie rows, e.g. the same state value seen by every demo).
        previous: optional (..., K, K) R whose diagonal is kept for rows never
            observed (else 1).

    Returns:
        R: (*B, 1, K, K).
    """
    o = stats.observed
    if diagonal:
        num = torch.diagonal(stats.observation, dim1=-2, dim2=-1).sum(-2)
        den = o.sum(-2)
        if previous is not None:
            previous = previous.squeeze(-3) if previous.ndim >= 3 and previous.shape[-3] == 1 else previous
        return _diag_update(num, den, groups, previous, floor).unsqueeze(-3)
    if groups is not None:
        raise ValueError("groups: only supported with diagonal=True")
    pair = (o.unsqueeze(-1) * o.unsqueeze(-2)).sum(-3)
    S = stats.observation.sum(-3) / pair.clamp_min(1.0)
    K = S.shape[-1]
    eye = torch.eye(K, dtype=S.dtype, device=S.device)
    S = torch.where(pair > 0, S, eye)
    return _full_update(S, shrinkage, floor).unsqueeze(-3)


def _trace_and_logdet(Sigma: Tensor, S: Tensor) -> tuple[Tensor, Tensor]:
    """``tr(Sigma^{-1} S)`` and ``log|Sigma|`` by one Cholesky factorisation."""
    L, _ = _cholesky(Sigma)
    tr = torch.diagonal(torch.cholesky_solve(S, L), dim1=-2, dim2=-1).sum(-1)
    return tr, 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


def expected_log_likelihood(stats: NoiseStatistics, Q: Tensor, R: Tensor, P0: Tensor) -> Tensor:
    """Expected complete-data log-likelihood E[log p(dx, y)] (module docstring).

    Args:
        stats: from :func:`noise_statistics`.
        Q: process noise broadcastable to (*B, T-1, n, n) (w's covariance: the
            original Q, not D^-1 Q D^-T, when a noise map was used).
        R: observation noise broadcastable to (*B, T, K, K).
        P0: (*B, n, n) prior covariance.

    Returns:
        (*B,) nats.
    """
    n = stats.initial.shape[-1]
    out = 0.0
    if stats.process.shape[-3] > 0:
        tr, ld = _trace_and_logdet(Q, stats.process)
        out = out - 0.5 * (tr + ld + n * _LOG_2PI).expand(stats.process.shape[:-2]).sum(-1)
    o = stats.observed
    # unobserved rows/columns of R become the identity's: they add 0 (as in the smoother)
    Rm = R * (o.unsqueeze(-1) * o.unsqueeze(-2)) + torch.diag_embed(1.0 - o)
    tr, ld = _trace_and_logdet(Rm, stats.observation)
    out = out - 0.5 * (tr + ld + o.sum(-1) * _LOG_2PI).sum(-1)
    tr, ld = _trace_and_logdet(P0, stats.initial)
    return out - 0.5 * (tr + ld + n * _LOG_2PI)
