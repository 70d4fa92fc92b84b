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

Trajectory learning runs the same statistics in the form its E-step produces them:
summed over t (:func:`process_second_moment`, with the random-walk rows of F skipped
and the noise map D_t applied on its block), per demo slot for the observation noise
(:func:`observation_second_moment`, :func:`demo_noise_scales`), tied per block
(:func:`tie_process_noise`), and the expected complete-data log-likelihood with the
observations in information form (:func:`expected_log_likelihood_information`), whose
gradient at the current parameters is the marginal likelihood's (Fisher's identity:
``d log p(y; th) / d th = E_q[d log p(x, y; th) / d th]`` for q the posterior at th);
the tests hold each to the dense per-time statistics above.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor

from .linear_gaussian import LinearGaussianSSM, SmootherResult, _cholesky, _prepare, small_matmul

if TYPE_CHECKING:
    from .observations import Observations
    from .trajectory import Layout

__all__ = [
    "NoiseStatistics",
    "noise_statistics",
    "update_process_noise",
    "update_observation_noise",
    "expected_log_likelihood",
    "expected_log_likelihood_information",
    "process_second_moment",
    "observation_second_moment",
    "demo_noise_scales",
    "tie_process_noise",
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


# --------------------------------------------------------------------------- summed, structured forms


def process_second_moment(
    F: Tensor, c: Tensor, mean: Tensor, cov: Tensor, cross: Tensor, dyn_rows: int | None = None,
    D: Tensor | None = None, curved: slice | None = None, dyn_cols: int | None = None,
) -> Tensor:
    """``sum_t E[w_t w_t^T]``, ``w_t = D_t e_t``, ``e_t = dx_{t+1} - F_t dx_t - c_t``, under
    the smoothed posterior (no batch dims), ``(n, n)``:

        E[e_t e_t^T] = (m_{t+1} - F m_t - c)(.)^T + P_{t+1} - F C_t^T - C_t F^T + F P_t F^T,

    ``C_t = Cov(dx_{t+1}, dx_t)``. ``dyn_rows = r``: only the first r rows of every F_t
    are not diagonal (trajectory learning: the state block; the rest are random walks,
    or the drift's ``a delta_t``), so with ``F = [Fs; 0 A]``, ``A = diag(a_t)`` read off
    F, ``F X = [Fs X; A X_{r:}]`` and ``F P F^T = [[Fs P Fs^T, (Fs P)_{:, r:} A], [.,
    A P_{r:, r:} A]]``: the products cost r/n of the dense ones (same sums to rounding). ``dyn_cols = k`` (with ``dyn_rows``): those rows are
    zero after their first k columns (the state does not depend on the drift), so
    ``Fs X = Fs_{:, :k} X_{:k}``. ``D (T-1, kc, kc)`` on ``curved``: the noise map of
    :class:`~.extended.TangentDynamics` (identity elsewhere), applied per t on the rows
    and columns it touches: ``(D S D^T)[c, :] = D_c S[c, :]``, ``[c, c] = D_c S[c, c] D_c^T``.

    Args:
        F: (T-1, n, n); c: (T-1, n); mean: (T, n); cov: (T, n, n); cross: (T-1, n, n).
    """
    n = F.shape[-1]
    if dyn_rows is None:
        res = mean[1:] - (F @ mean[:-1, :, None])[..., 0] - c
        FC = F @ cross.transpose(-1, -2)
        S = res[:, :, None] * res[:, None, :] + cov[1:] - FC - FC.transpose(-1, -2) + F @ cov[:-1] @ F.transpose(-1, -2)
        S = S.sum(0)

        def FT(X):  # X F^T
            return X @ F.transpose(-1, -2)
    else:
        r = dyn_rows
        k = n if dyn_cols is None else dyn_cols
        Fs = F[:, :r, :k]  # (T-1, r, k): the rest of F's first r rows is 0
        # the rows after r: diag(a_t) (a = 1: random walks; a < 1: a drift that reverts)
        a = F[:, r:, r:].diagonal(dim1=-2, dim2=-1)  # (T-1, n-r)
        walk = bool((a == 1).all())
        m0 = mean[:-1]
        res = mean[1:] - torch.cat(((Fs @ m0[:, :k, None])[..., 0], m0[:, r:] if walk else a * m0[:, r:]), 1) - c
        P = cov[:-1]
        FsP = Fs @ P[:, :k]  # (T-1, r, n)
        top = FsP.sum(0) if walk else torch.cat((FsP[..., :r], FsP[..., r:] * a[:, None, :]), -1).sum(0)
        blk = (FsP[..., :k] @ Fs.transpose(-1, -2)).sum(0)  # (F P F^T)[:r, :r]
        Pr = P[:, r:, r:].sum(0) if walk else (P[:, r:, r:] * a[:, :, None] * a[:, None, :]).sum(0)
        FPF = torch.cat((torch.cat((blk, top[:, r:]), 1), torch.cat((top[:, r:].T, Pr), 1)), 0)
        Ct = cross.transpose(-1, -2)
        Cr = Ct[:, r:].sum(0) if walk else (a[:, :, None] * Ct[:, r:]).sum(0)
        FC = torch.cat(((Fs @ Ct[:, :k]).sum(0), Cr), 0)
        S = res.T @ res + cov[1:].sum(0) - FC - FC.T + FPF

        def FT(X):  # X F^T = [X_{:, :k} Fs^T, X_{:, r:} diag(a)]
            return torch.cat((X[..., :k] @ Fs.transpose(-1, -2), X[..., r:] if walk else X[..., r:] * a[:, None, :]), -1)
    if D is None:
        return S
    cs = curved
    Fc = F[:, cs]  # (T-1, kc, n)
    if dyn_rows is not None and cs.stop <= dyn_rows:
        Fck = Fc[..., : (n if dyn_cols is None else dyn_cols)]
        FcX = lambda X: Fck @ X[:, : Fck.shape[-1]]  # noqa: E731
    else:
        FcX = lambda X: Fc @ X  # noqa: E731
    Sc = (res[:, cs, None] * res[:, None, :] + cov[1:, cs, :] - FcX(cross.transpose(-1, -2))
          - FT(cross[:, cs, :]) + FT(FcX(cov[:-1])))  # fmt: skip  (T-1, kc, n): rows cs of E[e e^T]
    A = D @ Sc
    rows_c = A.sum(0)  # (k, n) = sum_t D_t S_t[cs, :]
    cc = (A[:, :, cs] @ D.transpose(-1, -2)).sum(0)
    rows_c = torch.cat((rows_c[:, : cs.start], cc, rows_c[:, cs.stop :]), 1)
    return torch.cat((S[: cs.start], rows_c, S[cs.stop :]), 0).index_copy(
        1, torch.arange(cs.start, cs.stop, device=S.device), rows_c.T.contiguous()
    )  # fmt: skip


def expected_log_likelihood_information(
    F: Tensor, c: Tensor, Q: Tensor, J: Tensor, h: Tensor, yy: Tensor, rows: Tensor, logdet: Tensor,
    m0: Tensor, P0: Tensor, mean: Tensor, cov: Tensor, cross: Tensor, *,
    D: Tensor | None = None, curved: slice | None = None, dyn_rows: int | None = None,
) -> Tensor:
    """``E_q[log p(dx, y)]`` (nats) of the tangent model ``dx_{t+1} = F_t dx_t + c_t + D_t^{-1}
    w_t``, ``w_t ~ N(0, Q)``, with whitened observations in information form (``J_t =
    H_t^T H_t``, ``h_t = H_t^T y_t``, ``yy = sum |y|^2``, ``rows`` of them, ``logdet`` of
    their unwhitened noise) and ``dx_0 ~ N(m0, P0)``, under a posterior ``q`` with moments
    ``mean (T, n)``, ``cov (T, n, n)``, ``cross (T-1, n, n)``:

        -1/2 [tr(Q^-1 sum_t E[w w^T]) + (T-1) log det(2 pi Q)] + sum_t log |det D_t|
        -1/2 [yy - 2 sum_t h_t^T m_t + sum_t (m_t^T J_t m_t + tr(J_t P_t)) + rows log 2 pi + logdet]
        -1/2 [tr(P0^-1 ((m_0 - m0)(.)^T + P_0)) + log det(2 pi P0)]

    (``log |det D_t|``: the density of dx_{t+1} is that of ``w_t = D_t e_t`` times
    ``|det D_t|``). With q the exact posterior this plus q's entropy is ``log p(y)``, and
    its gradient in the model's parameters with q held fixed is ``d log p(y)``
    (Fisher's identity), which is how trajectory learning takes gradient steps on the
    marginal likelihood without differentiating through the smoother's recursion.

    Args:
        Q: (n, n) or (1, n, n) shared; or (T-1, n, n) per step when ``D`` is None.
        D, curved, dyn_rows: as :func:`process_second_moment`.
    """
    T, n = mean.shape
    if Q.ndim == 2:
        Q = Q[None]
    if T > 1 and Q.shape[0] == 1:
        W = process_second_moment(F, c, mean, cov, cross, dyn_rows, D, curved)
        L, _ = _cholesky(Q[0])
        tr = torch.diagonal(torch.cholesky_solve(W, L)).sum()
        proc = -0.5 * (tr + (T - 1) * (2.0 * torch.log(torch.diagonal(L)).sum() + n * _LOG_2PI))
        if D is not None:
            proc = proc + torch.linalg.slogdet(D)[1].sum()
    elif T > 1:
        if D is not None:
            raise ValueError("expected_log_likelihood_information: a noise map D needs a shared Q (1, n, n)")
        res = mean[1:] - (F @ mean[:-1, :, None])[..., 0] - c
        FC = F @ cross.transpose(-1, -2)
        S = res[:, :, None] * res[:, None, :] + cov[1:] - FC - FC.transpose(-1, -2) + F @ cov[:-1] @ F.transpose(-1, -2)
        tr, ld = _trace_and_logdet(Q, S)
        proc = -0.5 * (tr + ld + n * _LOG_2PI).sum()
    else:
        proc = mean.new_zeros(())
    quad = yy - 2.0 * (h * mean).sum() + (mean[:, None, :] @ J @ mean[:, :, None]).sum() + (J * cov).sum()
    obs = -0.5 * (quad + rows * _LOG_2PI + logdet)
    u = mean[0] - m0
    tr0, ld0 = _trace_and_logdet(P0, u[:, None] * u[None, :] + cov[0])
    return proc + obs - 0.5 * (tr0 + ld0 + n * _LOG_2PI)


# --------------------------------------------------------------------------- trajectory learning's observation noise


def _slot_second_moments(obs: Observations, mean, cov, rows: int) -> Tensor:
    """``E[(r0 - H dz)(.)^T]`` of every observed slot under the smoothed posterior,
    ``(M, rows, rows)``. (With soft alignment the scatter of the frames around their slot
    mean is not included: a slight underestimate of the observation noise.)"""
    Hm = obs.slot_H[:, :rows]  # (M, rows, c) on the columns obs.slot_cols (M, c)
    tt, cols = obs.slot_t, obs.slot_cols
    c = cols.shape[1]
    mean_c = mean[tt[:, None], cols]  # (M, c)
    cov_c = cov[tt[:, None, None].expand(-1, c, c), cols[:, :, None].expand(-1, c, c), cols[:, None, :].expand(-1, c, c)]
    res = obs.slot_r[:, :rows] - (Hm @ mean_c[:, :, None])[..., 0]
    return res[:, :, None] * res[:, None, :] + Hm @ cov_c @ Hm.transpose(-1, -2)


def demo_second_moments(obs: Observations, mean, cov, rows: int, K: int | None = None) -> Tensor:
    """``sum_{slots of demo k} w E[(r0 - H dz)(.)^T]`` per demo, ``(K, rows, rows)``: what
    :func:`_slot_second_moments` gives, summed, without forming it per slot.

    With H = A_k + E (:func:`~.observations.build_observations`: A_k demo k's fixed map,
    E only on the attitude block, ``dJ = J_l^{-1}(e) - I``) and C_t the smoothed
    covariance at the slot's step,

        E[(r0 - H dz)(.)^T] = res res^T + A_k C A_k^T + E C A_k^T + A_k C E^T + E C E^T,

    ``res = r0 - H m_t``. The sum of the second term is ``A_k (sum_t W_kt C_t) A_k^T``
    (one product over t); the others touch the attitude rows / columns only. ``K``: the
    number of demos (default: from the drift columns, else the largest slot demo + 1)."""
    from .observations import ATT_ROWS, demo_maps

    tt, kk, w = obs.slot_t, obs.slot_k, obs.slot_w
    T, n = mean.shape
    if K is None:
        K = (n - rows) // 3 if n > rows else (int(kk.max()) + 1 if kk.numel() else 1)
    A = demo_maps(rows, n, K, mean)  # (K, rows, n)
    # H m_t = A_k m_t + E m_t: the shared entries, demo k's drift on the position rows,
    # dJ m_t[att] on the attitude rows
    dJ = obs.slot_att - torch.eye(3, dtype=mean.dtype, device=mean.device)
    mt = mean[tt]
    Hm_t = mt[:, :rows].clone()
    Hm_t[:, ATT_ROWS] += (dJ @ mt[:, ATT_ROWS, None])[..., 0]
    if n > rows:
        Hm_t[:, :3] += mt.gather(1, rows + 3 * kk[:, None] + torch.arange(3, device=kk.device))
    res = obs.slot_r[:, :rows] - Hm_t  # (M, rows)
    onehot = torch.nn.functional.one_hot(kk, K).to(mean.dtype) * w[:, None]  # (M, K)
    # sum_m w res res^T per demo
    R = torch.einsum("mk,mi,mj->kij", onehot, res, res)
    Wkt = mean.new_zeros(K, T).index_put_((kk, tt), w, accumulate=True)
    Csum = (Wkt @ cov.reshape(T, n * n)).reshape(K, n, n)
    S = R + A @ Csum @ A.mT
    Catt = cov[tt, ATT_ROWS, :]  # (M, 3, n): C_t's attitude rows
    Gm = Catt[:, :, :rows]  # C[att] A_k^T: the shared columns, demo k's drift added to the position ones
    if n > rows:
        dcols = rows + 3 * kk[:, None, None] + torch.arange(3, device=kk.device)
        Gm = torch.cat((Gm[:, :, :3] + Catt.gather(2, dcols.expand(-1, 3, 3)), Gm[:, :, 3:]), 2)
    X = small_matmul(dJ, Gm)  # (M, 3, rows): rows att of E C A^T
    Y = small_matmul(small_matmul(dJ, Gm[:, :, ATT_ROWS]), dJ.mT)  # E C E^T on the attitude block
    Xk = torch.einsum("mk,mir->kir", onehot, X)
    Yk = torch.einsum("mk,mij->kij", onehot, Y)
    S[:, ATT_ROWS, :] += Xk
    S[:, :, ATT_ROWS] += Xk.mT
    S[:, ATT_ROWS, ATT_ROWS] += Yk
    return S


def observation_second_moment(obs: Observations, mean, cov, rows: int, demo_scale: Tensor | None = None,
                              moments: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``sum_slots (w / s_k) E[(r0 - H dz)(.)^T]`` over observed slots, ``(rows, rows)``, and
    the slot count ``sum w`` (``obs.slot_w`` already carries ``1 / s_k``, the per-demo
    noise scale of :func:`demo_noise_scales`, when ``demo_scale`` is given): the M-step
    ``Sigma^(y) = (1 / n) sum_slots E[r r^T] / s_k`` of ``Sigma^(y)_k = s_k Sigma^(y)``.
    ``moments``: :func:`demo_second_moments` of the same posterior, when already made."""
    S = (demo_second_moments(obs, mean, cov, rows) if moments is None else moments).sum(0)
    w = obs.slot_w
    n = w.sum() if demo_scale is None else (w * demo_scale[obs.slot_k]).sum()
    return S, n


def demo_noise_scales(obs: Observations, mean, cov, Sigma_y: Tensor, demo_scale: Tensor, rows: int,
                      moments: Tensor | None = None) -> Tensor:
    """M-step of the per-demo observation noise scale ``s_k`` in ``Sigma^(y)_k = s_k
    Sigma^(y)`` (a demo flown worse than the others is trusted less):
    ``s_k = sum_{slots of k} w tr(Sigma^(y)^-1 E[r r^T]) / (rows sum w)``, then divided by
    their geometric mean (``Sigma^(y)`` holds the common scale). ``(K,)``. (``obs.slot_w``
    carries ``1 / s_k``: the alignment's weights are ``slot_w s_k``.) ``moments``: as
    :func:`observation_second_moment` (K demos)."""
    K = demo_scale.shape[0]
    Sk = demo_second_moments(obs, mean, cov, rows, K) if moments is None else moments
    Sk = Sk * demo_scale[:, None, None]  # weights slot_w s_k
    Li = torch.linalg.inv(torch.linalg.cholesky(Sigma_y[:rows, :rows]))
    num = (Li @ Sk @ Li.T).diagonal(dim1=-2, dim2=-1).sum(-1)  # sum_slots w tr(Sigma^-1 E[r r^T]) per demo
    w = obs.slot_w * demo_scale[obs.slot_k]
    den = torch.zeros(K, dtype=num.dtype, device=num.device).index_add_(0, obs.slot_k, w) * rows
    s = num / den.clamp(min=1e-12)
    s = torch.where(den > 0, s, torch.ones_like(s)).clamp(min=1e-6)
    return s / s.log().mean().exp()


def noise_blocks(layout: Layout) -> list[tuple[str, list[slice]]]:
    """Tied covariance blocks of the process noise: drift shares one 3x3 over demos."""
    b = [("state", [layout.S]), ("control", [layout.U])]
    if layout.bias:
        b.append(("bias", [layout.B]))
    if layout.drift:
        b.append(("drift", [layout.D(k) for k in range(layout.n_demos)]))
    return b


def tie_process_noise(S: Tensor, count: float, layout: Layout, full: bool, floor: dict[str, Tensor]) -> Tensor:
    """The tied process covariance ``(n, n)`` from the summed second moment: one block
    per kind (state, control, bias; the drift block shared by all demos), diagonal
    unless ``full``, with its diagonal floored."""
    n = layout.dim
    Q = S.new_zeros(n, n)
    for name, sls in noise_blocks(layout):
        blk = sum(S[sl, sl] for sl in sls) / (count * len(sls))
        blk = 0.5 * (blk + blk.T)
        if not full:
            blk = torch.diag(torch.diagonal(blk))
        blk = blk + torch.diag((floor[name] - torch.diagonal(blk)).clamp(min=0))
        for sl in sls:
            Q[sl, sl] = blk
    return Q
