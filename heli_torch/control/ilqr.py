"""Batched iLQR / control-limited DDP (paper section 5.3; Jacobson & Mayne 1970).

Problem, per batch element b (horizon H steps of dt seconds, time indices
``tau_k = t0_b + k``, augmented state ``z_k = (x_k, u_{k-1})``, see :mod:`.cost`)::

    min_{u_0..u_{H-1}}  sum_k l_k(x_k, u_k, u_{k-1}) + l_H(x_H, u_{H-1})
    s.t.  x_{k+1} = f(x_k, u_k, tau_k),   x_0 given,   u_min <= u_k <= u_max

Each iteration (Gauss-Newton: first-order dynamics, no second-order terms):

1. linearise about the nominal ``(xbar, ubar)`` in the tangent space,
   ``dx' = A dx + B du`` (:meth:`DynamicsModel.linearize`, all H steps in one batched
   call), augmented to ``dz' = F [dz; du]``, ``F = [[A, 0, B], [0, 0, I]]``;
2. backward pass from ``V_H = l_H``::

       Q = l(w) + F^T V' F  (blocks Q_zz, Q_uz, Q_uu; gradient Q_z, Q_u)
       k = argmin_{lo <= k <= hi} 1/2 k^T (Q_uu + mu I) k + Q_u^T k     (box QP)
       K_free = -(Q_uu + mu I)_ff^{-1} Q_uz,f,   K_clamped = 0
       V_z = Q_z + K^T Q_uu k + K^T Q_u + Q_zu k
       V_zz = Q_zz + K^T Q_uu K + K^T Q_uz + Q_zu K

   (Tassa, Mansard & Todorov 2014, control-limited DDP; ``lo, hi = u_min - ubar,
   u_max - ubar``; ``mu`` Levenberg-Marquardt on Q_uu, per element);
3. forward pass for every line-search step ``alpha`` at once::

       u_k = clamp(ubar_k + alpha k_k + K_k dz_k),  dz_k = (x_k [-] xbar_k, u_{k-1} - ubar_{k-1})

   accepted where ``(J - J(alpha)) / dJ(alpha) > accept_ratio``, the largest such
   alpha, with the expected decrease ``dJ(alpha) = -(alpha sum k^T Q_u +
   alpha^2/2 sum k^T Q_uu k)``. Accepted: ``mu`` decreases; none: ``mu`` increases
   (Tassa, Erez & Todorov 2012 schedule). Converged where ``dJ(1) <= tol (1 + |J|)``
   after a backward pass; failed where ``mu > reg_max``. Elements stop independently.

Warm start with a trajectory (receding horizon): given ``x_init`` the first
linearisation is about ``(x_init, u_init)`` although ``x_init[:, 0]`` may differ from
``x0`` (the measured state); the first forward pass then also tries ``alpha = 0`` (the
closed-loop shifted plan) and takes the cheapest candidate. This saves the rollout
that would otherwise make the warm start a trajectory from ``x0``.

Speed (``fast=True``, the default): the per-step loops are where the time goes (tiny
tensors, microseconds of dispatch per op), so they run natively where they can: the
backward pass for any model (:func:`._native.native_backward`, box QPs by enumeration)
and, on the crude / local models, the forward pass and the central differences
(:class:`heli_torch.dynamics.fast.CrudeKernel`). The same equations, the same results
to rounding (tests compare them with the torch loops); CPU only, and without a C
compiler, on another device or under autograd the torch loops run.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple, Sequence

import torch
from torch import Tensor

from ._native import native_backward
from .boxqp import box_qp, masked_system
from ..dynamics.fast import fast_kernel
from .cost import HeliStateSpace, QuadraticValue, TrackingCost

__all__ = ["ILQRStatus", "ILQRResult", "ilqr", "linearize_fd", "DEFAULT_ALPHAS"]

DEFAULT_ALPHAS: tuple[float, ...] = tuple(0.5**i for i in range(8))


class ILQRStatus(IntEnum):
    CONVERGED = 0  # expected decrease below tol
    MAX_ITER = 1  # iteration budget spent (the normal case in receding horizon)
    FAILED = 2  # regularisation beyond reg_max (no descent found)


class ILQRResult(NamedTuple):
    """Solution of :func:`ilqr`; B batch, H steps, n state, m controls, d tangent,
    D = d + m the augmented tangent ``(dx, du_prev)``.

    ``K``, ``K_prev``, ``k``, ``V_x``, ``V_xx`` are from the last backward pass: about
    ``(x, u)`` where converged, else about the trajectory before the last step.
    The policy is ``u_k = clamp(u_k + K_k (x' [-] x_k) + K_prev_k (u'_{k-1} - u_{k-1}))``.

    Fields:
        x: ``(B, H+1, n)`` states. u: ``(B, H, m)`` controls.
        K: ``(B, H, m, d)``, K_prev: ``(B, H, m, m)`` feedback gains; k: ``(B, H, m)``.
        V_x: ``(B, H+1, D)``, V_xx: ``(B, H+1, D, D)`` cost-to-go gradient and Hessian.
        cost: ``(B,)``; costs: ``(B, max_iter+1)`` cost after each iteration.
        iterations: ``(B,)``; converged: ``(B,)`` bool; status: ``(B,)`` ILQRStatus;
        reg: ``(B,)`` final Levenberg-Marquardt mu.
    """

    x: Tensor
    u: Tensor
    K: Tensor
    K_prev: Tensor
    k: Tensor
    V_x: Tensor
    V_xx: Tensor
    cost: Tensor
    costs: Tensor
    iterations: Tensor
    converged: Tensor
    status: Tensor
    reg: Tensor


class _Backward(NamedTuple):
    K: Tensor  # (B, H, m, D)
    k: Tensor  # (B, H, m)
    V_x: Tensor  # (B, H+1, D)
    V_xx: Tensor  # (B, H+1, D, D)
    dV1: Tensor  # (B,) sum k^T Q_u
    dV2: Tensor  # (B,) sum 1/2 k^T Q_uu k
    ok: Tensor  # (B,) Q_uu + mu I positive definite at every step


def linearize_fd(dynamics, x: Tensor, u: Tensor, dt: float, t: Tensor, space, step=None) -> tuple[Tensor, Tensor, Tensor]:
    """Tangent Jacobians by central differences, all steps and directions in one
    batched ``step`` call: ``A e_j ~ (f(x [+] h e_j) [-] f(x [-] h e_j)) / 2h``.

    ``x (N, n)``, ``u (N, m)``, ``t (N,)`` -> ``(x_next (N, n), A (N, d, d), B (N, d, m))``.
    Truncation ``O(h^2)`` with ``h = eps^(1/3)`` (~1e-10 relative in float64): a faster
    stand-in for :meth:`DynamicsModel.linearize` (forward-mode AD pays the vmap overhead
    per op of the model). ``step``: the step function to use (default ``dynamics.step``).
    """
    N, n = x.shape
    m = u.shape[-1]
    d = space.tangent_dim(n)
    D = d + m
    h = torch.finfo(x.dtype).eps ** (1.0 / 3.0)
    E = h * torch.eye(D, dtype=x.dtype, device=x.device)
    E = torch.cat((E, -E), 0)  # (2D, D)
    xr = space.plus(x[:, None].expand(N, 2 * D, n), E[:, :d].expand(N, 2 * D, d))
    ur = u[:, None] + E[:, d:]
    X = torch.cat((x, xr.reshape(-1, n)), 0)
    U = torch.cat((u, ur.reshape(-1, m)), 0)
    T = torch.cat((t, t[:, None].expand(N, 2 * D).reshape(-1)), 0)
    Y = (dynamics.step if step is None else step)(X, U, dt, T)
    xn, Yp = Y[:N], Y[N:].reshape(N, 2 * D, n)
    dY = space.minus(Yp, xn[:, None])  # (N, 2D, d)
    J = ((dY[:, :D] - dY[:, D:]) / (2 * h)).mT  # (N, d, D)
    return xn, J[..., :d], J[..., d:]


def _increase(mu: Tensor, delta: Tensor, mask: Tensor, factor: float, mu_min: float):
    d_new = torch.clamp(delta * factor, min=factor)
    mu_new = torch.clamp(mu * d_new, min=mu_min)
    return torch.where(mask, mu_new, mu), torch.where(mask, d_new, delta)


def _decrease(mu: Tensor, delta: Tensor, mask: Tensor, factor: float, mu_min: float):
    d_new = torch.clamp(delta / factor, max=1.0 / factor)
    mu_new = mu * d_new
    mu_new = torch.where(mu_new > mu_min, mu_new, torch.zeros_like(mu_new))
    return torch.where(mask, mu_new, mu), torch.where(mask, d_new, delta)


def _backward(Fh, Lh, Vh_T, mu, lo, hi, k_warm, bounded: bool, qp: str, native: bool = False) -> _Backward:
    """LQ backward pass in homogeneous coordinates: the value is ``1/2 [dz;1]^T Vh [dz;1]``
    with ``Vh = [[V_zz, V_z], [V_z^T, .]]``, and the Q-function ``1/2 w^T Qh w`` in
    ``w = (dz, 1, du)``, so one product per step gives the whole Q-function and one
    more the whole value update::

        Qh = Lh_t + Fh_t^T Vh' Fh_t,     Vh = Mh^T Qh Mh,   Mh = [[I, 0], [0, 1], [K, k]]

    ``Fh (B,H,D+1,D+1+m) = [[F_z, 0, F_u], [0, 1, 0]]``, ``Lh (B,H,D+1+m,D+1+m)`` the
    stage quadratisation in ``w`` (Hessian, gradient in row/column D), ``Vh_T
    (B,D+1,D+1)`` the terminal; bounds ``lo, hi (B,H,m)`` on the control step ``k``.
    ``[K | k] = -(Q_uu + mu I)^{-1} [Q_uz | Q_u]`` is the row block ``Qh[D+1:, :D+1]``
    solved at once (the box QP of the module docstring where k leaves the box).
    ``Vh`` is not symmetrised inside the recursion (``Q_uu`` is read from its lower
    triangle by the Cholesky factorisation); the returned ``V`` are.

    ``native``: the same recursion in one call of :func:`._native.native_backward`
    where it can run (box QPs by enumeration: ``qp`` "auto" or "enumerate")."""
    Bsz, H, D1, Dm1 = Fh.shape
    D, m = D1 - 1, Dm1 - D1
    if native and qp in ("auto", "enumerate"):
        out = native_backward(Fh, Lh, Vh_T, mu, lo, hi, bounded)
        if out is not None:
            Kk, V, Qr, info = out
            return _finish_backward(Kk, V, Qr, info == 0, D)
    reg = bool((mu != 0).any())
    mu_eye = mu[:, None, None] * torch.eye(m, dtype=Fh.dtype, device=Fh.device)
    top = torch.eye(D1, dtype=Fh.dtype, device=Fh.device).expand(Bsz, D1, D1)  # Mh = [top; [K | k]]
    # per-step views in one call each (fewer ops in the loop: the time here is per op)
    Fs, FTs, Ls = Fh.unbind(1), Fh.mT.unbind(1), Lh.unbind(1)
    los, his = (lo.unbind(1), hi.unbind(1)) if bounded else (None, None)
    Vh = Vh_T
    Ks, Vs, Qs, infos = [], [Vh], [], []
    for t in range(H - 1, -1, -1):
        Qh = torch.baddbmm(Ls[t], FTs[t], Vh @ Fs[t])
        Qu_rows = Qh[:, D1:]
        Hreg = Qu_rows[:, :, D1:] + mu_eye if reg else Qu_rows[:, :, D1:]
        L, info = torch.linalg.cholesky_ex(Hreg)
        sol = torch.cholesky_solve(-Qu_rows[:, :, :D1], L)  # [K | k], unconstrained
        if bounded:
            kk = sol[..., D]
            out = ((kk < los[t]) | (kk > his[t])).any(-1)
            if bool(out.any()):  # the box QP only where the step leaves the box
                Qu, Quz = Qu_rows[:, :, D], Qu_rows[:, :, :D]
                res = box_qp(Hreg, Qu, los[t], his[t], x0=k_warm[:, t], method=qp)
                Kb = -torch.linalg.solve_ex(masked_system(Hreg, res.free), res.free[..., None].to(Quz.dtype) * Quz)[0]
                sol = torch.where(out[:, None, None], torch.cat((Kb, res.x[..., None]), -1), sol)
        Mh = torch.cat((top, sol), 1)
        Vh = Mh.mT @ Qh @ Mh
        Ks.append(sol)
        Vs.append(Vh)
        Qs.append(Qu_rows)
        infos.append(info)
    Kk = torch.stack(Ks[::-1], 1)  # (B, H, m, D+1)
    V = torch.stack(Vs[::-1], 1)  # (B, H+1, D+1, D+1)
    Qr = torch.stack(Qs[::-1], 1)  # (B, H, m, D+1+m)
    return _finish_backward(Kk, 0.5 * (V + V.mT), Qr, (torch.stack(infos, 1) == 0), D)


def _finish_backward(Kk, V, Qr, ok_t, D) -> _Backward:
    """Expected decrease terms ``sum k^T Q_u``, ``1/2 sum k^T Q_uu k`` and the fields."""
    k = Kk[..., D]
    dV1 = (k * Qr[..., D]).sum((-1, -2))
    dV2 = 0.5 * (k * (Qr[..., D + 1 :] @ k[..., None])[..., 0]).sum((-1, -2))
    return _Backward(Kk[..., :D], k, V[..., :D, D], V[..., :D, :D], dV1, dV2, ok_t.all(1))


def _forward(step, space, x0, xbar, ubar, K, k, alphas, lo, hi, dt, tau, u_prev0, kernel=None):
    """Closed-loop rollouts for every alpha at once -> ``x (B, A, H+1, n)``, ``u (B, A, H, m)``;
    in one native call where ``kernel`` (a :class:`~heli_torch.dynamics.fast.CrudeKernel`)
    can (the same loop, see :meth:`~heli_torch.dynamics.fast.CrudeKernel.closed_loop_rollout`)."""
    if kernel is not None and type(space) is HeliStateSpace:
        out = kernel.closed_loop_rollout(x0, u_prev0, xbar, ubar, K, k, alphas, lo, hi, dt, tau[:, :-1])
        if out is not None:
            return out
    Bsz, H, m = ubar.shape
    n = x0.shape[-1]
    nA = alphas.shape[0]
    x = x0[:, None].expand(Bsz, nA, n)
    up = u_prev0[:, None].expand(Bsz, nA, m)
    ubar_prev = torch.cat((u_prev0[:, None], ubar[:, :-1]), 1)
    tau_rep = tau[:, None, :].expand(Bsz, nA, tau.shape[1]).reshape(Bsz * nA, -1)
    ak = alphas[None, :, None, None] * k[:, None]  # (B, A, H, m)
    xs, us = [x], []
    for t in range(H):
        dz = torch.cat((space.minus(x, xbar[:, None, t]), up - ubar_prev[:, None, t]), -1)
        u = ubar[:, None, t] + ak[:, :, t] + dz @ K[:, t].mT
        u = torch.minimum(torch.maximum(u, lo[:, None, t]), hi[:, None, t])
        x = step(x.reshape(-1, n), u.reshape(-1, m), dt, tau_rep[:, t]).reshape(Bsz, nA, n)
        xs.append(x)
        us.append(u)
        up = u
    return torch.stack(xs, 2), torch.stack(us, 2)


def _rollout(step, x0: Tensor, u: Tensor, dt: float, tau: Tensor) -> Tensor:
    """Open loop: ``x0 (B, n)``, ``u (B, H, m)`` -> ``(B, H+1, n)``."""
    xs = [x0]
    for t in range(u.shape[1]):
        xs.append(step(xs[-1], u[:, t], dt, tau[:, t]))
    return torch.stack(xs, 1)


def _total_cost(cost, terminal, x, u, u_prev0, tau, rate_mask):
    """Total costs ``(B, A)`` of trajectories ``x (B, A, H+1, n)``, ``u (B, A, H, m)``."""
    Bsz, nA, H, m = u.shape
    n = x.shape[-1]
    uprev = torch.cat((u_prev0[:, None, None].expand(Bsz, nA, 1, m), u[:, :, :-1]), 2)
    tk = tau[:, None, :-1].expand(Bsz, nA, H)
    rm = rate_mask[:, None].expand(Bsz, nA, H)
    stage = cost.stage(
        x[:, :, :-1].reshape(Bsz, nA * H, n),
        u.reshape(Bsz, nA * H, m),
        uprev.reshape(Bsz, nA * H, m),
        tk.reshape(Bsz, nA * H),
        rm.reshape(Bsz, nA * H),
    ).reshape(Bsz, nA, H)
    if terminal is None:
        term = cost.terminal(x[:, :, -1], tau[:, None, -1].expand(Bsz, nA))
    else:
        term = terminal.value(x[:, :, -1], u[:, :, -1], cost.space)
    return stage.sum(-1) + term


def _check(name: str, t: Tensor, shape: tuple[int, ...]):
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")


def ilqr(
    dynamics,
    x0: Tensor,
    u_init: Tensor,
    cost: TrackingCost,
    dt: float,
    t0: int | Tensor = 0,
    *,
    x_init: Tensor | None = None,
    u_prev: Tensor | None = None,
    terminal: QuadraticValue | None = None,
    u_min: float | Tensor = -1.0,
    u_max: float | Tensor = 1.0,
    max_iter: int = 50,
    tol: float = 1e-7,
    reg_init: float = 0.0,
    reg_min: float = 1e-6,
    reg_max: float = 1e10,
    reg_factor: float = 2.0,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    accept_ratio: float = 1e-4,
    linearization: str = "autodiff",
    qp: str = "auto",
    fast: bool = True,
) -> ILQRResult:
    """Solve the tracking problem of the module docstring, batched over B.

    Args:
        dynamics: a :class:`~heli_torch.dynamics.DynamicsModel` (or any object with
            ``step(x, u, dt, t)`` and ``linearize(x, u, dt, t) -> (x_next, A, B)`` in
            the tangent space of ``cost.space``).
        x0: ``(B, n)`` initial states.
        u_init: ``(B, H, m)`` initial controls (clamped to the bounds).
        cost: the :class:`~.cost.TrackingCost` (references indexed by ``tau = t0 + k``).
        dt: step (s).
        t0: time index of step 0, int or ``(B,)``; the dynamics get ``t = tau_k``.
        x_init: ``(B, H+1, n)`` warm-start states (see the module docstring); None rolls
            ``u_init`` out from ``x0``.
        u_prev: ``(B, m)`` control applied before step 0 (for the rate term); None: no
            rate cost at step 0.
        terminal: cost-to-go after the horizon, replacing the cost's terminal term.
        u_min, u_max: control bounds, float or broadcastable to ``(B, H, m)``; +-inf for none.
        max_iter: iterations (one backward + one forward pass each).
        tol: convergence on the expected decrease, ``dJ(1) <= tol (1 + |J|)``.
        reg_init, reg_min, reg_max, reg_factor: Levenberg-Marquardt ``mu`` schedule.
        alphas: line-search steps, largest first.
        accept_ratio: minimum actual / expected decrease.
        linearization: ``"autodiff"`` (``dynamics.linearize``) or ``"fd"`` (:func:`linearize_fd`).
        qp: box-QP method (see :func:`~.boxqp.box_qp`).
        fast: use the crude model's fast kernel (:mod:`heli_torch.dynamics.fast`: the
            same equations in fewer ops, a native closed-loop forward pass) where the
            dynamics is a crude model; False runs ``dynamics.step`` throughout.

    Returns:
        :class:`ILQRResult`.

    Raises:
        ValueError: on inconsistent shapes or options.
    """
    if x0.ndim != 2:
        raise ValueError(f"x0 must be (B, n), got shape {tuple(x0.shape)}")
    if u_init.ndim != 3 or u_init.shape[0] != x0.shape[0] or u_init.shape[1] < 1:
        raise ValueError(f"u_init must be (B, H, m) with B = {x0.shape[0]} and H >= 1, got {tuple(u_init.shape)}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    if linearization not in ("autodiff", "fd"):
        raise ValueError(f"linearization must be 'autodiff' or 'fd', got {linearization!r}")
    Bsz, H, m = u_init.shape
    n = x0.shape[-1]
    dtype, device = x0.dtype, x0.device
    cost = cost.to(dtype, device)
    space = cost.space
    if cost.state_dim != n or cost.control_dim != m:
        raise ValueError(
            f"cost is for states of size {cost.state_dim} and controls of size {cost.control_dim}; "
            f"got x0 (.., {n}) and u_init (.., {m})"
        )
    if cost.x_ref.shape[0] not in (1, Bsz):
        raise ValueError(f"cost references have batch {cost.x_ref.shape[0]}, expected 1 or {Bsz}")
    d = space.tangent_dim(n)
    D = d + m
    if x_init is not None:
        _check("x_init", x_init, (Bsz, H + 1, n))
    if u_prev is not None:
        _check("u_prev", u_prev, (Bsz, m))
    if terminal is not None:
        terminal = QuadraticValue(*(f.to(dtype=dtype, device=device).expand(Bsz, *f.shape[1:]) for f in terminal))
        _check("terminal.V_xx", terminal.V_xx, (Bsz, D, D))
    al = torch.as_tensor(list(alphas), dtype=dtype, device=device)
    if al.ndim != 1 or al.numel() == 0 or bool((al <= 0).any()):
        raise ValueError(f"alphas must be a non-empty list of positive steps, got {list(alphas)}")

    lo = torch.as_tensor(u_min, dtype=dtype, device=device).expand(Bsz, H, m)
    hi = torch.as_tensor(u_max, dtype=dtype, device=device).expand(Bsz, H, m)
    if bool((lo > hi).any()):
        raise ValueError("u_min must be <= u_max")
    bounded = bool(torch.isfinite(lo).any() or torch.isfinite(hi).any())
    t0 = torch.as_tensor(t0, device=device, dtype=torch.long).expand(Bsz)
    tau = t0[:, None] + torch.arange(H + 1, device=device)  # (B, H+1)
    rate_mask = torch.ones(Bsz, H, dtype=dtype, device=device)
    if u_prev is None:
        rate_mask[:, 0] = 0.0
        u_prev0 = u_init[:, 0].clamp(lo[:, 0], hi[:, 0])
    else:
        u_prev0 = u_prev.to(dtype)

    kernel = fast_kernel(dynamics, dtype, device) if fast else None
    step = dynamics.step if kernel is None else kernel.step
    u = torch.minimum(torch.maximum(u_init.to(dtype), lo), hi)
    gap = x_init is not None
    if gap:
        x = x_init.to(dtype)
        J = x.new_full((Bsz,), torch.inf)
    else:
        x = _rollout(step, x0, u, dt, tau)
        J = _total_cost(cost, terminal, x[:, None], u[:, None], u_prev0, tau, rate_mask)[:, 0]

    mu = torch.full((Bsz,), float(reg_init), dtype=dtype, device=device)
    delta = torch.ones(Bsz, dtype=dtype, device=device)
    status = torch.full((Bsz,), int(ILQRStatus.MAX_ITER), dtype=torch.long, device=device)
    active = torch.ones(Bsz, dtype=torch.bool, device=device)
    iterations = torch.zeros(Bsz, dtype=torch.long, device=device)
    costs = x.new_full((Bsz, max_iter + 1), torch.nan)
    costs[:, 0] = J
    store: _Backward | None = None
    k_warm = u.new_zeros(Bsz, H, m)
    need_quad = True

    for it in range(max_iter):
        if not bool(active.any()):
            break
        first = gap and it == 0
        if need_quad:
            if linearization == "autodiff":
                _, A, Bm = dynamics.linearize(x[:, :-1], u, dt, tau[:, :-1])
            else:
                xf, uf, tf = x[:, :-1].reshape(-1, n), u.reshape(-1, m), tau[:, :-1].reshape(-1)
                lin = None
                if kernel is not None and type(space) is HeliStateSpace:
                    lin = kernel.linearize_fd(xf, uf, dt, tf)  # the same differences, natively
                _, A, Bm = linearize_fd(dynamics, xf, uf, dt, tf, space, step) if lin is None else lin
                A, Bm = A.reshape(Bsz, H, d, d), Bm.reshape(Bsz, H, d, m)
            Fh = torch.zeros(Bsz, H, D + 1, D + 1 + m, dtype=dtype, device=device)  # w = (dz, 1, du)
            Fh[:, :, :d, :d] = A
            Fh[:, :, :d, D + 1 :] = Bm
            Fh[:, :, d:D, D + 1 :] = torch.eye(m, dtype=dtype, device=device)
            Fh[:, :, D, D] = 1.0
            uprev_seq = torch.cat((u_prev0[:, None], u[:, :-1]), 1)
            _, gs, Hs = cost.quadratize(x[:, :-1], u, uprev_seq, tau[:, :-1], rate_mask)
            if terminal is None:
                _, gT, HT = cost.quadratize_terminal(x[:, -1], tau[:, -1], m)
            else:
                _, gT, HT = terminal.quadratize(x[:, -1], u[:, -1], space)
            # stage in w = (dz, 1, du): the Hessian of (dz, du) with the gradient as row/column D
            Lh = Hs.new_zeros(Bsz, H, D + 1 + m, D + 1 + m)
            Lh[..., :D, :D] = Hs[..., :D, :D]
            Lh[..., :D, D + 1 :] = Hs[..., :D, D:]
            Lh[..., D + 1 :, :D] = Hs[..., D:, :D]
            Lh[..., D + 1 :, D + 1 :] = Hs[..., D:, D:]
            Lh[..., :D, D] = Lh[..., D, :D] = gs[..., :D]
            Lh[..., D + 1 :, D] = Lh[..., D, D + 1 :] = gs[..., D:]
            VhT = torch.cat((torch.cat((HT, gT[..., None]), -1), torch.nn.functional.pad(gT, (0, 1))[:, None]), -2)
            need_quad = False

        def backward(mu_):
            return _backward(Fh, Lh, VhT, mu_, lo - u, hi - u, k_warm, bounded, qp, fast)

        bw = backward(mu)
        fail = active & ~bw.ok
        while bool(fail.any()):
            mu, delta = _increase(mu, delta, fail, reg_factor, reg_min)
            dead = fail & (mu > reg_max)
            status = torch.where(dead, int(ILQRStatus.FAILED), status)
            active = active & ~dead
            fail = fail & ~dead
            if not bool(fail.any()):
                break
            bw2 = backward(mu)
            bw = _Backward(*(torch.where(fail.view(-1, *([1] * (a.ndim - 1))), b, a) for a, b in zip(bw, bw2)))
            fail = fail & ~bw2.ok
        upd = active | first
        store = bw if store is None else _Backward(
            *(torch.where(upd.view(-1, *([1] * (a.ndim - 1))), b, a) for a, b in zip(store, bw))
        )
        k_warm = torch.where(bw.ok[:, None, None], bw.k, k_warm)
        iterations = iterations + active.long()
        expected1 = -(bw.dV1 + bw.dV2)
        if not first:
            conv = active & (expected1 <= tol * (1.0 + J.abs()))
            status = torch.where(conv, int(ILQRStatus.CONVERGED), status)
            active = active & ~conv
            if not bool(active.any()):
                costs[:, it + 1] = J
                break

        ok3 = bw.ok[:, None, None]
        Kf = torch.where(ok3[..., None], bw.K, torch.zeros_like(bw.K))
        kf = torch.where(ok3, bw.k, torch.zeros_like(bw.k))
        a_try = torch.cat((al, al.new_zeros(1))) if first else al
        xc, uc = _forward(step, space, x0, x, u, Kf, kf, a_try, lo, hi, dt, tau, u_prev0, kernel)
        Jc = _total_cost(cost, terminal, xc, uc, u_prev0, tau, rate_mask)
        Jc = torch.where(torch.isfinite(Jc), Jc, torch.full_like(Jc, torch.inf))
        if first:
            best = Jc.argmin(-1)
            accepted = torch.ones(Bsz, dtype=torch.bool, device=device)
            costs[:, 0] = Jc[:, -1]  # the closed-loop warm start (alpha = 0)
        else:
            expected = -(a_try * bw.dV1[:, None] + a_try**2 * bw.dV2[:, None])
            ratio = (J[:, None] - Jc) / expected
            good = torch.where(expected > 0, ratio > accept_ratio, Jc < J[:, None]) & torch.isfinite(Jc)
            accepted = active & bw.ok & good.any(-1)
            best = good.to(torch.int8).argmax(-1)
        sel = best[:, None, None, None]
        x = torch.where(accepted[:, None, None], torch.take_along_dim(xc, sel, 1)[:, 0], x)
        u = torch.where(accepted[:, None, None], torch.take_along_dim(uc, sel, 1)[:, 0], u)
        J = torch.where(accepted, torch.take_along_dim(Jc, best[:, None], 1)[:, 0], J)
        need_quad = bool(accepted.any())
        mu, delta = _decrease(mu, delta, accepted & active, reg_factor, reg_min)
        rejected = active & ~accepted
        mu, delta = _increase(mu, delta, rejected, reg_factor, reg_min)
        dead = rejected & (mu > reg_max)
        status = torch.where(dead, int(ILQRStatus.FAILED), status)
        active = active & ~dead
        costs[:, it + 1] = J

    costs = torch.where(torch.isnan(costs), J[:, None], costs)
    return ILQRResult(
        x=x,
        u=u,
        K=store.K[..., :d],
        K_prev=store.K[..., d:],
        k=store.k,
        V_x=store.V_x,
        V_xx=store.V_xx,
        cost=J,
        costs=costs,
        iterations=iterations,
        converged=status == int(ILQRStatus.CONVERGED),
        status=status,
        reg=mu,
    )
