"""Fast paths of the crude model for control: the same equations in few tensor ops,
and native (C) loops for the step, the central-difference linearisation and the
closed-loop rollout of the iLQR forward pass.

A control step of the receding-horizon controller evaluates the model on tiny tensors,
so its time is the per-op overhead of torch (a few microseconds per op), not flops.
:class:`CrudeModel` builds the derivative from generic pieces (~110 ops per
derivative, 4 per RK4 step); here the same equations (:mod:`.crude`, :mod:`.base`) are

    R(q)   = I + 2 q_w [q_v]_x + 2 [q_v]_x^2        (quadratic in q: one product with
                                                     a constant (16, 9) tensor, valid
                                                     for any |q| like quat_rotate)
    v_b    = R(q)^T v,   s = (Omega / Omega_0)^2 (rotor-speed model) or 1
    a      = phi @ M(theta),  phi = (v_b, w, u s, s, 1, qr, pr, pq)    (15 features)
    xdot   = (v,  R(q) a_uvw + g e_down,  1/2 q * (0, w),  a_pqr [, a_Omega])

in ~20 ops (:meth:`CrudeKernel.derivative`), with the RK4 step of :mod:`.base` and the
quaternion renormalised after it (:meth:`CrudeKernel.torch_step`). ``M(theta)`` is
built once per parameter table (``(T, 15, 6)`` for the time-varying local models).

On the CPU the loops run in a small C library written out from the same equations in
the same order of operations (:data:`_C_SOURCE`; compiled with the system C compiler on
first use, ~1 s, cached by its hash; loaded with ctypes): :meth:`CrudeKernel.step`, the
tangent-space central differences of :meth:`CrudeKernel.linearize_fd` (as
:func:`heli_torch.control.linearize_fd`), and :meth:`CrudeKernel.closed_loop_rollout`,
the whole feedback rollout of the iLQR forward pass for every line-search step in one
call. Deviation from writing everything in torch, for speed (~20x per control step):
anything the C code cannot run (another device, autograd, no compiler,
``HELI_TORCH_NATIVE=0``) falls back to the torch code, which gives the same results to
rounding (the tests compare them).

:func:`fast_kernel` returns the kernel of a :class:`CrudeModel` or
:class:`TimeVaryingCrudeModel` whose equations are not overridden, else None. The
kernel reads ``model.theta`` when it is built: build it again after changing theta.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import weakref
import warnings
from pathlib import Path

import torch
from torch import Tensor

from ..state import GRAVITY
from .base import DynamicsModel
from .crude import PARAM_NAMES, CrudeModel, TimeVaryingCrudeModel, _selection

__all__ = ["CrudeKernel", "fast_kernel", "native_available"]

_NP = len(PARAM_NAMES)


def _rot_tensor(dtype, device) -> Tensor:
    """``C (16, 9)`` with ``vec(R(q)) - vec(I) = vec(q q^T) @ C``, ``R(q) = I + 2 w [v]_x + 2 [v]_x^2``
    (row-major, ``q = (w, x, y, z)``), i.e. the polynomial entries of quat_to_rotmat."""
    C = torch.zeros(4, 4, 3, 3, dtype=torch.float64)
    w, x, y, z = range(4)

    def put(i, j, a, b, c):  # coefficient c of q_a q_b in R[i, j], split symmetric
        C[a, b, i, j] += 0.5 * c
        C[b, a, i, j] += 0.5 * c

    for i, (a, b) in enumerate(((y, z), (x, z), (x, y))):  # R_ii = 1 - 2 (q_a^2 + q_b^2)
        put(i, i, a, a, -2.0)
        put(i, i, b, b, -2.0)
    put(0, 1, x, y, 2.0), put(0, 1, w, z, -2.0)
    put(0, 2, x, z, 2.0), put(0, 2, w, y, 2.0)
    put(1, 0, x, y, 2.0), put(1, 0, w, z, 2.0)
    put(1, 2, y, z, 2.0), put(1, 2, w, x, -2.0)
    put(2, 0, x, z, 2.0), put(2, 0, w, y, -2.0)
    put(2, 1, y, z, 2.0), put(2, 1, w, x, 2.0)
    return C.reshape(16, 9).to(dtype=dtype, device=device)


def _qdot_tensor(dtype, device) -> Tensor:
    """``T (12, 4)`` with ``1/2 q * (0, w) = vec(q w^T) @ T`` (bilinear)."""
    T = torch.zeros(4, 3, 4, dtype=torch.float64)
    # q * (0, w) = (-v.w, q_w w + v x w), v = (x, y, z)
    for k in range(3):
        T[1 + k, k, 0] = -1.0  # -v.w
        T[0, k, 1 + k] = 1.0  # q_w w
    for (a, b, c) in ((1, 2, 0), (2, 0, 1), (0, 1, 2)):  # (v x w)_c = v_a w_b - v_b w_a
        T[1 + a, b, 1 + c] += 1.0
        T[1 + b, a, 1 + c] -= 1.0
    return (0.5 * T).reshape(12, 4).to(dtype=dtype, device=device)


def _base_constants():
    return (
        _rot_tensor(torch.float64, "cpu"),
        _qdot_tensor(torch.float64, "cpu"),
        torch.eye(3, dtype=torch.float64),
        torch.tensor([0.0, 0.0, GRAVITY], dtype=torch.float64),
        torch.tensor([1, 0, 0]),
        torch.tensor([2, 2, 1]),
    )


# built at import (a constant first made inside a torch.func transform would be cached
# as that transform's wrapped tensor)
_CONSTS: dict = {(torch.float64, torch.device("cpu")): _base_constants()}


def _constants(dtype, device):
    key = (dtype, torch.device(device))
    if key not in _CONSTS:
        base = _CONSTS[(torch.float64, torch.device("cpu"))]
        _CONSTS[key] = tuple(c.to(device=device, dtype=dtype if c.is_floating_point() else None) for c in base)
    return _CONSTS[key]


class CrudeKernel:
    """The crude model's step in few ops (see the module docstring).

    Args:
        model: a :class:`CrudeModel` or :class:`TimeVaryingCrudeModel`.
        dtype, device: of the tensors it will be called with (default: the model's theta).
    """

    def __init__(self, model: DynamicsModel, dtype: torch.dtype | None = None, device=None):
        if not isinstance(model, (CrudeModel, TimeVaryingCrudeModel)):
            raise ValueError(f"model must be a CrudeModel or TimeVaryingCrudeModel, got {type(model).__name__}")
        theta = model.theta.detach()
        dtype = dtype or theta.dtype
        device = device or theta.device
        self.time_varying = isinstance(model, TimeVaryingCrudeModel)
        self.rotor = bool(model.rotor)
        self.omega0 = float(model.omega0)
        self.state_dim = int(model.state_dim)
        self.theta = (theta if self.time_varying else theta[None]).to(dtype=dtype, device=device).contiguous()  # (T, P)
        self.T = self.theta.shape[0]
        self.M = (self.theta[:, :_NP] @ _selection(dtype, device)).unflatten(-1, (15, 6))  # (T, 15, 6)
        self.theta_rotor = self.theta[:, _NP:]  # (T, 6) or (T, 0)
        self.dtype, self.device = dtype, device
        self._C, self._Tq, self._I3, self._g, self._i1, self._i2 = _constants(dtype, device)

    # ---- parameters at time indices ------------------------------------------------
    def params_at(self, t: Tensor | int | None, batch: tuple[int, ...]):
        """``(M (..., 15, 6) or (15, 6), theta_rotor)`` at ``t`` (clamped like the model)."""
        if not self.time_varying:
            return self.M[0], self.theta_rotor[0]
        if t is None:
            raise ValueError("a TimeVaryingCrudeModel needs the time index t")
        ti = torch.as_tensor(t, device=self.device).clamp(0, self.T - 1).expand(batch)
        return self.M[ti], self.theta_rotor[ti]

    # ---- derivative and step -----------------------------------------------------------
    def _rot(self, q: Tensor) -> Tensor:
        return ((q[..., :, None] * q[..., None, :]).flatten(-2) @ self._C).unflatten(-1, (3, 3)) + self._I3

    def derivative(self, x: Tensor, u: Tensor, M: Tensor, th_r: Tensor) -> Tensor:
        """``xdot (..., n)`` of :meth:`DynamicsModel.derivative` (no bias), ``M, th_r``
        from :meth:`params_at`."""
        q, v, w = x[..., 6:10], x[..., 3:6], x[..., 10:13]
        R = self._rot(q)
        vb = (v[..., None, :] @ R)[..., 0, :]  # R^T v
        prods = w[..., self._i1] * w[..., self._i2]  # qr, pr, pq
        if self.rotor:
            s = (x[..., 13:14] / self.omega0) ** 2
            phi = torch.cat((vb, w, u * s, s, torch.ones_like(s), prods), -1)
        else:
            phi = torch.cat((vb, w, u, torch.ones_like(u[..., :2]), prods), -1)
        a = (phi[..., None, :] @ M)[..., 0, :] if M.ndim > 2 else phi @ M
        vdot = (R @ a[..., :3, None])[..., 0] + self._g
        qdot = (q[..., :, None] * w[..., None, :]).flatten(-2) @ self._Tq
        parts = [v, vdot, qdot, a[..., 3:6]]
        if self.rotor:
            ub, vbv, wb = vb.unbind(-1)
            om = x[..., 13]
            fr = torch.stack((torch.ones_like(om), om, u[..., 3], torch.sqrt(ub * ub + vbv * vbv + 1e-12),
                              u[..., 0] ** 2 + u[..., 1] ** 2, wb), -1)  # fmt: skip
            parts.append((fr * th_r).sum(-1, keepdim=True))
        return torch.cat(parts, -1)

    def step(self, x: Tensor, u: Tensor, dt: float, t: Tensor | int | None = None) -> Tensor:
        """:meth:`DynamicsModel.step` (RK4, zero-order hold, quaternion renormalised);
        natively where it can run (see :meth:`closed_loop_rollout`)."""
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        if x.shape[-1] == self.state_dim and u.shape[-1] == 4 and self._native_ok(x, u):
            N = 1
            for b in batch:
                N *= b
            xc = x.expand(*batch, x.shape[-1]).reshape(N, -1).contiguous()
            uc = u.to(x.dtype).expand(*batch, 4).reshape(N, 4).contiguous()
            tc = None if t is None else torch.as_tensor(t, device=x.device).to(torch.int64).expand(batch).reshape(N).contiguous()
            if tc is None and self.time_varying:
                raise ValueError("a TimeVaryingCrudeModel needs the time index t")
            th = self.theta.to(x.dtype).contiguous()
            out = torch.empty_like(xc)
            fn = _native().step_f64 if x.dtype == torch.float64 else _native().step_f32
            p = ctypes.c_void_p
            fn(N, x.shape[-1], self.T, th.shape[-1], int(self.rotor), self.omega0, float(dt), p(th.data_ptr()),
               None if tc is None else p(tc.data_ptr()), p(xc.data_ptr()), p(uc.data_ptr()), p(out.data_ptr()))  # fmt: skip
            return out.reshape(*batch, x.shape[-1])
        return self.torch_step(x, u, dt, t)

    def torch_step(self, x: Tensor, u: Tensor, dt: float, t: Tensor | int | None = None) -> Tensor:
        """:meth:`step` in torch (any device, autograd)."""
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        x, u = x.expand(*batch, x.shape[-1]), u.to(x.dtype).expand(*batch, u.shape[-1])
        M, th_r = self.params_at(t, batch)
        f = self.derivative
        k1 = f(x, u, M, th_r)
        k2 = f(x + (0.5 * dt) * k1, u, M, th_r)
        k3 = f(x + (0.5 * dt) * k2, u, M, th_r)
        k4 = f(x + dt * k3, u, M, th_r)
        xn = x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        q = xn[..., 6:10]
        return torch.cat((xn[..., :6], q / q.norm(dim=-1, keepdim=True), xn[..., 10:]), -1)

    # ---- native linearisation ------------------------------------------------------------
    def linearize_fd(self, x: Tensor, u: Tensor, dt: float, t: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor] | None:
        """:func:`heli_torch.control.linearize_fd` natively: tangent Jacobians of the step by
        central differences, ``A e_j ~ (f(x [+] h e_j) [-] f(x) - f(x [+] (-h e_j)) [-] f(x)) / 2h``
        with ``h = eps^(1/3)`` (truncation ``O(h^2)``, ~1e-10 relative in float64).

        ``x (N, n)``, ``u (N, m)``, ``t (N,)`` -> ``(x_next (N, n), A (N, n-1, n-1),
        B (N, n-1, m))``, or None where the native code cannot run (see
        :meth:`closed_loop_rollout`)."""
        if not self._native_ok(x, u):
            return None
        lib = _native()
        N, n = x.shape
        m = u.shape[-1]
        if n != self.state_dim or m != 4 or u.shape[0] != N:
            return None
        tt = torch.zeros(N, dtype=torch.int64) if t is None else torch.as_tensor(t).to(torch.int64).expand(N)
        xc, uc, tc = x.contiguous(), u.to(x.dtype).contiguous(), tt.contiguous()
        th = self.theta.to(x.dtype).contiguous()
        xn = x.new_empty(N, n)
        A = x.new_empty(N, n - 1, n - 1)
        Bm = x.new_empty(N, n - 1, m)
        h = torch.finfo(x.dtype).eps ** (1.0 / 3.0)
        fn = lib.linearize_f64 if x.dtype == torch.float64 else lib.linearize_f32
        p = ctypes.c_void_p
        fn(N, n, m, self.T, th.shape[-1], int(self.rotor), self.omega0, float(dt), h,
           p(th.data_ptr()), p(tc.data_ptr()), p(xc.data_ptr()), p(uc.data_ptr()),
           p(xn.data_ptr()), p(A.data_ptr()), p(Bm.data_ptr()))  # fmt: skip
        return xn, A, Bm

    @staticmethod
    def _native_ok(*ts: Tensor) -> bool:
        if any(t.device.type != "cpu" or t.dtype not in (torch.float64, torch.float32) for t in ts):
            return False
        if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
            return False
        return _native() is not None

    # ---- native closed-loop rollout -----------------------------------------------------
    def closed_loop_rollout(
        self,
        x0: Tensor,
        u_prev0: Tensor,
        xbar: Tensor,
        ubar: Tensor,
        K: Tensor,
        k: Tensor,
        alphas: Tensor,
        lo: Tensor,
        hi: Tensor,
        dt: float,
        tau: Tensor,
    ) -> tuple[Tensor, Tensor] | None:
        """The iLQR forward pass for every line-search step at once, natively::

            u_k = clamp(ubar_k + alpha k_k + K_k [x_k [-] xbar_k; u_{k-1} - ubar_{k-1}], lo_k, hi_k)
            x_{k+1} = step(x_k, u_k, dt, tau_k),   x_0 = x0,  u_{-1} = ubar_{-1} = u_prev0

        (``[-]`` :func:`~heli_torch.state.boxminus`). Shapes: ``x0 (B, n)``,
        ``u_prev0 (B, m)``, ``xbar (B, H+1, n)``, ``ubar, k, lo, hi (B, H, m)``,
        ``K (B, H, m, n-1+m)``, ``alphas (A,)``, ``tau (B, H)`` -> ``x (B, A, H+1, n)``,
        ``u (B, A, H, m)``. Returns None where the native code cannot run (no C
        compiler, not on the CPU, float16, autograd, ``HELI_TORCH_NATIVE=0``): the
        caller then runs the same loop in torch.
        """
        if not self._native_ok(x0, u_prev0, xbar, ubar, K, k):
            return None
        lib = _native()
        B, H, m = ubar.shape
        n = x0.shape[-1]
        if n != self.state_dim or m != 4 or K.shape != (B, H, m, n - 1 + m):
            return None
        A = alphas.shape[0]
        dt_ = x0.dtype
        c = [t.to(dt_).contiguous() for t in (self.theta, x0, u_prev0, xbar, ubar, K, k, alphas,
                                              lo.expand(B, H, m), hi.expand(B, H, m))]  # fmt: skip
        tau_c = tau.to(torch.int64).contiguous()
        xs = x0.new_empty(B, A, H + 1, n)
        us = x0.new_empty(B, A, H, m)
        fn = lib.rollout_f64 if dt_ == torch.float64 else lib.rollout_f32
        p = ctypes.c_void_p
        fn(B, A, H, n, m, self.T, self.theta.shape[-1], int(self.rotor), self.omega0, float(dt),
           p(c[0].data_ptr()), p(tau_c.data_ptr()), *(p(t.data_ptr()) for t in c[1:]),
           p(xs.data_ptr()), p(us.data_ptr()))  # fmt: skip
        return xs, us


def fast_kernel(model, dtype: torch.dtype | None = None, device=None) -> CrudeKernel | None:
    """:class:`CrudeKernel` of ``model`` where it is a crude model (or a subclass that
    overrides none of ``accel``, ``derivative``, ``step``) without a learnable theta
    needing gradients; else None."""
    if not isinstance(model, (CrudeModel, TimeVaryingCrudeModel)):
        return None
    cls, base = type(model), CrudeModel if isinstance(model, CrudeModel) else TimeVaryingCrudeModel
    if cls.accel is not base.accel or cls.derivative is not DynamicsModel.derivative or cls.step is not DynamicsModel.step:
        return None
    if model.theta.requires_grad and torch.is_grad_enabled():
        return None
    # one kernel per model, dtype and device, rebuilt when theta changes (in place: its
    # version counter; replaced: its storage): the controller asks for it at every step
    # and building it costs ~0.2 ms for a long time-varying model
    th = model.theta
    key = (dtype or th.dtype, torch.device(device) if device is not None else th.device, th.data_ptr(), th._version, tuple(th.shape))
    cached = _KERNELS.get(model)
    if cached is None or cached[0] != key:
        cached = (key, CrudeKernel(model, dtype, device))
        _KERNELS[model] = cached
    return cached[1]


_KERNELS: "weakref.WeakKeyDictionary[DynamicsModel, tuple]" = weakref.WeakKeyDictionary()


# ----------------------------------------------------------------------------- native code

_C_SOURCE = r"""
/* heli_torch crude-model closed-loop rollout; the equations of heli_torch.dynamics.crude,
   .base (RK4, zero-order hold, quaternion renormalised) and heli_torch.state.boxminus,
   written out in the same order of operations as the torch code. */
#include <math.h>
#include <stdint.h>

#define GRAV 9.80665

#define DEFINE_ROLLOUT(REAL, SUFFIX)                                                        \
static void accel_##SUFFIX(const REAL *x, const REAL *u, const REAL *th, int rotor,         \
                           REAL omega0, REAL *a) {                                          \
    REAL qw = x[6], ux = -x[7], uy = -x[8], uz = -x[9];     /* R(q)^T v = rot(conj q) v */  \
    REAL vx = x[3], vy = x[4], vz = x[5];                                                   \
    REAL tx = 2 * (uy * vz - uz * vy), ty = 2 * (uz * vx - ux * vz), tz = 2 * (ux * vy - uy * vx); \
    REAL ub = vx + qw * tx + (uy * tz - uz * ty);                                           \
    REAL vb = vy + qw * ty + (uz * tx - ux * tz);                                           \
    REAL wb = vz + qw * tz + (ux * ty - uy * tx);                                           \
    REAL p = x[10], q = x[11], r = x[12], s = 1;                                            \
    if (rotor) { REAL o = x[13] / omega0; s = o * o; }                                      \
    a[0] = th[0] * ub;                                                                      \
    a[1] = th[1] * vb + th[10];                                                             \
    a[2] = th[2] * wb + th[9] * (u[3] * s) + th[14] * s;                                    \
    a[3] = th[3] * p + th[6] * (u[0] * s) + th[11] + th[15] * (q * r);                      \
    a[4] = th[4] * q + th[7] * (u[1] * s) + th[12] + th[16] * (p * r);                      \
    a[5] = th[5] * r + th[8] * (u[2] * s) + th[13] + th[17] * (p * q);                      \
    if (rotor)                                                                              \
        a[6] = th[18] + th[19] * x[13] + th[20] * u[3]                                      \
             + th[21] * (REAL)sqrt(ub * ub + vb * vb + (REAL)1e-12)                         \
             + th[22] * (u[0] * u[0] + u[1] * u[1]) + th[23] * wb;                          \
}                                                                                           \
static void deriv_##SUFFIX(const REAL *x, const REAL *u, const REAL *th, int rotor,         \
                           REAL omega0, REAL *xd) {                                         \
    REAL a[7];                                                                              \
    accel_##SUFFIX(x, u, th, rotor, omega0, a);                                             \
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
    if (rotor) xd[13] = a[6];                                                               \
}                                                                                           \
static void rk4_##SUFFIX(const REAL *x, const REAL *u, const REAL *th, int rotor,           \
                         REAL omega0, int n, REAL dt, REAL *out) {                          \
    REAL k1[14], k2[14], k3[14], k4[14], xs[14];                                            \
    REAL h2 = (REAL)0.5 * dt, h6 = dt / (REAL)6.0;                                          \
    int i;                                                                                  \
    deriv_##SUFFIX(x, u, th, rotor, omega0, k1);                                            \
    for (i = 0; i < n; i++) xs[i] = x[i] + h2 * k1[i];                                      \
    deriv_##SUFFIX(xs, u, th, rotor, omega0, k2);                                           \
    for (i = 0; i < n; i++) xs[i] = x[i] + h2 * k2[i];                                      \
    deriv_##SUFFIX(xs, u, th, rotor, omega0, k3);                                           \
    for (i = 0; i < n; i++) xs[i] = x[i] + dt * k3[i];                                      \
    deriv_##SUFFIX(xs, u, th, rotor, omega0, k4);                                           \
    for (i = 0; i < n; i++) out[i] = x[i] + h6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);   \
    REAL nq = (REAL)sqrt(out[6] * out[6] + out[7] * out[7] + out[8] * out[8] + out[9] * out[9]); \
    for (i = 6; i < 10; i++) out[i] = out[i] / nq;                                          \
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
                      const REAL *hi, REAL *xs, REAL *us) {                                 \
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
void linearize_##SUFFIX(int N, int n, int m, int T, int P, int rotor, double omega0,        \
                        double dt, double h, const REAL *theta, const int64_t *tau,         \
                        const REAL *x, const REAL *u, REAL *xn, REAL *A, REAL *Bm) {        \
    int d = n - 1, D = d + m, r, j, i, sgn;                                                 \
    REAL dx[16], xp[14], up[8], yp[14], e[2][16];                                           \
    for (r = 0; r < N; r++) {                                                               \
        const REAL *xr = x + (int64_t)r * n, *ur = u + (int64_t)r * m;                      \
        int64_t t = tau[r];                                                                 \
        t = t < 0 ? 0 : (t > T - 1 ? T - 1 : t);                                            \
        const REAL *th = theta + t * P;                                                     \
        REAL *xo = xn + (int64_t)r * n;                                                     \
        rk4_##SUFFIX(xr, ur, th, rotor, (REAL)omega0, n, (REAL)dt, xo);                     \
        for (j = 0; j < D; j++) {                                                           \
            for (sgn = 0; sgn < 2; sgn++) {                                                 \
                REAL hs = sgn == 0 ? (REAL)h : -(REAL)h;                                    \
                for (i = 0; i < d; i++) dx[i] = 0;                                          \
                for (i = 0; i < m; i++) up[i] = ur[i];                                      \
                if (j < d) dx[j] = hs; else up[j - d] = ur[j - d] + hs;                     \
                boxplus_##SUFFIX(xr, dx, n, xp);                                            \
                rk4_##SUFFIX(xp, up, th, rotor, (REAL)omega0, n, (REAL)dt, yp);             \
                boxminus_##SUFFIX(yp, xo, n, e[sgn]);                                       \
            }                                                                               \
            for (i = 0; i < d; i++) {                                                       \
                REAL v = (e[0][i] - e[1][i]) / (2 * (REAL)h);                               \
                if (j < d) A[((int64_t)r * d + i) * d + j] = v;                             \
                else Bm[((int64_t)r * d + i) * m + (j - d)] = v;                            \
            }                                                                               \
        }                                                                                   \
    }                                                                                       \
}

#define DEFINE_STEP(REAL, SUFFIX)                                                           \
void step_##SUFFIX(int N, int n, int T, int P, int rotor, double omega0, double dt,         \
                   const REAL *theta, const int64_t *tau, const REAL *x, const REAL *u,     \
                   REAL *out) {                                                             \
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
"""

_LIBS: dict[str, ctypes.CDLL | None] = {}
_LOCK = threading.Lock()


def _cache_dir() -> Path:
    root = os.environ.get("HELI_TORCH_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "heli_torch")
    try:
        Path(root).mkdir(parents=True, exist_ok=True)
        if os.access(root, os.W_OK):
            return Path(root)
    except OSError:
        pass
    return Path(tempfile.gettempdir())


def _machine_tag() -> str:
    """What identifies this CPU for a library built with ``-march=native`` (the cache may
    be a shared home directory): the model name and feature flags of /proc/cpuinfo, else
    what :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            info = [ln for ln in f.read().split("\n\n")[0].splitlines() if ln.startswith(("model name", "flags"))]
        if info:
            return "\n".join(info)
    except OSError:
        pass
    import platform

    return platform.machine() + platform.processor()


def _build(name: str, source: str, signatures: dict, flags: tuple[str, ...] | None = None) -> ctypes.CDLL | None:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None
    # default -ffp-contract=off: no fused multiply-adds, the rounding of the torch code
    flags = ["-O2", "-fPIC", "-shared", "-ffp-contract=off"] if flags is None else ["-fPIC", "-shared", *flags]
    key = source + cc + sys.platform + " ".join(flags)
    if any(f.startswith(("-march=native", "-mcpu=native", "-mtune=native")) for f in flags):
        key += _machine_tag()  # the library only runs on this kind of CPU
    tag = hashlib.sha256(key.encode()).hexdigest()[:16]
    out = _cache_dir() / f"heli_torch_{name}_{tag}.so"
    if not out.exists():
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_text(source)
            so = Path(tmp) / f"{name}.so"
            cmd = [cc, *flags, "-o", str(so), str(src), "-lm"]
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            if res.returncode != 0:
                warnings.warn(f"heli_torch: native {name} not built ({cc}): {res.stderr.strip()[:500]}")
                return None
            tmp_out = out.with_suffix(f".{os.getpid()}.tmp")
            shutil.copyfile(so, tmp_out)
            os.replace(tmp_out, out)
    lib = ctypes.CDLL(str(out))
    for fname, argtypes in signatures.items():
        fn = getattr(lib, fname)
        fn.restype = None
        fn.argtypes = argtypes
    return lib


def load_native(name: str, source: str, signatures: dict, flags: tuple[str, ...] | None = None) -> ctypes.CDLL | None:
    """Compile C ``source`` with the system compiler (once; cached by its hash under
    ``$HELI_TORCH_CACHE`` or ``~/.cache/heli_torch``) and load it with ctypes, the
    functions typed by ``signatures {name: argtypes}``. None where it cannot be built
    or ``HELI_TORCH_NATIVE=0``: callers then run their torch code. ``flags``: compiler
    options instead of the default ``-O2 -ffp-contract=off`` (part of the cache key,
    with the CPU's identity where they hold ``-march=native``); ``name`` keys the
    loaded library for the process, so one name is built with one set of flags."""
    if name in _LIBS:
        return _LIBS[name]
    with _LOCK:
        if name not in _LIBS:
            lib = None
            if os.environ.get("HELI_TORCH_NATIVE", "1") not in ("0", "false", "False", "no"):
                try:
                    lib = _build(name, source, signatures, None if flags is None else tuple(flags))
                except (OSError, subprocess.SubprocessError, AttributeError) as e:
                    warnings.warn(f"heli_torch: native {name} unavailable ({e}); using torch")
            _LIBS[name] = lib
    return _LIBS[name]


_I, _D, _P = ctypes.c_int, ctypes.c_double, ctypes.c_void_p
_SIGNATURES = {
    **{f"rollout_{s}": [_I] * 8 + [_D] * 2 + [_P] * 13 for s in ("f64", "f32")},
    **{f"linearize_{s}": [_I] * 6 + [_D] * 3 + [_P] * 7 for s in ("f64", "f32")},
    **{f"step_{s}": [_I] * 5 + [_D] * 2 + [_P] * 5 for s in ("f64", "f32")},
}


def _native() -> ctypes.CDLL | None:
    """The compiled crude-model library (None: disabled or no compiler)."""
    return load_native("crude", _C_SOURCE, _SIGNATURES)


def native_available() -> bool:
    """Whether :meth:`CrudeKernel.closed_loop_rollout` runs natively here."""
    return _native() is not None
