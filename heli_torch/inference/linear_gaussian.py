"""The linear-Gaussian state-space model of the E-step and the pieces every smoother shares.

For t = 0..T-1 and tangent size n (see :mod:`heli_torch.inference.kalman`)::

    dx_0     ~ N(m0, P0)
    dx_{t+1} = F_t dx_t + c_t + w_t,      w_t ~ N(0, Q_t)          t = 0..T-2
    y_t      = H_t dx_t + e_t + v_t,      v_t ~ N(0, R_t)          K rows per t

:class:`LinearGaussianSSM` holds it, :class:`SmootherResult` the posterior moments;
``_prepare`` validates a model against its observations, gives every per-time tensor a
time dim and makes masked rows inert. The sequential smoothers
(:mod:`heli_torch.inference.kalman`) and the parallel one
(:mod:`heli_torch.inference.parallel_kalman`) both import from here, so neither
imports the other's module at load time.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["LinearGaussianSSM", "SmootherResult"]

_LOG_2PI = math.log(2.0 * math.pi)


class LinearGaussianSSM(NamedTuple):
    """A time-varying linear-Gaussian model in a tangent space (module docstring).

    Attributes (``*B`` batch dims broadcast; a time dim of size 1 broadcasts too):
        F: (*B, T-1, n, n) transition Jacobians, dx_t -> dx_{t+1}.
        c: (*B, T-1, n) transition offsets (the nominal's one-step defect).
        Q: (*B, T-1, n, n) process-noise covariances (the paper's Sigma^(z),
            Sigma^(beta), Sigma^(delta) blocks), positive definite.
        H: (*B, T, K, n) observation Jacobians.
        e: (*B, T, K) observation offsets (predicted observation at the nominal).
        R: (*B, T, K, K) observation-noise covariances (Sigma^(y), Sigma^(rho)),
            positive definite.
        m0: (*B, n) prior mean of dx_0.
        P0: (*B, n, n) prior covariance of dx_0, positive definite.
    """

    F: Tensor
    c: Tensor
    Q: Tensor
    H: Tensor
    e: Tensor
    R: Tensor
    m0: Tensor
    P0: Tensor


class SmootherResult(NamedTuple):
    """Posterior moments of dx given all observations.

    Attributes:
        mean: (*B, T, n) E[dx_t | y].
        cov: (*B, T, n, n) Cov(dx_t | y).
        cross_cov: (*B, T-1, n, n) Cov(dx_{t+1}, dx_t | y), the pairwise marginals
            the M-step needs.
        filtered_mean: (*B, T, n) E[dx_t | y_0..y_t].
        filtered_cov: (*B, T, n, n) Cov(dx_t | y_0..y_t).
        log_likelihood: (*B,) log p(y) (nats), by the prediction-error decomposition.
        ok: (*B,) bool, False where a Cholesky or LU factorisation failed (the
            outputs of that batch element are then not to be trusted).
    """

    mean: Tensor
    cov: Tensor
    cross_cov: Tensor
    filtered_mean: Tensor
    filtered_cov: Tensor
    log_likelihood: Tensor
    ok: Tensor


class _Prepared(NamedTuple):
    """Validated model with time dims, masking applied, vectors as columns."""

    F: Tensor  # (*b, T-1|1, n, n)
    c: Tensor  # (*b, T-1|1, n, 1)
    Q: Tensor  # (*b, T-1|1, n, n)
    H: Tensor  # (*b, T|1, K, n)   masked rows zero
    e: Tensor  # (*b, T|1, K, 1)   masked rows zero
    R: Tensor  # (*b, T|1, K, K)   masked rows/cols identity
    m0: Tensor  # (*b, n, 1)
    P0: Tensor  # (*b, n, n)
    y: Tensor  # (*B, T, K, 1)    masked rows zero
    count: Tensor  # (*B, T) observed rows per t
    batch: torch.Size


def small_matmul(A: Tensor, B: Tensor) -> Tensor:
    """``A @ B`` for a tiny inner size (the 3x3 attitude blocks): a sum of broadcast
    products, several times faster than batched matmul over many tiny matrices (a
    larger inner size uses matmul)."""
    if A.shape[-1] > 4:
        return A @ B
    out = A[..., :, 0, None] * B[..., 0, None, :]
    for j in range(1, A.shape[-1]):
        out = out + A[..., :, j, None] * B[..., j, None, :]
    return out


def _sym(X: Tensor) -> Tensor:
    return (X + X.mT).mul_(0.5)


def _with_time(name: str, x: Tensor, rows: int, cols: int | None, steps: int) -> Tensor:
    """Check ``x`` is ``(..., [time,] rows[, cols])`` and give it a time dim."""
    core = 1 if cols is None else 2
    shape = (rows,) if cols is None else (rows, cols)
    if not isinstance(x, Tensor) or x.ndim < core or tuple(x.shape[-core:]) != shape:
        got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{name}: expected shape (*B, T', {', '.join(map(str, shape))}), got {got}")
    if x.ndim == core:
        x = x.unsqueeze(0)
    if x.shape[-core - 1] not in (1, steps):
        raise ValueError(f"{name}: time dim must be {steps} or 1, got {x.shape[-core - 1]}")
    return x


def _prepare(model: LinearGaussianSSM, y: Tensor, mask: Tensor | None) -> _Prepared:
    if not isinstance(model, LinearGaussianSSM):
        raise ValueError(f"model: expected a LinearGaussianSSM, got {type(model).__name__}")
    if not isinstance(y, Tensor) or y.ndim < 2 or y.shape[-2] < 1:
        raise ValueError(f"y: expected shape (*B, T, K) with T >= 1, got {getattr(y, 'shape', y)}")
    T, K = y.shape[-2], y.shape[-1]
    if mask is not None and (not isinstance(mask, Tensor) or mask.ndim < 2 or tuple(mask.shape[-2:]) != (T, K)):
        raise ValueError(f"mask: expected shape (*B, {T}, {K}) of bools, got {getattr(mask, 'shape', mask)}")
    if model.m0.ndim < 1:
        raise ValueError("m0: expected shape (*B, n)")
    n = model.m0.shape[-1]
    if model.P0.ndim < 2 or tuple(model.P0.shape[-2:]) != (n, n):
        raise ValueError(f"P0: expected shape (*B, {n}, {n}), got {tuple(model.P0.shape)}")
    F = _with_time("F", model.F, n, n, T - 1)
    c = _with_time("c", model.c, n, None, T - 1).unsqueeze(-1)
    Q = _with_time("Q", model.Q, n, n, T - 1)
    H = _with_time("H", model.H, K, n, T)
    e = _with_time("e", model.e, K, None, T).unsqueeze(-1)
    R = _with_time("R", model.R, K, K, T)
    m0, P0 = model.m0.unsqueeze(-1), model.P0
    dtype = torch.promote_types(y.dtype, F.dtype)
    if not dtype.is_floating_point:
        raise ValueError(f"y: expected a floating-point dtype, got {dtype}")
    F, c, Q, H, e, R, m0, P0 = (t.to(dtype) for t in (F, c, Q, H, e, R, m0, P0))
    y = y.to(dtype).unsqueeze(-1)
    try:
        batch = torch.broadcast_shapes(
            y.shape[:-3], F.shape[:-3], c.shape[:-3], Q.shape[:-3], H.shape[:-3],
            e.shape[:-3], R.shape[:-3], m0.shape[:-2], P0.shape[:-2],
            () if mask is None else mask.shape[:-2],
        )  # fmt: skip
    except RuntimeError as err:
        raise ValueError(f"model, y, mask: batch dims do not broadcast ({err})") from None
    H, e, R, y, count = _apply_mask(H, e, R, y, mask)
    y = y.expand(*batch, T, K, 1)
    return _Prepared(F, c, Q, H, e, R, m0, P0, y, count.expand(*batch, T), batch)


def _apply_mask(H: Tensor, e: Tensor, R: Tensor, y: Tensor, mask: Tensor | None):
    """Make masked rows inert: ``H (..., K, n)``, ``e, y (..., K, 1)`` rows zeroed,
    ``R (..., K, K)`` rows and columns replaced by the identity's. Returns them and the
    number of observed rows ``(...)``."""
    if mask is None:
        return H, e, R, y, torch.full(y.shape[:-2], float(y.shape[-2]), dtype=y.dtype, device=y.device)
    mask = mask.to(torch.bool)
    mf = mask.to(y.dtype).unsqueeze(-1)  # (..., K, 1)
    y = torch.where(mask.unsqueeze(-1), y, torch.zeros((), dtype=y.dtype, device=y.device))
    R = R * (mf * mf.mT) + torch.diag_embed(1.0 - mf.squeeze(-1))
    return H * mf, e * mf, R, y, mf.sum((-2, -1))


def _at(x: Tensor, t: int) -> Tensor:
    """Time slice ``t`` of a per-time tensor ``(..., T|1, a, b)`` (size 1 broadcasts)."""
    return x[..., t if x.shape[-3] > 1 else 0, :, :]


def _gaussian_loglik(r: Tensor, L: Tensor, count: Tensor) -> Tensor:
    """log N(r; 0, S) for ``r (..., K, 1)`` with ``S = L L^T``, ``count`` observed rows
    (masked rows carry r = 0 and a unit block of L, so they add exactly 0)."""
    w = torch.linalg.solve_triangular(L, r, upper=False)
    quad = (w * w).sum((-2, -1))
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (quad + logdet + count * _LOG_2PI)


def _cholesky(S: Tensor) -> tuple[Tensor, Tensor]:
    """Lower Cholesky factor of ``S`` (only its lower triangle is read, so no
    symmetrisation is needed) and a bool ``ok`` per matrix."""
    L, info = torch.linalg.cholesky_ex(S)
    return L, info == 0


def _cholesky_rounded(S: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`_cholesky` of a covariance that is positive semi-definite in exact
    arithmetic but may not be after rounding (a predicted covariance ``F P F^T + Q``
    whose P came from the covariance-form update ``P - W^T W``: in float32 its
    smallest eigenvalues come out at -1e-6 against a largest of 2, six roundings of
    the largest). Where the plain factorisation fails, ``S + delta I`` is factorised,
    ``delta = 8 n eps max_i S_ii``, at most 3 times with delta 100x larger each time: a
    change at the rounding level of S, which the factor is used to solve against (the
    RTS gain). ``ok`` is False only where even the largest delta failed."""
    L, info = torch.linalg.cholesky_ex(S)
    ok = info == 0
    if bool(ok.all()):
        return L, ok
    n = S.shape[-1]
    scale = torch.diagonal(S, dim1=-2, dim2=-1).abs().amax(-1, keepdim=True)[..., None]
    eye = torch.eye(n, dtype=S.dtype, device=S.device)
    delta = 8 * n * torch.finfo(S.dtype).eps
    for _ in range(3):
        bad = ~ok
        L2, info2 = torch.linalg.cholesky_ex(S + (delta * scale) * eye)
        fix = bad & (info2 == 0)
        L = torch.where(fix[..., None, None], L2, L)
        ok = ok | fix
        if bool(ok.all()):
            break
        delta *= 100
    return L, ok
