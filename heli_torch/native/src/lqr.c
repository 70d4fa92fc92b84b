/* heli_torch: the LQ backward pass of heli_torch.control.ilqr in one call (double: backward_f64,
   float: backward_f32); the recursion is in heli_torch/control/_native.py. Compiled
   with -ffp-contract=off: no fused multiply-adds, the rounding of the torch code. */
#include <math.h>
#include "ht_simd.h"
#include <stdint.h>

#define DEFINE_BACKWARD(REAL, SUFFIX)                                                       \
static int chol_##SUFFIX(const REAL *A, int m, REAL *L) {  /* lower, reads A's lower part */ \
    int i, j, k;                                                                            \
    for (i = 0; i < m * m; i++) L[i] = 0;                                                   \
    for (j = 0; j < m; j++) {                                                               \
        REAL s = A[j * m + j];                                                              \
        for (k = 0; k < j; k++) s -= L[j * m + k] * L[j * m + k];                           \
        if (!(s > 0)) return j + 1;                                                         \
        REAL d = (REAL)sqrt(s);                                                             \
        L[j * m + j] = d;                                                                   \
        for (i = j + 1; i < m; i++) {                                                       \
            REAL t = A[i * m + j];                                                          \
            for (k = 0; k < j; k++) t -= L[i * m + k] * L[j * m + k];                       \
            L[i * m + j] = t / d;                                                           \
        }                                                                                   \
    }                                                                                       \
    return 0;                                                                               \
}                                                                                           \
static void cholsolve_##SUFFIX(const REAL *L, int m, REAL *X, int r) {  /* L L^T X = X */   \
    int i, k, c;                                                                            \
    for (c = 0; c < r; c++) {                                                               \
        for (i = 0; i < m; i++) {                                                           \
            REAL t = X[i * r + c];                                                          \
            for (k = 0; k < i; k++) t -= L[i * m + k] * X[k * r + c];                       \
            X[i * r + c] = t / L[i * m + i];                                                \
        }                                                                                   \
        for (i = m - 1; i >= 0; i--) {                                                      \
            REAL t = X[i * r + c];                                                          \
            for (k = i + 1; k < m; k++) t -= L[k * m + i] * X[k * r + c];                   \
            X[i * r + c] = t / L[i * m + i];                                                \
        }                                                                                   \
    }                                                                                       \
}                                                                                           \
static void gsolve_##SUFFIX(const REAL *M0, int m, REAL *X, int r) {  /* M X = X, pivoting */ \
    REAL M[64];                                                                             \
    int i, j, k, c;                                                                         \
    for (i = 0; i < m * m; i++) M[i] = M0[i];                                               \
    for (k = 0; k < m; k++) {                                                               \
        int p = k;                                                                          \
        for (i = k + 1; i < m; i++) if (fabs(M[i * m + k]) > fabs(M[p * m + k])) p = i;     \
        if (p != k) {                                                                       \
            for (j = 0; j < m; j++) { REAL t = M[k * m + j]; M[k * m + j] = M[p * m + j]; M[p * m + j] = t; } \
            for (c = 0; c < r; c++) { REAL t = X[k * r + c]; X[k * r + c] = X[p * r + c]; X[p * r + c] = t; } \
        }                                                                                   \
        for (i = k + 1; i < m; i++) {                                                       \
            REAL f = M[i * m + k] / M[k * m + k];                                           \
            for (j = k; j < m; j++) M[i * m + j] -= f * M[k * m + j];                       \
            for (c = 0; c < r; c++) X[i * r + c] -= f * X[k * r + c];                       \
        }                                                                                   \
    }                                                                                       \
    for (k = m - 1; k >= 0; k--)                                                            \
        for (c = 0; c < r; c++) {                                                           \
            REAL t = X[k * r + c];                                                          \
            for (j = k + 1; j < m; j++) t -= M[k * m + j] * X[j * r + c];                   \
            X[k * r + c] = t / M[k * m + k];                                                \
        }                                                                                   \
}                                                                                           \
/* box_qp "enumerate": every active set, the feasible candidate of least objective */       \
static void boxqp_##SUFFIX(const REAL *H, const REAL *g, const REAL *lo, const REAL *hi,    \
                           int m, REAL tol, REAL *xout, int *freeout) {                     \
    int P = 1, p, i, j, bi = 0;                                                             \
    for (i = 0; i < m; i++) P *= 3;                                                         \
    REAL best = (REAL)INFINITY, xb[8], x0[8], scale[8];                                     \
    for (i = 0; i < m; i++) {                                                               \
        REAL a = isinf(lo[i]) ? 0 : fabs(lo[i]), b = isinf(hi[i]) ? 0 : fabs(hi[i]);        \
        scale[i] = tol * (1 + (a > b ? a : b));                                             \
    }                                                                                       \
    for (p = 0; p < P; p++) {                                                               \
        REAL f[8], c[8], M[64], x[8];                                                       \
        int finite = 1, q = p;                                                              \
        for (i = m - 1; i >= 0; i--) {        /* itertools.product((-1, 0, 1), repeat=m) */ \
            int dg = q % 3 - 1;                                                             \
            q /= 3;                                                                         \
            f[i] = dg == 0 ? 1 : 0;                                                         \
            c[i] = dg < 0 ? lo[i] : (dg > 0 ? hi[i] : 0);                                   \
            if (!isfinite(c[i])) { finite = 0; c[i] = 0; }                                  \
        }                                                                                   \
        for (i = 0; i < m; i++) {                                                           \
            REAL hc = 0;                                                                    \
            for (j = 0; j < m; j++) {                                                       \
                M[i * m + j] = H[i * m + j] * (f[i] * f[j]) + (i == j ? 1 - f[i] : 0);      \
                hc += c[j] * H[i * m + j];                                                  \
            }                                                                               \
            x[i] = -f[i] * (g[i] + hc) + (1 - f[i]) * c[i];                                 \
        }                                                                                   \
        gsolve_##SUFFIX(M, m, x, 1);                                                        \
        if (p == 0) for (i = 0; i < m; i++) x0[i] = x[i];                                   \
        int feas = finite;                                                                  \
        for (i = 0; i < m; i++)                                                             \
            if (!(x[i] >= lo[i] - scale[i] && x[i] <= hi[i] + scale[i])) feas = 0;          \
        if (!feas) continue;                                                                \
        REAL obj = 0;                                                                       \
        for (i = 0; i < m; i++) {                                                           \
            REAL hx = 0;                                                                    \
            for (j = 0; j < m; j++) hx += H[i * m + j] * x[j];                              \
            obj += x[i] * ((REAL)0.5 * hx + g[i]);                                          \
        }                                                                                   \
        if (obj < best) { best = obj; bi = p; for (i = 0; i < m; i++) xb[i] = x[i]; }       \
    }                                                                                       \
    if (!(best < (REAL)INFINITY)) { bi = 0; for (i = 0; i < m; i++) xb[i] = x0[i]; }        \
    for (i = m - 1; i >= 0; i--) { int dg = bi % 3 - 1; bi /= 3; freeout[i] = dg == 0; }    \
    for (i = 0; i < m; i++) {                                                               \
        REAL v = xb[i] < lo[i] ? lo[i] : xb[i];                                             \
        xout[i] = v > hi[i] ? hi[i] : v;                                                    \
    }                                                                                       \
}                                                                                           \
void backward_##SUFFIX(int B, int H, int D1, int m, int bounded, double tol,                \
                       const REAL *Fh, const REAL *Lh, const REAL *VT, const REAL *mu,      \
                       const REAL *lo, const REAL *hi, REAL *Kk, REAL *V, REAL *Qr,         \
                       int32_t *info) { ht_clear_upper();                                   \
    int Dm1 = D1 + m, D = D1 - 1, b, t, i, j, k;                                            \
    REAL W[D1 * Dm1], Q[Dm1 * Dm1], QM[Dm1 * D1], Hr[64], L[64], S[8 * D1], R[8 * D1];      \
    for (b = 0; b < B; b++) {                                                               \
        REAL *Vb = V + (int64_t)b * (H + 1) * D1 * D1;                                      \
        for (i = 0; i < D1 * D1; i++) Vb[(int64_t)H * D1 * D1 + i] = VT[(int64_t)b * D1 * D1 + i]; \
        for (t = H - 1; t >= 0; t--) {                                                      \
            int64_t bt = (int64_t)b * H + t;                                                \
            const REAL *F = Fh + bt * D1 * Dm1, *Lt = Lh + bt * Dm1 * Dm1;                  \
            const REAL *Vn = Vb + (int64_t)(t + 1) * D1 * D1;                               \
            const REAL *lt = lo + bt * m, *ht = hi + bt * m;                                \
            /* W = V' F, Q = L + F^T W, skipping the zeros of F (about half of it: the */ \
            /* columns of u_prev, the 1 and the identity blocks) */                         \
            for (i = 0; i < D1 * Dm1; i++) W[i] = 0;                                        \
            for (k = 0; k < D1; k++)                                                        \
                for (j = 0; j < Dm1; j++) {                                                 \
                    REAL f = F[k * Dm1 + j];                                                \
                    if (f == 0) continue;                                                   \
                    for (i = 0; i < D1; i++) W[i * Dm1 + j] += Vn[i * D1 + k] * f;          \
                }                                                                           \
            for (i = 0; i < Dm1 * Dm1; i++) Q[i] = Lt[i];                                   \
            for (k = 0; k < D1; k++)                                                        \
                for (i = 0; i < Dm1; i++) {                                                 \
                    REAL f = F[k * Dm1 + i];                                                \
                    if (f == 0) continue;                                                   \
                    for (j = 0; j < Dm1; j++) Q[i * Dm1 + j] += f * W[k * Dm1 + j];         \
                }                                                                           \
            for (i = 0; i < m; i++)                                                         \
                for (j = 0; j < m; j++)                                                     \
                    Hr[i * m + j] = Q[(D1 + i) * Dm1 + D1 + j] + (i == j ? mu[b] : 0);      \
            int inf = chol_##SUFFIX(Hr, m, L);                                              \
            info[bt] = inf;                                                                 \
            for (i = 0; i < m; i++)                                                         \
                for (j = 0; j < D1; j++) S[i * D1 + j] = inf ? 0 : -Q[(D1 + i) * Dm1 + j];  \
            if (!inf) cholsolve_##SUFFIX(L, m, S, D1);                                      \
            if (bounded && !inf) {                                                          \
                int out = 0;                                                                \
                for (i = 0; i < m; i++) if (S[i * D1 + D] < lt[i] || S[i * D1 + D] > ht[i]) out = 1; \
                if (out) {                                                                  \
                    REAL g[8], x[8], Mm[64];                                                \
                    int fr[8];                                                              \
                    for (i = 0; i < m; i++) g[i] = Q[(D1 + i) * Dm1 + D];                   \
                    boxqp_##SUFFIX(Hr, g, lt, ht, m, (REAL)tol, x, fr);                     \
                    for (i = 0; i < m; i++) {                                               \
                        for (j = 0; j < m; j++)                                             \
                            Mm[i * m + j] = fr[i] && fr[j] ? Hr[i * m + j] : (i == j && !fr[i] ? 1 : 0); \
                        for (j = 0; j < D; j++) R[i * D + j] = fr[i] ? Q[(D1 + i) * Dm1 + j] : 0; \
                    }                                                                       \
                    gsolve_##SUFFIX(Mm, m, R, D);                                           \
                    for (i = 0; i < m; i++) {                                               \
                        for (j = 0; j < D; j++) S[i * D1 + j] = -R[i * D + j];              \
                        S[i * D1 + D] = x[i];                                               \
                    }                                                                       \
                }                                                                           \
            }                                                                               \
            REAL *Kt = Kk + bt * m * D1, *Qt = Qr + bt * m * Dm1;                           \
            for (i = 0; i < m * D1; i++) Kt[i] = S[i];                                      \
            for (i = 0; i < m; i++)                                                         \
                for (j = 0; j < Dm1; j++) Qt[i * Dm1 + j] = Q[(D1 + i) * Dm1 + j];          \
            for (i = 0; i < Dm1; i++)                            /* QM = Q [I; S] */        \
                for (j = 0; j < D1; j++) {                                                  \
                    REAL s = Q[i * Dm1 + j];                                                \
                    for (k = 0; k < m; k++) s += Q[i * Dm1 + D1 + k] * S[k * D1 + j];       \
                    QM[i * D1 + j] = s;                                                     \
                }                                                                           \
            REAL *Vt = Vb + (int64_t)t * D1 * D1;                /* V = [I; S]^T QM */     \
            for (i = 0; i < D1; i++)                                                        \
                for (j = 0; j < D1; j++) {                                                  \
                    REAL s = QM[i * D1 + j];                                                \
                    for (k = 0; k < m; k++) s += S[k * D1 + i] * QM[(D1 + k) * D1 + j];     \
                    Vt[i * D1 + j] = s;                                                     \
                }                                                                           \
        }                                                                                   \
    }                                                                                       \
}

DEFINE_BACKWARD(double, f64)
DEFINE_BACKWARD(float, f32)
