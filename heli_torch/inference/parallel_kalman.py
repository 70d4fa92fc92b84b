"""Parallel-in-time Kalman filter and smoother (Särkkä & García-Fernández 2021).

"Temporal parallelization of Bayesian smoothers", IEEE TAC 66(1). The filter and the
smoother are both written as prefix sums of an associative operator over per-time
elements; an associative scan then does all T steps as batched matrix ops in
O(log T) sequential levels. Same model and results as
:func:`heli_torch.inference.kalman.rts_smoother` (module docstring there).

Filter elements a_t = (A, b, C, eta, J) stand for the two Gaussian potentials

    p(dx_t | dx_{t-1}, y_t) = N(dx_t; A dx_{t-1} + b, C)
    p(y_t | dx_{t-1})      ∝ N_I(dx_{t-1}; eta, J)       (information form)

and are combined (paper, Lemma 8), with Z = (I + C_i J_j)^{-1}:

    A_ij   = A_j Z A_i
    b_ij   = A_j Z (b_i + C_i eta_j) + b_j
    C_ij   = A_j Z C_i A_j^T + C_j
    eta_ij = A_i^T Z^T (eta_j - J_j b_i) + eta_i
    J_ij   = A_i^T Z^T J_j A_i + J_i

The prefix a_0 x ... x a_t has A = 0, J = 0 and (b, C) = the filtered moments.

Smoother elements (E, g, L) stand for p(dx_t | dx_{t+1}, y_0..y_t) =
N(E dx_{t+1} + g, L), with the RTS gain E_t = P_t F_t^T P_{t+1|t}^{-1}:

    E_t = G_t,   g_t = m_t - G_t m_{t+1|t},   L_t = P_t - G_t F_t P_t     (t < T-1)
    E_{T-1} = 0, g_{T-1} = m_{T-1},           L_{T-1} = P_{T-1}

combined from the end: (E_i, g_i, L_i) x (E_j, g_j, L_j) = (E_i E_j, E_i g_j + g_i,
E_i L_j E_i^T + L_i); the suffix a_t x ... x a_{T-1} has (g, L) = the smoothed moments.

Implementation notes (not in the paper): the scan is the odd-even recursion of
``jax.lax.associative_scan``; in its down-sweep the left operand is always a full
prefix (A = 0, J = 0, eta = 0 for the filter; E = 0 for the smoother), so a cheaper
combine that skips the terms that vanish is used there. Z is applied through one LU
factorisation of I + C_i J_j (nonsingular: C_i J_j has eigenvalues >= 0). The
log-likelihood is computed from the predictive moments m_{t|t-1}, P_{t|t-1} of the
parallel filter (batched over t), which the smoother needs anyway.

On CPUs the default evaluates the same scans in blocks of ~sqrt(T) steps
(:func:`_blocked_smoother`): a sequential fold inside every block, batched over the
blocks, then the scan over the block aggregates. Any bracketing of an associative
product gives the same result; this one needs ~40% fewer flops for the filter, no
n x n LU per step, and keeps each batched op cache-sized.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

from .linear_gaussian import (
    _LOG_2PI,
    LinearGaussianSSM,
    SmootherResult,
    _cholesky,
    _cholesky_rounded,
    _gaussian_loglik,
    _prepare,
    _sym,
)

__all__ = ["parallel_smoother", "associative_scan"]

Elems = tuple[Tensor, ...]


def _time_slice(elems: Elems, s: slice) -> Elems:
    return tuple(x[..., s, :, :] for x in elems)


def _apply(op, a: Elems, b: Elems, out: Elems, at: slice, chunk: int) -> None:
    """``out[at] = op(a, b)`` over the time axis in pieces of ``chunk`` steps, so that
    the temporaries stay small (cache-resident and reused by the allocator)."""
    T = a[0].shape[-3]
    start, step = at.start, at.step
    for k in range(0, T, chunk):
        piece = slice(k, min(k + chunk, T))
        res = op(_time_slice(a, piece), _time_slice(b, piece))
        dst = slice(start + k * step, start + piece.stop * step, step)
        for o, r in zip(out, res):
            o[..., dst, :, :] = r


def associative_scan(
    op: Callable[[Elems, Elems], Elems],
    elems: Elems,
    op_end: Callable[[Elems, Elems], Elems] | None = None,
    reverse: bool = False,
    chunk: int = 256,
) -> Elems:
    """Inclusive scan ``out_t = a_0 x a_1 x ... x a_t`` of an associative ``op``
    (``reverse``: ``out_t = a_t x ... x a_{T-1}``), in O(log T) levels of batched ops.

    The odd-even recursion of ``jax.lax.associative_scan``: combine neighbours in
    pairs, scan the pairs recursively, then fill in the other half with one more
    combine each. In that fill-in step one operand is always a finished prefix
    (``reverse``: suffix), and ``op_end`` (default ``op``) may exploit that.

    Args:
        op: ``op(a, b) -> a x b`` on tuples of tensors, ``a`` earlier in time; its
            results have the shapes of its inputs.
        elems: tuple of tensors ``(..., T, p, q)``, time axis at -3, same batch dims.
        op_end: as ``op``, called only when ``a`` is a prefix ``a_0 x ... x a_s``
            (``reverse``: when ``b`` is a suffix ``a_s x ... x a_{T-1}``).
        reverse: scan from the end.
        chunk: each level's combines are evaluated ``chunk`` time steps at a time
            (an implementation detail for CPU caches; the result does not depend on it).

    Returns:
        tuple of tensors shaped like ``elems``.
    """
    op_end = op if op_end is None else op_end
    T = elems[0].shape[-3]
    if T < 2:
        return elems
    s = T % 2 if reverse else 0  # pairs (s, s+1), (s+2, s+3), ...
    P = T // 2
    pairs = tuple(x.new_empty(*x.shape[:-3], P, *x.shape[-2:]) for x in elems)
    _apply(op, _time_slice(elems, slice(s, T - 1, 2)), _time_slice(elems, slice(s + 1, T, 2)), pairs, slice(0, P, 1), chunk)
    done = associative_scan(op, pairs, op_end, reverse, chunk)
    out = tuple(torch.empty_like(x) for x in elems)
    if reverse:  # done holds t = s, s+2, ..., T-2; fill t = (s+1)%2, ..., T-3 from t+1
        for o, x, d in zip(out, elems, done):
            o[..., s : T - 1 : 2, :, :] = d
            o[..., T - 1 :, :, :] = x[..., T - 1 :, :, :]
        rest = slice((s + 1) % 2, T - 1, 2)
        right = done if s == 1 else _time_slice(done, slice(1, None))
        if right[0].shape[-3]:
            _apply(op_end, _time_slice(elems, rest), right, out, rest, chunk)
    else:  # done holds t = 1, 3, ...; fill t = 2, 4, ... from t-1
        for o, x, d in zip(out, elems, done):
            o[..., 1:T:2, :, :] = d
            o[..., :1, :, :] = x[..., :1, :, :]
        left = done if T % 2 else _time_slice(done, slice(0, -1))
        if left[0].shape[-3]:
            _apply(op_end, left, _time_slice(elems, slice(2, T, 2)), out, slice(2, T, 2), chunk)
    return out


def _mm_add(X: Tensor, Y: Tensor, Z: Tensor) -> Tensor:
    """``X @ Y + Z``, accumulating into the fresh product (one allocation, not two)."""
    out = X @ Y
    return out.add_(Z) if out.shape == torch.broadcast_shapes(out.shape, Z.shape) else out + Z


def _filter_op(ei: Elems, ej: Elems) -> Elems:
    """General combine a_i x a_j of filter elements (module docstring)."""
    Ai, bi, Ci, etai, Ji = ei
    Aj, bj, Cj, etaj, Jj = ej
    n = Ai.shape[-1]
    M = Ci @ Jj
    M.diagonal(dim1=-2, dim2=-1).add_(1.0)
    LU, piv, _ = torch.linalg.lu_factor_ex(M)
    sol = torch.linalg.lu_solve(LU, piv, torch.cat((Ai, Ci, bi), -1))
    V, Y, zb = sol[..., :n], sol[..., n : 2 * n], sol[..., 2 * n :]  # Z A_i, Z C_i, Z b_i
    A = Aj @ V
    b = _mm_add(Aj, _mm_add(Y, etaj, zb), bj)
    C = _mm_add(Aj @ Y, Aj.mT, Cj)
    eta = _mm_add(V.mT, etaj - Jj @ bi, etai)
    J = _mm_add(V.mT, Jj @ Ai, Ji)
    return A, b, C, eta, J


def _filter_op_prefix(ei: Elems, ej: Elems) -> Elems:
    """``a_i x a_j`` when ``a_i`` is a prefix (A_i = 0, eta_i = 0, J_i = 0): condition
    N(b_i, C_i) on the information (eta_j, J_j), then push it through (A_j, b_j, C_j)."""
    Ai, bi, Ci, etai, Ji = ei
    Aj, bj, Cj, etaj, Jj = ej
    n = Ai.shape[-1]
    M = Ci @ Jj
    M.diagonal(dim1=-2, dim2=-1).add_(1.0)
    LU, piv, _ = torch.linalg.lu_factor_ex(M)
    sol = torch.linalg.lu_solve(LU, piv, torch.cat((Ci, _mm_add(Ci, etaj, bi)), -1))
    Y, mb = sol[..., :n], sol[..., n:]  # Z C_i, Z (b_i + C_i eta_j)
    b = _mm_add(Aj, mb, bj)
    C = _mm_add(Aj @ Y, Aj.mT, Cj)
    zeros = Ai.new_zeros(()).expand(*C.shape)
    return zeros, b, C, zeros[..., :1], zeros


def _smooth_op(ei: Elems, ej: Elems) -> Elems:
    """Combine smoother elements, ``i`` earlier in time than ``j``."""
    Ei, gi, Li = ei
    Ej, gj, Lj = ej
    return Ei @ Ej, _mm_add(Ei, gj, gi), _mm_add(Ei @ Lj, Ei.mT, Li)


def _smooth_op_suffix(ei: Elems, ej: Elems) -> Elems:
    """As :func:`_smooth_op` when ``j`` is a suffix ending at T-1 (E_j = 0)."""
    Ei, gi, Li = ei
    Ej, gj, Lj = ej
    L = _mm_add(Ei @ Lj, Ei.mT, Li)
    return Ej.new_zeros(()).expand(*L.shape), _mm_add(Ei, gj, gi), L


def _filter_elements(p) -> tuple[Elems, Tensor]:
    """Elements a_t for all t at once. The first is the plain Kalman update of the
    prior, obtained from the generic formula with F_{-1} = 0, c_{-1} = m0,
    Q_{-1} = P0. With S = H Q H^T + R = L L^T, U = L^{-1} H, V = L^{-1} H Q = U Q,
    w = L^{-1} (y - e - H c):

        A = F - V^T (U F),  b = c + V^T w,  C = Q - V^T V,
        eta = (U F)^T w,    J = (U F)^T (U F).
    """
    batch = p.batch
    n = p.m0.shape[-2]
    T = p.y.shape[-3]
    F0 = torch.zeros_like(p.P0)
    Fx = _cat_time(F0, p.F, T)
    cx = _cat_time(p.m0, p.c, T)
    Qx = _cat_time(p.P0, p.Q, T)
    H = p.H
    HQ = H @ Qx
    L, ok = _cholesky(HQ @ H.mT + p.R)
    r = p.y - p.e - H @ cx
    shape = torch.broadcast_shapes(H.shape[:-1], HQ.shape[:-1], r.shape[:-1])
    rhs = torch.cat((H.expand(*shape, n), HQ.expand(*shape, n), r.expand(*shape, 1)), -1)
    sol = torch.linalg.solve_triangular(L, rhs, upper=False)
    U, V, w = sol[..., :n], sol[..., n : 2 * n], sol[..., 2 * n :]
    UF = U @ Fx
    A = Fx - V.mT @ UF
    b = cx + V.mT @ w
    C = _sym(Qx - V.mT @ V)
    eta = UF.mT @ w
    J = _sym(UF.mT @ UF)
    elems = tuple(x.expand(*batch, *x.shape[-3:]) for x in (A, b, C, eta, J))
    return elems, ok.reshape(*ok.shape[:-1], -1).all(-1).expand(batch)


def _cat_time(first: Tensor, rest: Tensor, T: int) -> Tensor:
    """``first (..., a, b)`` at t = 0, then ``rest (..., T-1|1, a, b)`` for t >= 1."""
    rest = rest.expand(*rest.shape[:-3], T - 1, *rest.shape[-2:])
    shape = torch.broadcast_shapes(first.shape[:-2], rest.shape[:-3])
    return torch.cat((first.unsqueeze(-3).expand(*shape, 1, *first.shape[-2:]), rest.expand(*shape, *rest.shape[-3:])), -3)


class _BlockLayout:
    """Per-time inputs rearranged once so that step j of every block is one
    contiguous slice: ``X (..., T|1, a, b)`` -> ``(..., L, nb, a, b)``, t = b L + j,
    zero-padded past T. Shared inputs (time dim 1) stay as they are. ``first`` (the
    prior's stand-in for the step into t = 0) makes it the layout of X_{t-1} (the
    dynamics into t)."""

    def __init__(self, X: Tensor, T: int, L: int, nb: int, first: Tensor | None = None, pad_eye: bool = False):
        self.shared = X.shape[-3] == 1
        self.X, self.first, self.nb = X, first, nb
        if self.shared:
            return
        if first is not None:  # shift: entry t holds X_{t-1}
            shape = torch.broadcast_shapes(first.shape[:-2], X.shape[:-3])
            X = torch.cat((first.unsqueeze(-3).expand(*shape, 1, *first.shape[-2:]), X.expand(*shape, *X.shape[-3:])), -3)
        pad = nb * L - T
        if pad:  # padded steps: zeros, or the identity for R (keeps S positive definite)
            fill = X.new_zeros(*X.shape[:-3], pad, *X.shape[-2:])
            if pad_eye:
                fill = fill + torch.eye(X.shape[-1], dtype=X.dtype, device=X.device)
            X = torch.cat((X, fill), -3)
        self.Xb = X.reshape(*X.shape[:-3], nb, L, *X.shape[-2:]).transpose(-4, -3).contiguous()

    def step(self, j: int) -> Tensor:
        """(..., nb, a, b) (or broadcastable) values at t = b L + j."""
        if not self.shared:
            return self.Xb[..., j, :, :, :]
        X = self.X[..., :1, :, :]
        if self.first is None or j > 0:
            return X
        shape = torch.broadcast_shapes(self.first.shape[:-2], X.shape[:-3])
        return torch.cat((self.first.unsqueeze(-3).expand(*shape, 1, *X.shape[-2:]),
                          X.expand(*shape, self.nb - 1, *X.shape[-2:])), -3)  # fmt: skip


def _blocked_smoother(p, L: int):
    """Filter and smoother scans evaluated in blocks of L steps (same elements, same
    result; ``block=L`` of :func:`parallel_smoother`). With nb blocks, t = b L + j:

    Filter. 1. Block aggregates a_{bL} x ... x a_{bL+L-1}, batched over blocks, as
    the left fold in Kalman form: conditioned on xi = dx_{bL-1}, dx_t | xi, y ~
    N(A xi + b, C) is a Kalman filter with xi known, and p(y | xi) ∝ N_I(eta, J)
    collects the whitened innovations' dependence on xi:

        Abar = F A, bbar = F b + c, Cbar = F C F^T + Q, S = H Cbar H^T + R = L L^T,
        W_c = L^-1 H Cbar, W_a = L^-1 H Abar, w = L^-1 (y - e - H bbar),
        C = Cbar - W_c^T W_c, A = Abar - W_c^T W_a, b = bbar + W_c^T w,
        J += W_a^T W_a, eta += W_a^T w.

    2. The associative scan over the block aggregates gives the filtered moments at
    each block's end. 3. Within blocks, the plain Kalman filter from the previous
    block's end, which also gives log p(y) and, at step t, the smoother element of
    t-1 (RTS gain G_{t-1} = P_{t-1} F_{t-1}^T P_{t|t-1}^{-1}).

    Smoother, on those elements in the same layout, shifted by one step (block b
    holds t-1 = bL-1 .. bL+L-2; the slot t = -1 holds the identity element, slots
    after the last element are inert since E_{T-1} = 0): 1. block aggregates by the
    right fold, 2. the suffix scan over blocks, 3. back through each block,
    m^s = g + E m^s_next, P^s = L + E P^s_next E^T, Cov(x_{t+1}, x_t) = P^s_next E^T.

    Steps past the end are computed on padded inputs (identity R and Q) and dropped.
    No n x n LU per step and ~40% fewer flops than the element-wise filter scan;
    O(L + log(T/L)) sequential steps, each a batched op over the nb blocks.
    """
    T = p.y.shape[-3]
    n = p.m0.shape[-2]
    nb = T // L + 1  # room for t = 0..T (the smoother's last element sits at t = T)
    batch = p.batch
    dt, dev = p.P0.dtype, p.P0.device
    eye = torch.eye(n, dtype=dt, device=dev)
    lay = [
        _BlockLayout(p.F, T, L, nb, torch.zeros_like(p.P0)), _BlockLayout(p.c, T, L, nb, p.m0),
        _BlockLayout(p.Q, T, L, nb, p.P0, pad_eye=True), _BlockLayout(p.H, T, L, nb), _BlockLayout(p.e, T, L, nb),
        _BlockLayout(p.R, T, L, nb, pad_eye=True), _BlockLayout(p.y, T, L, nb),
    ]  # fmt: skip
    count = _BlockLayout(p.count[..., None, None].expand(*batch, T, 1, 1), T, L, nb).Xb[..., 0, 0]  # (*B, L, nb)
    tb = torch.arange(nb * L, device=dev).reshape(nb, L).T  # (L, nb) time of each slot
    oks = []
    # filter 1. block aggregates
    A = eye.expand(*batch, nb, n, n)
    b = torch.zeros(*batch, nb, n, 1, dtype=dt, device=dev)
    C = torch.zeros(*batch, nb, n, n, dtype=dt, device=dev)
    eta, J = b, C
    for j in range(L):
        F_, c_, Q_, H_, e_, R_, y_ = (x.step(j) for x in lay)
        if j == 0:
            Ab, bb, Cb = F_.expand(*batch, nb, n, n), c_.expand(*batch, nb, n, 1), Q_.expand(*batch, nb, n, n)
        else:
            Ab, bb, Cb = F_ @ A, _mm_add(F_, b, c_), _mm_add(F_ @ C, F_.mT, Q_)
        HC = H_ @ Cb
        Lc, okj = _cholesky(_mm_add(HC, H_.mT, R_))
        HA = H_ @ Ab
        r0 = y_ - e_ - H_ @ bb
        HC, HA = torch.broadcast_tensors(HC, HA)
        sol = torch.linalg.solve_triangular(Lc, torch.cat((HC, HA, r0.expand(*HA.shape[:-1], 1)), -1), upper=False)
        Wc, Wa, w = sol[..., :n], sol[..., n : 2 * n], sol[..., 2 * n :]
        WcT, WaT = Wc.mT, Wa.mT
        C = Cb - WcT @ Wc
        A = Ab - WcT @ Wa
        b = _mm_add(WcT, w, bb)
        J = _mm_add(WaT, Wa, J)
        eta = _mm_add(WaT, w, eta)
        oks.append(okj | (tb[j] >= T))
    # filter 2. scan over blocks: filtered moments at each block's end
    _, mb, Pb, _, _ = associative_scan(_filter_op, (A, b, C, eta, J), _filter_op_prefix)
    # filter 3. Kalman filter within blocks (block 0 starts from the prior through F_{-1} = 0)
    m = torch.cat((torch.zeros_like(mb[..., :1, :, :]), mb[..., :-1, :, :]), -3)
    P = torch.cat((torch.zeros_like(Pb[..., :1, :, :]), _sym(Pb[..., :-1, :, :])), -3)
    lls = []
    out_m = m.new_empty(*batch, nb, L, n, 1)  # time-major: slot (b, j) is t = b L + j
    out_P = P.new_empty(*batch, nb, L, n, n)
    sm = ([], [], [])
    jT = T - (nb - 1) * L  # the last block's slot of t = T
    for j in range(L):
        F_, c_, Q_, H_, e_, R_, y_ = (x.step(j) for x in lay)
        FP = F_ @ P
        Pp = _mm_add(FP, F_.mT, Q_)
        mp = _mm_add(F_, m, c_)
        # smoother element of t-1 (fixed below at t = 0, t = T and past T)
        Lp, okp = _cholesky_rounded(Pp)  # for the RTS gain only
        G = torch.linalg.solve_triangular(Lp.mT, torch.linalg.solve_triangular(Lp, FP, upper=False), upper=True).mT
        for lst, x in zip(sm, (G, m - G @ mp, P - G @ FP)):
            lst.append(x)
        if j == jT:
            last = (m[..., -1, :, :], P[..., -1, :, :])
        HP = H_ @ Pp
        Lc, okj = _cholesky(_mm_add(HP, H_.mT, R_))
        r = y_ - e_ - H_ @ mp
        sol = torch.linalg.solve_triangular(Lc, torch.cat((HP, r.expand(*HP.shape[:-1], 1)), -1), upper=False)
        Wp, w = sol[..., :n], sol[..., n:]
        WpT = Wp.mT
        P = _sym(Pp - WpT @ Wp)
        m = _mm_add(WpT, w, mp)
        lls.append(_gaussian_loglik_white(w, Lc, count[..., j, :]))
        oks.append(okj | (tb[j] >= T))
        oks.append(okp | (tb[j] < 1) | (tb[j] >= T))
        out_m[..., j, :, :] = m
        out_P[..., j, :, :] = P
    ll = torch.where(tb < T, torch.stack(lls, -2), 0.0).sum((-2, -1))
    ok = torch.stack(oks, -1).reshape(*batch, -1).all(-1)
    # smoother 1. block aggregates (slot (j, b) holds time b L + j - 1), from each end
    Eb, gb, Lb = (torch.stack(x, -4) for x in sm)  # (*B, L, nb, ., .)
    # slot t = 0 holds the identity element, t = T the last one (E = 0, g = m_{T-1},
    # L = P_{T-1}); slots past it are never reached (E = 0 stops the fold)
    Eb[..., 0, 0, :, :] = eye
    gb[..., 0, 0, :, :] = 0.0
    Lb[..., 0, 0, :, :] = 0.0
    Eb[..., jT, -1, :, :] = 0.0
    gb[..., jT, -1, :, :] = last[0]
    Lb[..., jT, -1, :, :] = last[1]
    Eb[..., jT + 1 :, -1, :, :] = eye
    gb[..., jT + 1 :, -1, :, :] = 0.0
    Lb[..., jT + 1 :, -1, :, :] = 0.0
    Ea = eye.expand(*batch, nb, n, n)
    ga, La = torch.zeros_like(m), torch.zeros_like(P)
    for j in range(L - 1, -1, -1):
        Ej = Eb[..., j, :, :, :]
        Ea, ga, La = Ej @ Ea, _mm_add(Ej, ga, gb[..., j, :, :, :]), _mm_add(Ej @ La, Ej.mT, Lb[..., j, :, :, :])
    # smoother 2. suffix scan; block b starts from the smoothed moments at block b+1's start
    _, ms, Ps = associative_scan(_smooth_op, (Ea, ga, La), _smooth_op_suffix, reverse=True)
    m = torch.cat((ms[..., 1:, :, :], torch.zeros_like(ms[..., :1, :, :])), -3)
    P = torch.cat((Ps[..., 1:, :, :], torch.zeros_like(Ps[..., :1, :, :])), -3)
    # smoother 3. back through each block
    sm_m, sm_P, sm_X = out_m.new_empty(out_m.shape), out_P.new_empty(out_P.shape), out_P.new_empty(out_P.shape)
    for j in range(L - 1, -1, -1):
        Ej = Eb[..., j, :, :, :]
        sm_X[..., j, :, :] = P @ Ej.mT  # Cov(x_{t}, x_{t-1}) with P = P^s_t
        m = _mm_add(Ej, m, gb[..., j, :, :, :])
        P = _sym(_mm_add(Ej @ P, Ej.mT, Lb[..., j, :, :, :]))
        sm_m[..., j, :, :], sm_P[..., j, :, :] = m, P

    def time_major(x, start, stop):  # (*B, nb, L, a, b) -> (*B, T', a, b)
        return x.reshape(*batch, nb * L, *x.shape[-2:])[..., start:stop, :, :]

    return (
        time_major(out_m, 0, T), time_major(out_P, 0, T), ll, ok,
        time_major(sm_m, 1, T + 1), time_major(sm_P, 1, T + 1), time_major(sm_X, 1, T),
    )  # fmt: skip


def _gaussian_loglik_white(w: Tensor, L: Tensor, count: Tensor) -> Tensor:
    """log N(r; 0, L L^T) from the whitened residual ``w = L^-1 r``."""
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * ((w * w).sum((-2, -1)) + logdet + count * _LOG_2PI)


def _scan_filter(p):
    """Filter by the element-wise associative scan; then the predictive moments and
    log p(y) batched over t."""
    T = p.y.shape[-3]
    elems, ok = _filter_elements(p)
    _, mf, Pf, _, _ = associative_scan(_filter_op, elems, _filter_op_prefix)
    FP = p.F @ Pf[..., :-1, :, :]
    P_pred = _cat_time(p.P0, _mm_add(FP, p.F.mT, p.Q), T)
    m_pred = _cat_time(p.m0, _mm_add(p.F, mf[..., :-1, :, :], p.c), T)
    HP = p.H @ P_pred
    Ls, okl = _cholesky(_mm_add(HP, p.H.mT, p.R))
    r = p.y - p.H @ m_pred - p.e
    ll = _gaussian_loglik(r, Ls, p.count).sum(-1)
    ok = ok & okl.reshape(*okl.shape[:-1], -1).all(-1)
    FP = torch.cat((torch.zeros_like(FP[..., :1, :, :]), FP), -3)
    return mf, Pf, m_pred, P_pred, FP, ll, ok


def _auto_block(T: int, device: torch.device) -> int | None:
    """Blocks of ~sqrt(T) on CPUs (fewer flops, no per-step LU); the pure O(log T)
    scan elsewhere (launch latency dominates on accelerators) and for short T."""
    if device.type != "cpu" or T < 64:
        return None
    return max(2, round(math.sqrt(T)))


def parallel_smoother(
    model: LinearGaussianSSM, y: Tensor, mask: Tensor | None = None, block: int | str | None = "auto"
) -> SmootherResult:
    """Kalman filter and RTS smoother by associative scans (module docstring).

    Same arguments, returns and raises as
    :func:`heli_torch.inference.kalman.rts_smoother`, to which it is equal up to
    rounding, plus:

    Args:
        block: how the scans are evaluated. ``None``: the element-wise odd-even
            scans, O(log T) sequential levels of batched ops. An int L: blocks of L
            steps folded sequentially (batched over blocks), the blocks scanned
            (:func:`_blocked_smoother`): O(L + log(T/L)) levels, fewer flops, no
            n x n LU per step, cache-sized batches. ``"auto"``: L ~ sqrt(T) on CPU
            (faster there), ``None`` on other devices (fewer launches).

    Work O(T n^3).
    """
    p = _prepare(model, y, mask)
    T = p.y.shape[-3]
    n = p.m0.shape[-2]
    if block == "auto":
        block = _auto_block(T, p.y.device)
    if block is not None and (not isinstance(block, int) or block < 1):
        raise ValueError(f"block: expected None, 'auto' or an int >= 1, got {block!r}")
    if block is not None and 1 < block < T:
        mf, Pf, ll, ok, mean, cov, cross = _blocked_smoother(p, block)
    else:
        mf, Pf, m_pred, P_pred, FP, ll, ok = _scan_filter(p)
        Pf = _sym(Pf)  # the combines keep symmetry only up to rounding
        if T > 1:
            # smoother elements with the RTS gains G_t = P_t F_t^T P_{t+1|t}^{-1}
            Lp, okg = _cholesky_rounded(P_pred[..., 1:, :, :])
            FPn = FP[..., 1:, :, :]
            G = torch.linalg.solve_triangular(Lp.mT, torch.linalg.solve_triangular(Lp, FPn, upper=False), upper=True).mT
            ok = ok & okg.reshape(*okg.shape[:-1], -1).all(-1)
            g = mf[..., :-1, :, :] - G @ m_pred[..., 1:, :, :]
            Lc = Pf[..., :-1, :, :] - G @ FPn
            sm = (
                torch.cat((G, torch.zeros_like(G[..., :1, :, :])), -3),
                torch.cat((g, mf[..., -1:, :, :]), -3),
                torch.cat((Lc, Pf[..., -1:, :, :]), -3),
            )
            _, mean, cov = associative_scan(_smooth_op, sm, _smooth_op_suffix, reverse=True)
            cov = _sym(cov)
            cross = cov[..., 1:, :, :] @ G.mT
        else:
            mean, cov = mf, Pf
            cross = Pf.new_zeros(*p.batch, 0, n, n)
    return SmootherResult(
        mean.squeeze(-1).expand(*p.batch, T, n), cov.expand(*p.batch, T, n, n), cross,
        mf.squeeze(-1).expand(*p.batch, T, n), Pf.expand(*p.batch, T, n, n), ll.expand(p.batch), ok.expand(p.batch),
    )  # fmt: skip
