/* The information smoother's loops for one REAL type; included by kalman.c once per
   type with REAL, SUF(name) (the type's suffix), VL (elements per SIMD vector) and VEC
   defined. Every workspace matrix is n x n in rows of ld >= n elements (ld a multiple
   of VL, the padding kept 0), so that every row splits into whole vectors. */
typedef REAL VEC __attribute__((vector_size(VL * sizeof(REAL)), aligned(sizeof(REAL)), may_alias));

/* out[j] = (init[j] + sign sum_{k0 <= k < k1} coef[k * cs] M[k, j]) / d for the
   columns jv0 VL <= j < je of one row (rows of M ld apart; init NULL: 0; d 1: none) */
static inline void SUF(rowsum)(int ld, int jv0, int je, int k0, int k1, const REAL *coef, int cs, REAL sign,
                              const REAL *restrict M, const REAL *init, REAL d, REAL *out) {
    for (int j = jv0 * VL; j < je; j += VL) {
        VEC acc = init ? LDV(init + j) : (VEC){0};
        for (int k = k0; k < k1; k++) acc += (sign * coef[k * cs]) * LDV(M + k * ld + j);
        if (d != 1) acc /= d;
        STV(out + j, acc);
    }
}

/* rowsum for the four rows r = 0..3 at once (they share the loads of M's rows): the
   coefficient of row r at k is coef[k * ck + r * cr]; init and out rows ld apart */
static inline void SUF(rowsum4)(int ld, int jv0, int je, int k0, int k1, const REAL *coef, int ck, int cr,
                               REAL sign, const REAL *restrict M, const REAL *init, REAL *out) {
    const REAL *a0 = coef, *a1 = coef + cr, *a2 = coef + 2 * cr, *a3 = coef + 3 * cr;
    int j = jv0 * VL;
    for (; j + 2 * VL <= je; j += 2 * VL) {  /* two vectors per row: 8 sums in registers */
        VEC c0 = {0}, c1 = {0}, c2 = {0}, c3 = {0}, e0 = {0}, e1 = {0}, e2 = {0}, e3 = {0};
        if (init) {
            c0 = LDV(init + j); c1 = LDV(init + ld + j);
            c2 = LDV(init + 2 * ld + j); c3 = LDV(init + 3 * ld + j);
            e0 = LDV(init + j + VL); e1 = LDV(init + ld + j + VL);
            e2 = LDV(init + 2 * ld + j + VL); e3 = LDV(init + 3 * ld + j + VL);
        }
        /* the sign as two loops, not a multiply per coefficient (c - x b is c + (-x) b
           exactly): a broadcast straight from memory, one instruction less each */
        if (sign > 0) {
            for (int k = k0; k < k1; k++) {
                const VEC b = LDV(M + k * ld + j), g = LDV(M + k * ld + j + VL);
                const REAL x0 = a0[k * ck], x1 = a1[k * ck], x2 = a2[k * ck], x3 = a3[k * ck];
                c0 += x0 * b; c1 += x1 * b; c2 += x2 * b; c3 += x3 * b;
                e0 += x0 * g; e1 += x1 * g; e2 += x2 * g; e3 += x3 * g;
            }
        } else {
            for (int k = k0; k < k1; k++) {
                const VEC b = LDV(M + k * ld + j), g = LDV(M + k * ld + j + VL);
                const REAL x0 = a0[k * ck], x1 = a1[k * ck], x2 = a2[k * ck], x3 = a3[k * ck];
                c0 -= x0 * b; c1 -= x1 * b; c2 -= x2 * b; c3 -= x3 * b;
                e0 -= x0 * g; e1 -= x1 * g; e2 -= x2 * g; e3 -= x3 * g;
            }
        }
        STV(out + j, c0); STV(out + ld + j, c1); STV(out + 2 * ld + j, c2); STV(out + 3 * ld + j, c3);
        STV(out + j + VL, e0); STV(out + ld + j + VL, e1);
        STV(out + 2 * ld + j + VL, e2); STV(out + 3 * ld + j + VL, e3);
    }
    for (; j < je; j += VL) {
        VEC c0 = {0}, c1 = {0}, c2 = {0}, c3 = {0};
        if (init) {
            c0 = LDV(init + j); c1 = LDV(init + ld + j);
            c2 = LDV(init + 2 * ld + j); c3 = LDV(init + 3 * ld + j);
        }
        if (sign > 0) {
            for (int k = k0; k < k1; k++) {
                const VEC b = LDV(M + k * ld + j);
                c0 += a0[k * ck] * b; c1 += a1[k * ck] * b; c2 += a2[k * ck] * b; c3 += a3[k * ck] * b;
            }
        } else {
            for (int k = k0; k < k1; k++) {
                const VEC b = LDV(M + k * ld + j);
                c0 -= a0[k * ck] * b; c1 -= a1[k * ck] * b; c2 -= a2[k * ck] * b; c3 -= a3[k * ck] * b;
            }
        }
        STV(out + j, c0); STV(out + ld + j, c1); STV(out + 2 * ld + j, c2); STV(out + 3 * ld + j, c3);
    }
}

/* rows r0 <= i < r1 of C = A B (A's rows of lda elements, B and C padded), four rows
   of C at a time */
static void SUF(mm_rows)(int n, int ld, const REAL *restrict A, int lda, const REAL *restrict B, REAL *restrict C,
                         int r0, int r1) {
    int i = r0;
    for (; i + 4 <= r1; i += 4) SUF(rowsum4)(ld, 0, ld, 0, n, A + i * lda, 1, lda, 1, B, 0, C + i * ld);
    for (; i < r1; i++) SUF(rowsum)(ld, 0, ld, 0, n, A + i * lda, 1, 1, B, 0, 1, C + i * ld);
}

static inline void SUF(mm)(int n, int ld, const REAL *restrict A, int lda, const REAL *restrict B, REAL *restrict C) {
    SUF(mm_rows)(n, ld, A, lda, B, C, 0, n);
}

/* the 2 x 2 block of rows i, i + 1 (a0, a1) and columns j, j + 1, transposed into rows
   j, j + 1 at columns i, i + 1 of B (rows ld apart): two adjacent elements read and
   written per row, half the strided accesses of element by element */
static inline void SUF(block2_t)(int ld, const REAL *a0, const REAL *a1, int i, int j, REAL *B) {
    const REAL x00 = a0[j], x01 = a0[j + 1], x10 = a1[j], x11 = a1[j + 1];
    B[j * ld + i] = x00; B[j * ld + i + 1] = x10;
    B[(j + 1) * ld + i] = x01; B[(j + 1) * ld + i + 1] = x11;
}

/* B = A^T, in 2 x 2 blocks (x86-64-v2, n = 37 in L1: 1.1k -> 0.65k cycles) */
static void SUF(transpose)(int n, int ld, const REAL *restrict A, REAL *restrict B) {
    int i = 0;
    for (; i + 2 <= n; i += 2) {
        const REAL *a0 = A + i * ld, *a1 = a0 + ld;
        int j = 0;
        for (; j + 2 <= n; j += 2) SUF(block2_t)(ld, a0, a1, i, j, B);
        for (; j < n; j++) { B[j * ld + i] = a0[j]; B[j * ld + i + 1] = a1[j]; }
    }
    for (; i < n; i++)
        for (int j = 0; j < n; j++) B[j * ld + i] = A[i * ld + j];
}

/* copy the lower triangle onto the upper one, in 2 x 2 blocks as transpose */
static void SUF(mirror_lower)(int n, int ld, REAL *A) {
    int i = 0;
    for (; i + 2 <= n; i += 2) {
        const REAL *a0 = A + i * ld, *a1 = a0 + ld;
        for (int j = 0; j + 2 <= i; j += 2) SUF(block2_t)(ld, a0, a1, i, j, A);
        A[i * ld + i + 1] = a1[i];  /* the block on the diagonal */
    }
    for (; i < n; i++)
        for (int j = 0; j < i; j++) A[j * ld + i] = A[i * ld + j];
}

/* upper Cholesky factor U of A (U^T U = A; reads A's upper triangle; U's lower part
   0), row by row: U[i, j] = (A[i, j] - sum_{k<i} U[k, i] U[k, j]) / U[i, i] for j >= i,
   U[i, i] = sqrt(A[i, i] - sum_{k<i} U[k, i]^2), four rows at a time (their sums over
   the rows k < i shared). Returns 0 or the first failed pivot + 1 (not > 0, NaN
   included) and goes on past it. */
static int SUF(chol_upper)(int n, int ld, const REAL *restrict A, REAL *restrict U) {
    int info = 0, i = 0;
    for (; i + 4 <= n; i += 4) {  /* rows i..i+3: the sums over k < i shared, then their triangle */
        const int j0 = i / VL * VL;
        SUF(rowsum4)(ld, i / VL, ld, 0, i, U + i, ld, 1, -1, U, A + i * ld, U + i * ld);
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
            const REAL di = 1 / d;
            for (int j = i + r + 1; j < n; j++) ur[j] *= di;
        }
    }
    for (; i < n; i++) {
        const int jv = i / VL;
        REAL *ui = U + i * ld;
        SUF(rowsum)(ld, jv, ld, 0, i, U + i, ld, -1, U, A + i * ld, 1, ui);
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
   time, their sums over the rows k < i shared, then the 4 x 4 triangle in registers.
   tri: X is lower triangular (X = I gives U^{-T}), so row i's sums stop at column i
   (its later columns stay 0): n^3 / 6 multiply-adds instead of n^3 / 2 */
static void SUF(solve_ut)(int n, int ld, const REAL *restrict U, REAL *restrict X, int tri) {
    int i = 0;
    for (; i + 4 <= n; i += 4) {
        const REAL *u = U + i;  /* u[k * ld + r] = U[k, i + r] */
        const int je = tri ? ((i + 3) / VL + 1) * VL : ld;  /* the vectors up to column i + 3 */
        /* the pivots' reciprocals: a multiply per element instead of a division (a
           division costs 4-5 multiplies' issue slots; the result moves by <= 1 ulp) */
        const REAL d0 = 1 / U[i * ld + i], d1 = 1 / U[(i + 1) * ld + i + 1];
        const REAL d2 = 1 / U[(i + 2) * ld + i + 2], d3 = 1 / U[(i + 3) * ld + i + 3];
        REAL *x = X + i * ld;
        /* the sums over k < i: two vectors per row at a time (8 sums in registers). tri:
           the columns from j on are 0 in the rows k < j, so each pair of vectors sums
           from k = j (n^3 / 6 multiply-adds in all; from k = 0 it was n^3 / 3, half of
           them on zeros, which leave every sum as it was) */
        if (tri)
            for (int j = 0; j < je; j += 2 * VL)
                SUF(rowsum4)(ld, j / VL, j + 2 * VL < je ? j + 2 * VL : je, j < i ? j : i, i, u, ld, 1, -1, X, x, x);
        else
            SUF(rowsum4)(ld, 0, je, 0, i, u, ld, 1, -1, X, x, x);
        for (int j = 0; j < je; j += VL) {  /* then the 4 x 4 triangle */
            VEC a0 = LDV(x + j), a1 = LDV(x + ld + j), a2 = LDV(x + 2 * ld + j), a3 = LDV(x + 3 * ld + j);
            a0 *= d0;
            a1 -= u[i * ld + 1] * a0; a1 *= d1;
            a2 -= u[i * ld + 2] * a0; a2 -= u[(i + 1) * ld + 2] * a1; a2 *= d2;
            a3 -= u[i * ld + 3] * a0; a3 -= u[(i + 1) * ld + 3] * a1; a3 -= u[(i + 2) * ld + 3] * a2; a3 *= d3;
            STV(x + j, a0); STV(x + ld + j, a1); STV(x + 2 * ld + j, a2); STV(x + 3 * ld + j, a3);
        }
    }
    for (; i < n; i++)
        SUF(rowsum)(ld, 0, tri ? (i / VL + 1) * VL : ld, 0, i, U + i, ld, -1, X, X + i * ld, U[i * ld + i], X + i * ld);
}

/* X = U^{-1} X (back substitution with the upper U), in place, blocked likewise from the
   bottom: rows i-3..i, their sums over the rows k > i shared */
static inline void SUF(solve_u)(int n, int ld, const REAL *restrict U, REAL *restrict X) {
    int i = n - 1;
    for (; i >= 3; i -= 4) {
        const int i0 = i - 3;
        const REAL *u0 = U + i0 * ld, *u1 = u0 + ld, *u2 = u1 + ld, *u3 = u2 + ld;
        const REAL d0 = 1 / u0[i0], d1 = 1 / u1[i0 + 1], d2 = 1 / u2[i0 + 2], d3 = 1 / u3[i0 + 3];
        REAL *x = X + i0 * ld;
        SUF(rowsum4)(ld, 0, ld, i + 1, n, u0, 1, ld, -1, X, x, x);  /* the sums over k > i */
        for (int j = 0; j < ld; j += VL) {  /* then the 4 x 4 triangle (reciprocals as in solve_ut) */
            VEC a0 = LDV(x + j), a1 = LDV(x + ld + j), a2 = LDV(x + 2 * ld + j), a3 = LDV(x + 3 * ld + j);
            a3 *= d3;
            a2 -= u2[i] * a3; a2 *= d2;
            a1 -= u1[i] * a3; a1 -= u1[i - 1] * a2; a1 *= d1;
            a0 -= u0[i] * a3; a0 -= u0[i - 1] * a2; a0 -= u0[i - 2] * a1; a0 *= d0;
            STV(x + j, a0); STV(x + ld + j, a1); STV(x + 2 * ld + j, a2); STV(x + 3 * ld + j, a3);
        }
    }
    for (; i >= 0; i--)
        SUF(rowsum)(ld, 0, ld, i + 1, n, U + i * ld, 1, -1, X, X + i * ld, U[i * ld + i], X + i * ld);
}

/* rows r0 <= i < r1 of the lower triangle of C0 + A^T B into C (and a few entries right
   of the diagonal), four rows at a time; tri: A is lower triangular (A[k, i] = 0 for
   k < i), so row i's sum starts at k = i (A = B = V lower: V^T V in n^3 / 6 instead of
   n^3 / 2) */
static void SUF(atb_lower_rows)(int n, int ld, const REAL *restrict A, const REAL *restrict B, const REAL *C0,
                                REAL *restrict C, int tri, int r0, int r1) {
    int i = r0;
    for (; i + 4 <= r1; i += 4) {
        const int ld_i = ((i + 3) / VL + 1) * VL;  /* the vectors up to the diagonal of row i + 3 */
        SUF(rowsum4)(ld, 0, ld_i, tri ? i : 0, n, A + i, ld, 1, 1, B, C0 ? C0 + i * ld : 0, C + i * ld);
    }
    for (; i < r1; i++) {
        const int ld_i = (i / VL + 1) * VL;
        SUF(rowsum)(ld, 0, ld_i, tri ? i : 0, n, A + i, ld, 1, B, C0 ? C0 + i * ld : 0, 1, C + i * ld);
    }
}

/* all n rows */
static inline void SUF(atb_lower)(int n, int ld, const REAL *restrict A, const REAL *restrict B, const REAL *C0,
                                  REAL *restrict C, int tri) {
    SUF(atb_lower_rows)(n, ld, A, B, C0, C, tri, 0, n);
}

/* A prefetch cursor over the next step's n x n blocks, run a share at a time between the
   step's phases. Why: each step reads 3 n^2 values it has not touched (F, Q, J forward;
   G^T, P_t, F P backward) and writes 3 n^2, all out of cache (3 n^2 T values are more
   than it holds); the hardware prefetcher starts each block cold, so the first phase to
   touch one waited on memory (~10k of ~104k cycles per step in the x86-64-v2 build's
   profile). Issued all at once the prefetches stalled the step instead (no gain); a
   share after each phase overlaps them with its arithmetic: E-step problem, v2 build
   39.0-39.7 to 34.3-34.7 us per step (harness, alternated). */
#define PF_BLOCKS 6
typedef struct {
    const char *p[PF_BLOCKS];
    int64_t left[PF_BLOCKS];
    int write[PF_BLOCKS], k, nb, per;
} SUF(prefetch_t);

static inline void SUF(pf_add)(SUF(prefetch_t) *s, const REAL *p, int64_t count, int write) {
    s->p[s->nb] = (const char *)p;
    s->left[s->nb] = count * (int64_t)sizeof(REAL);
    s->write[s->nb++] = write;
}

/* per call: the total lines over the calls the step makes */
static inline void SUF(pf_share)(SUF(prefetch_t) *s, int calls) {
    int64_t lines = 0;
    for (int b = 0; b < s->nb; b++) lines += (s->left[b] + 63) / 64;
    s->per = (int)((lines + calls - 1) / calls);
}

static inline void SUF(pf_run)(SUF(prefetch_t) *s) {
    for (int q = s->per; q > 0 && s->k < s->nb;) {
        if (s->left[s->k] <= 0) { s->k++; continue; }
        if (s->write[s->k]) __builtin_prefetch(s->p[s->k], 1, 3);
        else __builtin_prefetch(s->p[s->k], 0, 3);
        s->p[s->k] += 64;
        s->left[s->k] -= 64;
        q--;
    }
}

/* X = I (padded) */
static inline void SUF(identity)(int n, int ld, REAL *X) {
    memset(X, 0, sizeof(REAL) * (size_t)n * ld);
    for (int i = 0; i < n; i++) X[i * ld + i] = 1;
}

/* the columns [lo[i], hi[i]) outside which row i of the n x n row-major F is 0, and the
   same union over each block of four rows (lo4, hi4 at i / 4): the products with F then
   skip its zeros. The E-step's F has 12 dense rows over 22 columns and 25 diagonal ones
   (the bias and drift random walks): F P costs 0.27 n^3 instead of n^3. Skipping exact
   zeros leaves every sum as it was (x + 0 b = x for finite b). */
static void SUF(row_ranges)(int n, const REAL *F, int *lo, int *hi, int *lo4, int *hi4) {
    for (int i = 0; i < n; i++) {
        const REAL *f = F + (int64_t)i * n;
        int a = 0, b = n;
        while (a < n && f[a] == 0) a++;
        while (b > a && f[b - 1] == 0) b--;
        if (a == n) a = b = 0;
        lo[i] = a; hi[i] = b;
    }
    for (int i = 0; i < n; i += 4) {
        int a = n, b = 0;
        for (int r = i; r < i + 4 && r < n; r++)
            if (hi[r] > lo[r]) { if (lo[r] < a) a = lo[r]; if (hi[r] > b) b = hi[r]; }
        if (a >= b) a = b = 0;
        lo4[i / 4] = a; hi4[i / 4] = b;
    }
}

/* y[:w] = sum_k x[k] M[k, :w] over the n rows of M, rs apart (M symmetric or transposed:
   y = M^T x), w >= VL: padded rows (rs = w = ld), or n x n as given (rs = w = n). Where w
   is not a multiple of VL the last vector ends at column w, overlapping the one before
   it, so that every element gets the vector code's operations (a scalar tail would
   round differently where the build contracts the sums into FMAs) */
static void SUF(vm)(int n, int rs, int w, const REAL *restrict x, const REAL *restrict M, REAL *restrict y) {
    for (int j0 = 0; j0 < w; j0 += VL) {
        const int j = j0 + VL <= w ? j0 : w - VL;
        VEC acc = {0};
        for (int k = 0; k < n; k++) acc += x[k] * LDV(M + (int64_t)k * rs + j);
        STV(y + j, acc);
    }
}

/* copy n elements (a row; not a memcpy call: ~300 of them per step, each a libc call) */
static inline void SUF(copy_row)(int n, const REAL *restrict src, REAL *restrict dst) {
    int j = 0;
    for (; j + VL <= n; j += VL) STV(dst + j, LDV(src + j));
    for (; j < n; j++) dst[j] = src[j];
}

static void SUF(load)(int n, int ld, const REAL *restrict src, REAL *restrict dst) {  /* unpadded -> padded */
    for (int i = 0; i < n; i++) SUF(copy_row)(n, src + (int64_t)i * n, dst + i * ld);
}

static void SUF(store)(int n, int ld, const REAL *restrict src, REAL *restrict dst) {  /* padded -> unpadded */
    for (int i = 0; i < n; i++) SUF(copy_row)(n, src + i * ld, dst + (int64_t)i * n);
}

/* The backward pass in chunks of rows, claimed in order by whichever thread runs
   (ht_pipe.bnext): per step s = 0..T-2 (t = T-2-s), first nA chunks of rows of Y and D
   (phase A), then nA chunks of rows of P^s_t's lower triangle (phase B, split by area:
   row i costs i + 1 columns), then a last nA chunks that finish t = 0. A phase starts
   once every chunk before it is finished (bdone). Phase A's chunk of rows R of step s
   first finishes rows R of step s - 1 (P^s_{t+1}'s upper part from its lower triangle,
   and rows R of it and of Y into cov[t + 1] and cross[t + 1]), then Y = P^s_{t+1} G_t^T
   and D rows R: its rows of P^s_{t+1} are then whole, and cross[t + 1] (G_{t+1}^T, which
   a thread joining late reads) is overwritten only once phase B of step s - 1 is done.
   Chunk 0 of phase A also runs the means. */
typedef struct {
    int T, n, ld, nA, total;   /* nA chunks in each phase */
    int ra[8 + 1], rb[8 + 1];  /* phase A's row bounds, phase B's */
    REAL *mean, *cov, *cross;
    const REAL *fmean, *fcov;
    REAL *buf[2];         /* P^s of step s in buf[(s + 1) & 1]; buf[0] = P_{T-1} on entry */
    REAL *D, *Y, *X;      /* shared, by rows */
    REAL *G[2], *v, *mp;  /* G_t^T: one copy per thread */
    ht_pipe *pipe;
} SUF(back_ctx);

static void SUF(back_setup)(SUF(back_ctx) *b) {
    const int n = b->n;
    int nA = (n + 7) / 8;
    if (nA > 8) nA = 8;
    b->nA = nA;
    for (int k = 0; k <= nA; k++) {
        b->ra[k] = k == nA ? n : (int)((double)n * k / nA + 2) / 4 * 4;  /* multiples of 4 */
        b->rb[k] = k == nA ? n : (int)(n * sqrt((double)k / nA) + 2) / 4 * 4;  /* equal areas */
        if (b->rb[k] > n) b->rb[k] = n;
    }
    b->total = b->T > 1 ? (b->T - 1) * 2 * nA + nA : 0;
}

static inline void SUF(prefetch_rows)(const REAL *p, int64_t count) {
    const char *c = (const char *)p;
    for (int64_t off = 0; off < count * (int64_t)sizeof(REAL); off += 64) __builtin_prefetch(c + off, 0, 3);
}

/* one chunk of the backward pass (index idx of the sequence above), on thread w */
static void SUF(back_chunk)(SUF(back_ctx) *b, int idx, int w, int *gstep) {
    const int T = b->T, n = b->n, ld = b->ld, per = 2 * b->nA;
    const int64_t nn = (int64_t)n * n;
    const int s = idx / per, r = idx % per, t = T - 2 - s;
    REAL *Psn = b->buf[s & 1], *Z = b->buf[(s + 1) & 1], *G = b->G[w], *Y = b->Y, *D = b->D;
    if (s <= T - 2 && *gstep != t) {                   /* G_t^T, this thread's copy */
        SUF(load)(n, ld, b->cross + t * nn, G);
        *gstep = t;
    }
    if (r < b->nA) {                                   /* phase A: rows [r0, r1) */
        const int r0 = b->ra[r], r1 = b->ra[r + 1];
        if (s > 0)                                     /* finish rows R of step s - 1 (t + 1) */
            for (int j = r0; j < r1; j++) {
                REAL *zj = Psn + j * ld;
                for (int i = j + 1; i < n; i++) zj[i] = Psn[i * ld + j];
                SUF(copy_row)(n, zj, b->cov + (t + 1) * nn + j * n);
                SUF(copy_row)(n, Y + j * ld, b->cross + (t + 1) * nn + j * n);
            }
        if (s > T - 2) return;                         /* (the last chunks: only that) */
        if (r == 0) {                                  /* the means */
            REAL *ms = b->mean + t * n, *v = b->v, *mp = b->mp;
            const REAL *msn = b->mean + (t + 1) * n, *mft = b->fmean + t * n;
            for (int k = 0; k < n; k++) v[k] = msn[k] - ms[k];  /* ms holds m_{t+1|t} */
            for (int i = 0; i < n; i++) mp[i] = mft[i];
            for (int k = 0; k < n; k++) {                      /* m_t + G (.) */
                const REAL a = v[k];
                const REAL *restrict gk = G + k * ld;
                for (int i = 0; i < n; i++) mp[i] += a * gk[i];
            }
            for (int i = 0; i < n; i++) ms[i] = mp[i];
        }
        const int rh = (r0 + r1) / 2 / 4 * 4 > r0 ? (r0 + r1) / 2 / 4 * 4 : r1;
        SUF(mm_rows)(n, ld, Psn, ld, G, Y, r0, rh);
        if (t > 0) SUF(prefetch_rows)(b->cov + (t - 1) * nn + r0 * n, (int64_t)(r1 - r0) * n);
        SUF(mm_rows)(n, ld, Psn, ld, G, Y, rh, r1);
        if (t > 0) SUF(prefetch_rows)(b->cross + (t - 1) * nn + r0 * n, (int64_t)(r1 - r0) * n);
        /* D = (P^s_{t+1} - P_{t+1|t}) G_t^T = Y - F_t P_t, as P_{t+1|t} G_t^T = F_t P_t (the
           forward pass left F_t P_t in cov[t]): one n^3 product less than forming the
           difference first */
        for (int i = r0; i < r1; i++) {
            const REAL *wr = b->cov + t * nn + i * n;
            for (int j = 0; j < n; j++) D[i * ld + j] = Y[i * ld + j] - wr[j];
            for (int j = n; j < ld; j++) D[i * ld + j] = 0;
        }
    } else {                                           /* phase B: rows [r0, r1) of P^s_t */
        const int r0 = b->rb[r - b->nA], r1 = b->rb[r - b->nA + 1];
        for (int i = r0; i < r1; i++) SUF(copy_row)(n, b->fcov + t * nn + i * n, b->X + i * ld);
        if (t > 0) SUF(prefetch_rows)(b->fcov + (t - 1) * nn + r0 * n, (int64_t)(r1 - r0) * n);
        SUF(atb_lower_rows)(n, ld, G, D, b->X, Z, 0, r0, r1);  /* P^s_t = P_t + G_t D */
    }
}

/* claim and run backward chunks until none is left */
static void SUF(back_run)(SUF(back_ctx) *b, int w) {
    ht_pipe *p = b->pipe;
    const int per = 2 * b->nA;
    int gstep = -1;
    for (;;) {
        const int idx = atomic_fetch_add(&p->bnext, 1);
        if (idx >= b->total) break;
        const int r = idx % per;
        ht_wait_ge(&p->bdone, idx - r + (r < b->nA ? 0 : b->nA));  /* its phase's start */
        SUF(back_chunk)(b, idx, w, &gstep);
        atomic_fetch_add(&p->bdone, 1);
    }
}

/* The gain's share of the forward pass: the ring of slots (each M, the factor the gain
   needs, and W = F_{t-1} P_{t-1}, n x ld) and where its results go */
typedef struct {
    ht_pipe *pipe;
    int T, n, ld, late;  /* late: the worker starts 2 ms late (tests: the filter's claims) */
    REAL *ring, *G;
    REAL *cov, *cross;
    SUF(back_ctx) *back;  /* then the backward pass */
} SUF(gain_ctx);

/* step t >= 1 of the gain: G_{t-1}^T = P_{t|t-1}^{-1} W into cross[t - 1], and W into
   cov[t - 1] (F_{t-1} P_{t-1}, for the backward pass); G: the caller's workspace */
static void SUF(gain_step)(SUF(gain_ctx) *g, int t, REAL *G) {
    const int n = g->n, ld = g->ld;
    const int64_t nn = (int64_t)n * n, mm = (int64_t)n * ld;
    const REAL *M = g->ring + (t % HT_SLOTS) * 2 * mm, *W = M + mm;
#if INFO_EXPLICIT
    SUF(mm)(n, ld, M, ld, W, G);                      /* M = P_{t|t-1}^{-1} */
#else
    memcpy(G, W, sizeof(REAL) * mm);                  /* M = U_p: two triangular solves */
    SUF(solve_ut)(n, ld, M, G, 0);
    SUF(solve_u)(n, ld, M, G);
#endif
    SUF(store)(n, ld, G, g->cross + (t - 1) * nn);
    SUF(store)(n, ld, W, g->cov + (t - 1) * nn);
}

/* claim and run one posted gain up to step `last`: 1 if one was run */
static int SUF(gain_claim)(SUF(gain_ctx) *g, int last, REAL *G) {
    ht_pipe *p = g->pipe;
    const int s = ht_claim(&p->gnext, last);
    if (s < 0) return 0;
    SUF(gain_step)(g, s, G);
    atomic_store(&p->gdone[s % HT_SLOTS], s);
    atomic_fetch_add(&p->gcount, 1);
    return 1;
}

/* the filter: wait until *x >= v (a slot's gdone, or gcount), meanwhile running any
   posted gain up to step `last` that the worker has not claimed */
static void SUF(gain_wait)(SUF(gain_ctx) *g, atomic_int *x, int v, int last, REAL *G) {
    for (int spin = 0; atomic_load(x) < v; spin++)
        if (!SUF(gain_claim)(g, last, G)) {
            if (spin < 1024) ht_pause();
            else sched_yield();
        }
}

static void *SUF(gain_worker)(void *arg) {
    SUF(gain_ctx) *g = (SUF(gain_ctx) *)arg;
    ht_pipe *p = g->pipe;
    ht_clear_upper();
    if (g->late) {
        struct timespec d = {0, 2000000};
        nanosleep(&d, 0);
    }
    for (;;) {
        if (SUF(gain_claim)(g, atomic_load(&p->posted), g->G)) continue;
        const int next = atomic_load(&p->gnext);
        if (next >= g->T) break;                       /* every gain claimed */
        ht_pipe_wait_posted(p, next, next + HT_BATCH - 1 < g->T - 1 ? next + HT_BATCH - 1 : g->T - 1);
    }
    ht_wait_ge(&p->fwd_done, 1);
    SUF(back_run)(g->back, 1);
    return 0;
}

/* the whole filter and smoother: *status = the number of failed factorisations, or -1
   if out of memory; *ll2 = sum_t (quad_t + logdet_t). threads 2: a second thread takes
   the forward pass's gains (G_{t-1}^T from P_{t|t-1}^{-1} and W, pipelined behind the
   filter: gain_worker) and backward chunks (back_run), claimed by whichever thread
   runs; the same operations either way, so the same results to the bit. 1 (or no
   thread to be had): all on this one. -2: two, the second starting 2 ms late (for the
   tests: the filter then claims the worker's share). */
void SUF(info_smoother)(int T, int n, int q_shared, int threads,
                       const REAL *F, const REAL *c, const REAL *Q, const REAL *J, const REAL *h,
                       const REAL *m0, const REAL *P0,
                       REAL *mean, REAL *cov, REAL *cross, REAL *fmean, REAL *fcov, double *ll2, int *status) {
    ht_clear_upper();
    const int ld = (n + VL - 1) / VL * VL;
    const int64_t nn = (int64_t)n * n, mm = (int64_t)n * ld;
    const int nbuf = 10 + 2 * HT_SLOTS;
    REAL *work = (REAL *)calloc(nbuf * mm + 4 * ld + 2 * VL, sizeof(REAL));
    int *rng = (int *)malloc(sizeof(int) * (2 * (size_t)n + 2 * ((size_t)n / 4 + 1)));
    if (!work || !rng) { free(work); free(rng); *status = -1; return; }
    int *lo = rng, *hi = lo + n, *lo4 = hi + n, *hi4 = lo4 + n / 4 + 1;
    REAL *Wt = work, *B = Wt + mm, *C = B + mm, *Us = C + mm, *X = Us + mm;
    REAL *Pf = X + mm, *Pp = Pf + mm, *G = Pp + mm, *Gf = G + mm, *Qp = Gf + mm, *ring = Qp + mm;
    REAL *mp = ring + 2 * HT_SLOTS * mm, *Jm = mp + ld, *v = Jm + ld, *u = v + ld;
    ht_pipe pipe;
    atomic_init(&pipe.posted, 0);
    atomic_init(&pipe.gnext, 1);
    atomic_init(&pipe.gcount, 0);
    for (int k = 0; k < HT_SLOTS; k++) atomic_init(&pipe.gdone[k], k == 0 ? 0 : -1);  /* step 0 has no gain */
    atomic_init(&pipe.sleeping, 0);
    atomic_init(&pipe.waitfor, 0);
    atomic_init(&pipe.fwd_done, 0);
    atomic_init(&pipe.bnext, 0);
    atomic_init(&pipe.bdone, 0);
    /* the worker's G (gains, then its copy of G_t^T backward) and the filter's (Gf) */
    SUF(back_ctx) bk = {.T = T, .n = n, .ld = ld, .mean = mean, .cov = cov, .cross = cross, .fmean = fmean,
                        .fcov = fcov, .buf = {Pf, C}, .D = Wt, .Y = B, .X = X, .G = {Gf, G}, .v = v, .mp = mp,
                        .pipe = &pipe};
    SUF(back_setup)(&bk);
    SUF(gain_ctx) gc = {.pipe = &pipe, .T = T, .n = n, .ld = ld, .ring = ring, .G = G, .cov = cov, .cross = cross,
                        .back = &bk};
    pthread_t worker;
    int threaded = 0;
    gc.late = threads == -2;
    if ((threads > 1 || threads == -2) && T > 2 && pthread_mutex_init(&pipe.mu, 0) == 0) {
        if (pthread_cond_init(&pipe.cv, 0) == 0) {
            threaded = pthread_create(&worker, 0, SUF(gain_worker), &gc) == 0;
            if (!threaded) pthread_cond_destroy(&pipe.cv);
        }
        if (!threaded) pthread_mutex_destroy(&pipe.mu);
    }
    int fails = 0;
    double acc = 0;
    if (T > 1 && q_shared) SUF(load)(n, ld, Q, Qp);
    for (int t = 0; t < T; t++) {
        REAL *mf = fmean + t * n;
        double logdet = 0;
        /* this step's slot: M (P_{t|t-1}^{-1} or U_p) and W; free once the gain of step
           t - HT_SLOTS is finished (if the worker has not claimed it, run it here) */
        REAL *M = ring + (t % HT_SLOTS) * 2 * mm, *W = M + mm;
        if (threaded) SUF(gain_wait)(&gc, &pipe.gdone[t % HT_SLOTS], t - HT_SLOTS, t - HT_SLOTS, Gf);
        SUF(prefetch_t) pf = {{0}, {0}, {0}, 0, 0, 0};  /* step t + 1's blocks */
        if (t + 1 < T) {
            SUF(pf_add)(&pf, F + t * nn, nn, 0);
            if (!q_shared) SUF(pf_add)(&pf, Q + t * nn, nn, 0);
            SUF(pf_add)(&pf, J + (t + 1) * nn, nn, 0);
            if (!threaded) {  /* the outputs the gain writes (the worker's, when threaded) */
                SUF(pf_add)(&pf, cov + t * nn, nn, 1);
                SUF(pf_add)(&pf, cross + t * nn, nn, 1);
            }
            SUF(pf_add)(&pf, fcov + (t + 1) * nn, nn, 1);
        }
        /* as many shares as this step makes pf_run calls: 3 in the prediction (t > 0),
           then 4 in the explicit update or 3 in the S form */
        SUF(pf_share)(&pf, (t > 0 ? 3 : 0) + (INFO_EXPLICIT ? 4 : 3));
        if (t == 0) {
            for (int i = 0; i < n; i++) mp[i] = m0[i];
            SUF(load)(n, ld, P0, Pp);
            SUF(mirror_lower)(n, ld, Pp);  /* the torch code reads P0's lower triangle */
        } else {
            const REAL *Fm = F + (t - 1) * nn, *mprev = fmean + (t - 1) * n;
            SUF(row_ranges)(n, Fm, lo, hi, lo4, hi4);
            SUF(pf_run)(&pf);
            for (int i = 0; i < n; i++) {              /* m_{t|t-1} = F m_{t-1} + c */
                REAL s = c[(t - 1) * n + i];
                for (int k = lo[i]; k < hi[i]; k++) s += Fm[i * n + k] * mprev[k];
                mp[i] = s;
                mean[(t - 1) * n + i] = s;
            }
            if (!q_shared) SUF(load)(n, ld, Q + (t - 1) * nn, Qp);
            int i = 0;                                /* W = F P_{t-1}, over F's nonzero columns */
            for (; i + 4 <= n; i += 4) SUF(rowsum4)(ld, 0, ld, lo4[i / 4], hi4[i / 4], Fm + i * n, 1, n, 1, Pf, 0, W + i * ld);
            for (; i < n; i++) SUF(rowsum)(ld, 0, ld, lo[i], hi[i], Fm + i * n, 1, 1, Pf, 0, 1, W + i * ld);
            SUF(transpose)(n, ld, W, Wt);              /* W^T = P_{t-1} F^T */
            SUF(pf_run)(&pf);
            /* upper of P_{t|t-1} = Q + F W^T (= Q + F P F^T; F on the left, so its zeros are skipped) */
            for (i = 0; i + 4 <= n; i += 4) SUF(rowsum4)(ld, i / VL, ld, lo4[i / 4], hi4[i / 4], Fm + i * n, 1, n, 1, Wt, Qp + i * ld, Pp + i * ld);
            for (; i < n; i++) SUF(rowsum)(ld, i / VL, ld, lo[i], hi[i], Fm + i * n, 1, 1, Wt, Qp + i * ld, 1, Pp + i * ld);
            /* (only its upper triangle is read: by the Cholesky factorisation) */
            SUF(pf_run)(&pf);
        }
        const REAL *ht = h + t * n, *Jt = J + t * nn;
        int i;
        if (!INFO_EXPLICIT || n < VL) {                /* J padded: the S form's U_p J reads */
            SUF(load)(n, ld, Jt, X);                   /* it so; vm over J as given, n >= VL */
            SUF(vm)(n, ld, ld, mp, X, Jm);             /* J m_{t|t-1} (J symmetric) */
        } else
            SUF(vm)(n, n, n, mp, Jt, Jm);              /* the same, J as given */
        for (i = 0; i < n; i++) v[i] = ht[i] - Jm[i];
#if INFO_EXPLICIT
        /* the information update with explicit inverses (double only; cond(P_{t|t-1}) of
           the E-step ~1e4, so ~1e-12 from the S form below), 2 n^3 with the gain against
           3.2 n^3: V = U_p^{-T}, P_{t|t-1}^{-1} = V^T V (into the slot: M),
           G^T = P_{t|t-1}^{-1} W (gain_step), Lambda = P_{t|t-1}^{-1} + J_t = U_l^T U_l,
           P_t = Y^T Y with Y = U_l^{-T}; log det S_t = log det P_{t|t-1} + log det Lambda */
        fails += SUF(chol_upper)(n, ld, Pp, Us) != 0;  /* U_p */
        for (i = 0; i < n; i++) logdet += 2.0 * log((double)Us[i * ld + i]);
        SUF(identity)(n, ld, B);
        SUF(solve_ut)(n, ld, Us, B, 1);                /* B = V = U_p^{-T} (lower) */
        SUF(pf_run)(&pf);
        SUF(atb_lower)(n, ld, B, B, 0, M, 1);          /* M = P_{t|t-1}^{-1} = V^T V */
        SUF(pf_run)(&pf);
        SUF(mirror_lower)(n, ld, M);
        if (t > 0) {
            if (threaded) ht_pipe_post(&pipe, t);
            else SUF(gain_step)(&gc, t, Gf);
        }
        for (i = 0; i < n; i++)                       /* upper of Lambda = P_{t|t-1}^{-1} + J_t */
            for (int j = i; j < n; j++) Pp[i * ld + j] = M[i * ld + j] + Jt[i * n + j];
        fails += SUF(chol_upper)(n, ld, Pp, Us) != 0;  /* U_l */
        SUF(pf_run)(&pf);
        SUF(identity)(n, ld, X);
        SUF(solve_ut)(n, ld, Us, X, 1);                /* Y = U_l^{-T} (lower) */
        SUF(pf_run)(&pf);
        SUF(atb_lower)(n, ld, X, X, 0, Pf, 1);         /* P_t = Y^T Y */
        for (i = 0; i < n; i++) logdet += 2.0 * log((double)Us[i * ld + i]);
#else
        REAL *Up = M;
        fails += SUF(chol_upper)(n, ld, Pp, Up) != 0;  /* U_p (into the slot: M) */
        if (t > 0) {
            if (threaded) ht_pipe_post(&pipe, t);
            else SUF(gain_step)(&gc, t, Gf);              /* G^T = P_{t|t-1}^{-1} F P_{t-1} */
        }
        for (i = 0; i + 4 <= n; i += 4) SUF(rowsum4)(ld, 0, ld, i, n, Up + i * ld, 1, ld, 1, X, 0, B + i * ld);
        for (; i < n; i++) SUF(rowsum)(ld, 0, ld, i, n, Up + i * ld, 1, 1, X, 0, 1, B + i * ld);
        /* B = U_p J (U_p[i, k < i] = 0) */
        SUF(transpose)(n, ld, B, C);                   /* C = J U_p^T */
        REAL *S = Pp;                                  /* upper of S = I + U_p C */
        memset(S, 0, sizeof(REAL) * mm);
        for (i = 0; i < n; i++) S[i * ld + i] = 1;
        for (i = 0; i + 4 <= n; i += 4) SUF(rowsum4)(ld, i / VL, ld, i, n, Up + i * ld, 1, ld, 1, C, S + i * ld, S + i * ld);
        for (; i < n; i++) SUF(rowsum)(ld, i / VL, ld, i, n, Up + i * ld, 1, 1, C, S + i * ld, 1, S + i * ld);
        SUF(pf_run)(&pf);
        fails += SUF(chol_upper)(n, ld, S, Us) != 0;
        SUF(pf_run)(&pf);
        memcpy(X, Up, sizeof(REAL) * mm);
        SUF(solve_ut)(n, ld, Us, X, 0);                /* X = U_s^{-T} U_p */
        SUF(pf_run)(&pf);
        SUF(atb_lower)(n, ld, X, X, 0, Pf, 0);         /* P_t = X^T X */
        for (i = 0; i < n; i++) logdet += 2.0 * log((double)Us[i * ld + i]);
#endif
        SUF(mirror_lower)(n, ld, Pf);
        SUF(store)(n, ld, Pf, fcov + t * nn);
        SUF(vm)(n, ld, ld, v, Pf, u);                  /* u = P_t v, and |X v|^2 = v^T P_t v */
        double quad = 0;
        for (i = 0; i < n; i++) {
            mf[i] = mp[i] + u[i];
            quad += -2.0 * (double)ht[i] * mp[i] + (double)mp[i] * Jm[i] - (double)v[i] * u[i];
        }
        acc += quad + logdet;
    }
    *ll2 = acc;
    if (threaded) SUF(gain_wait)(&gc, &pipe.gcount, T - 1, T - 1, Gf);  /* the gains still running or unclaimed */
    /* backward: buf[0] = Pf holds P_{T-1} (padded, whole) */
    for (int i = 0; i < n; i++) mean[(T - 1) * n + i] = fmean[(T - 1) * n + i];
    memcpy(cov + (T - 1) * nn, fcov + (T - 1) * nn, sizeof(REAL) * nn);
    atomic_store(&pipe.fwd_done, 1);
    SUF(back_run)(&bk, 0);
    if (threaded) {
        pthread_join(worker, 0);  /* the worker returns once its last chunk is finished */
        pthread_cond_destroy(&pipe.cv);
        pthread_mutex_destroy(&pipe.mu);
    }
    free(work);
    free(rng);
    *status = fails;
}
