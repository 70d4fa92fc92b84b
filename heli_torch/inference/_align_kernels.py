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

from .. import native


def load() -> ctypes.CDLL | None:
    """The compiled kernel library to use, built on first call; ``None`` when unavailable."""
    return native.get("align")


def _probe() -> tuple[float, float]:
    """Seconds of one hard and one soft alignment (value and posterior) of 2 demos x 150
    frames onto 400 hidden steps, kernel and torch path, the best of 3."""
    import time

    import torch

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


native.register_probe("align", _probe)
