/* heli_torch: the loops of heli_torch.inference.kalman.information_smoother (the
   forward information filter and the RTS pass) for double (info_smoother_f64) and
   float (info_smoother_f32); the equations are in heli_torch/inference/_kalman_native.py.

   The SIMD width is chosen per target at compile time. GCC's generic vectors wider
   than the target's registers are lowered piecewise through the stack: with the
   former fixed 8 doubles (512 bits) an x86-64-v3 (AVX2) build stored and reloaded
   every partial sum (487 ymm spills in the library; 765 us per step at n = 37 against
   86 us with 4 doubles, same CPU). So VL is the register width: 64 bytes with
   AVX-512, 32 with AVX, 16 otherwise (SSE2, NEON); -DHT_VECTOR_BYTES=N overrides.

   threads = 2: a second (POSIX) thread takes forward gains and chunks of each backward
   step, whichever it claims first (kalman_impl.h: gain_worker, back_run); the results
   are the same to the bit as with one. */
#include <math.h>
#include "ht_simd.h"
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

/* The second thread's share (kalman_impl.h, info_smoother), claimed, not assigned:
   forward, the gains G_{t-1}^T (gnext: the next step to claim; the filter posts step t
   once its slot holds what the gain needs, and claims a gain itself when the ring of
   slots is full); backward, chunks of rows of each step's products (bnext: the next
   chunk to claim, bdone: how many are finished). Whoever is running takes the next
   piece of work, so a worker that the OS deschedules (another process's threads, the
   spinning OpenMP threads torch leaves behind a parallel op) costs its share of the
   work, not a stall. A worker with nothing to do spins for about a step, then sleeps
   on a condition variable until a batch of steps is posted. */
#define HT_SLOTS 8
#define HT_BATCH 4
typedef struct {
    atomic_int posted;            /* the last step the filter posted */
    atomic_int gnext, gcount;     /* the next gain to claim; gains finished */
    atomic_int gdone[HT_SLOTS];   /* per slot, the last step whose gain is finished */
    atomic_int sleeping, waitfor; /* the worker waits on cv for step waitfor */
    atomic_int fwd_done;          /* the forward pass and all its gains are finished */
    atomic_int bnext, bdone;      /* backward chunks claimed / finished */
    pthread_mutex_t mu;
    pthread_cond_t cv;
} ht_pipe;

static inline void ht_pause(void) {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#elif defined(__aarch64__)
    __asm__ volatile("yield");
#endif
}

/* wait until *x >= v: spin a little, then give the core away between looks */
static void ht_wait_ge(atomic_int *x, int v) {
    for (int spin = 0; atomic_load(x) < v; spin++) {
        if (spin < 1024) ht_pause();
        else sched_yield();
    }
}

/* claim the next index of *next if it is <= last: the index, or -1 */
static inline int ht_claim(atomic_int *next, int last) {
    int s = atomic_load(next);
    while (s <= last)
        if (atomic_compare_exchange_weak(next, &s, s + 1)) return s;
    return -1;
}

/* the worker: wait until step `next` is posted, spinning for about a step of the
   filter; past that, sleep until step `need` (a batch later) is. Why spin first: a
   sleeping worker is woken by an interrupt to its core, and on a virtual machine that
   is slow (x86-64-v2, E-step problem, harness: 36-41 us per step always sleeping,
   35-39 spinning first) */
static void ht_pipe_wait_posted(ht_pipe *p, int next, int need) {
    for (int spin = 0; spin < 2048; spin++) {
        if (atomic_load(&p->posted) >= next) return;
        ht_pause();
    }
    pthread_mutex_lock(&p->mu);
    atomic_store(&p->waitfor, need);
    atomic_store(&p->sleeping, 1);
    while (atomic_load(&p->posted) < need) pthread_cond_wait(&p->cv, &p->mu);
    atomic_store(&p->sleeping, 0);
    pthread_mutex_unlock(&p->mu);
}

/* the filter: step t is posted (wake the worker if it waits for it). The store of
   `posted` and the load of `sleeping` (seq_cst), against the worker's store of
   `sleeping` and load of `posted`: one of the two sees the other's, so no wake is lost */
static void ht_pipe_post(ht_pipe *p, int t) {
    atomic_store(&p->posted, t);
    if (atomic_load(&p->sleeping) && t >= atomic_load(&p->waitfor)) {
        pthread_mutex_lock(&p->mu);
        pthread_cond_signal(&p->cv);
        pthread_mutex_unlock(&p->mu);
    }
}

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
