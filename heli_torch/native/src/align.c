/* heli_torch: the time-alignment recursions of heli_torch.inference.alignment (hard DP
   and soft-DTW forward/backward, one demo per call) for double (_f64) and float (_f32);
   the equations are in align_impl.h and heli_torch/inference/_align_kernels.py.

   The loops over the hidden step t carry no dependence and vectorise (#pragma omp simd
   with -fopenmp-simd), exp/log through glibc's vector math library (libmvec) when it
   is there: built with -DHT_MVEC, which makes glibc's <math.h> declare the SIMD
   variants. That is ONLY a declaration switch: the code is not compiled with
   -ffast-math and keeps IEEE infinities. Without HT_MVEC the loops call scalar exp/log.

   Weights exp(x) are evaluated as exp(max(x, XMIN)): a weight below exp(-100) (double)
   or exp(-80) (float) relative to the largest one, far below the rounding of the sums
   it enters, comes out as that floor instead of its true value; this keeps the vector
   exp off its slow path for large negative arguments (about 10x slower). The clamp is
   applied to the candidate (a = min(a, m + |XMIN| gamma)), not to x, because gcc turns
   exp(max(x, c)) back into a blend of exp(x). Unreachable cells (+inf) are masked
   separately and stay exact zeros / infinities. */
#ifdef HT_MVEC
#  define __FAST_MATH__ 1
#  include <math.h>
#  undef __FAST_MATH__
#else
#  include <math.h>
#endif
#include <stdint.h>
#include "ht_simd.h"

#define real double
#define SUF(name) name##_f64
#define EXP exp
#define LOG log
#define XMIN -100.0
#include "align_impl.h"
#undef real
#undef SUF
#undef EXP
#undef LOG
#undef XMIN

#define real float
#define SUF(name) name##_f32
#define EXP expf
#define LOG logf
#define XMIN -80.0f
#include "align_impl.h"
