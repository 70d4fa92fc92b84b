"""Compiled CPU kernels for :mod:`heli_torch.inference.alignment` (private).

The alignment recursions run over the demo frame ``j``; each row ``R[j, :]`` depends
only on the previous row, so the loop over hidden steps ``t`` has no carried
dependence and vectorises (SIMD, with glibc's vector ``exp``/``log`` where present).
The kernels are the C file ``heli_torch/native/src/align.c`` (with ``align_impl.h``),
built on first use by :mod:`heli_torch.native` (its one build, private verified cache
and ``HELI_TORCH_NATIVE`` switch; the former ``HELI_TORCH_NO_KERNELS=1`` still turns
all native code off) and called through ``ctypes`` on raw tensor pointers; ctypes
releases the GIL, so demos run in parallel threads. When they cannot run (no
compiler, native code off, or measured slower than the torch path on this machine),
:func:`load` returns ``None`` and the pure-torch path is used (the tests check the two
paths agree).

One kernel call handles one demo: cost rows ``C (n, T)`` with row stride ``ldc`` (the
hard DP also takes banded rows, ``C[j, t]`` stored at ``j ldc + t - coff[j]``),
negative log step probabilities ``nl (S,)`` (``nl[s-1] = -log d_s``), the cells of
row ``j`` restricted to ``[lo[j], hi[j])`` (every other cell is +inf); the recursions
are written at the top of each function in ``align_impl.h``.
"""

from __future__ import annotations

import ctypes
import math
import os
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from .. import native

_INF = math.inf


def load() -> ctypes.CDLL | None:
    """The compiled kernel library to use, built on first call; ``None`` when unavailable."""
    return native.get("align")


def _probe() -> tuple[float, float]:
    """Seconds of one hard and one soft alignment (value and posterior) of 2 demos x 150
    frames onto 400 hidden steps, kernel and torch path, the best of 3."""
    import time

    from .alignment import hard_align, soft_alignment_posterior

    g = torch.Generator().manual_seed(0)
    C = torch.rand(2, 150, 400, generator=g, dtype=torch.float64) * 10
    log_step = torch.log(torch.tensor([0.25, 0.5, 0.25], dtype=torch.float64))
    lengths = torch.tensor([150, 140])
    best = [float("inf"), float("inf")]
    for _ in range(3):
        for i, backend in enumerate(("kernel", "torch")):
            t0 = time.perf_counter()
            hard_align(C, log_step, lengths, backend=backend)
            soft_alignment_posterior(C, log_step, lengths, gamma=1.0, backend=backend)
            best[i] = min(best[i], time.perf_counter() - t0)
    return best[0], best[1]


def _ptr(x: Tensor, k: int) -> int:
    return x.data_ptr() + k * x.stride(0) * x.element_size()


_POOL: ThreadPoolExecutor | None = None


def _per_demo(fn, prob) -> list:
    """fn(k) for every demo, in up to torch.get_num_threads() threads (ctypes releases the GIL)."""
    global _POOL
    K = prob.C.shape[0]
    workers = min(K, max(1, torch.get_num_threads()))
    if workers == 1 or prob.C[0].numel() * K < 100_000:  # small: threads cost more than they give
        return [fn(k) for k in range(K)]
    if _POOL is None or _POOL._max_workers < workers:
        _POOL = ThreadPoolExecutor(max(workers, os.cpu_count() or 1), thread_name_prefix="heli_align")
    groups = [range(i, K, workers) for i in range(workers)]  # demo k runs in group k % workers
    parts = list(_POOL.map(lambda g: [fn(k) for k in g], groups))
    return [parts[k % workers][k // workers] for k in range(K)]


def _kernel_inputs(prob):
    C = prob.C.detach()
    C = C if C.stride(-1) == 1 else C.contiguous()
    nl = (-prob.log_step.detach()).contiguous()
    lib = load()
    sfx = "f64" if C.dtype == torch.float64 else "f32"
    return lib, sfx, C, nl, [int(n) for n in prob.lengths.tolist()]


def hard_dp(prob) -> tuple[Tensor, Tensor]:
    """The hard DP of :func:`~.align_hard.hard_align` on one :class:`~._align_problem._Problem`:
    ``(tau (K, N), cost (K,))``."""
    lib, sfx, C, nl, ns = _kernel_inputs(prob)
    fn = getattr(lib, f"hard_dp_{sfx}")
    K, N, W = C.shape  # W = T for dense storage
    T = prob.T
    S = nl.shape[1]
    b0, bend = prob.b0.detach().contiguous(), prob.bend.detach().contiguous()
    tau = torch.full((K, N), -1, dtype=torch.long, device=C.device)
    choice = torch.empty((K, N, W), dtype=torch.int8, device=C.device)
    buf = C.new_empty((K, 2 * (S + T)))
    lo, hi = prob.lo, prob.hi
    coff = prob.coff

    def run(k):
        return fn(_ptr(C, k), C.stride(1), 0 if coff is None else _ptr(coff, k), ns[k], T, S, _ptr(nl, k),
                  _ptr(b0, k), _ptr(bend, k), _ptr(lo, k), _ptr(hi, k), _ptr(buf, k), _ptr(choice, k), W,
                  _ptr(tau, k))  # fmt: skip

    cost = torch.tensor(_per_demo(run, prob), dtype=C.dtype, device=C.device)
    return tau, cost


def soft_forward(prob, gamma: float) -> tuple[Tensor, Tensor]:
    """The soft-DP table and row offsets of :func:`~.align_soft._soft_forward`."""
    lib, sfx, C, nl, ns = _kernel_inputs(prob)
    fn = getattr(lib, f"soft_forward_{sfx}")
    K, N, T = C.shape
    S = nl.shape[1]
    b0 = prob.b0.detach().contiguous()
    R = C.new_full((K, N, T + 2 * S), _INF)
    delta = C.new_zeros((K, N))
    work = C.new_empty((K, 2 * T))
    lo, hi = prob.lo, prob.hi
    _per_demo(lambda k: fn(_ptr(C, k), C.stride(1), ns[k], T, S, _ptr(nl, k), _ptr(b0, k), gamma,
                           _ptr(lo, k), _ptr(hi, k), _ptr(R, k), R.stride(1), _ptr(delta, k), _ptr(work, k)), prob)  # fmt: skip
    return R, delta


def soft_backward(prob, R: Tensor, delta: Tensor, p_end: Tensor, gamma: float) -> tuple[Tensor, Tensor]:
    """Occupancy E and step counts of :func:`~.align_soft._soft_backward`."""
    lib, sfx, C, nl, ns = _kernel_inputs(prob)
    fn = getattr(lib, f"soft_backward_{sfx}")
    K, N, T = C.shape
    S = nl.shape[1]
    E = C.new_zeros((K, N, T + 2 * S))
    E[torch.arange(K, device=E.device), prob.lengths - 1, S : S + T] = p_end
    counts = C.new_zeros((K, S))
    work = C.new_empty((K, T + S))
    lo, hi = prob.lo, prob.hi
    _per_demo(lambda k: fn(_ptr(C, k), C.stride(1), ns[k], T, S, _ptr(nl, k), gamma, _ptr(lo, k), _ptr(hi, k),
                           _ptr(R, k), _ptr(delta, k), _ptr(E, k), R.stride(1), _ptr(counts, k), _ptr(work, k)), prob)  # fmt: skip
    return E, counts


native.register_probe("align", _probe)
