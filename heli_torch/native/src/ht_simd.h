/* heli_torch: included by every kernel source. ht_clear_upper(), called first in every
   exported function, clears the upper halves of the vector registers (vzeroupper) in a
   build without AVX (x86-64-v2, generic) running on a CPU that has it.

   Why: legacy-SSE code (all an x86-64-v2 build has) that runs while the upper halves
   are "dirty", left so by the caller's AVX code (torch's, XLA's) without a vzeroupper,
   pays for a merge with the upper halves at each instruction that writes a vector
   register. Measured on an AMD EPYC Zen 5, the x86-64-v2 smoother build, E-step
   problem, one process, alternated: 43-46 us per step called clean, 50-67 us called
   with dirty upper halves; this is the x86-64-v2 row's bimodal time inside
   bench_smoother.py (README "Kalman smoother"). The instruction is written as bytes
   because a compiler targeting x86-64-v2 will not emit it, and it only runs where the
   CPU and the OS support AVX (__builtin_cpu_supports reads both). Safe for the caller:
   the SysV ABI makes every vector register call-clobbered. */
#ifndef HT_SIMD_H
#define HT_SIMD_H
#if (defined(__x86_64__) || defined(__i386__)) && !defined(__AVX__) && defined(__GNUC__)
static inline void ht_clear_upper(void) {
    static int avx = -1;  /* benign race: every thread writes the same value */
    if (avx < 0) {
        __builtin_cpu_init();
        avx = __builtin_cpu_supports("avx") != 0;
    }
    if (avx) __asm__ volatile(".byte 0xc5, 0xf8, 0x77" ::: "memory"); /* vzeroupper */
}
#else
static inline void ht_clear_upper(void) {}
#endif
#endif
