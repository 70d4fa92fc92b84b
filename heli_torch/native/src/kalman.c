/* heli_torch: the loops of heli_torch.inference.kalman.information_smoother (the
   forward information filter and the RTS pass) for double (info_smoother_f64) and
   float (info_smoother_f32); the equations are in heli_torch/inference/_kalman_native.py.

   The SIMD width is chosen per target at compile time. GCC's generic vectors wider
   than the target's registers are lowered piecewise through the stack: with the
   former fixed 8 doubles (512 bits) an x86-64-v3 (AVX2) build stored and reloaded
   every partial sum (487 ymm spills in the library; 765 us per step at n = 37 against
   86 us with 4 doubles, same CPU). So VL is the register width: 64 bytes with
   AVX-512, 32 with AVX, 16 otherwise (SSE2, NEON); -DHT_VECTOR_BYTES=N overrides. */
#include <math.h>
#include "ht_simd.h"
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifndef HT_VECTOR_BYTES
#  if defined(__AVX512F__)
#    define HT_VECTOR_BYTES 64
#  elif defined(__AVX__)
#    define HT_VECTOR_BYTES 32
#  else
#    define HT_VECTOR_BYTES 16
#  endif
#endif

#define LDV(p) (*(const VEC *)(p))
#define STV(p, v) (*(VEC *)(p) = (v))

#define REAL double
#define SUF(name) name##_f64
#define VL (HT_VECTOR_BYTES / 8)
#define VEC vec_f64
#define INFO_EXPLICIT 1
#include "kalman_impl.h"
#undef INFO_EXPLICIT
#undef REAL
#undef SUF
#undef VL
#undef VEC

#define REAL float
#define SUF(name) name##_f32
#define VL (HT_VECTOR_BYTES / 4)
#define VEC vec_f32
#define INFO_EXPLICIT 0
#include "kalman_impl.h"

/* the vector width this library was built with, in bytes (for the benchmarks' report) */
int kalman_vector_bytes(void) { return HT_VECTOR_BYTES; }
