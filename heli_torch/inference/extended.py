"""Extended (nonlinear) Kalman smoothing on a manifold state.

Model, for states x_t on a manifold with tangent size n (boxplus ``[+]``, boxminus
``[-]``; plain vectors by default, :func:`heli_torch.state.boxplus` /
:func:`heli_torch.state.boxminus` for helicopter states, which also treat anything
appended after the 13 state values, e.g. controls, bias beta_t, drift delta^k_t, as a
plain vector):

    x_0     = x0 [+] u,          u   ~ N(0, P0)
    x_{t+1} = f(x_t, t) [+] w_t, w_t ~ N(0, Q_t)      (the paper's eq. 5 with eps^(z))
    y_t     = h(x_t, t) + v_t,   v_t ~ N(0, R_t)      (eqs. 9-10: demos and priors rho)

Two linearisations:

- ``linearization="nominal"`` (iterated EKS, i.e. Gauss-Newton on the negative log
  posterior): write x_t = xbar_t [+] dx_t around a nominal trajectory xbar and
  linearise every residual at dx = 0, all t at once (``torch.func.jacfwd`` under
  ``vmap``). With r_t(dx) = (xbar_{t+1} [+] dx_{t+1}) [-] f(xbar_t [+] dx_t, t)
  ~ r0_t + D_t dx_{t+1} + E_t dx_t, the tangent model is

      dx_{t+1} = F_t dx_t + c_t + D_t^{-1} w_t,
      F_t = -D_t^{-1} E_t,  c_t = -D_t^{-1} r0_t,  Q'_t = D_t^{-1} Q_t D_t^{-T},
      y_t ~ h(xbar_t) + H_t dx_t,   H_t = dh(xbar_t [+] dx)/d dx,

  and likewise for the prior. (D_t = I for plain vectors; on a manifold it is the
  inverse right Jacobian of the residual, which the paper does not discuss; keeping
  it makes the fixed point exactly the MAP of the objective above.) The linear
  smoother (parallel by default) gives the tangent posterior; the nominal moves to
  xbar [+] mean and the model is relinearised, ``iterations`` times or until
  ``max |mean| < tol``.
- ``linearization="filter"`` (classic EKF + RTS, sequential, for reference): F_t at
  the filtered state, H_t at the predicted state, inside the forward pass.

Callables are batched: ``f(x (..., nx), t (...) int64) -> (..., nx)`` and
``h(x (..., nx), t (...)) -> (..., K)``; both must be differentiable by
``torch.func`` (no in-place ops on inputs, no ``.item()``).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
from torch import Tensor

from .kalman import (
    LinearGaussianSSM,
    SmootherResult,
    _apply_mask,
    _cholesky,
    _gaussian_loglik,
    _sym,
    kalman_smoother,
)

__all__ = ["ExtendedSmootherResult", "extended_smoother", "linearize"]

Fn = Callable[[Tensor, Tensor], Tensor]


class ExtendedSmootherResult(NamedTuple):
    """Output of :func:`extended_smoother`.

    Attributes:
        states: (*B, T, nx) smoothed states on the manifold, nominal [+] mean.
        cov: (*B, T, n, n) tangent covariances (in the tangent at ``nominal``; at
            convergence the two points coincide).
        cross_cov: (*B, T-1, n, n) Cov(dx_{t+1}, dx_t | y).
        log_likelihood: (*B,) log p(y) of the (last) linearised model.
        converged: (*B,) bool, last step ``max |mean| < tol``.
        step: (*B,) that last step ``max |mean|``.
        iterations: number of linearisations done.
        ok: (*B,) bool, no factorisation failed.
        nominal: (*B, T, nx) the last linearisation point.
        model: the last tangent :class:`LinearGaussianSSM` (None for ``"filter"``).
        linear: its :class:`SmootherResult` (None for ``"filter"``).
        noise_map: (*B, T-1, n, n) D_t with w_t = D_t (dx_{t+1} - F_t dx_t - c_t),
            for the M-step; None when D = I (plain vectors) or for ``"filter"``.
    """

    states: Tensor
    cov: Tensor
    cross_cov: Tensor
    log_likelihood: Tensor
    converged: Tensor
    step: Tensor
    iterations: int
    ok: Tensor
    nominal: Tensor
    model: LinearGaussianSSM | None
    linear: SmootherResult | None
    noise_map: Tensor | None


def _jacobian(fn: Callable[..., Tensor], *points: Tensor) -> Tensor:
    """Jacobian of a pointwise ``fn(*points) -> (..., m)`` w.r.t. all its arguments
    (each ``(..., n_i)``) stacked, ``(..., m, sum n_i)``, at every leading index at
    once: forward mode (``torch.func.jvp``) under ``vmap`` over the sum n_i basis
    directions, i.e. ``jacfwd`` of the batched function. Valid because ``fn`` acts on
    each leading index independently, so one tangent per index gives its own column.
    ``fn`` sees plain batched tensors (index time-varying tables with ``t`` freely)."""
    sizes = [p.shape[-1] for p in points]
    eye = torch.eye(sum(sizes), dtype=points[0].dtype, device=points[0].device)
    tangents = [
        blk.reshape(blk.shape[0], *([1] * (p.ndim - 1)), blk.shape[1]).expand(blk.shape[0], *p.shape)
        for blk, p in zip(eye.split(sizes, dim=1), points)
    ]
    cols = torch.func.vmap(lambda *v: torch.func.jvp(fn, points, tuple(v))[1])(*tangents)
    return cols.movedim(0, -1).contiguous()


def linearize(
    f: Fn,
    h: Fn,
    nominal: Tensor,
    x0: Tensor,
    P0: Tensor,
    Q: Tensor,
    R: Tensor,
    boxplus: Callable | None = None,
    boxminus: Callable | None = None,
) -> tuple[LinearGaussianSSM, Tensor | None]:
    """Tangent model of the nonlinear one around ``nominal (*B, T, nx)`` (module
    docstring), all t at once.

    Args:
        f, h: the dynamics and observation callables.
        nominal: (*B, T, nx) linearisation points xbar_t.
        x0: (*B, nx) prior mean; P0: (*B, n, n) its tangent covariance.
        Q: (*B, T-1|1, n, n) process noise; R: (*B, T|1, K, K) observation noise.
        boxplus, boxminus: manifold ops, None for plain vectors.

    Returns:
        ``(model, D)``: the :class:`LinearGaussianSSM` in dx, and D (*B, T-1, n, n)
        (None for plain vectors).
    """
    *batch, T, nx = nominal.shape
    n = P0.shape[-1]
    tt = torch.arange(T, device=nominal.device).expand(*batch, T)
    e = h(nominal, tt)
    if boxplus is None:
        H = _jacobian(lambda x: h(x, tt), nominal)
    else:
        H = _jacobian(lambda d: h(boxplus(nominal, d), tt), nominal.new_zeros(*batch, T, n))
    D = None
    if T > 1:
        x_a, x_b = nominal[..., :-1, :], nominal[..., 1:, :]
        t1 = tt[..., :-1]
        fa = f(x_a, t1)
        if boxplus is None:
            F = _jacobian(lambda x: f(x, t1), x_a)
            c = fa - x_b  # dx_{t+1} = F dx_t + (f(xbar_t) - xbar_{t+1}) + w_t
            Qt = Q
        else:
            z = x_a.new_zeros(*batch, T - 1, n)
            DE = _jacobian(lambda d1, d0: boxminus(boxplus(x_b, d1), f(boxplus(x_a, d0), t1)), z, z)
            Dm, E = DE[..., :n], DE[..., n:]
            r0 = boxminus(x_b, fa).unsqueeze(-1)
            LU, piv, _ = torch.linalg.lu_factor_ex(Dm)
            sol = torch.linalg.lu_solve(LU, piv, torch.cat((E, r0), -1))
            F, c = -sol[..., :n], -sol[..., n]
            Qh = torch.linalg.lu_solve(LU, piv, Q.expand(*Dm.shape))  # D^-1 Q
            Qt = _sym(torch.linalg.lu_solve(LU, piv, Qh.mT))  # D^-1 Q D^-T
            D = Dm
    else:
        F = nominal.new_zeros(*batch, 0, n, n)
        c = nominal.new_zeros(*batch, 0, n)
        Qt = F
    if boxplus is None:
        m0, P0t = x0 - nominal[..., 0, :], P0
    else:
        xb0 = nominal[..., 0, :]
        D0 = _jacobian(lambda d: boxminus(boxplus(xb0, d), x0), xb0.new_zeros(*batch, n))
        u0 = boxminus(xb0, x0)
        m0 = -torch.linalg.solve(D0, u0.unsqueeze(-1)).squeeze(-1)
        Ph = torch.linalg.solve(D0, P0.expand(*D0.shape))
        P0t = _sym(torch.linalg.solve(D0, Ph.mT))
    return LinearGaussianSSM(F, c, Qt, H, e, R, m0, P0t), D


def _rollout(f: Fn, x0: Tensor, T: int) -> Tensor:
    xs = [x0]
    for t in range(T - 1):
        xs.append(f(xs[-1], torch.full(x0.shape[:-1], t, dtype=torch.long, device=x0.device)))
    return torch.stack(xs, -2)


def extended_smoother(
    f: Fn,
    h: Fn,
    y: Tensor,
    x0: Tensor,
    P0: Tensor,
    Q: Tensor,
    R: Tensor,
    nominal: Tensor | None = None,
    mask: Tensor | None = None,
    *,
    boxplus: Callable | None = None,
    boxminus: Callable | None = None,
    iterations: int = 1,
    tol: float = 1e-8,
    linearization: str = "nominal",
    method: str = "parallel",
) -> ExtendedSmootherResult:
    """Extended Kalman smoother on a manifold (module docstring).

    Args:
        f: dynamics ``f(x (..., nx), t (...)) -> x_next (..., nx)``.
        h: observation ``h(x (..., nx), t (...)) -> (..., K)``.
        y: (*B, T, K) observations; masked entries may hold anything.
        x0: (*B, nx) prior mean of x_0; P0: (*B, n, n) its tangent covariance.
        Q: (*B, T-1|1, n, n) tangent process noise; R: (*B, T|1, K, K).
        nominal: (*B, T, nx) first linearisation trajectory (``"nominal"`` only);
            default the open-loop rollout of f from x0.
        mask: optional (*B, T, K) bool, True where observed.
        boxplus, boxminus: ``boxplus(x, dx)``, ``boxminus(x1, x0)``; None for
            plain vectors (then nx = n).
        iterations: maximum number of linearisations (``"nominal"``).
        tol: convergence threshold on the tangent step ``max |mean|``.
        linearization: ``"nominal"`` (batched, iterated) or ``"filter"`` (EKF).
        method: linear smoother for ``"nominal"``, ``"parallel"`` or ``"sequential"``.

    Returns:
        :class:`ExtendedSmootherResult`.

    Raises:
        ValueError: on bad shapes or options.
    """
    if (boxplus is None) != (boxminus is None):
        raise ValueError("boxplus, boxminus: give both or neither")
    if not isinstance(y, Tensor) or y.ndim < 2:
        raise ValueError(f"y: expected shape (*B, T, K), got {getattr(y, 'shape', y)}")
    if not isinstance(x0, Tensor) or x0.ndim < 1:
        raise ValueError("x0: expected shape (*B, nx)")
    if iterations < 1:
        raise ValueError(f"iterations: expected >= 1, got {iterations}")
    T = y.shape[-2]
    n = P0.shape[-1]
    if boxplus is None and x0.shape[-1] != n:
        raise ValueError(f"x0: plain vectors need nx = n = {n}, got {x0.shape[-1]}")
    if linearization == "filter":
        return _ekf_smoother(f, h, y, x0, P0, Q, R, mask, boxplus, boxminus)
    if linearization != "nominal":
        raise ValueError(f"linearization: expected 'nominal' or 'filter', got {linearization!r}")
    if nominal is None:
        nominal = _rollout(f, x0, T)
    if nominal.ndim < 2 or nominal.shape[-2] != T or nominal.shape[-1] != x0.shape[-1]:
        raise ValueError(f"nominal: expected shape (*B, {T}, {x0.shape[-1]}), got {tuple(nominal.shape)}")
    batch = torch.broadcast_shapes(
        nominal.shape[:-2], y.shape[:-2], x0.shape[:-1], P0.shape[:-2], Q.shape[:-3], R.shape[:-3]
    )
    nominal = nominal.expand(*batch, T, x0.shape[-1])
    converged = torch.zeros(batch, dtype=torch.bool, device=y.device)
    for it in range(1, iterations + 1):
        model, D = linearize(f, h, nominal, x0, P0, Q, R, boxplus, boxminus)
        res = kalman_smoother(model, y, mask, method)
        step = res.mean.abs().amax((-2, -1))
        converged = step < tol
        states = nominal + res.mean if boxplus is None else boxplus(nominal, res.mean)
        if it == iterations or bool(converged.all()):
            break
        nominal = states
    return ExtendedSmootherResult(
        states, res.cov, res.cross_cov, res.log_likelihood, converged, step, it, res.ok,
        nominal, model, res, D,
    )  # fmt: skip


def _ekf_smoother(f, h, y, x0, P0, Q, R, mask, boxplus, boxminus) -> ExtendedSmootherResult:
    """Classic EKF + RTS: F_t linearised at the filtered state x_t, H_t at the
    predicted state x_{t|t-1}. The update moves the state by x_t = x_{t|t-1} [+] K r
    and keeps the covariance (no reset Jacobian; exact for plain vectors)."""
    plus = (lambda x, d: x + d) if boxplus is None else boxplus
    minus = (lambda a, b: a - b) if boxminus is None else boxminus
    T, K = y.shape[-2], y.shape[-1]
    n = P0.shape[-1]
    batch = torch.broadcast_shapes(y.shape[:-2], x0.shape[:-1], P0.shape[:-2])
    nx = x0.shape[-1]
    dtype = y.dtype
    eye = torch.eye(n, dtype=dtype, device=y.device)
    Qt = Q if Q.ndim > 2 else Q.unsqueeze(0)
    Rt = R if R.ndim > 2 else R.unsqueeze(0)
    at = lambda X, t: X[..., t if X.shape[-3] > 1 else 0, :, :]  # noqa: E731

    x = x0.expand(*batch, nx)
    P = P0.expand(*batch, n, n)
    ll = y.new_zeros(batch)
    ok = torch.ones(batch, dtype=torch.bool, device=y.device)
    xf_, Pf_, xp_, Pp_, Fs = [], [], [], [], []
    for t in range(T):
        tb = torch.full(batch, t, dtype=torch.long, device=y.device)
        if t > 0:
            xp = f(x, tb - 1)
            F = _jacobian(lambda d: minus(f(plus(x, d), tb - 1), xp), x.new_zeros(*batch, n))
            P = _sym(F @ P @ F.mT + at(Qt, t - 1))
            x = xp
            Fs.append(F)
            xp_.append(xp)
            Pp_.append(P)
        H = _jacobian(lambda d: h(plus(x, d), tb), x.new_zeros(*batch, n))
        r = (y[..., t, :] - h(x, tb)).unsqueeze(-1)
        m = None if mask is None else mask[..., t, :]
        H, _, Rm, r, count = _apply_mask(H, torch.zeros_like(r), at(Rt, t), r, m)
        HP = H @ P
        L, okt = _cholesky(HP @ H.mT + Rm)
        Kt = torch.cholesky_solve(HP, L)
        ll = ll + _gaussian_loglik(r, L, count)
        ok = ok & okt
        x = plus(x, (Kt.mT @ r).squeeze(-1))
        IKH = eye - Kt.mT @ H
        P = _sym(IKH @ P @ IKH.mT + Kt.mT @ Rm @ Kt)
        xf_.append(x)
        Pf_.append(P)
    xs, Ps = [None] * T, [None] * T
    xs[-1], Ps[-1] = xf_[-1], Pf_[-1]
    Gs = [None] * (T - 1)
    for t in range(T - 2, -1, -1):
        Lp, okp = _cholesky(Pp_[t])
        ok = ok & okp
        G = torch.cholesky_solve(Fs[t] @ Pf_[t], Lp).mT
        xs[t] = plus(xf_[t], (G @ minus(xs[t + 1], xp_[t]).unsqueeze(-1)).squeeze(-1))
        Ps[t] = _sym(Pf_[t] + G @ (Ps[t + 1] - Pp_[t]) @ G.mT)
        Gs[t] = G
    states, cov = torch.stack(xs, -2), torch.stack(Ps, -3)
    cross = cov[..., 1:, :, :] @ torch.stack(Gs, -3).mT if T > 1 else cov.new_zeros(*batch, 0, n, n)
    step = torch.zeros(batch, dtype=dtype, device=y.device)
    conv = torch.ones(batch, dtype=torch.bool, device=y.device)
    return ExtendedSmootherResult(states, cov, cross, ll, conv, step, 1, ok, states, None, None, None)

