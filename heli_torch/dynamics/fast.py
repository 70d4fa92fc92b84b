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
the same order of operations (``heli_torch/native/src/crude.c``, built by
:mod:`heli_torch.native` on first use, ~1 s, in its private verified cache; loaded
with ctypes): :meth:`CrudeKernel.step`, the
tangent-space central differences of :meth:`CrudeKernel.linearize_fd` (as
:func:`heli_torch.control.linearize_fd`), and :meth:`CrudeKernel.closed_loop_rollout`,
the whole feedback rollout of the iLQR forward pass for every line-search step in one
call. Deviation from writing everything in torch, for speed (~20x per control step):
anything the C code cannot run (another device, autograd, no compiler,
``HELI_TORCH_NATIVE=0``, or the native step measured slower than torch here) falls
back to the torch code, which gives the same results to rounding (the tests compare
them).

:func:`fast_kernel` returns the kernel of a :class:`CrudeModel` or
:class:`TimeVaryingCrudeModel` whose equations are not overridden, a
:class:`ResidualKernel` for a :class:`~.residual.NeuralResidualModel` (the same loops,
with the MLP ``a += s_out * (W2 tanh(W1 (phi - mu) / s_in + b1) + b2)`` inside the
acceleration), else None. The kernel reads the model's parameters when it is built;
:func:`fast_kernel` rebuilds it when they change (their version counters).
"""

from __future__ import annotations

import ctypes
import weakref

import torch
from torch import Tensor

from ..state import GRAVITY
from .base import DynamicsModel
from .crude import PARAM_NAMES, CrudeModel, TimeVaryingCrudeModel, _selection

__all__ = ["CrudeKernel", "ResidualKernel", "fast_kernel", "native_available"]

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
        tv = isinstance(model, TimeVaryingCrudeModel)
        self._setup_native(theta if tv else theta[None], tv, bool(model.rotor), float(model.omega0), int(model.state_dim),
                           int(bool(model.rotor)), dtype, device)  # fmt: skip
        self.M = (self.theta[:, :_NP] @ _selection(dtype, device)).unflatten(-1, (15, 6))  # (T, 15, 6)
        self.theta_rotor = self.theta[:, _NP:]  # (T, 6) or (T, 0)
        self._C, self._Tq, self._I3, self._g, self._i1, self._i2 = _constants(dtype, device)

    def _setup_native(self, theta_rows: Tensor, time_varying: bool, rotor: bool, omega0: float, state_dim: int, flags: int,
                      dtype: torch.dtype, device) -> None:  # fmt: skip
        """What the native loops read: the parameter table ``(T, P)`` and ``flags``
        (``crude.c``: bit 0 rotor speed, bit 1 a neural residual, :class:`ResidualKernel`)."""
        self.time_varying, self.rotor, self.omega0, self.state_dim, self.flags = time_varying, rotor, omega0, state_dim, flags
        self.theta = theta_rows.to(dtype=dtype, device=device).contiguous()
        self.T = self.theta.shape[0]
        self.dtype, self.device = dtype, device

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
            fn(N, x.shape[-1], self.T, th.shape[-1], self.flags, self.omega0, float(dt), p(th.data_ptr()),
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
    def linearize_fd(
        self, x: Tensor, u: Tensor, dt: float, t: Tensor | None = None, bias: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor] | tuple[Tensor, Tensor, Tensor, Tensor] | None:
        """:func:`heli_torch.control.linearize_fd` natively: tangent Jacobians of the step by
        central differences, ``A e_j ~ (f(x [+] h e_j) [-] f(x) - f(x [+] (-h e_j)) [-] f(x)) / 2h``
        with ``h = eps^(1/3)`` (truncation ``O(h^2)``, ~1e-10 relative in float64).

        ``x (N, n)``, ``u (N, m)``, ``t (N,)`` -> ``(x_next (N, n), A (N, n-1, n-1),
        B (N, n-1, m))``, or None where the native code cannot run (see
        :meth:`closed_loop_rollout`). With ``bias (N, nb)`` (the paper's beta_t, added to
        the predicted accelerations as in :meth:`DynamicsModel.derivative`, nb <= the
        model's acceleration count) the step is ``f(x, u, beta)`` and its Jacobian
        ``G (N, n-1, nb)`` in beta is returned fourth."""
        if not self._native_ok(x, u) or (bias is not None and not self._native_ok(bias)):
            return None
        lib = _native()
        N, n = x.shape
        m = u.shape[-1]
        if n != self.state_dim or m != 4 or u.shape[0] != N:
            return None
        nb = 0 if bias is None else bias.shape[-1]
        if bias is not None and (bias.shape[0] != N or not 1 <= nb <= self.state_dim - 7):
            return None
        tt = torch.zeros(N, dtype=torch.int64) if t is None else torch.as_tensor(t).to(torch.int64).expand(N)
        xc, uc, tc = x.contiguous(), u.to(x.dtype).contiguous(), tt.contiguous()
        bc = None if bias is None else bias.to(x.dtype).contiguous()
        th = self.theta.to(x.dtype).contiguous()
        xn = x.new_empty(N, n)
        A = x.new_empty(N, n - 1, n - 1)
        Bm = x.new_empty(N, n - 1, m)
        G = None if bias is None else x.new_empty(N, n - 1, nb)
        h = torch.finfo(x.dtype).eps ** (1.0 / 3.0)
        fn = lib.linearize_f64 if x.dtype == torch.float64 else lib.linearize_f32
        p = ctypes.c_void_p
        ptr = lambda a: None if a is None else p(a.data_ptr())  # noqa: E731
        fn(N, n, m, nb, self.T, th.shape[-1], self.flags, self.omega0, float(dt), h,
           ptr(th), ptr(tc), ptr(xc), ptr(uc), ptr(bc), ptr(xn), ptr(A), ptr(Bm), ptr(G))  # fmt: skip
        return (xn, A, Bm) if G is None else (xn, A, Bm, G)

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
        fn(B, A, H, n, m, self.T, self.theta.shape[-1], self.flags, self.omega0, float(dt),
           p(c[0].data_ptr()), p(tau_c.data_ptr()), *(p(t.data_ptr()) for t in c[1:]),
           p(xs.data_ptr()), p(us.data_ptr()))  # fmt: skip
        return xs, us


class ResidualKernel(CrudeKernel):
    """:class:`CrudeKernel` of a :class:`~.residual.NeuralResidualModel` (the crude model
    plus an MLP on its accelerations): the native loops evaluate the MLP inside the
    acceleration (``crude.c``, flag bit 1: its weights and scalings packed after the 18
    crude parameters), so the controller's rollouts, its linearisation and the E-step's
    Jacobians run compiled for it too; the torch fallback is the model's own step."""

    def __init__(self, model, dtype: torch.dtype | None = None, device=None):
        th = model.theta.detach()
        dtype = dtype or th.dtype
        device = device or th.device
        with torch.no_grad():
            packed = torch.cat([th.to(dtype), torch.tensor([float(model.hidden)], dtype=dtype, device=th.device)]
                               + [t.detach().to(dtype).reshape(-1) for t in (model.mu, model.s_in, model.s_out, model.l1.weight,
                                                                             model.l1.bias, model.l2.weight, model.l2.bias)])  # fmt: skip
        # omega0 unused without rotor speed; the torch form is the model's own (torch_step)
        self._setup_native(packed[None], False, False, 1.0, 13, 2, dtype, device)
        self._model = weakref.ref(model)

    def params_at(self, t: Tensor | int | None, batch: tuple[int, ...]):
        return None, None  # the MLP's weights live in the model: derivative() reads them there

    def derivative(self, x: Tensor, u: Tensor, M=None, th_r=None) -> Tensor:
        return self._model().derivative(x, u)

    def torch_step(self, x: Tensor, u: Tensor, dt: float, t: Tensor | int | None = None) -> Tensor:
        model = self._model()
        dt_m = model.theta.dtype  # the MLP's layers run in the model's own dtype
        return model.step(x.to(dt_m), u.to(dt_m), dt, t).to(x.dtype)


_MLP_MAX_HIDDEN = 256  # crude.c: HT_MLP_MAX_HIDDEN


def _cached_kernel(model, key: tuple, build):
    """One kernel per model, rebuilt when ``key`` (dtype, device and the parameters'
    storage and version counters) changes: the controller asks for it at every step, and
    building one costs ~0.2 ms for a long time-varying model."""
    cached = _KERNELS.get(model)
    if cached is None or cached[0] != key:
        cached = (key, build())
        _KERNELS[model] = cached
    return cached[1]


def _residual_kernel(model, dtype, device):
    from .residual import NeuralResidualModel

    if type(model) is not NeuralResidualModel or model.hidden > _MLP_MAX_HIDDEN:
        return None
    ps = list(model.parameters()) + list(model.buffers())
    if torch.is_grad_enabled() and any(p.requires_grad for p in ps):
        return None
    key = (dtype or model.theta.dtype, torch.device(device) if device is not None else model.theta.device,
           tuple((p.data_ptr(), p._version) for p in ps))  # fmt: skip
    return _cached_kernel(model, key, lambda: ResidualKernel(model, dtype, device))


def fast_kernel(model, dtype: torch.dtype | None = None, device=None) -> CrudeKernel | None:
    """:class:`CrudeKernel` of ``model`` where it is a crude model (or a subclass that
    overrides none of ``accel``, ``derivative``, ``step``) without a learnable theta
    needing gradients, :class:`ResidualKernel` for a neural-residual model whose
    parameters need no gradient; else None."""
    if not isinstance(model, (CrudeModel, TimeVaryingCrudeModel)):
        return _residual_kernel(model, dtype, device)
    cls, base = type(model), CrudeModel if isinstance(model, CrudeModel) else TimeVaryingCrudeModel
    if cls.accel is not base.accel or cls.derivative is not DynamicsModel.derivative or cls.step is not DynamicsModel.step:
        return None
    if model.theta.requires_grad and torch.is_grad_enabled():
        return None
    th = model.theta  # rebuilt when theta changes (in place: its version counter; replaced: its storage)
    key = (dtype or th.dtype, torch.device(device) if device is not None else th.device, th.data_ptr(), th._version, tuple(th.shape))
    return _cached_kernel(model, key, lambda: CrudeKernel(model, dtype, device))


_KERNELS: "weakref.WeakKeyDictionary[DynamicsModel, tuple]" = weakref.WeakKeyDictionary()


# ----------------------------------------------------------------------------- native code
# The C source is heli_torch/native/src/crude.c, built by heli_torch.native (one build,
# cache and switch for every kernel).


def load_native(name: str, source: str, signatures: dict, flags: tuple[str, ...] | None = None) -> ctypes.CDLL | None:
    """Compile C ``source`` (a string) and load it with ctypes, the functions typed by
    ``signatures {name: argtypes}``, through :mod:`heli_torch.native` (its private
    verified cache, compile timeout and ``HELI_TORCH_NATIVE`` switch); None where it
    cannot be built or native code is off: callers then run their torch code.
    ``flags``: compiler options instead of the default ``-O2 -ffp-contract=off``. The
    library kernels of heli_torch are C files of :mod:`heli_torch.native` instead."""
    from .. import native

    return native.load_source(name, source, signatures, flags)


def _native() -> ctypes.CDLL | None:
    """The compiled crude-model library to use (None: native code off, no compiler, or
    measured slower than :meth:`CrudeKernel.torch_step` here)."""
    from .. import native

    return native.get("crude")


def native_available() -> bool:
    """Whether :meth:`CrudeKernel.closed_loop_rollout` runs natively here."""
    return _native() is not None


def _probe() -> tuple[float, float]:
    """Seconds of :meth:`CrudeKernel.step` natively and in torch, 64 states of the
    default crude model (the controller's batch of line-search rollouts is of that
    order), the best of 5."""
    import time

    model = CrudeModel()
    kern = CrudeKernel(model, torch.float64)
    g = torch.Generator().manual_seed(0)
    x = torch.zeros(64, 13, dtype=torch.float64)
    x[:, 6] = 1.0
    x[:, 3:6] = torch.randn(64, 3, generator=g, dtype=torch.float64)
    u = 0.3 * torch.randn(64, 4, generator=g, dtype=torch.float64)
    best = [float("inf"), float("inf")]
    for _ in range(5):
        for i, f in enumerate((kern.step, kern.torch_step)):
            t0 = time.perf_counter()
            for _ in range(4):
                f(x, u, 0.05)
            best[i] = min(best[i], time.perf_counter() - t0)
    return best[0], best[1]


def _register() -> None:
    from .. import native

    native.register_probe("crude", _probe)


_register()
