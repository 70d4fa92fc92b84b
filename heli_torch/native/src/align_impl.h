/* hard_dp: R[j,t] = C[j,t] + min_s (R[j-1,t-s] + nl[s-1]), row 0: C[0,t] + b0[t];
   choice[j*T+t] = the minimising s (smallest on ties); end: argmin_t R[n-1,t] + bend[t]
   (first on ties); backtrack into tau. buf: 2*(S+T) reals. Returns the path cost
   (+inf when no path exists; tau is then left as -1).
   Banded storage: with coff != NULL, row j of C and of choice holds t = coff[j] + w
   (row strides ldc and ldch), i.e. C[j,t] = C[j*ldc + t - coff[j]]; dense: coff = NULL. */
real SUF(hard_dp)(const real* C, int64_t ldc, const int64_t* coff, int64_t n, int64_t T, int64_t S,
                 const real* nl, const real* b0, const real* bend,
                 const int64_t* lo, const int64_t* hi,
                 real* buf, int8_t* choice, int64_t ldch, int64_t* tau)
{
    ht_clear_upper();
    const real inf = (real)INFINITY;
    for (int64_t i = 0; i < 2 * (S + T); i++) buf[i] = inf;
    real* prev = buf + S;             /* left pad of S infs: R[j-1, t-s] for t-s < 0 */
    real* cur = buf + (S + T) + S;
    int64_t plo = lo[0], phi = hi[0]; /* range written in prev */
    int64_t clo = 0, chi = 0;         /* range written in cur (stale, to reset) */
    const real* C0 = C - (coff ? coff[0] : 0);
    for (int64_t t = plo; t < phi; t++) prev[t] = C0[t] + b0[t];
    for (int64_t j = 1; j < n; j++) {
        for (int64_t t = clo; t < chi; t++) cur[t] = inf;
        const int64_t l = lo[j], h = hi[j];
        const int64_t oj = coff ? coff[j] : 0;
        const real* restrict Cj = C + j * ldc - oj;
        const real* restrict pv = prev;
        real* restrict cu = cur;
        int8_t* restrict ch = choice + j * ldch - oj;
        const real nl0 = nl[0];
        for (int64_t t = l; t < h; t++) { cu[t] = pv[t - 1] + nl0; ch[t] = 1; }
        for (int64_t s = 2; s <= S; s++) {
            const real nls = nl[s - 1];
            const int8_t si = (int8_t)s;
            for (int64_t t = l; t < h; t++) {
                const real c = pv[t - s] + nls;
                const int take = c < cu[t];
                cu[t] = take ? c : cu[t];
                ch[t] = take ? si : ch[t];
            }
        }
        for (int64_t t = l; t < h; t++) cu[t] += Cj[t];
        real* tmp = prev; prev = cur; cur = tmp;
        clo = plo; chi = phi; plo = l; phi = h;
    }
    real best = inf;
    int64_t arg = -1;
    for (int64_t t = plo; t < phi; t++) {
        const real c = prev[t] + bend[t];
        if (c < best) { best = c; arg = t; }
    }
    for (int64_t j = 0; j < n; j++) tau[j] = -1;
    if (arg < 0) return inf;
    tau[n - 1] = arg;
    for (int64_t j = n - 1; j > 0; j--) tau[j - 1] = tau[j] - choice[j * ldch + tau[j] - (coff ? coff[j] : 0)];
    return best;
}

/* soft_forward: R[j,t] = C[j,t] + softmin_gamma_s (R[j-1,t-s] + nl[s-1]),
   softmin_gamma(a) = m - gamma log sum_s exp(-(a_s - m)/gamma), m = min_s a_s.
   Each row is stored shifted by its minimum, Rs[j,t] = R[j,t] - O_j with
   O_j = O_{j-1} + delta[j] (so float32 keeps the local precision of long demos).
   Rs: n rows of stride ldr (= T + 2S), data at offset S, pre-filled with +inf.
   delta: n reals out. work: 2*T reals. */
void SUF(soft_forward)(const real* C, int64_t ldc, int64_t n, int64_t T, int64_t S,
                      const real* nl, const real* b0, real gamma,
                      const int64_t* lo, const int64_t* hi, real* R, int64_t ldr,
                      real* delta, real* work)
{
    ht_clear_upper();
    const real inf = (real)INFINITY;
    const real ig = (real)1 / gamma;
    const real cap_off = -(real)XMIN * gamma;
    real* restrict m = work;
    real* restrict acc = work + T;
    for (int64_t j = 0; j < n; j++) {
        const int64_t l = lo[j], h = hi[j];
        real* restrict Rc = R + j * ldr + S;
        const real* restrict Cj = C + j * ldc;
        if (j == 0) {
            for (int64_t t = l; t < h; t++) Rc[t] = Cj[t] + b0[t];
        } else {
            const real* restrict Rp = R + (j - 1) * ldr + S;
            for (int64_t t = l; t < h; t++) m[t] = Rp[t - 1] + nl[0];
            for (int64_t s = 2; s <= S; s++) {
                const real nls = nl[s - 1];
                for (int64_t t = l; t < h; t++) { const real c = Rp[t - s] + nls; m[t] = c < m[t] ? c : m[t]; }
            }
            /* an unreachable cell (m = +inf) is flagged by acc < 0 and gets R = +inf */
            for (int64_t t = l; t < h; t++) { acc[t] = m[t] == inf ? (real)-1 : (real)0; m[t] = m[t] == inf ? (real)0 : m[t]; }
            for (int64_t s = 1; s <= S; s++) {
                const real nls = nl[s - 1];
                if (nls == inf) continue;  /* a forbidden step (d_s = 0) has exactly zero weight */
                #pragma omp simd
                for (int64_t t = l; t < h; t++) {
                    const real a = Rp[t - s] + nls, cap = m[t] + cap_off;  /* exp argument >= XMIN */
                    acc[t] += EXP((m[t] - (a < cap ? a : cap)) * ig);
                }
            }
            #pragma omp simd
            for (int64_t t = l; t < h; t++) Rc[t] = acc[t] < (real)0 ? inf : Cj[t] + m[t] - gamma * LOG(acc[t]);
        }
        real mn = inf;
        #pragma omp simd reduction(min:mn)
        for (int64_t t = l; t < h; t++) mn = Rc[t] < mn ? Rc[t] : mn;
        mn = mn == inf ? (real)0 : mn;
        for (int64_t t = l; t < h; t++) Rc[t] -= mn;
        delta[j] = mn;
    }
}

/* soft_backward: E[j-1,t] = sum_s E[j,t+s] exp((R[j,t+s] - C[j,t+s] - R[j-1,t] - nl[s-1])/gamma),
   the posterior occupancy propagated back (Cuturi & Blondel's E matrix for this step set),
   with R[j] - R[j-1] = Rs[j] - Rs[j-1] + delta[j]; cnt[s-1] += the expected number of
   steps of size s. E: same layout as R, pre-filled with 0, row n-1 set by the caller.
   work: T + S reals. */
void SUF(soft_backward)(const real* C, int64_t ldc, int64_t n, int64_t T, int64_t S,
                       const real* nl, real gamma, const int64_t* lo, const int64_t* hi,
                       const real* R, const real* delta, real* E, int64_t ldr, real* cnt, real* work)
{
    ht_clear_upper();
    const real inf = (real)INFINITY;
    const real ig = (real)1 / gamma;
    const real cap_off = -(real)XMIN * gamma;
    real* v = work;
    for (int64_t t = 0; t < T + S; t++) v[t] = 0;
    for (int64_t j = n - 1; j > 0; j--) {
        const int64_t l = lo[j], h = hi[j], lp = lo[j - 1], hp = hi[j - 1];
        const real* Rc = R + j * ldr + S;
        const real* Rp = R + (j - 1) * ldr + S;
        const real* Ec = E + j * ldr + S;
        real* Ep = E + (j - 1) * ldr + S;
        const real* Cj = C + j * ldc;
        const real dj = delta[j];
        for (int64_t t = l; t < h; t++) v[t] = Rc[t] + dj - Cj[t];
        for (int64_t s = 1; s <= S; s++) {
            const real nls = nl[s - 1];
            if (nls == inf) continue;  /* a forbidden step (d_s = 0) has exactly zero weight */
            const real* es = Ec + s;
            const real* vs = v + s;
            real total = 0;
            #pragma omp simd reduction(+:total)
            for (int64_t t = lp; t < hp; t++) {
                const real a = Rp[t] + nls, cap = vs[t] + cap_off;  /* exp argument >= XMIN */
                const real w = es[t] * EXP((vs[t] - (a < cap ? a : cap)) * ig);
                const real term = (es[t] > (real)0) & (Rp[t] < inf) ? w : (real)0;
                Ep[t] += term;
                total += term;
            }
            cnt[s - 1] += total;
        }
        for (int64_t t = l; t < h; t++) v[t] = 0;
    }
}
