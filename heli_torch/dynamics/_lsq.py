r"""Least-squares machinery of :mod:`.identify`: window kernels, ridge solve, and the
score covariance ("meat" of the sandwich) of overlapping-window regressions.

Shapes: ``K`` episodes, ``M`` windows (samples) per episode, ``r`` equations per
sample, ``P`` parameters: ``X (K, M, r, P)``, ``Y (K, M, r)``, ``valid (K, M)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

KERNELS = ("box", "savgol")


def kernel_weights(kind: str, k: int, dtype=torch.float64, device=None) -> Tensor:
    """Weights ``w (k,)`` over ``k`` consecutive intervals, ``sum w = 1``.

    ``box``: ``1/k`` (the difference ``(x_{t+k} - x_t) / (k h)``). ``savgol``:
    ``w_j ∝ (j+1)(k-j)``, exactly the order-2 Savitzky-Golay derivative over the
    ``k+1`` frames, ``sum_i c_i x_i = sum_j w_j (x_{j+1} - x_j) / h``.
    """
    if k < 1:
        raise ValueError(f"window must be >= 1 interval, got {k}")
    j = torch.arange(k, dtype=dtype, device=device)
    if kind == "box":
        w = torch.ones(k, dtype=dtype, device=device)
    elif kind == "savgol":
        w = (j + 1) * (k - j)
    else:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kind!r}")
    return w / w.sum()


def smoothing_weights(k: int, dtype=torch.float64, device=None) -> Tensor:
    """Savitzky-Golay (order ``min(2, k)``) value at the centre of ``k+1`` frames."""
    tau = torch.arange(k + 1, dtype=dtype, device=device) - k / 2
    V = torch.stack([tau**p for p in range(min(2, k) + 1)], -1)
    return torch.linalg.pinv(V)[0]


def window_filter(z: Tensor, w: Tensor) -> Tensor:
    """``out[:, m] = sum_j w_j z[:, m + j]`` along dim 1: ``(K, T, *F) -> (K, T-k+1, *F)``."""
    K, T = z.shape[:2]
    feat = z.shape[2:]
    zf = z.reshape(K, T, -1).transpose(1, 2).reshape(-1, 1, T)
    out = torch.nn.functional.conv1d(zf, w.to(z).reshape(1, 1, -1))
    return out.reshape(K, -1, out.shape[-1]).transpose(1, 2).reshape(K, out.shape[-1], *feat)


class RidgeSolution(NamedTuple):
    theta: Tensor  # (P,)
    bread: Tensor  # (P, P) (X^T X + Lambda)^+
    gram: Tensor  # (P, P) X^T X
    residual: Tensor  # (K, M, r), zero on invalid samples
    deficient: tuple[int, ...]  # parameter positions in the null space


def ridge_solve(X: Tensor, Y: Tensor, valid: Tensor, lam: Tensor, theta0: Tensor) -> RidgeSolution:
    """``theta = (X^T X + Lambda)^-1 (X^T Y + Lambda theta_0)`` over the valid samples,
    columns scaled to unit norm first; a pseudo-inverse where the scaled system is
    singular (relative eigenvalue < 1e-10), its null-space parameters reported."""
    vm = valid.to(X)
    A = torch.einsum("kmrp,kmrq,km->pq", X, X, vm)
    b = torch.einsum("kmrp,kmr,km->p", X, Y, vm)
    lam, theta0 = lam.to(X), theta0.to(X)
    d = torch.sqrt(torch.diagonal(A) + lam)
    d = torch.where(d > 0, d, torch.ones_like(d))
    ev, V = torch.linalg.eigh((A + torch.diag(lam)) / (d[:, None] * d[None, :]))
    good = ev > 1e-10 * ev.abs().max().clamp(min=1e-300)
    inv_s = (V[:, good] / ev[good]) @ V[:, good].T
    theta = (inv_s @ ((b + lam * theta0) / d)) / d
    null = V[:, ~good].abs().amax(-1) if (~good).any() else torch.zeros_like(d)
    deficient = tuple(i for i, c in enumerate(null.tolist()) if c > 1e-3)
    r = (Y - torch.einsum("kmrp,p->kmr", X, theta)) * vm[..., None]
    return RidgeSolution(theta, inv_s / (d[:, None] * d[None, :]), A, r, deficient)


def spectral_meat(X: Tensor | None, r: Tensor, valid: Tensor, bins: int = 6, Xf: Tensor | None = None) -> Tensor:
    r"""Covariance ``S (P, P)`` of the score ``sum_{k,m,c} X_kmc r_kmc`` from the residual
    spectrum (a frequency-domain sandwich):

        S = sum_c sum_k (1/T) sum_omega Re(X^_kc(omega) X^_kc(omega)^H) f_c(omega)

    ``f_c`` is the residual spectrum of channel ``c``: Hann-tapered periodograms of each
    episode's valid samples, pooled over episodes (weighted by length), smoothed over
    ``+-bins`` Fourier bins (Daniell); ``T = 2M`` zero padding keeps the quadratic form
    from wrapping around. Exact for noise stationary within a channel and independent
    of the regressors, whatever its correlation; unlike a lag-window HAC it does not sum
    near-cancelling autocovariances, which is what differenced measurement noise gives
    overlapping windows on slow regressors.

    ``X`` and ``r`` are real, so the sum runs over the half spectrum (bins ``0 .. M``,
    the interior ones twice). ``Xf``: :func:`column_spectra` of ``X`` precomputed (then
    ``X`` may be None), for callers that reuse columns.
    """
    vm = valid.to(r)
    K, M = vm.shape
    T = 2 * M
    nk = vm.sum(1)
    t = torch.arange(M, device=r.device, dtype=r.dtype)
    taper = torch.sin(math.pi * (t[None, :] + 0.5) / nk[:, None].clamp(min=1)) ** 2 * vm  # (K, M)
    R = torch.fft.rfft(r * vm[..., None] * taper[..., None], n=T, dim=1)  # (K, M + 1, r)
    per = R.abs() ** 2 / (taper**2).sum(1).clamp(min=1e-300)[:, None, None]
    f = (per * nk[:, None, None]).sum(0) / nk.sum().clamp(min=1)  # (M + 1, r); the rest mirrors it
    m = 2 * bins  # raw bins are 2 apart at T = 2M
    fp = torch.cat((f[1 : m + 1].flip(0), f, f[M - m : M].flip(0)), 0).T[:, None, :]  # circular, even
    kern = torch.full((1, 1, 2 * m + 1), 1.0 / (2 * m + 1), dtype=r.dtype, device=r.device)
    f = torch.nn.functional.conv1d(fp, kern)[:, 0, :].T  # (M + 1, r)
    twice = torch.full((M + 1, 1), 2.0, dtype=r.dtype, device=r.device)
    twice[0] = twice[M] = 1.0  # DC and Nyquist appear once in the full spectrum
    if Xf is None:
        Xf = column_spectra(X, valid)
    P = Xf.shape[-1]
    # Re(X^H diag(w) X) = Re X^T w Re X + Im X^T w Im X, one complex product on views
    # (splitting Re and Im is a copy of the spectra: 1.5x slower, measured)
    Xw = (Xf * (f * twice / T)[None, :, :, None]).reshape(-1, P)
    S = (Xw.mH @ Xf.reshape(-1, P)).real
    return 0.5 * (S + S.T)


def column_spectra(X: Tensor, valid: Tensor) -> Tensor:
    """Half-spectrum DFT ``(K, M + 1, r, P)`` of the valid samples of ``X (K, M, r, P)``
    zero-padded to ``2M`` (what :func:`spectral_meat` sums)."""
    vm = valid.to(X)
    return torch.fft.rfft(X * vm[..., None, None], n=2 * vm.shape[1], dim=1)


def hac_meat(X: Tensor, r: Tensor, valid: Tensor, lag: int) -> Tensor:
    """Truncated-kernel HAC ``S = sum_{|l| <= lag} sum_m g_m g_{m+l}^T`` of the scores
    ``g_m = sum_c X_mc r_mc`` within episodes, negative eigenvalues clipped."""
    g = torch.einsum("kmrp,kmr->kmp", X, r * valid.to(r)[..., None])
    S = torch.einsum("kmp,kmq->pq", g, g)
    for l in range(1, min(lag, g.shape[1] - 1) + 1):
        G = torch.einsum("kmp,kmq->pq", g[:, :-l], g[:, l:])
        S = S + G + G.T
    ev, V = torch.linalg.eigh(0.5 * (S + S.T))
    return (V * ev.clamp(min=0)) @ V.T
