/* heli_torch crude-model step, linearisation and closed-loop rollout; the equations of heli_torch.dynamics.crude,
   .base (RK4, zero-order hold, quaternion renormalised) and heli_torch.state.boxminus,
   written out in the same order of operations as the torch code. */
#include <math.h>
#include "ht_simd.h"
#include <stdint.h>

#define GRAV 9.80665

/* ``rotor`` below is a set of flags: bit 0 the rotor-speed extension (14 states, eq. 12),
   bit 1 a neural residual on the six accelerations (heli_torch.dynamics.residual, 13
   states), described in th after the 18 crude parameters:
   [H, mu (13), s_in (13), s_out (6), W1 (H x 13), b1 (H), W2 (6 x H), b2 (6)];
   a += s_out * (W2 tanh(W1 (phi - mu) / s_in + b1) + b2), phi = (R^T v, w, u, R^T e_z). */
#define HT_MLP_MAX_HIDDEN 256

#define DEFINE_ROLLOUT(REAL, SUFFIX)                                                        \
static void mlp_##SUFFIX(const REAL *x, const REAL *u, REAL ub, REAL vb, REAL wb,           \
                         const REAL *w, REAL *a) {                                          \
    int H = (int)w[0], i, j, k;                                                             \
    const REAL *mu = w + 1, *si = mu + 13, *so = si + 13, *W1 = so + 6;                     \
    const REAL *b1 = W1 + 13 * H, *W2 = b1 + H, *b2 = W2 + 6 * H;                           \
    REAL qw = x[6], ux = -x[7], uy = -x[8], uz = -x[9];      /* R(q)^T e_z, as R^T v */     \
    REAL tx = 2 * uy, ty = -2 * ux;                                                         \
    REAL f[13] = {ub, vb, wb, x[10], x[11], x[12], u[0], u[1], u[2], u[3],                  \
                  qw * tx - uz * ty, qw * ty + uz * tx, 1 + (ux * ty - uy * tx)};           \
    REAL z[13], h[HT_MLP_MAX_HIDDEN];                                                       \
    for (k = 0; k < 13; k++) z[k] = (f[k] - mu[k]) / si[k];                                 \
    for (j = 0; j < H; j++) {                                                               \
        REAL s = b1[j];                                                                     \
        for (k = 0; k < 13; k++) s += W1[j * 13 + k] * z[k];                                \
        h[j] = (REAL)tanh((double)s);                                                       \
    }                                                                                       \
    for (i = 0; i < 6; i++) {                                                               \
        REAL s = b2[i];                                                                     \
        for (j = 0; j < H; j++) s += W2[i * H + j] * h[j];                                  \
        a[i] += so[i] * s;                                                                  \
    }                                                                                       \
}                                                                                           \
static void accel_##SUFFIX(const REAL *x, const REAL *u, const REAL *bias, int nb,          \
                           const REAL *th, int rotor, REAL omega0, REAL *a) {               \
    REAL qw = x[6], ux = -x[7], uy = -x[8], uz = -x[9];     /* R(q)^T v = rot(conj q) v */  \
    REAL vx = x[3], vy = x[4], vz = x[5];                                                   \
    REAL tx = 2 * (uy * vz - uz * vy), ty = 2 * (uz * vx - ux * vz), tz = 2 * (ux * vy - uy * vx); \
    REAL ub = vx + qw * tx + (uy * tz - uz * ty);                                           \
    REAL vb = vy + qw * ty + (uz * tx - ux * tz);                                           \
    REAL wb = vz + qw * tz + (ux * ty - uy * tx);                                           \
    REAL p = x[10], q = x[11], r = x[12], s = 1;                                            \
    if (rotor & 1) { REAL o = x[13] / omega0; s = o * o; }                                  \
    a[0] = th[0] * ub;                                                                      \
    a[1] = th[1] * vb + th[10];                                                             \
    a[2] = th[2] * wb + th[9] * (u[3] * s) + th[14] * s;                                    \
    a[3] = th[3] * p + th[6] * (u[0] * s) + th[11] + th[15] * (q * r);                      \
    a[4] = th[4] * q + th[7] * (u[1] * s) + th[12] + th[16] * (p * r);                      \
    a[5] = th[5] * r + th[8] * (u[2] * s) + th[13] + th[17] * (p * q);                      \
    if (rotor & 2) mlp_##SUFFIX(x, u, ub, vb, wb, th + 18, a);                              \
    if (rotor & 1)                                                                          \
        a[6] = th[18] + th[19] * x[13] + th[20] * u[3]                                      \
             + th[21] * (REAL)sqrt(ub * ub + vb * vb + (REAL)1e-12)                         \
             + th[22] * (u[0] * u[0] + u[1] * u[1]) + th[23] * wb;                          \
    for (int ib = 0; ib < nb; ib++) a[ib] = a[ib] + bias[ib];   /* a + beta (base.py) */    \
}                                                                                           \
static void deriv_##SUFFIX(const REAL *x, const REAL *u, const REAL *bias, int nb,          \
                           const REAL *th, int rotor, REAL omega0, REAL *xd) {              \
    REAL a[7];                                                                              \
    accel_##SUFFIX(x, u, bias, nb, th, rotor, omega0, a);                                   \
    REAL qw = x[6], qx = x[7], qy = x[8], qz = x[9], p = x[10], q = x[11], r = x[12];       \
    REAL tx = 2 * (qy * a[2] - qz * a[1]), ty = 2 * (qz * a[0] - qx * a[2]), tz = 2 * (qx * a[1] - qy * a[0]); \
    xd[0] = x[3]; xd[1] = x[4]; xd[2] = x[5];                                               \
    xd[3] = a[0] + qw * tx + (qy * tz - qz * ty);                                           \
    xd[4] = a[1] + qw * ty + (qz * tx - qx * tz);                                           \
    xd[5] = a[2] + qw * tz + (qx * ty - qy * tx) + (REAL)GRAV;                              \
    xd[6] = (REAL)0.5 * (-(qx * p + qy * q + qz * r));                                      \
    xd[7] = (REAL)0.5 * (qw * p + (qy * r - qz * q));                                       \
    xd[8] = (REAL)0.5 * (qw * q + (qz * p - qx * r));                                       \
    xd[9] = (REAL)0.5 * (qw * r + (qx * q - qy * p));                                       \
    xd[10] = a[3]; xd[11] = a[4]; xd[12] = a[5];                                            \
    if (rotor & 1) xd[13] = a[6];                                                           \
}                                                                                           \
static void rk4b_##SUFFIX(const REAL *x, const REAL *u, const REAL *bias, int nb,           \
                          const REAL *th, int rotor, REAL omega0, int n, REAL dt, REAL *out) { \
    REAL k1[14], k2[14], k3[14], k4[14], xs[14];                                            \
    REAL h2 = (REAL)0.5 * dt, h6 = dt / (REAL)6.0;                                          \
    int i;                                                                                  \
    deriv_##SUFFIX(x, u, bias, nb, th, rotor, omega0, k1);                                            \
    for (i = 0; i < n; i++) xs[i] = x[i] + h2 * k1[i];                                      \
    deriv_##SUFFIX(xs, u, bias, nb, th, rotor, omega0, k2);                                           \
    for (i = 0; i < n; i++) xs[i] = x[i] + h2 * k2[i];                                      \
    deriv_##SUFFIX(xs, u, bias, nb, th, rotor, omega0, k3);                                           \
    for (i = 0; i < n; i++) xs[i] = x[i] + dt * k3[i];                                      \
    deriv_##SUFFIX(xs, u, bias, nb, th, rotor, omega0, k4);                                           \
    for (i = 0; i < n; i++) out[i] = x[i] + h6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);   \
    REAL nq = (REAL)sqrt(out[6] * out[6] + out[7] * out[7] + out[8] * out[8] + out[9] * out[9]); \
    for (i = 6; i < 10; i++) out[i] = out[i] / nq;                                          \
}                                                                                           \
static void rk4_##SUFFIX(const REAL *x, const REAL *u, const REAL *th, int rotor,           \
                         REAL omega0, int n, REAL dt, REAL *out) {                          \
    rk4b_##SUFFIX(x, u, 0, 0, th, rotor, omega0, n, dt, out);                               \
}                                                                                           \
static void boxminus_##SUFFIX(const REAL *x1, const REAL *x0, int n, REAL *d) {             \
    int i;                                                                                  \
    for (i = 0; i < 6; i++) d[i] = x1[i] - x0[i];                                           \
    REAL w1 = x0[6], a1 = -x0[7], b1 = -x0[8], c1 = -x0[9];   /* conj(q0) * q1 */           \
    REAL w2 = x1[6], a2 = x1[7], b2 = x1[8], c2 = x1[9];                                    \
    REAL qw = w1 * w2 - a1 * a2 - b1 * b2 - c1 * c2;                                        \
    REAL qx = w1 * a2 + a1 * w2 + b1 * c2 - c1 * b2;                                        \
    REAL qy = w1 * b2 - a1 * c2 + b1 * w2 + c1 * a2;                                        \
    REAL qz = w1 * c2 + a1 * b2 - b1 * a2 + c1 * w2;                                        \
    if (qw < 0) { qw = -qw; qx = -qx; qy = -qy; qz = -qz; }   /* quat_canonical */          \
    REAL n2 = qx * qx + qy * qy + qz * qz, k;                                               \
    if (n2 < (REAL)1e-10) k = (REAL)2.0 / qw * (1 - n2 / (3 * qw * qw));                    \
    else { REAL nn = (REAL)sqrt(n2); k = (REAL)2.0 * (REAL)atan2(nn, qw) / nn; }            \
    d[6] = k * qx; d[7] = k * qy; d[8] = k * qz;                                            \
    for (i = 10; i < n; i++) d[i - 1] = x1[i] - x0[i];                                      \
}                                                                                           \
void rollout_##SUFFIX(int B, int A, int H, int n, int m, int T, int P, int rotor,          \
                      double omega0, double dt, const REAL *theta, const int64_t *tau,      \
                      const REAL *x0, const REAL *up0, const REAL *xbar, const REAL *ubar,  \
                      const REAL *K, const REAL *kff, const REAL *alphas, const REAL *lo,   \
                      const REAL *hi, REAL *xs, REAL *us) { ht_clear_upper();               \
    int d = n - 1, D = d + m, b, a, k, i, j;                                                \
    REAL dz[32], up[8];                                                                     \
    for (b = 0; b < B; b++)                                                                 \
        for (a = 0; a < A; a++) {                                                           \
            REAL *xo = xs + (int64_t)(b * A + a) * (H + 1) * n;                             \
            REAL *uo = us + (int64_t)(b * A + a) * H * m;                                   \
            REAL alpha = alphas[a];                                                         \
            for (i = 0; i < n; i++) xo[i] = x0[b * n + i];                                  \
            for (j = 0; j < m; j++) up[j] = up0[b * m + j];                                 \
            for (k = 0; k < H; k++) {                                                       \
                const REAL *xk = xo + k * n;                                                \
                const REAL *ubp = k == 0 ? up0 + b * m : ubar + ((int64_t)b * H + k - 1) * m; \
                const REAL *ub = ubar + ((int64_t)b * H + k) * m;                           \
                const REAL *Kk = K + ((int64_t)b * H + k) * m * D;                          \
                const REAL *kk = kff + ((int64_t)b * H + k) * m;                            \
                const REAL *lk = lo + ((int64_t)b * H + k) * m, *hk = hi + ((int64_t)b * H + k) * m; \
                boxminus_##SUFFIX(xk, xbar + ((int64_t)b * (H + 1) + k) * n, n, dz);        \
                for (j = 0; j < m; j++) dz[d + j] = up[j] - ubp[j];                         \
                for (i = 0; i < m; i++) {                                                   \
                    REAL s = 0;                                                             \
                    for (j = 0; j < D; j++) s += Kk[i * D + j] * dz[j];                     \
                    REAL v = ub[i] + alpha * kk[i] + s;                                     \
                    v = v < lk[i] ? lk[i] : v;                                              \
                    v = v > hk[i] ? hk[i] : v;                                              \
                    uo[k * m + i] = v;                                                      \
                    up[i] = v;                                                              \
                }                                                                           \
                int64_t t = tau[(int64_t)b * H + k];                                        \
                t = t < 0 ? 0 : (t > T - 1 ? T - 1 : t);                                    \
                rk4_##SUFFIX(xk, uo + k * m, theta + t * P, rotor, (REAL)omega0, n, (REAL)dt, \
                             xo + (k + 1) * n);                                             \
            }                                                                               \
        }                                                                                   \
}

#define DEFINE_LINEARIZE(REAL, SUFFIX)                                                      \
static void boxplus_##SUFFIX(const REAL *x, const REAL *dx, int n, REAL *y) {               \
    int i;                                                                                  \
    for (i = 0; i < 6; i++) y[i] = x[i] + dx[i];                                            \
    REAL px = dx[6], py = dx[7], pz = dx[8];                  /* quat_exp */                \
    REAL th2 = px * px + py * py + pz * pz, w2, k;                                          \
    if (th2 < (REAL)1e-10) { w2 = 1 - th2 / 8; k = (REAL)0.5 - th2 / 48; }                  \
    else { REAL th = (REAL)sqrt(th2); w2 = (REAL)cos((REAL)0.5 * th); k = (REAL)sin((REAL)0.5 * th) / th; } \
    REAL a2 = k * px, b2 = k * py, c2 = k * pz;                                             \
    REAL w1 = x[6], a1 = x[7], b1 = x[8], c1 = x[9];          /* q * exp(dphi) */           \
    y[6] = w1 * w2 - a1 * a2 - b1 * b2 - c1 * c2;                                           \
    y[7] = w1 * a2 + a1 * w2 + b1 * c2 - c1 * b2;                                           \
    y[8] = w1 * b2 - a1 * c2 + b1 * w2 + c1 * a2;                                           \
    y[9] = w1 * c2 + a1 * b2 - b1 * a2 + c1 * w2;                                           \
    for (i = 10; i < n; i++) y[i] = x[i] + dx[i - 1];                                       \
}                                                                                           \
/* Central differences in the tangent of the state, the controls and (bias != 0) the nb    \
   acceleration biases beta (the paper's bias terms, added to the predicted accelerations): \
   A (N, d, d), Bm (N, d, m), G (N, d, nb) of f(x [+] dx, u + du, beta + db) [-] f(x, u, beta). */ \
void linearize_##SUFFIX(int N, int n, int m, int nb, int T, int P, int rotor, double omega0, \
                        double dt, double h, const REAL *theta, const int64_t *tau,         \
                        const REAL *x, const REAL *u, const REAL *bias, REAL *xn, REAL *A,  \
                        REAL *Bm, REAL *G) { ht_clear_upper();                              \
    int d = n - 1, D = d + m + nb, r, j, i, sgn;                                            \
    REAL dx[16], xp[14], up[8], bp[8], yp[14], e[2][16];                                    \
    for (r = 0; r < N; r++) {                                                               \
        const REAL *xr = x + (int64_t)r * n, *ur = u + (int64_t)r * m;                      \
        const REAL *br = nb ? bias + (int64_t)r * nb : 0;                                   \
        int64_t t = tau[r];                                                                 \
        t = t < 0 ? 0 : (t > T - 1 ? T - 1 : t);                                            \
        const REAL *th = theta + t * P;                                                     \
        REAL *xo = xn + (int64_t)r * n;                                                     \
        rk4b_##SUFFIX(xr, ur, br, nb, th, rotor, (REAL)omega0, n, (REAL)dt, xo);            \
        for (j = 0; j < D; j++) {                                                           \
            for (sgn = 0; sgn < 2; sgn++) {                                                 \
                REAL hs = sgn == 0 ? (REAL)h : -(REAL)h;                                    \
                for (i = 0; i < d; i++) dx[i] = 0;                                          \
                for (i = 0; i < m; i++) up[i] = ur[i];                                      \
                for (i = 0; i < nb; i++) bp[i] = br[i];                                     \
                if (j < d) dx[j] = hs;                                                      \
                else if (j < d + m) up[j - d] = ur[j - d] + hs;                             \
                else bp[j - d - m] = br[j - d - m] + hs;                                    \
                boxplus_##SUFFIX(xr, dx, n, xp);                                            \
                rk4b_##SUFFIX(xp, up, bp, nb, th, rotor, (REAL)omega0, n, (REAL)dt, yp);    \
                boxminus_##SUFFIX(yp, xo, n, e[sgn]);                                       \
            }                                                                               \
            for (i = 0; i < d; i++) {                                                       \
                REAL v = (e[0][i] - e[1][i]) / (2 * (REAL)h);                               \
                if (j < d) A[((int64_t)r * d + i) * d + j] = v;                             \
                else if (j < d + m) Bm[((int64_t)r * d + i) * m + (j - d)] = v;             \
                else G[((int64_t)r * d + i) * nb + (j - d - m)] = v;                        \
            }                                                                               \
        }                                                                                   \
    }                                                                                       \
}

#define DEFINE_STEP(REAL, SUFFIX)                                                           \
void step_##SUFFIX(int N, int n, int T, int P, int rotor, double omega0, double dt,         \
                   const REAL *theta, const int64_t *tau, const REAL *x, const REAL *u,     \
                   REAL *out) { ht_clear_upper();                                           \
    int r;                                                                                  \
    for (r = 0; r < N; r++) {                                                               \
        int64_t t = tau ? tau[r] : 0;                                                       \
        t = t < 0 ? 0 : (t > T - 1 ? T - 1 : t);                                            \
        rk4_##SUFFIX(x + (int64_t)r * n, u + (int64_t)r * 4, theta + t * P, rotor,          \
                     (REAL)omega0, n, (REAL)dt, out + (int64_t)r * n);                      \
    }                                                                                       \
}

DEFINE_ROLLOUT(double, f64)
DEFINE_ROLLOUT(float, f32)
DEFINE_STEP(double, f64)
DEFINE_STEP(float, f32)
DEFINE_LINEARIZE(double, f64)
DEFINE_LINEARIZE(float, f32)
