"""The loops of :func:`~.kalman.information_smoother` in one native call (CPU, float32/64).

The same equations as the torch code (read that docstring), per step a few products of
``n x n`` matrices (n ~ 37): at that size each torch op costs more in dispatch than in
flops, so the forward filter and the backward RTS pass are written here in C, compiled
on first use with :func:`heli_torch.dynamics.fast.load_native` (``-O3 -march=native``,
cached per CPU; without ``-march=native`` where the compiler refuses it) and called
through ctypes. None where it cannot run, and the caller runs the torch loop.

Every factor is kept as an upper triangle ``U = L^T`` and every product is written as
sums of whole rows (``C[i, :] = sum_k a_ik B[k, :]``) in SIMD vectors over rows padded to
a multiple of 8, four rows of C at a time (the triangular solves: four rows, then their
4 x 4 triangle), the sums held in registers. The compiler fuses multiply-adds (FMA), so
the rounding differs from the torch code's (~1e-15 relative at n = 37; the tests hold
them to 1e-10). Per step, with ``U_p^T U_p = P_{t|t-1}``, ``U_s^T U_s = S_t``:

    forward  W = F_{t-1} P_{t-1},   P_{t|t-1} = W F_{t-1}^T + Q (upper triangle)
             G_{t-1}^T = P_{t|t-1}^{-1} W              (two triangular solves with U_p)
             S_t = I + U_p J_t U_p^T,   X = U_s^{-T} U_p   (= Ls^-1 Lp^T of the torch code)
             P_t = X^T X (lower triangle),   v = h_t - J_t m_{t|t-1},  m_t = m_{t|t-1} + P_t v
             quad_t = -2 h_t^T m_{t|t-1} + m_{t|t-1}^T J_t m_{t|t-1} - v^T P_t v  (= |X v|^2),
             logdet_t = 2 sum_i log U_s[i, i]
    backward m^s_t = m_t + G_t (m^s_{t+1} - m_{t+1|t})
             P^s_t = P_t + G_t (P^s_{t+1} - P_{t+1|t}) G_t^T (lower triangle),
             Cov(dx_{t+1}, dx_t | y) = P^s_{t+1} G_t^T

No workspace in time beyond the outputs: the forward pass keeps ``m_{t+1|t}`` in
``mean[t]``, ``P_{t+1|t}`` in ``cov[t]`` and ``G_t^T`` in ``cross[t]``, which the backward
pass reads just before it overwrites them. A Cholesky factorisation fails where a pivot
is not > 0 (NaN included), like LAPACK's ``potrf``; its count is returned and the loop
goes on (the outputs are then not to be trusted, as with the torch code).
"""

from __future__ import annotations

import ctypes
import math

import torch
from torch import Tensor

from ..dynamics.fast import load_native

_TEMPLATE = r"""
/* vectors of VL elements; every workspace matrix is n x n in rows of ld >= n elements
   (ld a multiple of VL, the padding kept 0), so that every row splits into whole
   vectors; the compiler maps them onto the machine's SIMD registers */
typedef REAL vec_SUF __attribute__((vector_size(VL * sizeof(REAL)), aligned(sizeof(REAL)), may_alias));
#define LD_SUF(p) (*(const vec_SUF *)(p))
#define ST_SUF(p, v) (*(vec_SUF *)(p) = (v))

/* out[j] = (init[j] + sign sum_{k0 <= k < k1} coef[k * cs] M[k, j]) / d for the
   columns jv0 VL <= j < je of one row (rows of M ld apart; init NULL: 0; d 1: none) */
static inline void rowsum_SUF(int ld, int jv0, int je, int k0, int k1, const REAL *coef, int cs, REAL sign,
                              const REAL *restrict M, const REAL *init, REAL d, REAL *out) {
    for (int j = jv0 * VL; j < je; j += VL) {
        vec_SUF acc = init ? LD_SUF(init + j) : (vec_SUF){0};
        for (int k = k0; k < k1; k++) acc += (sign * coef[k * cs]) * LD_SUF(M + k * ld + j);
        if (d != 1) acc /= d;
        ST_SUF(out + j, acc);
    }
}

/* rowsum for the four rows r = 0..3 at once (they share the loads of M's rows): the
   coefficient of row r at k is coef[k * ck + r * cr]; init and out rows ld apart */
static inline void rowsum4_SUF(int ld, int jv0, int je, int k0, int k1, const REAL *coef, int ck, int cr,
                               REAL sign, const REAL *restrict M, const REAL *init, REAL *out) {
    const REAL *a0 = coef, *a1 = coef + cr, *a2 = coef + 2 * cr, *a3 = coef + 3 * cr;
    int j = jv0 * VL;
    for (; j + 2 * VL <= je; j += 2 * VL) {  /* two vectors per row: 8 sums in registers */
        vec_SUF c0 = {0}, c1 = {0}, c2 = {0}, c3 = {0}, e0 = {0}, e1 = {0}, e2 = {0}, e3 = {0};
        if (init) {
            c0 = LD_SUF(init + j); c1 = LD_SUF(init + ld + j);
            c2 = LD_SUF(init + 2 * ld + j); c3 = LD_SUF(init + 3 * ld + j);
            e0 = LD_SUF(init + j + VL); e1 = LD_SUF(init + ld + j + VL);
            e2 = LD_SUF(init + 2 * ld + j + VL); e3 = LD_SUF(init + 3 * ld + j + VL);
        }
        for (int k = k0; k < k1; k++) {
            const vec_SUF b = LD_SUF(M + k * ld + j), g = LD_SUF(M + k * ld + j + VL);
            const REAL x0 = sign * a0[k * ck], x1 = sign * a1[k * ck], x2 = sign * a2[k * ck], x3 = sign * a3[k * ck];
            c0 += x0 * b; c1 += x1 * b; c2 += x2 * b; c3 += x3 * b;
            e0 += x0 * g; e1 += x1 * g; e2 += x2 * g; e3 += x3 * g;
        }
        ST_SUF(out + j, c0); ST_SUF(out + ld + j, c1); ST_SUF(out + 2 * ld + j, c2); ST_SUF(out + 3 * ld + j, c3);
        ST_SUF(out + j + VL, e0); ST_SUF(out + ld + j + VL, e1);
        ST_SUF(out + 2 * ld + j + VL, e2); ST_SUF(out + 3 * ld + j + VL, e3);
    }
    for (; j < je; j += VL) {
        vec_SUF c0 = {0}, c1 = {0}, c2 = {0}, c3 = {0};
        if (init) {
            c0 = LD_SUF(init + j); c1 = LD_SUF(init + ld + j);
            c2 = LD_SUF(init + 2 * ld + j); c3 = LD_SUF(init + 3 * ld + j);
        }
        for (int k = k0; k < k1; k++) {
            const vec_SUF b = LD_SUF(M + k * ld + j);
            c0 += (sign * a0[k * ck]) * b; c1 += (sign * a1[k * ck]) * b;
            c2 += (sign * a2[k * ck]) * b; c3 += (sign * a3[k * ck]) * b;
        }
        ST_SUF(out + j, c0); ST_SUF(out + ld + j, c1); ST_SUF(out + 2 * ld + j, c2); ST_SUF(out + 3 * ld + j, c3);
    }
}

/* C = A B (A's rows of lda elements, B and C padded), four rows of C at a time */
static void mm_SUF(int n, int ld, const REAL *restrict A, int lda, const REAL *restrict B, REAL *restrict C) {
    int i = 0;
    for (; i + 4 <= n; i += 4) rowsum4_SUF(ld, 0, ld, 0, n, A + i * lda, 1, lda, 1, B, 0, C + i * ld);
    for (; i < n; i++) rowsum_SUF(ld, 0, ld, 0, n, A + i * lda, 1, 1, B, 0, 1, C + i * ld);
}

static void transpose_SUF(int n, int ld, const REAL *restrict A, REAL *restrict B) {
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) B[j * ld + i] = A[i * ld + j];
}

/* copy the lower triangle onto the upper one, or the upper onto the lower */
static void mirror_lower_SUF(int n, int ld, REAL *A) {
    for (int i = 0; i < n; i++)
        for (int j = 0; j < i; j++) A[j * ld + i] = A[i * ld + j];
}

static void mirror_upper_SUF(int n, int ld, REAL *A) {
    for (int i = 0; i < n; i++)
        for (int j = i + 1; j < n; j++) A[j * ld + i] = A[i * ld + j];
}

/* upper Cholesky factor U of A (U^T U = A; reads A's upper triangle; U's lower part
   0), row by row: U[i, j] = (A[i, j] - sum_{k<i} U[k, i] U[k, j]) / U[i, i] for j >= i,
   U[i, i] = sqrt(A[i, i] - sum_{k<i} U[k, i]^2), four rows at a time (their sums over
   the rows k < i shared). Returns 0 or the first failed pivot + 1 (not > 0, NaN
   included) and goes on past it. */
static int chol_upper_SUF(int n, int ld, const REAL *restrict A, REAL *restrict U) {
    int info = 0, i = 0;
    for (; i + 4 <= n; i += 4) {  /* rows i..i+3: the sums over k < i shared, then their triangle */
        const int j0 = i / VL * VL;
        rowsum4_SUF(ld, i / VL, ld, 0, i, U + i, ld, 1, -1, U, A + i * ld, U + i * ld);
        for (int r = 0; r < 4; r++) {
            REAL *ur = U + (i + r) * ld;
            for (int q = 0; q < r; q++) {
                const REAL *uq = U + (i + q) * ld;
                const REAL a = uq[i + r];
                for (int j = i + r; j < n; j++) ur[j] -= a * uq[j];
            }
            const REAL s = ur[i + r];
            if (!(s > 0) && !info) info = i + r + 1;
            const REAL d = (REAL)sqrt((double)s);
            for (int j = j0; j < i + r; j++) ur[j] = 0;
            ur[i + r] = d;
            for (int j = i + r + 1; j < n; j++) ur[j] /= d;
        }
    }
    for (; i < n; i++) {
        const int jv = i / VL;
        REAL *ui = U + i * ld;
        rowsum_SUF(ld, jv, ld, 0, i, U + i, ld, -1, U, A + i * ld, 1, ui);
        const REAL s = ui[i];
        if (!(s > 0) && !info) info = i + 1;
        const REAL d = (REAL)sqrt((double)s);
        for (int j = jv * VL; j < i; j++) ui[j] = 0;
        ui[i] = d;
        for (int j = i + 1; j < n; j++) ui[j] /= d;
    }
    return info;
}

/* X = U^{-T} X (forward substitution with the lower U^T), in place: rows i..i+3 at a
   time, their sums over the rows k < i shared, then the 4 x 4 triangle in registers */
static void solve_ut_SUF(int n, int ld, const REAL *restrict U, REAL *restrict X) {
    int i = 0;
    for (; i + 4 <= n; i += 4) {
        const REAL *u = U + i;  /* u[k * ld + r] = U[k, i + r] */
        const REAL d0 = U[i * ld + i], d1 = U[(i + 1) * ld + i + 1];
        const REAL d2 = U[(i + 2) * ld + i + 2], d3 = U[(i + 3) * ld + i + 3];
        REAL *x = X + i * ld;
        for (int j = 0; j < ld; j += VL) {
            vec_SUF a0 = LD_SUF(x + j), a1 = LD_SUF(x + ld + j), a2 = LD_SUF(x + 2 * ld + j), a3 = LD_SUF(x + 3 * ld + j);
            for (int k = 0; k < i; k++) {
                const vec_SUF b = LD_SUF(X + k * ld + j);
                const REAL *uk = u + k * ld;
                a0 -= uk[0] * b; a1 -= uk[1] * b; a2 -= uk[2] * b; a3 -= uk[3] * b;
            }
            a0 /= d0;
            a1 -= u[i * ld + 1] * a0; a1 /= d1;
            a2 -= u[i * ld + 2] * a0; a2 -= u[(i + 1) * ld + 2] * a1; a2 /= d2;
            a3 -= u[i * ld + 3] * a0; a3 -= u[(i + 1) * ld + 3] * a1; a3 -= u[(i + 2) * ld + 3] * a2; a3 /= d3;
            ST_SUF(x + j, a0); ST_SUF(x + ld + j, a1); ST_SUF(x + 2 * ld + j, a2); ST_SUF(x + 3 * ld + j, a3);
        }
    }
    for (; i < n; i++)
        rowsum_SUF(ld, 0, ld, 0, i, U + i, ld, -1, X, X + i * ld, U[i * ld + i], X + i * ld);
}

/* X = U^{-1} X (back substitution with the upper U), in place, blocked likewise from the
   bottom: rows i-3..i, their sums over the rows k > i shared */
static void solve_u_SUF(int n, int ld, const REAL *restrict U, REAL *restrict X) {
    int i = n - 1;
    for (; i >= 3; i -= 4) {
        const int i0 = i - 3;
        const REAL *u0 = U + i0 * ld, *u1 = u0 + ld, *u2 = u1 + ld, *u3 = u2 + ld;
        const REAL d0 = u0[i0], d1 = u1[i0 + 1], d2 = u2[i0 + 2], d3 = u3[i0 + 3];
        REAL *x = X + i0 * ld;
        for (int j = 0; j < ld; j += VL) {
            vec_SUF a0 = LD_SUF(x + j), a1 = LD_SUF(x + ld + j), a2 = LD_SUF(x + 2 * ld + j), a3 = LD_SUF(x + 3 * ld + j);
            for (int k = i + 1; k < n; k++) {
                const vec_SUF b = LD_SUF(X + k * ld + j);
                a0 -= u0[k] * b; a1 -= u1[k] * b; a2 -= u2[k] * b; a3 -= u3[k] * b;
            }
            a3 /= d3;
            a2 -= u2[i] * a3; a2 /= d2;
            a1 -= u1[i] * a3; a1 -= u1[i - 1] * a2; a1 /= d1;
            a0 -= u0[i] * a3; a0 -= u0[i - 1] * a2; a0 -= u0[i - 2] * a1; a0 /= d0;
            ST_SUF(x + j, a0); ST_SUF(x + ld + j, a1); ST_SUF(x + 2 * ld + j, a2); ST_SUF(x + 3 * ld + j, a3);
        }
    }
    for (; i >= 0; i--)
        rowsum_SUF(ld, 0, ld, i + 1, n, U + i * ld, 1, -1, X, X + i * ld, U[i * ld + i], X + i * ld);
}

/* the lower triangle of C0 + A^T B into C (and a few entries right of the diagonal),
   four rows at a time */
static void atb_lower_SUF(int n, int ld, const REAL *restrict A, const REAL *restrict B, const REAL *C0,
                          REAL *restrict C) {
    int i = 0;
    for (; i + 4 <= n; i += 4) {
        const int ld_i = ((i + 3) / VL + 1) * VL;  /* the vectors up to the diagonal of row i + 3 */
        rowsum4_SUF(ld, 0, ld_i, 0, n, A + i, ld, 1, 1, B, C0 ? C0 + i * ld : 0, C + i * ld);
    }
    for (; i < n; i++) {
        const int ld_i = (i / VL + 1) * VL;
        rowsum_SUF(ld, 0, ld_i, 0, n, A + i, ld, 1, B, C0 ? C0 + i * ld : 0, 1, C + i * ld);
    }
}

/* y = sum_k x[k] M[k, :] over padded rows (M symmetric or transposed: y = M^T x) */
static void vm_SUF(int n, int ld, const REAL *restrict x, const REAL *restrict M, REAL *restrict y) {
    for (int j = 0; j < ld; j += VL) {
        vec_SUF acc = {0};
        for (int k = 0; k < n; k++) acc += x[k] * LD_SUF(M + k * ld + j);
        ST_SUF(y + j, acc);
    }
}

static void load_SUF(int n, int ld, const REAL *restrict src, REAL *restrict dst) {  /* unpadded -> padded */
    for (int i = 0; i < n; i++) memcpy(dst + i * ld, src + (int64_t)i * n, sizeof(REAL) * n);
}

static void store_SUF(int n, int ld, const REAL *restrict src, REAL *restrict dst) {  /* padded -> unpadded */
    for (int i = 0; i < n; i++) memcpy(dst + (int64_t)i * n, src + i * ld, sizeof(REAL) * n);
}

/* the whole filter and smoother: *status = the number of failed factorisations, or -1
   if out of memory; *ll2 = sum_t (quad_t + logdet_t) */
void info_smoother_SUF(int T, int n, int q_shared,
                       const REAL *F, const REAL *c, const REAL *Q, const REAL *J, const REAL *h,
                       const REAL *m0, const REAL *P0,
                       REAL *mean, REAL *cov, REAL *cross, REAL *fmean, REAL *fcov, double *ll2, int *status) {
    const int ld = (n + VL - 1) / VL * VL;
    const int64_t nn = (int64_t)n * n, mm = (int64_t)n * ld;
    const int nbuf = 11;
    REAL *work = (REAL *)calloc(nbuf * mm + 4 * ld + 2 * VL, sizeof(REAL));
    if (!work) { *status = -1; return; }
    REAL *W = work, *Up = W + mm, *Ft = Up + mm, *B = Ft + mm, *C = B + mm, *Us = C + mm, *X = Us + mm;
    REAL *Pf = X + mm, *Pp = Pf + mm, *G = Pp + mm, *Qp = G + mm;
    REAL *mp = Qp + mm, *Jm = mp + ld, *v = Jm + ld, *u = v + ld;
    int fails = 0;
    double acc = 0;
    if (T > 1 && q_shared) load_SUF(n, ld, Q, Qp);
    for (int t = 0; t < T; t++) {
        REAL *mf = fmean + t * n;
        if (t == 0) {
            for (int i = 0; i < n; i++) mp[i] = m0[i];
            load_SUF(n, ld, P0, W);
            mirror_lower_SUF(n, ld, W);  /* the torch code reads P0's lower triangle */
            fails += chol_upper_SUF(n, ld, W, Up) != 0;
        } else {
            const REAL *Fm = F + (t - 1) * nn, *mprev = fmean + (t - 1) * n;
            for (int i = 0; i < n; i++)
                for (int j = 0; j < n; j++) Ft[j * ld + i] = Fm[i * n + j];
            vm_SUF(n, ld, mprev, Ft, mp);             /* m_{t|t-1} = F m_{t-1} + c */
            for (int i = 0; i < n; i++) mp[i] += c[(t - 1) * n + i];
            for (int i = 0; i < n; i++) mean[(t - 1) * n + i] = mp[i];
            if (!q_shared) load_SUF(n, ld, Q + (t - 1) * nn, Qp);
            mm_SUF(n, ld, Fm, n, Pf, W);              /* W = F P_{t-1} */
            int i = 0;                                /* upper of P_{t|t-1} = Q + W F^T */
            for (; i + 4 <= n; i += 4) rowsum4_SUF(ld, i / VL, ld, 0, n, W + i * ld, 1, ld, 1, Ft, Qp + i * ld, Pp + i * ld);
            for (; i < n; i++) rowsum_SUF(ld, i / VL, ld, 0, n, W + i * ld, 1, 1, Ft, Qp + i * ld, 1, Pp + i * ld);
            mirror_upper_SUF(n, ld, Pp);
            store_SUF(n, ld, Pp, cov + (t - 1) * nn);
            fails += chol_upper_SUF(n, ld, Pp, Up) != 0;
            memcpy(G, W, sizeof(REAL) * mm);
            solve_ut_SUF(n, ld, Up, G);               /* G^T = P_{t|t-1}^{-1} F P_{t-1} */
            solve_u_SUF(n, ld, Up, G);
            store_SUF(n, ld, G, cross + (t - 1) * nn);
        }
        load_SUF(n, ld, J + t * nn, X);
        const REAL *ht = h + t * n;
        int i = 0;                                    /* B = U_p J (U_p[i, k < i] = 0) */
        for (; i + 4 <= n; i += 4) rowsum4_SUF(ld, 0, ld, i, n, Up + i * ld, 1, ld, 1, X, 0, B + i * ld);
        for (; i < n; i++) rowsum_SUF(ld, 0, ld, i, n, Up + i * ld, 1, 1, X, 0, 1, B + i * ld);
        vm_SUF(n, ld, mp, X, Jm);                     /* J m_{t|t-1} (J symmetric) */
        for (i = 0; i < n; i++) v[i] = ht[i] - Jm[i];
        transpose_SUF(n, ld, B, C);                   /* C = J U_p^T */
        memset(W, 0, sizeof(REAL) * mm);              /* upper of S = I + U_p C */
        for (i = 0; i < n; i++) W[i * ld + i] = 1;
        for (i = 0; i + 4 <= n; i += 4) rowsum4_SUF(ld, i / VL, ld, i, n, Up + i * ld, 1, ld, 1, C, W + i * ld, W + i * ld);
        for (; i < n; i++) rowsum_SUF(ld, i / VL, ld, i, n, Up + i * ld, 1, 1, C, W + i * ld, 1, W + i * ld);
        fails += chol_upper_SUF(n, ld, W, Us) != 0;
        memcpy(X, Up, sizeof(REAL) * mm);
        solve_ut_SUF(n, ld, Us, X);                   /* X = U_s^{-T} U_p */
        atb_lower_SUF(n, ld, X, X, 0, Pf);            /* P_t = X^T X */
        mirror_lower_SUF(n, ld, Pf);
        store_SUF(n, ld, Pf, fcov + t * nn);
        vm_SUF(n, ld, v, Pf, u);                      /* u = P_t v, and |X v|^2 = v^T P_t v */
        double quad = 0, logdet = 0;
        for (i = 0; i < n; i++) {
            mf[i] = mp[i] + u[i];
            quad += -2.0 * (double)ht[i] * mp[i] + (double)mp[i] * Jm[i] - (double)v[i] * u[i];
            logdet += 2.0 * log((double)Us[i * ld + i]);
        }
        acc += quad + logdet;
    }
    *ll2 = acc;
    /* backward: Pf holds P^s_{t+1} (padded), from P_{T-1} */
    for (int i = 0; i < n; i++) mean[(T - 1) * n + i] = fmean[(T - 1) * n + i];
    memcpy(cov + (T - 1) * nn, fcov + (T - 1) * nn, sizeof(REAL) * nn);
    REAL *Psn = Pf, *D = W, *Y = B, *Z = C;
    for (int t = T - 2; t >= 0; t--) {
        REAL *ms = mean + t * n;
        const REAL *msn = mean + (t + 1) * n, *mft = fmean + t * n;
        load_SUF(n, ld, cross + t * nn, G);           /* G_t^T */
        for (int k = 0; k < n; k++) v[k] = msn[k] - ms[k];      /* ms holds m_{t+1|t} */
        for (int i = 0; i < n; i++) mp[i] = mft[i];
        for (int k = 0; k < n; k++) {                          /* m_t + G (.) */
            const REAL a = v[k];
            const REAL *restrict gk = G + k * ld;
            for (int i = 0; i < n; i++) mp[i] += a * gk[i];
        }
        for (int i = 0; i < n; i++) ms[i] = mp[i];
        for (int i = 0; i < n; i++)                   /* D = P^s_{t+1} - P_{t+1|t} */
            for (int j = 0; j < n; j++) D[i * ld + j] = Psn[i * ld + j] - cov[t * nn + i * n + j];
        mm_SUF(n, ld, D, ld, G, Y);                   /* Y = D G^T */
        load_SUF(n, ld, fcov + t * nn, X);
        atb_lower_SUF(n, ld, G, Y, X, Z);             /* P_t + G D G^T */
        mirror_lower_SUF(n, ld, Z);
        mm_SUF(n, ld, Psn, ld, G, Y);                 /* P^s_{t+1} G^T */
        store_SUF(n, ld, Y, cross + t * nn);
        store_SUF(n, ld, Z, cov + t * nn);
        REAL *tmp = Psn; Psn = Z; Z = tmp;
    }
    free(work);
    *status = fails;
}
"""

_HEADER = """#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#define VL 8
"""
_C_SOURCE = _HEADER + "".join(
    _TEMPLATE.replace("REAL", real).replace("_SUF", "_" + suf) for real, suf in (("double", "f64"), ("float", "f32"))
)
_I, _P = ctypes.c_int, ctypes.c_void_p
_SIGNATURES = {f"info_smoother_{s}": [_I] * 3 + [_P] * 14 for s in ("f64", "f32")}
_FLAGS = ("-O3", "-march=native", "-fno-math-errno")
_FLAGS_GENERIC = ("-O3", "-fno-math-errno")
_LOG_2PI = math.log(2.0 * math.pi)


def _lib():
    lib = load_native("kalman", _C_SOURCE, _SIGNATURES, _FLAGS)
    if lib is None:  # a compiler without -march=native (or native code disabled)
        lib = load_native("kalman_generic", _C_SOURCE, _SIGNATURES, _FLAGS_GENERIC)
    return lib


def native_information_smoother(F, c, Q, J, h, m0, P0, yy, rows):
    """``(mean, cov, cross, filtered_mean, filtered_cov, log_likelihood, ok)`` of
    :func:`~.kalman.information_smoother` (shapes checked by it), or None where the
    native code cannot run (not the CPU, mixed or other dtypes, autograd, no compiler,
    ``HELI_TORCH_NATIVE=0``)."""
    ts = (F, c, Q, J, h, m0, P0)
    dtype = h.dtype
    if dtype not in (torch.float64, torch.float32) or any(t.dtype != dtype or t.device.type != "cpu" for t in ts):
        return None
    if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
        return None
    extra = [x for x in (yy, rows) if isinstance(x, Tensor)]
    if any(x.device.type != "cpu" or x.requires_grad for x in extra):
        return None
    lib = _lib()
    if lib is None:
        return None
    T, n = h.shape
    F, c, Q, J, h, m0, P0 = (t.detach().contiguous() for t in ts)
    mean, fmean = h.new_empty(T, n), h.new_empty(T, n)
    cov, fcov = h.new_empty(T, n, n), h.new_empty(T, n, n)
    cross = h.new_empty(max(T - 1, 0), n, n)
    ll2, status = ctypes.c_double(), ctypes.c_int()
    fn = lib.info_smoother_f64 if dtype == torch.float64 else lib.info_smoother_f32
    p = ctypes.c_void_p
    fn(T, n, int(Q.shape[0] == 1), *(p(t.data_ptr()) for t in (F, c, Q, J, h, m0, P0, mean, cov, cross, fmean, fcov)),
       ctypes.byref(ll2), ctypes.byref(status))  # fmt: skip
    fails = status.value
    if fails < 0:
        raise MemoryError("information_smoother: native workspace could not be allocated")
    yy_t = torch.as_tensor(yy, dtype=dtype)
    rows_t = torch.as_tensor(rows, dtype=dtype)
    ll = -0.5 * (yy_t + torch.tensor(ll2.value, dtype=dtype) + rows_t * _LOG_2PI)
    ok = torch.tensor(fails == 0)
    return mean, cov, cross, fmean, fcov, ll, ok
