"""Linear-Gaussian Kalman smoothing in a tangent space: the E-step of section 3.

Once the time alignment tau is fixed, the paper's trajectory model (eqs. 5-10) is a
Gaussian state-space model over the hidden trajectory z_t (with bias beta_t and drift
delta^k_t appended). Linearised around a nominal trajectory (see
:mod:`heli_torch.inference.extended`), it is, for t = 0..T-1 and tangent size n:

    dx_0     ~ N(m0, P0)
    dx_{t+1} = F_t dx_t + c_t + w_t,      w_t ~ N(0, Q_t)          t = 0..T-2
    y_t      = H_t dx_t + e_t + v_t,      v_t ~ N(0, R_t)          K rows per t

Rows of ``y_t`` whose ``mask`` is False are not observed. They contribute nothing,
exactly: their rows of H are zeroed, their residuals set to 0, and their rows and
columns of R replaced by the identity, so the innovation covariance is
block-diagonal with an identity block that adds 0 to the log-determinant and the
quadratic form (the tests check that this equals dropping the rows).

Two implementations compute the same posterior (the tests hold them to 1e-8):

- :func:`rts_smoother`: the sequential reference, a forward Kalman filter (Cholesky
  gain, Joseph-form covariance update) and the Rauch-Tung-Striebel backward pass;
- :func:`heli_torch.inference.parallel_kalman.parallel_smoother`: Särkkä &
  García-Fernández (2021), all T steps as batched matrix ops in O(log T) levels.

:func:`kalman_smoother` picks one (parallel by default). :func:`information_smoother`
is the sequential filter for whitened observations given only in information form
(``J_t = H_t^T H_t``, ``h_t = H_t^T y_t``), what trajectory learning assembles; on a CPU
it is the fastest of the three for long T (a few small ops per step, natively in C
there; the parallel scans do ~3x the flops, which the 2-core CPU does not hide).

Shapes are batch first. Model tensors broadcast against the leading batch dims
``*B`` and have a time dim (size T-1 for the dynamics, T for the observations, or 1
to share one value over time; a matrix with no time dim is shared too). Vectors are
handled internally as columns ``(..., n, 1)`` so that every per-time tensor has its
time axis at position -3.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .linear_gaussian import (
    _LOG_2PI,
    LinearGaussianSSM as LinearGaussianSSM,
    SmootherResult as SmootherResult,
    _apply_mask as _apply_mask,
    _at,
    _cholesky as _cholesky,
    _gaussian_loglik as _gaussian_loglik,
    _prepare as _prepare,
    _Prepared,
    _sym as _sym,
)
from .parallel_kalman import parallel_smoother

__all__ = ["LinearGaussianSSM", "SmootherResult", "information_smoother", "kalman_smoother", "rts_smoother"]


def _rts_gains(p: _Prepared, Pf: Tensor, mf: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Batched over t = 0..T-2: predicted moments of dx_{t+1} from the filtered ones,
    and the RTS gains ``G_t = P_t F_t^T P_{t+1|t}^{-1}`` (by a Cholesky solve).

    Returns ``(m_pred (..., T-1, n, 1), P_pred (..., T-1, n, n), G (..., T-1, n, n),
    F P (..., T-1, n, n), ok (..., T-1))``.
    """
    FP = p.F @ Pf[..., :-1, :, :]
    P_pred = _sym(FP @ p.F.mT + p.Q)
    m_pred = p.F @ mf[..., :-1, :, :] + p.c
    Lp, ok = _cholesky(P_pred)
    G = torch.cholesky_solve(FP, Lp).mT
    return m_pred, P_pred, G, FP, ok


def rts_smoother(model: LinearGaussianSSM, y: Tensor, mask: Tensor | None = None) -> SmootherResult:
    """Sequential Kalman filter + Rauch-Tung-Striebel smoother (the reference).

    Filter, for t = 0..T-1 (with m_{0|-1} = m0, P_{0|-1} = P0):

        m_{t|t-1} = F_{t-1} m_{t-1} + c_{t-1},   P_{t|t-1} = F_{t-1} P_{t-1} F_{t-1}^T + Q_{t-1}
        r_t = y_t - H_t m_{t|t-1} - e_t,         S_t = H_t P_{t|t-1} H_t^T + R_t = L_t L_t^T
        K_t = P_{t|t-1} H_t^T S_t^{-1}           (two triangular solves with L_t)
        m_t = m_{t|t-1} + K_t r_t
        P_t = (I - K_t H_t) P_{t|t-1} (I - K_t H_t)^T + K_t R_t K_t^T      (Joseph form)
        log p(y) = sum_t log N(r_t; 0, S_t)     (prediction-error decomposition)

    Smoother, for t = T-2..0, with G_t = P_t F_t^T P_{t+1|t}^{-1}:

        m^s_t = m_t + G_t (m^s_{t+1} - m_{t+1|t})
        P^s_t = P_t + G_t (P^s_{t+1} - P_{t+1|t}) G_t^T
        Cov(dx_{t+1}, dx_t | y) = P^s_{t+1} G_t^T

    Args:
        model: the :class:`LinearGaussianSSM`.
        y: (*B, T, K) observations (any values where masked, NaN included).
        mask: optional (*B, T, K) bool, True where observed.

    Returns:
        :class:`SmootherResult`.

    Raises:
        ValueError: on shapes that do not fit.
    """
    p = _prepare(model, y, mask)
    T = p.y.shape[-3]
    n = p.m0.shape[-2]
    eye = torch.eye(n, dtype=p.P0.dtype, device=p.P0.device)
    m, P = p.m0, p.P0
    ll = torch.zeros(p.batch, dtype=p.P0.dtype, device=p.P0.device)
    ok = torch.ones(p.batch, dtype=torch.bool, device=p.P0.device)
    ms, Ps = [], []
    for t in range(T):
        if t > 0:
            F = _at(p.F, t - 1)
            m = F @ m + _at(p.c, t - 1)
            P = _sym(F @ P @ F.mT + _at(p.Q, t - 1))
        H, R = _at(p.H, t), _at(p.R, t)
        r = p.y[..., t, :, :] - H @ m - _at(p.e, t)
        HP = H @ P
        L, okt = _cholesky(HP @ H.mT + R)
        Kt = torch.cholesky_solve(HP, L)  # K_t^T = S^-1 H P
        K = Kt.mT
        m = m + K @ r
        IKH = eye - K @ H
        P = _sym(IKH @ P @ IKH.mT + K @ R @ Kt)
        ll = ll + _gaussian_loglik(r, L, p.count[..., t])
        ok = ok & okt
        ms.append(m)
        Ps.append(P)
    mf, Pf = torch.stack(ms, -3), torch.stack(Ps, -3)
    mf, Pf = mf.expand(*p.batch, *mf.shape[-3:]), Pf.expand(*p.batch, *Pf.shape[-3:])
    if T == 1:
        cross = Pf.new_zeros(*p.batch, 0, n, n)
        return SmootherResult(mf.squeeze(-1), Pf, cross, mf.squeeze(-1), Pf, ll, ok)
    m_pred, P_pred, G, _, okg = _rts_gains(p, Pf, mf)
    ok = ok & okg.reshape(*okg.shape[:-1], -1).all(-1)
    msm, Psm = [None] * T, [None] * T
    msm[-1], Psm[-1] = mf[..., -1, :, :], Pf[..., -1, :, :]
    for t in range(T - 2, -1, -1):
        Gt = G[..., t, :, :]
        msm[t] = mf[..., t, :, :] + Gt @ (msm[t + 1] - m_pred[..., t, :, :])
        Psm[t] = _sym(Pf[..., t, :, :] + Gt @ (Psm[t + 1] - P_pred[..., t, :, :]) @ Gt.mT)
    mean, cov = torch.stack(msm, -3), torch.stack(Psm, -3)
    cross = cov[..., 1:, :, :] @ G.mT
    return SmootherResult(mean.squeeze(-1), cov, cross, mf.squeeze(-1), Pf, ll, ok)


def kalman_smoother(
    model: LinearGaussianSSM, y: Tensor, mask: Tensor | None = None, method: str = "parallel"
) -> SmootherResult:
    """Smooth a :class:`LinearGaussianSSM`: ``method`` ``"parallel"`` (Särkkä &
    García-Fernández associative scan, the fast default) or ``"sequential"`` (RTS).
    Both give the same :class:`SmootherResult`; see :func:`rts_smoother` for the
    arguments."""
    if method == "sequential":
        return rts_smoother(model, y, mask)
    if method == "parallel":
        return parallel_smoother(model, y, mask)
    raise ValueError(f"method: expected 'parallel' or 'sequential', got {method!r}")


def information_smoother(
    F: Tensor, c: Tensor, Q: Tensor, J: Tensor, h: Tensor, m0: Tensor, P0: Tensor,
    yy: Tensor | float = 0.0, rows: Tensor | int = 0, workspace=None,
) -> SmootherResult:
    """Sequential Kalman filter + RTS smoother with the observations in information form.

    Model: ``dx_0 ~ N(m0, P0)``, ``dx_{t+1} = F_t dx_t + c_t + w_t``, ``w_t ~ N(0, Q_t)``, and
    at every t whitened observations ``y_t = H_t dx_t + v_t``, ``v_t ~ N(0, I)``, given only
    through ``J_t = H_t^T H_t``, ``h_t = H_t^T y_t``, their total ``yy = sum_t |y_t|^2`` and
    number of rows ``rows = sum_t m_t`` (no H, no eigendecomposition of J). The
    posterior equals :func:`rts_smoother`'s on ``(H_t, y_t)``. Filter, t = 0..T-1, from
    ``m_{0|-1} = m0``, ``P_{0|-1} = P0``:

        m_{t|t-1} = F m_{t-1} + c,  P_{t|t-1} = F P_{t-1} F^T + Q = Lp Lp^T
        S_t = I + Lp^T J_t Lp = Ls Ls^T,   X = Lp Ls^{-T}
        P_t = (P_{t|t-1}^{-1} + J_t)^{-1} = X X^T       (PSD by construction)
        v_t = h_t - J_t m_{t|t-1},   m_t = m_{t|t-1} + P_t v_t

    and log p(y) by the prediction-error decomposition with Woodbury and Sylvester,
    ``(I + H P H^T)^{-1} = I - H (P^{-1} + J)^{-1} H^T``, ``det(I + H P H^T) = det S``:

        log p(y) = -1/2 [ yy + sum_t (-2 h_t^T m_{t|t-1} + m_{t|t-1}^T J_t m_{t|t-1}
                          - |X^T v_t|^2 + log det S_t) + rows log 2 pi ]

    Smoother: the RTS recursion of :func:`rts_smoother` (gains batched over t).

    On the CPU without autograd both loops run natively (:mod:`._kalman_native`: the
    same equations, 5-7x faster at n = 37 in ``benchmarks/bench_smoother.py``);
    elsewhere, or with ``HELI_TORCH_NATIVE=0``, in torch ops. The two agree to rounding.

    Args:
        F: (T-1, n, n); c: (T-1, n); Q: (T-1|1, n, n) positive definite.
        J: (T, n, n) positive semi-definite; h: (T, n).
        m0: (n,); P0: (n, n) positive definite.
        yy: scalar ``sum |y|^2``; rows: total number of observed rows.
        workspace: a :class:`~._kalman_native.SmootherWorkspace` whose buffers the
            native path writes the result into (valid until the second call after
            it); None: fresh tensors.

    Returns:
        :class:`SmootherResult` (no batch dims; ``log_likelihood`` a 0-d tensor).
    """
    if J.ndim != 3 or J.shape[-1] != J.shape[-2] or h.shape != J.shape[:2]:
        raise ValueError(f"J, h: expected (T, n, n) and (T, n), got {tuple(J.shape)}, {tuple(h.shape)}")
    T, n = h.shape
    if F.shape != (T - 1, n, n) or c.shape != (T - 1, n) or Q.ndim != 3 or Q.shape[0] not in (1, T - 1):
        raise ValueError(f"F, c, Q: expected ({T - 1}, {n}, {n}), ({T - 1}, {n}), ({T - 1}|1, {n}, {n}); "
                         f"got {tuple(F.shape)}, {tuple(c.shape)}, {tuple(Q.shape)}")  # fmt: skip
    if m0.shape != (n,) or P0.shape != (n, n):
        raise ValueError(f"m0, P0: expected ({n},), ({n}, {n}); got {tuple(m0.shape)}, {tuple(P0.shape)}")
    # Deviation from writing it in torch, for speed: on the CPU the two loops run as
    # one native call with the same equations (heli_torch.inference._kalman_native);
    # the torch code below is the reference, run wherever that cannot (tests compare).
    from ._kalman_native import native_information_smoother  # (imports the compiler glue lazily)

    out = native_information_smoother(F, c, Q, J, h, m0, P0, yy, rows, workspace)
    if out is not None:
        return SmootherResult(*out)
    return _information_smoother_torch(F, c, Q, J, h, m0, P0, yy, rows)


def _information_smoother_torch(
    F: Tensor, c: Tensor, Q: Tensor, J: Tensor, h: Tensor, m0: Tensor, P0: Tensor,
    yy: Tensor | float, rows: Tensor | int,
) -> SmootherResult:
    """:func:`information_smoother` in torch ops (the reference; shapes checked)."""
    T, n = h.shape
    dtype, dev = h.dtype, h.device
    eye = torch.eye(n, dtype=dtype, device=dev)
    Qs = Q.expand(T - 1, n, n)
    hc = h.unsqueeze(-1)
    mpl, Ppl, Lpl, Lsl, vl, mfl, Pfl, ipl, isl = ([] for _ in range(9))
    m, P = m0.unsqueeze(-1), P0
    # per-step views made once (indexing in the loop costs as much as the small matmuls)
    Fl, cl, Ql, Jl, hl = F.unbind(0), c.unsqueeze(-1).unbind(0), Qs.unbind(0), J.unbind(0), hc.unbind(0)
    for t in range(T):
        if t > 0:
            Ft = Fl[t - 1]
            m = torch.addmm(cl[t - 1], Ft, m)
            # only the lower triangle is read (Cholesky); the smoother symmetrises
            P = torch.addmm(Ql[t - 1], Ft @ P, Ft.mT)
        Lp, ip = torch.linalg.cholesky_ex(P)
        Jt = Jl[t]
        Ls, is_ = torch.linalg.cholesky_ex(torch.addmm(eye, Lp.mT, Jt @ Lp))
        mpl.append(m), Ppl.append(P), Lpl.append(Lp), Lsl.append(Ls), ipl.append(ip), isl.append(is_)
        Xt = torch.linalg.solve_triangular(Ls, Lp.mT, upper=False)  # X^T = Ls^-1 Lp^T
        P = Xt.mT @ Xt
        v = torch.addmm(hl[t], Jt, m, alpha=-1.0)
        m = torch.addmm(m, P, v)
        vl.append(v), mfl.append(m), Pfl.append(P)
    mp_all, Pp_all, Lp_all, Ls_all, vt_all, mf, Pf = (torch.stack(x) for x in (mpl, Ppl, Lpl, Lsl, vl, mfl, Pfl))
    infos_p, infos_s = torch.stack(ipl), torch.stack(isl)
    # log-likelihood terms, batched over t
    mp = mp_all
    Jm = J @ mp
    quad = -2 * (hc * mp).sum((-2, -1)) + (mp * Jm).sum((-2, -1))
    u = torch.linalg.solve_triangular(Ls_all, Lp_all.mT @ vt_all, upper=False)  # X^T v
    quad = quad - (u * u).sum((-2, -1))
    logdet = 2.0 * torch.log(torch.diagonal(Ls_all, dim1=-2, dim2=-1)).sum(-1)
    yy_t = torch.as_tensor(yy, dtype=dtype, device=dev)
    rows_t = torch.as_tensor(rows, dtype=dtype, device=dev)
    ll = -0.5 * (yy_t + quad.sum() + logdet.sum() + rows_t * _LOG_2PI)
    ok = (infos_p == 0).all() & (infos_s == 0).all()
    if T == 1:
        return SmootherResult(mf[..., 0], Pf, Pf.new_zeros(0, n, n), mf[..., 0], Pf, ll, ok)
    # RTS gains G_t = P_t F_t^T P_{t+1|t}^{-1}, batched
    FP = F @ Pf[:-1]
    G = torch.cholesky_solve(FP, Lp_all[1:]).mT
    dm = mf[:-1] - G @ mp_all[1:]  # m_t - G_t m_{t+1|t}
    Gl, dml, Pfl2, Ppl2 = (x.unbind(0) for x in (G, dm, Pf, Pp_all))
    ms, Ps = mf[-1], Pf[-1]
    msl, Psl = [ms], [Ps]
    for t in range(T - 2, -1, -1):
        Gt = Gl[t]
        ms = torch.addmm(dml[t], Gt, ms)
        Ps = torch.addmm(Pfl2[t], Gt @ (Ps - Ppl2[t + 1]), Gt.mT)
        msl.append(ms), Psl.append(Ps)
    msm, Psm = torch.stack(msl[::-1]), torch.stack(Psl[::-1])
    # symmetrised once at the end: the antisymmetric rounding part only adds up (~T eps)
    Psm = _sym(Psm)
    cross = Psm[1:] @ G.mT
    return SmootherResult(msm[..., 0], Psm, cross, mf[..., 0], Pf, ll, ok)
