"""The LQ backward pass of :func:`~.ilqr.ilqr` in one native call (CPU, float32/64).

The same recursion as :func:`~.ilqr._backward` (read its docstring): per step
``Qh = Lh_t + Fh_t^T Vh' Fh_t``; ``[K | k] = -(Q_uu + mu I)^{-1} [Q_uz | Q_u]`` by a
Cholesky factorisation (its failure is the ``info`` of ``torch.linalg.cholesky_ex``:
``Q_uu + mu I`` not positive definite); where ``k`` leaves the box, the box QP by
enumerating the ``3^m`` active sets exactly as :func:`~.boxqp.box_qp` ``"enumerate"``
(the feasible candidate of least objective; the free rows of ``K`` from the free block
``H_ff``, the clamped rows zero); then ``Vh = Mh^T Qh Mh``. Each of the hundreds of tiny
torch ops of the loop costs microseconds of dispatch; here the whole recursion is
~0.1 ms. The C source is ``heli_torch/native/src/lqr.c``, built on first use by
:mod:`heli_torch.native`; None where it cannot run (or was measured slower than the
torch loop here), and the caller runs the torch loop.
"""

from __future__ import annotations

import ctypes

import torch
from torch import Tensor

from .. import native

def _lib():
    """The compiled library to use (``heli_torch/native/src/lqr.c``), or None: native
    code off, no compiler, or measured slower than the torch recursion here."""
    return native.get("lqr")

def _probe() -> tuple[float, float]:
    """Seconds of one backward pass natively and in torch at the controller's size
    (12 tangent states + 4 controls, a 40-step horizon, no active bounds), best of 3."""
    import time

    from .ilqr import _backward

    g = torch.Generator().manual_seed(0)
    B, H, D, m = 1, 40, 12, 4
    D1, Dm1 = D + 1, D + 1 + m
    Fh = torch.zeros(B, H, D1, Dm1, dtype=torch.float64)
    Fh[..., :D, :D] = torch.eye(D, dtype=torch.float64) + 0.05 * torch.randn(B, H, D, D, generator=g, dtype=torch.float64)
    Fh[..., :D, D1:] = 0.1 * torch.randn(B, H, D, m, generator=g, dtype=torch.float64)
    Fh[..., D, D] = 1.0
    A = torch.randn(B, H, Dm1, Dm1, generator=g, dtype=torch.float64)
    Lh = A @ A.mT / Dm1 + torch.eye(Dm1, dtype=torch.float64)
    VT = torch.eye(D1, dtype=torch.float64).expand(B, D1, D1).contiguous()
    mu = torch.zeros(B, dtype=torch.float64)
    lo, hi = torch.full((B, H, m), -1e9, dtype=torch.float64), torch.full((B, H, m), 1e9, dtype=torch.float64)
    best = [float("inf"), float("inf")]
    for _ in range(3):
        for i, nat in enumerate((True, False)):
            t0 = time.perf_counter()
            _backward(Fh, Lh, VT, mu, lo, hi, None, False, "auto", native=nat)
            best[i] = min(best[i], time.perf_counter() - t0)
    return best[0], best[1]

native.register_probe("lqr", _probe)

def native_backward(Fh: Tensor, Lh: Tensor, Vh_T: Tensor, mu: Tensor, lo: Tensor, hi: Tensor, bounded: bool,
                    tol: float | None = None):  # fmt: skip
    """``(Kk (B,H,m,D+1), V (B,H+1,D+1,D+1) symmetrised, Qr (B,H,m,D+1+m), info (B,H))``
    of the recursion in the module docstring (arguments as :func:`~.ilqr._backward`),
    or None where the native code cannot run (not the CPU, another dtype, autograd,
    m > 5, no compiler)."""
    Bsz, H, D1, Dm1 = Fh.shape
    m = Dm1 - D1
    ts = (Fh, Lh, Vh_T, mu, lo, hi)
    if Fh.device.type != "cpu" or Fh.dtype not in (torch.float64, torch.float32) or m > 5 or m < 1:
        return None
    if any(t.dtype != Fh.dtype or t.device != Fh.device for t in ts):
        return None
    if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
        return None
    lib = _lib()
    if lib is None:
        return None
    if tol is None:
        tol = 1e-2 * torch.finfo(Fh.dtype).eps ** 0.5  # box_qp's default
    c = [t.contiguous() for t in (Fh, Lh, Vh_T, mu, lo.expand(Bsz, H, m), hi.expand(Bsz, H, m))]
    Kk = Fh.new_empty(Bsz, H, m, D1)
    V = Fh.new_empty(Bsz, H + 1, D1, D1)
    Qr = Fh.new_empty(Bsz, H, m, Dm1)
    info = torch.empty(Bsz, H, dtype=torch.int32)
    fn = lib.backward_f64 if Fh.dtype == torch.float64 else lib.backward_f32
    p = ctypes.c_void_p
    fn(Bsz, H, D1, m, int(bounded), float(tol), *(p(t.data_ptr()) for t in c),
       p(Kk.data_ptr()), p(V.data_ptr()), p(Qr.data_ptr()), p(info.data_ptr()))  # fmt: skip
    return Kk, 0.5 * (V + V.mT), Qr, info
