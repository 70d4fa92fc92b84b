"""Receding-horizon DDP (paper section 5.3): re-solve over a 2 s horizon at every
control step, warm-started, with the full-trajectory solution's cost-to-go as the
terminal cost.

At control step t (time index into the reference, ``dt_control`` s per step)::

    u_t = first control of  min  sum_{k=t}^{t+H-1} l_k + V^full_{t+H}(x_{t+H}, u_{t+H-1})
                           from the measured x_t, the previous control u_{t-1}

``V^full`` is the quadratic cost-to-go (``V_x``, ``V_xx``) of :meth:`full_horizon_solve`,
an iLQR over the whole reference, expanded about that solution's trajectory (the
paper: "assuming the precomputed controller and cost-to-go are correct after this
horizon"). Warm start: the previous plan shifted by one step, the new last control from
the full solution and its state from one model step; the gap between the plan's first
state and the measured state is closed by the first forward pass (see
:func:`~.ilqr.ilqr`, ``x_init``). ``iters_per_step`` iterations per control step (the
survey mentions 3; 1 is the real-time setting). Deviation (the paper's horizon is
fixed): near the end of the reference the horizon shrinks to the steps left
(``H_t = min(H, T-1-t)``, at least 1), so the re-solve is exactly the tail of the full
problem; past the end (t >= T-1) it holds the last reference state with the final cost.

Speed: every tensor here is tiny, so the time is per-op overhead; run control loops
with ``torch.set_num_threads(1)`` (intra-op threads only add wake-up latency; on a busy
2-core machine 2 threads measured 3-9x slower). On the crude and local models the
sequential loops run natively (:mod:`heli_torch.dynamics.fast`: forward pass and
central differences; :mod:`._native`: the LQ backward pass), which takes a re-solve
from ~70 ms to ~4 ms on the 2-core machine (``benchmarks/bench_control.py``);
``fast=False`` (passed to :func:`~.ilqr.ilqr`) runs everything in torch.

Control rate vs. simulation rate: the model holds ``u_t`` for ``dt_control`` (zero-order
hold). An environment stepping faster (e.g. 50 Hz under 20 Hz control) either holds
``u_t`` over the control period, or applies :meth:`feedback` at its sub-steps:
``u = clamp(u_t + K_t (x [-] xbar(s)))`` with ``xbar(s)`` the plan's state ``s`` seconds into
the period (the LQ gain of the period start, applied to the mid-period deviation: an
approximation that the ZOH model does not itself contain).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..dynamics.fast import fast_kernel
from .cost import QuadraticValue, StateSpace, TrackingCost
from .ilqr import ILQRResult, ilqr

__all__ = ["RecedingHorizonController"]


def _finite(a: Tensor) -> Tensor:
    """``(B,)`` every value of batch element b is finite."""
    return torch.isfinite(a).flatten(1).all(1)


def _take(arr: Tensor, idx: Tensor) -> Tensor:
    """``arr (Bf, L, *e)`` at time indices ``idx (B, K)`` (clamped) -> ``(B, K, *e)``."""
    idx = idx.clamp(0, arr.shape[1] - 1)
    idx = idx.reshape(*idx.shape, *([1] * (arr.ndim - 2)))
    return torch.take_along_dim(arr, idx, dim=1)


class RecedingHorizonController:
    """Receding-horizon iLQR tracking of a reference, batched over independent flights.

    Args:
        dynamics: the model (any DynamicsModel; time-varying models get absolute t).
        reference_x: target states ``(T, n)`` or ``(B, T, n)``, one per control step.
        reference_u: target controls ``(T, m)`` or ``(B, T, m)``.
        Q, R, S, Q_terminal: weights of :class:`~.cost.TrackingCost`.
        dt_control: control period (s), 0.05 in the paper (20 Hz).
        horizon: steps H of the re-solve, 40 in the paper (2 s).
        iters_per_step: iLQR iterations per control step.
        u_min, u_max: control bounds.
        full_max_iter: iterations of the full-horizon solve.
        space: state space of the cost (helicopter by default).
        linearization: ``"fd"`` by default here: central differences in one batched model
            call (natively on the crude models), much faster than forward-mode AD and
            ~1e-10 relative error in float64 (``"autodiff"`` for the exact Jacobians).
        alphas: line-search steps (few: each is one more rollout in the batch).
        **ilqr_options: passed to :func:`~.ilqr.ilqr` (``tol``, ``reg_init``, ``qp``, ...).
    """

    def __init__(
        self,
        dynamics,
        reference_x: Tensor,
        reference_u: Tensor,
        *,
        Q: Tensor | float,
        R: Tensor | float,
        S: Tensor | float | None = None,
        Q_terminal: Tensor | float | None = None,
        dt_control: float = 0.05,
        horizon: int = 40,
        iters_per_step: int = 1,
        u_min: float | Tensor = -1.0,
        u_max: float | Tensor = 1.0,
        full_max_iter: int = 30,
        space: StateSpace | None = None,
        linearization: str = "fd",
        alphas: tuple[float, ...] = (1.0, 0.5, 0.25),
        **ilqr_options,
    ):
        if horizon < 1 or iters_per_step < 1:
            raise ValueError(f"horizon and iters_per_step must be >= 1, got {horizon} and {iters_per_step}")
        self.dynamics = dynamics
        self.cost = TrackingCost(reference_x, reference_u, Q, R, S, Q_terminal, space)
        if self.cost.horizon < 2:
            raise ValueError(f"the reference needs at least 2 time steps, got {self.cost.horizon}")
        self.dt = float(dt_control)
        self.horizon = int(horizon)
        self.iters_per_step = int(iters_per_step)
        self.u_min, self.u_max = u_min, u_max
        self.full_max_iter = int(full_max_iter)
        self.options = dict(linearization=linearization, alphas=alphas, **ilqr_options)
        self.full: ILQRResult | None = None
        self.plan: ILQRResult | None = None
        self._t_prev: Tensor | None = None
        self._u_last: Tensor | None = None
        self.fallbacks = 0  # re-solves replaced by the full solution's policy (see _fallback)

    def full_horizon_solve(self, x0: Tensor | None = None) -> ILQRResult:
        """iLQR over the whole reference (T-1 steps), linearised first about the
        reference itself; stores and returns the solution (its ``V_x``, ``V_xx`` are the
        terminal costs of the re-solves). ``x0 (Bf, n)`` defaults to the reference start."""
        x_ref, u_ref = self.cost.x_ref, self.cost.u_ref
        x0 = x_ref[:, 0] if x0 is None else x0
        self.full = ilqr(
            self.dynamics, x0, u_ref[:, :-1], self.cost, self.dt, 0,
            x_init=x_ref.expand(x0.shape[0], *x_ref.shape[1:]),
            u_min=self.u_min, u_max=self.u_max, max_iter=self.full_max_iter, **self.options,
        )  # fmt: skip
        return self.full

    def reset(self) -> None:
        """Forget the previous plan (the next :meth:`act` warm-starts from the full solution)."""
        self.plan, self._t_prev, self._u_last = None, None, None

    def terminal_value(self, j: Tensor | int, batch: int | None = None) -> QuadraticValue:
        """The full solution's cost-to-go at time indices ``j (B,)`` (clamped to T-1), or
        at one int ``j`` for ``batch`` flights."""
        f = self.full
        if isinstance(j, int):  # one index for every flight: views, no gathers
            jc, B = min(max(j, 0), f.x.shape[1] - 1), f.x.shape[0] if batch is None else batch
            ju = min(max(jc - 1, 0), f.u.shape[1] - 1)
            return QuadraticValue(*(a[:, i].expand(B, *a.shape[2:]) for a, i in
                                    ((f.x, jc), (f.u, ju), (f.V_x, jc), (f.V_xx, jc))))  # fmt: skip
        jj = j[:, None]
        return QuadraticValue(
            x=_take(f.x, jj)[:, 0],
            u=_take(f.u, jj - 1)[:, 0],
            V_x=_take(f.V_x, jj)[:, 0],
            V_xx=_take(f.V_xx, jj)[:, 0],
        )

    def act(self, x_measured: Tensor, t_index: int | Tensor, u_prev: Tensor | None = None) -> Tensor:
        """Re-solve from the measured state and return the control to apply now.

        Args:
            x_measured: ``(B, n)`` states, B independent flights.
            t_index: control step(s) into the reference, int or ``(B,)``.
            u_prev: ``(B, m)`` control applied in the previous period; default: the last
                returned one on consecutive calls, else the full solution's.

        Returns:
            ``(B, m)`` controls; the whole solution is in :attr:`plan`.
        """
        if x_measured.ndim != 2 or x_measured.shape[-1] != self.cost.state_dim:
            raise ValueError(f"x_measured must be (B, {self.cost.state_dim}), got {tuple(x_measured.shape)}")
        if self.full is None:
            self.full_horizon_solve()
        Bsz = x_measured.shape[0]
        dev = x_measured.device
        t = torch.as_tensor(t_index, device=dev, dtype=torch.long).expand(Bsz)
        T = self.cost.horizon
        H = max(1, min(self.horizon, T - 1 - int(t.max())))  # shrinks at the end
        full = self.full
        t_int = int(t_index) if isinstance(t_index, int) or (isinstance(t_index, Tensor) and t_index.ndim == 0) else None
        if t_int is not None and 0 <= t_int and t_int + H <= full.x.shape[1] - 1:
            # one time index for all flights, inside the full solution: views, no gathers
            x_warm = full.x[:, t_int : t_int + H + 1].expand(Bsz, H + 1, full.x.shape[-1])
            u_warm = full.u[:, t_int : t_int + H].expand(Bsz, H, full.u.shape[-1])
            u_before = full.u[:, max(t_int - 1, 0)].expand(Bsz, full.u.shape[-1])
            terminal = self.terminal_value(t_int + H, Bsz)
        else:
            steps = t[:, None] + torch.arange(H + 1, device=dev)
            x_warm = _take(full.x, steps)
            u_warm = _take(full.u, steps[:, :H])
            u_before = _take(full.u, steps[:, :1] - 1)[:, 0]
            terminal = self.terminal_value(t + H)
        plan = self.plan
        if plan is not None and plan.x.shape[0] == Bsz:
            shift = t == self._t_prev + 1
            if bool(shift.any()):
                xs, us = plan.x[:, 1 : H + 2], plan.u[:, 1 : H + 1]
                if us.shape[1] < H:  # append one step: the full solution's control, a model step
                    u_app = u_warm[:, -1]
                    kern = fast_kernel(self.dynamics, xs.dtype, xs.device) if self.options.get("fast", True) else None
                    x_app = (self.dynamics if kern is None else kern).step(xs[:, -1], u_app, self.dt, t + H - 1)
                    xs = torch.cat((xs, x_app[:, None]), 1)
                    us = torch.cat((us, u_app[:, None]), 1)
                x_warm = torch.where(shift[:, None, None], xs, x_warm)
                u_warm = torch.where(shift[:, None, None], us, u_warm)
                u_before = torch.where(shift[:, None], self._u_last, u_before)
        if u_prev is None and (plan is not None or bool((t > 0).any())):
            u_prev = u_before  # else: a fresh start at t = 0 has no rate term, as the full solve
        res = ilqr(
            self.dynamics, x_measured, u_warm, self.cost, self.dt, t,
            x_init=x_warm, u_prev=u_prev, terminal=terminal,
            u_min=self.u_min, u_max=self.u_max, max_iter=self.iters_per_step, **self.options,
        )  # fmt: skip
        bad = ~(_finite(res.x) & _finite(res.u) & _finite(res.K) & _finite(res.K_prev))
        if bool(bad.any()):
            res = self._fallback(res, bad, x_measured, t[:, None] + torch.arange(H + 1, device=dev), H)
        self.plan, self._t_prev, self._u_last = res, t, res.u[:, 0]
        return res.u[:, 0]

    def _fallback(self, res: ILQRResult, bad: Tensor, x_measured: Tensor, steps: Tensor, H: int) -> ILQRResult:
        """Flights whose re-solve came back non-finite (a diverged model rollout, a
        failed factorisation) fly the full-horizon solution's time-varying LQ policy
        from this step instead, ``u = clamp(u*_t + K*_t (x [-] x*_t))``, always finite;
        counted in :attr:`fallbacks`."""
        f = self.full
        sel = bad[:, None, None]
        x = torch.where(sel, _take(f.x, steps), res.x)
        u = torch.where(sel, _take(f.u, steps[:, :H]), res.u)
        K = torch.where(sel[..., None], _take(f.K, steps[:, :H]), res.K)
        Kp = torch.where(sel[..., None], _take(f.K_prev, steps[:, :H]), res.K_prev)
        u0 = u[:, 0] + (K[:, 0] @ self.cost.space.minus(x_measured, x[:, 0])[..., None])[..., 0]
        u0 = self._clamp(u0)
        u = u.clone()
        u[:, 0] = torch.where(bad[:, None], u0, u[:, 0])
        x = x.clone()
        x[:, 0] = torch.where(bad[:, None], x_measured, x[:, 0])
        self.fallbacks += int(bad.sum())
        return res._replace(x=x, u=u, K=K, K_prev=Kp)

    def feedback(self, x_measured: Tensor, elapsed: float) -> Tensor:
        """Control for a sub-step ``elapsed`` s (``0 <= elapsed < dt_control``) into the
        current period: ``clamp(u_0 + K_0 (x [-] xbar(elapsed)))`` (module docstring)."""
        if self.plan is None:
            raise ValueError("feedback needs a plan: call act first")
        p = self.plan
        if elapsed <= 0.0:
            xbar = p.x[:, 0]
        else:
            kern = fast_kernel(self.dynamics, p.x.dtype, p.x.device) if self.options.get("fast", True) else None
            xbar = (self.dynamics if kern is None else kern).step(p.x[:, 0], p.u[:, 0], float(elapsed), self._t_prev)
        u = p.u[:, 0] + (p.K[:, 0] @ self.cost.space.minus(x_measured, xbar)[..., None])[..., 0]
        return self._clamp(u)

    def _clamp(self, u: Tensor) -> Tensor:
        """``u`` clamped to ``[u_min, u_max]`` (floats or per-control tensors)."""
        lo = torch.as_tensor(self.u_min, dtype=u.dtype, device=u.device)
        hi = torch.as_tensor(self.u_max, dtype=u.dtype, device=u.device)
        return torch.minimum(torch.maximum(u, lo), hi)
