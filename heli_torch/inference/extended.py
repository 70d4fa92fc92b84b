"""Extended (nonlinear) Kalman smoothing on a manifold state: the E-step of trajectory
learning and its reference tests run this one implementation.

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
  linearise every residual at dx = 0, all t at once (``torch.func.jvp`` under
  ``vmap``, :func:`linearize_dynamics`). With r_t(dx) = (xbar_{t+1} [+] dx_{t+1}) [-]
  f(xbar_t [+] dx_t, t) ~ r0_t + D_t dx_{t+1} + E_t dx_t, the tangent model is

      dx_{t+1} = F_t dx_t + c_t + D_t^{-1} w_t,
      F_t = -D_t^{-1} E_t,  c_t = -D_t^{-1} r0_t,  Q'_t = D_t^{-1} Q_t D_t^{-T},
      y_t ~ h(xbar_t) + H_t dx_t,   H_t = dh(xbar_t [+] dx)/d dx,

  and likewise for the prior. (D_t = I for plain vectors; on a manifold it is the
  inverse right Jacobian of the residual, which the paper does not discuss; keeping
  it makes the fixed point exactly the MAP of the objective above.) The linear
  smoother gives the tangent posterior; the nominal moves to xbar [+] mean and the
  model is relinearised, ``iterations`` times or until ``max |mean| < tol``.
- ``linearization="filter"`` (classic EKF + RTS, sequential, for reference): F_t at
  the filtered state, H_t at the predicted state, inside the forward pass.

Observations come in one of two forms. :func:`extended_smoother` takes ``h, y, R``
(dense rows); :func:`extended_smoother_information` takes a callable ``observe(xbar)``
that returns the observations linearised at ``xbar`` and whitened, in information
form (:class:`InformationObservations`: ``J_t = H_t^T H_t``, ``h_t = H_t^T y_t`` and the
totals the likelihood needs), which is what trajectory learning assembles (one slot
per demo frame, compressed exactly per step). ``extended_smoother(...,
method="information")`` turns its dense rows into that form and runs the same loop, so
the tests of the dense smoother (exact on a linear model, the MAP of a pendulum and of
a quaternion random walk) test trajectory learning's E-step.

Structure that makes the linearisation cheap (both optional, both exact):

- ``active = k``: f's outputs depend only on the first k tangent entries of x, and the
  other entries (plain vectors after them) are carried unchanged, ``x_{t+1} = x_t +
  w``; their Jacobian columns are the identity's and are not differentiated (the drift
  of every demo in trajectory learning).
- ``curved = slice``: the tangent entries where boxplus is not vector addition (the
  attitude, ``slice(6, 9)``, of a helicopter state); elsewhere D_t = I exactly, so
  D_t is computed and inverted on that block only.

Everything is differentiable: with model parameters, noise covariances or prior
scales that require grad, the log-likelihood's gradient flows through the
linearisation (forward mode inside, reverse mode outside) and the torch smoother.

Callables are batched: ``f(x (..., nx), t (...) int64) -> (..., nx)`` and
``h(x (..., nx), t (...)) -> (..., K)``; both must be differentiable by
``torch.func`` (no in-place ops on inputs, no ``.item()``).
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, NamedTuple

import torch
from torch import Tensor

from .kalman import information_smoother, kalman_smoother
from .linear_gaussian import (
    LinearGaussianSSM,
    SmootherResult,
    _apply_mask,
    _cholesky,
    _gaussian_loglik,
    _sym,
    small_matmul,
)

__all__ = [
    "ExtendedSmootherResult",
    "InformationObservations",
    "TangentDynamics",
    "extended_smoother",
    "extended_smoother_information",
    "linearize",
    "linearize_dynamics",
    "linearize_prior",
]

Fn = Callable[[Tensor, Tensor], Tensor]
# jacobian(x_a, x_b, t) -> (f(x_a), x_b [-] f(x_a), E_a) or None (see linearize_dynamics)
DynamicsJacobian = Callable[[Tensor, Tensor, Tensor], "tuple[Tensor, Tensor, Tensor] | None"]
# retraction_jacobian(a, b) -> d[(a [+] d) [-] b]/dd at 0 on the curved block
RetractionJacobian = Callable[[Tensor, Tensor], Tensor]
_LOG_2PI = math.log(2.0 * math.pi)


class TangentDynamics(NamedTuple):
    """The dynamics linearised about a nominal trajectory (module docstring).

    Attributes:
        F: (*B, T-1, n, n) ``-D_t^{-1} E_t``.
        c: (*B, T-1, n) ``-D_t^{-1} r0_t``.
        Q: (*B, T-1|1, n, n) ``D_t^{-1} Q D_t^{-T}`` (Q itself when D = I).
        D: (*B, T-1, k, k) the block of D_t on ``curved`` (identity elsewhere), or None
            when D = I (plain vectors).
        curved: the slice of tangent entries D acts on (None with D).
    """

    F: Tensor
    c: Tensor
    Q: Tensor
    D: Tensor | None
    curved: slice | None

    def noise_map(self) -> Tensor | None:
        """The full D_t, ``(*B, T-1, n, n)``, or None."""
        if self.D is None:
            return None
        n = self.F.shape[-1]
        eye = torch.eye(n, dtype=self.F.dtype, device=self.F.device)
        full = eye.expand(*self.D.shape[:-2], n, n).clone()
        full[..., self.curved, self.curved] = self.D
        return full


class InformationObservations(NamedTuple):
    """Whitened observations ``y_i = H_i dx_{t_i} + v_i``, ``v_i ~ N(0, I)``, linearised at a
    nominal, in information form (no batch dims):

    Attributes:
        J: (T, n, n) ``sum_i H_i^T H_i`` per step.
        h: (T, n) ``sum_i H_i^T y_i``.
        yy: () ``sum_i |y_i|^2``.
        rows: () number of observed rows.
        logdet: () ``log det`` of the unwhitened noise covariance of all rows (the
            likelihood of the raw observations is that of the whitened ones times
            ``exp(-logdet / 2)``).
        extra: anything the caller keeps with them (trajectory learning: the slot-level
            residuals and Jacobians for the M-step).
    """

    J: Tensor
    h: Tensor
    yy: Tensor
    rows: Tensor
    logdet: Tensor
    extra: Any = None


class ExtendedSmootherResult(NamedTuple):
    """Output of :func:`extended_smoother` / :func:`extended_smoother_information`.

    Attributes:
        states: (*B, T, nx) smoothed states on the manifold, nominal [+] mean.
        cov: (*B, T, n, n) tangent covariances (in the tangent at ``nominal``; at
            convergence the two points coincide).
        cross_cov: (*B, T-1, n, n) Cov(dx_{t+1}, dx_t | y).
        log_likelihood: (*B,) log p(y) of the (last) linearised model.
        converged: (*B,) bool, last step ``max |mean| < tol``.
        step: (*B,) that last step ``max |mean|``.
        iterations: number of linearisations done.
        ok: (*B,) bool, no factorisation failed (in any linearisation).
        nominal: (*B, T, nx) the last linearisation point.
        model: the last tangent :class:`LinearGaussianSSM` (dense observations; None for
            ``"filter"`` and the information form).
        linear: its :class:`SmootherResult` (None for ``"filter"``).
        noise_map: (*B, T-1, n, n) D_t with w_t = D_t (dx_{t+1} - F_t dx_t - c_t),
            for the M-step; None when D = I (plain vectors), for ``"filter"`` and for
            the information form (there: ``dynamics.D``, the block on ``curved``).
        dynamics: the last :class:`TangentDynamics` (None for ``"filter"``).
        observations: the last :class:`InformationObservations` (information form).
        prior: ``(m0, P0)`` of dx_0 in the last linearisation (None for ``"filter"``).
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
    dynamics: TangentDynamics | None = None
    observations: InformationObservations | None = None
    prior: tuple[Tensor, Tensor] | None = None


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


def _embed(d: Tensor, where: slice, n: int) -> Tensor:
    """``d (..., k)`` placed at ``where`` of a zero ``(..., n)`` vector (differentiable,
    vmap-safe: no in-place writes)."""
    lo, hi = where.start, where.stop
    parts = [d.new_zeros(*d.shape[:-1], lo), d, d.new_zeros(*d.shape[:-1], n - hi)]
    return torch.cat([p for p in parts if p.shape[-1]], -1)


def _curved_slice(curved: slice | None, n: int) -> slice:
    cs = slice(0, n, 1) if curved is None else slice(*curved.indices(n))
    if cs.step != 1 or not 0 <= cs.start < cs.stop <= n:
        raise ValueError(f"curved: expected a contiguous slice of the {n} tangent entries, got {curved!r}")
    return cs


def _unmap(Dc: Tensor, cs: slice, X: Tensor) -> Tensor:
    """``D^{-1} X`` for ``D = I`` except the block ``Dc`` on rows/columns ``cs`` (rows of
    ``X (..., n, m)`` outside ``cs`` are unchanged)."""
    top, mid, bot = X[..., : cs.start, :], X[..., cs, :], X[..., cs.stop :, :]
    return torch.cat((top, torch.linalg.solve(Dc, mid), bot), -2)


def linearize_dynamics(
    f: Fn,
    nominal: Tensor,
    Q: Tensor,
    boxplus: Callable | None = None,
    boxminus: Callable | None = None,
    *,
    active: int | None = None,
    curved: slice | None = None,
    jacobian: "DynamicsJacobian | None" = None,
    retraction_jacobian: "RetractionJacobian | None" = None,
    carry: Tensor | None = None,
) -> TangentDynamics:
    """The tangent dynamics ``dx_{t+1} = F_t dx_t + c_t + D_t^{-1} w_t`` about ``nominal
    (*B, T, nx)`` (module docstring), all t at once.

    ``E_t = d r_t / d dx_t`` by forward mode over the first ``active`` tangent
    directions only (the rest: ``-I`` on their own rows, by the promise of ``active``);
    ``D_t = d r_t / d dx_{t+1}`` on the ``curved`` block only (identity elsewhere); both
    arguments are exact shortcuts, and the tests check them against the plain
    computation.

    Args:
        f: dynamics ``f(x (..., nx), t (...)) -> (..., nx)``.
        nominal: (*B, T, nx), T >= 2.
        Q: (*B, T-1|1, n, n) process noise of w_t.
        boxplus, boxminus: manifold ops, None for plain vectors (then nx = n).
        active: k <= n, see the module docstring (None: all n).
        curved: slice of the tangent where boxplus is not addition (None: all of it).
        jacobian: optional ``jacobian(x_a, x_b, t) -> (f(x_a), r0, E_a)`` or None, the
            same quantities the forward-mode code computes (``x_a = nominal[..., :-1,
            :]``, ``x_b = nominal[..., 1:, :]``; ``r0 = x_b [-] f(x_a)``; ``E_a (..., n,
            k)`` the first ``active`` columns of E, or only its first r rows ``(..., r,
            k)`` when the rows after them are random walks, -I on their own columns)
            by a faster route that knows f
            (trajectory learning's native central differences of the crude model,
            :func:`heli_torch.inference.em.z_jacobian`). Returning None (e.g. under
            autograd) uses the forward-mode code. Manifold states only.
        retraction_jacobian: optional ``(a, b) -> d[(a [+] d) [-] b]/dd`` at d = 0 on the
            ``curved`` block, in closed form (for the helicopter state the inverse right
            Jacobian of SO(3), :func:`heli_torch.state.retraction_jacobian`); it gives D_c
            (and D0 in :func:`linearize_prior`) instead of forward mode, which costs
            ~50 ms per call on tiny inputs.
        carry: (n,) the diagonal of F on the entries the shortcuts take as carried (the
            columns after ``active``, and the rows after a ``jacobian``'s r): entry i is
            ``x_{t+1,i} = carry_i x_{t,i} + w``, ``E = -carry_i`` there. None: 1 (random
            walks). Trajectory learning's mean-reverting drift has ``a < 1``
            (:meth:`~.trajectory.Layout.carry`).

    Returns:
        :class:`TangentDynamics`.
    """
    *batch, T, nx = nominal.shape
    n = Q.shape[-1]
    if T < 2:
        raise ValueError(f"nominal: need T >= 2 steps to linearise the dynamics, got {T}")
    k = n if active is None else int(active)
    if not 1 <= k <= n:
        raise ValueError(f"active: expected 1..{n} tangent entries, got {active!r}")
    x_a, x_b = nominal[..., :-1, :], nominal[..., 1:, :]
    t1 = torch.arange(T - 1, device=nominal.device).expand(*batch, T - 1)
    if carry is not None and carry.shape != (n,):
        raise ValueError(f"carry: expected shape ({n},), got {tuple(carry.shape)}")
    eye_p = torch.eye(n - k, dtype=nominal.dtype, device=nominal.device)
    if carry is not None:
        eye_p = torch.diag(carry[k:].to(nominal.dtype))
    if boxplus is None:
        if nx != n:
            raise ValueError(f"nominal: plain vectors need nx = n = {n}, got {nx}")
        fa = f(x_a, t1)
        Fa = _jacobian(lambda d: f(torch.cat((x_a[..., :k] + d, x_a[..., k:]), -1), t1), x_a.new_zeros(*x_a.shape[:-1], k))
        F = Fa if k == n else torch.cat((Fa, torch.cat((Fa.new_zeros(*Fa.shape[:-2], k, n - k), eye_p.expand(*Fa.shape[:-2], n - k, n - k)), -2)), -1)
        return TangentDynamics(F, fa - x_b, Q, None, None)
    cs = _curved_slice(curved, n)
    fast = None if jacobian is None else jacobian(x_a, x_b, t1)
    if fast is not None:
        fa, r0, Ea = fast
    else:
        fa = f(x_a, t1)
        r0 = boxminus(x_b, fa)  # (*B, T-1, n)
        Ea = _jacobian(lambda d: boxminus(x_b, f(boxplus(x_a, _embed(d, slice(0, k), n)), t1)), x_a.new_zeros(*x_a.shape[:-1], k))
    Dc = _retraction_block(x_b, fa, boxplus, boxminus, cs, n, retraction_jacobian)
    # D = I except the block Dc on cs, so with Di = Dc^{-1}:
    #   F = -D^{-1} E:            rows outside cs: -E;  rows cs: -Di E[cs]
    #   c = -D^{-1} r0:           likewise
    #   Q' = D^{-1} Q D^{-T}:     Q outside rows/columns cs; rows cs: X = Di Q[cs, :],
    #                             columns cs: X^T, block (cs, cs): Di Q[cs, cs] Di^T
    # (the carried entries k.. of E: -I on their own rows, the promise of ``active``)
    Di = torch.linalg.inv(Dc)
    # (written into fresh tensors from sources that are not modified afterwards: autograd)
    r = Ea.shape[-2]  # < n: rows r.. of E are -carry (-I) on their own columns (random walks)
    if not (r == n or cs.stop <= r <= k):
        raise ValueError(f"jacobian: E_a must have all {n} rows, or r rows with {cs.stop} <= r <= active = {k}; got {r}")
    F = Ea.new_zeros(*Ea.shape[:-2], n, n)
    F[..., :r, :k] = -Ea
    if r < n:
        if carry is None:
            F[..., r:, r:].diagonal(dim1=-2, dim2=-1).fill_(1.0)
        else:
            F[..., r:, r:].diagonal(dim1=-2, dim2=-1).copy_(carry[r:].to(F.dtype).expand(*F.shape[:-2], n - r))
    elif k < n:
        F[..., k:, k:] = eye_p
    F[..., cs, :k] = -small_matmul(Di, Ea[..., cs, :])
    c = -r0.clone()
    c[..., cs] = -small_matmul(Di, r0[..., cs, None])[..., 0]
    Qf = Q.expand(*torch.broadcast_shapes(Q.shape[:-3], Dc.shape[:-3]), T - 1, n, n)
    X = small_matmul(Di, Qf[..., cs, :])  # (..., kc, n)
    X = torch.cat((X[..., : cs.start], _sym(small_matmul(X[..., cs], Di.mT)), X[..., cs.stop :]), -1)
    Qt = Qf.clone()
    Qt[..., cs, :] = X
    Qt[..., :, cs] = X.mT
    return TangentDynamics(F, c, Qt, Dc, cs)


def _retraction_block(a: Tensor, b: Tensor, boxplus, boxminus, cs: slice, n: int, closed_form=None) -> Tensor:
    """``d[(a [+] d) [-] b]/dd`` at d = 0 on the block ``cs``: ``closed_form(a, b)`` when
    given, else forward mode."""
    if closed_form is not None:
        return closed_form(a, b)
    return _jacobian(lambda d: boxminus(boxplus(a, _embed(d, cs, n)), b)[..., cs], a.new_zeros(*a.shape[:-1], cs.stop - cs.start))


def linearize_prior(
    x0: Tensor, P0: Tensor, xbar0: Tensor, boxplus: Callable | None = None, boxminus: Callable | None = None,
    *, curved: slice | None = None, retraction_jacobian: "RetractionJacobian | None" = None,
) -> tuple[Tensor, Tensor]:
    """The prior ``x_0 = x0 [+] u``, ``u ~ N(0, P0)``, in the tangent at ``xbar0``:
    ``dx_0 ~ N(m0, P0')`` with ``D0 = d [(xbar0 [+] d) [-] x0] / d d``, ``m0 = -D0^{-1}
    (xbar0 [-] x0)``, ``P0' = D0^{-1} P0 D0^{-T}`` (D0 on the ``curved`` block only).
    Returns ``(m0 (*B, n), P0' (*B, n, n))``."""
    n = P0.shape[-1]
    if boxplus is None:
        return x0 - xbar0, P0
    cs = _curved_slice(curved, n)
    batch = torch.broadcast_shapes(x0.shape[:-1], xbar0.shape[:-1])
    xb0 = xbar0.expand(*batch, xbar0.shape[-1])
    x0b = x0.expand(*batch, x0.shape[-1])
    D0 = _retraction_block(xb0, x0b, boxplus, boxminus, cs, n, retraction_jacobian)
    u0 = boxminus(xb0, x0b)
    m0 = -_unmap(D0, cs, u0.unsqueeze(-1)).squeeze(-1)
    P0f = P0.expand(*batch, n, n)
    return m0, _sym(_unmap(D0, cs, _unmap(D0, cs, P0f).mT))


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
    *,
    active: int | None = None,
    curved: slice | None = None,
) -> tuple[LinearGaussianSSM, Tensor | None]:
    """Tangent model of the nonlinear one around ``nominal (*B, T, nx)`` (module
    docstring), all t at once: :func:`linearize_dynamics`, :func:`linearize_prior` and
    ``H_t = dh(xbar_t [+] dx)/d dx``.

    Args:
        f, h: the dynamics and observation callables.
        nominal: (*B, T, nx) linearisation points xbar_t.
        x0: (*B, nx) prior mean; P0: (*B, n, n) its tangent covariance.
        Q: (*B, T-1|1, n, n) process noise; R: (*B, T|1, K, K) observation noise.
        boxplus, boxminus: manifold ops, None for plain vectors.
        active, curved: as :func:`linearize_dynamics`.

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
        dyn = linearize_dynamics(f, nominal, Q, boxplus, boxminus, active=active, curved=curved)
        F, c, Qt, D = dyn.F, dyn.c, dyn.Q, dyn.noise_map()
    else:
        F = nominal.new_zeros(*batch, 0, n, n)
        c = nominal.new_zeros(*batch, 0, n)
        Qt = F
    m0, P0t = linearize_prior(x0, P0, nominal[..., 0, :], boxplus, boxminus, curved=curved)
    return LinearGaussianSSM(F, c, Qt, H, e, R, m0, P0t), D


def _rollout(f: Fn, x0: Tensor, T: int) -> Tensor:
    xs = [x0]
    for t in range(T - 1):
        xs.append(f(xs[-1], torch.full(x0.shape[:-1], t, dtype=torch.long, device=x0.device)))
    return torch.stack(xs, -2)


def dense_information(H: Tensor, e: Tensor, R: Tensor, y: Tensor, mask: Tensor | None = None) -> InformationObservations:
    """Dense rows ``y_t = H_t dx_t + e_t + v_t``, ``v_t ~ N(0, R_t)`` (no batch dims: ``H (T|1,
    K, n)``, ``e (T|1, K)``, ``R (T|1, K, K)``, ``y (T, K)``, mask ``(T, K)``) whitened by
    ``R_t = L_t L_t^T`` into :class:`InformationObservations` (masked rows inert)."""
    T, K = y.shape
    n = H.shape[-1]
    Hm, em, Rm, ym, count = _apply_mask(H.expand(T, K, n), e.expand(T, K).unsqueeze(-1), R.expand(T, K, K), y.unsqueeze(-1), mask)
    L, ok = _cholesky(Rm)
    if not bool(ok.all()):
        raise ValueError("R: expected positive definite observation covariances")
    Hw = torch.linalg.solve_triangular(L, Hm, upper=False)
    yw = torch.linalg.solve_triangular(L, ym - em, upper=False)
    J = Hw.mT @ Hw
    h = (Hw.mT @ yw).squeeze(-1)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum()
    return InformationObservations(_sym(J), h, (yw * yw).sum(), count.sum(), logdet)


def _compressed_smoother(dyn: TangentDynamics, obs: InformationObservations, m0: Tensor, P0: Tensor):
    """The information-form problem through the parallel smoother: J_t compressed to at
    most n rows per step (exact; :func:`~.observations.compress_information`)."""
    from .observations import compress_information

    n = obs.h.shape[-1]
    T = obs.h.shape[0]
    rows_t = obs.rows.new_zeros(T) if obs.rows.ndim == 0 else obs.rows
    yc, Hc, mc, _ = compress_information(obs.J, obs.h, rows_t, obs.yy)
    # the correction of the compressed likelihood: -1/2 (|y|^2 - |y'|^2) - 1/2 (m - r) log 2 pi
    corr = -0.5 * (obs.yy - (yc * yc).sum()) - 0.5 * _LOG_2PI * (obs.rows - mc.sum())
    ssm = LinearGaussianSSM(F=dyn.F, c=dyn.c, Q=dyn.Q, H=Hc, e=yc.new_zeros(1, n),
                            R=torch.eye(n, dtype=yc.dtype, device=yc.device)[None], m0=m0, P0=P0)  # fmt: skip
    res = kalman_smoother(ssm, yc, mc)
    return res._replace(log_likelihood=res.log_likelihood + corr)


def extended_smoother_information(
    f: Fn,
    observe: Callable[[Tensor], InformationObservations],
    x0: Tensor,
    P0: Tensor,
    Q: Tensor,
    nominal: Tensor,
    *,
    boxplus: Callable | None = None,
    boxminus: Callable | None = None,
    iterations: int = 1,
    tol: float = 1e-8,
    active: int | None = None,
    curved: slice | None = None,
    method: str = "information",
    timings: dict[str, float] | None = None,
    jacobian: "DynamicsJacobian | None" = None,
    retraction_jacobian: "RetractionJacobian | None" = None,
    workspace=None,
    carry: Tensor | None = None,
) -> ExtendedSmootherResult:
    """Iterated extended smoother with the observations in information form (module
    docstring): per linearisation, :func:`linearize_dynamics` and :func:`linearize_prior`
    about ``nominal``, ``observe(nominal)``, then the linear smoother, and the nominal
    moves to ``nominal [+] mean``; ``log p(y) = log p(y_white) - logdet / 2``.

    Args:
        f: dynamics, as :func:`extended_smoother`.
        observe: ``observe(xbar (T, nx)) -> InformationObservations`` at that nominal.
        x0: (nx,) prior mean; P0: (n, n); Q: (T-1|1, n, n) process noise of w_t.
        nominal: (T, nx) first linearisation point, T >= 2.
        boxplus, boxminus, active, curved, jacobian, retraction_jacobian, carry: as
            :func:`linearize_dynamics`.
        iterations, tol: as :func:`extended_smoother`.
        method: ``"information"`` (:func:`~.kalman.information_smoother`, native on
            CPU without autograd) or ``"parallel"`` (J_t compressed to rows, then the
            parallel smoother; fewer launches on accelerators).
        timings: when given, seconds spent are added to its ``"linearize"``,
            ``"observations"`` and ``"smoother"`` entries.
        workspace: passed to :func:`~.kalman.information_smoother` (the result's
            tensors then live in its buffers until the second smoother call after).

    Returns:
        :class:`ExtendedSmootherResult` (no batch dims; ``ok`` False when any
        factorisation failed in any linearisation).
    """
    if (boxplus is None) != (boxminus is None):
        raise ValueError("boxplus, boxminus: give both or neither")
    if method not in ("information", "parallel"):
        raise ValueError(f"method: expected 'information' or 'parallel', got {method!r}")
    if iterations < 1:
        raise ValueError(f"iterations: expected >= 1, got {iterations}")
    if nominal.ndim != 2 or nominal.shape[0] < 2:
        raise ValueError(f"nominal: expected shape (T, nx) with T >= 2, got {tuple(nominal.shape)}")
    ok = torch.ones((), dtype=torch.bool, device=nominal.device)
    tm = {} if timings is None else timings
    clock = time.perf_counter
    for it in range(1, iterations + 1):
        t0 = clock()
        dyn = linearize_dynamics(f, nominal, Q, boxplus, boxminus, active=active, curved=curved, jacobian=jacobian,
                                 retraction_jacobian=retraction_jacobian, carry=carry)  # fmt: skip
        m0, P0t = linearize_prior(x0, P0, nominal[0], boxplus, boxminus, curved=curved, retraction_jacobian=retraction_jacobian)
        t1 = clock()
        obs = observe(nominal)
        t2 = clock()
        if method == "information":
            res = information_smoother(dyn.F, dyn.c, dyn.Q, obs.J, obs.h, m0, P0t, obs.yy, obs.rows, workspace)
        else:
            res = _compressed_smoother(dyn, obs, m0, P0t)
        t3 = clock()
        for key, dt in (("linearize", t1 - t0), ("observations", t2 - t1), ("smoother", t3 - t2)):
            tm[key] = tm.get(key, 0.0) + dt
        ok = ok & res.ok
        step = res.mean.abs().amax()
        converged = step < tol
        states = nominal + res.mean if boxplus is None else boxplus(nominal, res.mean)
        if it == iterations or bool(converged):
            break
        nominal = states
    ll = res.log_likelihood - 0.5 * obs.logdet
    return ExtendedSmootherResult(
        states, res.cov, res.cross_cov, ll, converged, step, it, ok, nominal, None, res, None, dyn, obs, (m0, P0t),
    )  # fmt: skip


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
    active: int | None = None,
    curved: slice | None = None,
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
        method: linear smoother for ``"nominal"``: ``"parallel"``, ``"sequential"``, or
            ``"information"`` (the rows whitened into information form, then
            :func:`extended_smoother_information`, per batch element: trajectory
            learning's E-step).
        active, curved: structure of f and of the manifold (:func:`linearize_dynamics`).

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
    if method not in ("parallel", "sequential", "information"):
        raise ValueError(f"method: expected 'parallel', 'sequential' or 'information', got {method!r}")
    if nominal is None:
        nominal = _rollout(f, x0, T)
    if nominal.ndim < 2 or nominal.shape[-2] != T or nominal.shape[-1] != x0.shape[-1]:
        raise ValueError(f"nominal: expected shape (*B, {T}, {x0.shape[-1]}), got {tuple(nominal.shape)}")
    batch = torch.broadcast_shapes(
        nominal.shape[:-2], y.shape[:-2], x0.shape[:-1], P0.shape[:-2], Q.shape[:-3], R.shape[:-3]
    )
    nominal = nominal.expand(*batch, T, x0.shape[-1])
    if method == "information":
        return _information_batched(f, h, y, x0, P0, Q, R, nominal, mask, batch, boxplus, boxminus, iterations, tol, active, curved)
    converged = torch.zeros(batch, dtype=torch.bool, device=y.device)
    ok = torch.ones(batch, dtype=torch.bool, device=y.device)
    for it in range(1, iterations + 1):
        model, D = linearize(f, h, nominal, x0, P0, Q, R, boxplus, boxminus, active=active, curved=curved)
        res = kalman_smoother(model, y, mask, method)
        ok = ok & res.ok
        step = res.mean.abs().amax((-2, -1))
        converged = step < tol
        states = nominal + res.mean if boxplus is None else boxplus(nominal, res.mean)
        if it == iterations or bool(converged.all()):
            break
        nominal = states
    return ExtendedSmootherResult(
        states, res.cov, res.cross_cov, res.log_likelihood, converged, step, it, ok,
        nominal, model, res, D, None, None, (model.m0, model.P0),
    )  # fmt: skip


def _information_batched(f, h, y, x0, P0, Q, R, nominal, mask, batch, boxplus, boxminus, iterations, tol, active, curved):
    """``extended_smoother(method="information")``: the dense rows of each batch element
    whitened into information form and smoothed by :func:`extended_smoother_information`
    (which has no batch dims); results stacked back."""
    T, K = y.shape[-2:]
    n = P0.shape[-1]
    tt = torch.arange(T, device=y.device)

    def pick(x, core: int, b: tuple):
        """Batch element ``b`` of ``x (*B', *core)`` (``*B'`` broadcasts against ``batch``)."""
        lead = x.shape[: x.ndim - core]
        idx = tuple(i if s > 1 else 0 for i, s in zip(b[len(b) - len(lead):], lead))
        return x[idx] if lead else x

    outs = []
    for b in (torch.cartesian_prod(*[torch.arange(s) for s in batch]).reshape(-1, len(batch)).tolist() if batch else [[]]):
        b = tuple(b)
        Qi, Ri = pick(Q, 3 if Q.ndim >= 3 else 2, b), pick(R, 3 if R.ndim >= 3 else 2, b)
        Qi, Ri = (X if X.ndim == 3 else X[None] for X in (Qi, Ri))
        yi, mi = pick(y, 2, b), None if mask is None else pick(mask, 2, b)

        def observe(xbar, yi=yi, Ri=Ri, mi=mi):
            e = h(xbar, tt)
            if boxplus is None:
                Hm = _jacobian(lambda x: h(x, tt), xbar)
            else:
                Hm = _jacobian(lambda d: h(boxplus(xbar, d), tt), xbar.new_zeros(T, n))
            return dense_information(Hm, e, Ri, yi, mi)

        outs.append(extended_smoother_information(
            f, observe, pick(x0, 1, b), pick(P0, 2, b), Qi, pick(nominal, 2, b), boxplus=boxplus, boxminus=boxminus,
            iterations=iterations, tol=tol, active=active, curved=curved,
        ))  # fmt: skip

    def st(xs):
        return torch.stack(xs).reshape(tuple(batch) + tuple(xs[0].shape))

    D = None if outs[0].dynamics.D is None else st([o.dynamics.noise_map() for o in outs])
    one = len(outs) == 1
    return ExtendedSmootherResult(
        st([o.states for o in outs]), st([o.cov for o in outs]), st([o.cross_cov for o in outs]),
        st([o.log_likelihood for o in outs]), st([o.converged for o in outs]), st([o.step for o in outs]),
        max(o.iterations for o in outs), st([o.ok for o in outs]), st([o.nominal for o in outs]), None,
        outs[0].linear if one else None, D, outs[0].dynamics if one else None, outs[0].observations if one else None,
        outs[0].prior if one else None,
    )  # fmt: skip


def _ekf_smoother(f, h, y, x0, P0, Q, R, mask, boxplus, boxminus) -> ExtendedSmootherResult:
    """Classic EKF + RTS: F_t linearised at the filtered state x_t, H_t at the
    predicted state x_{t|t-1}. The update moves the state by x_t = x_{t|t-1} [+] K r
    and keeps the covariance (no reset Jacobian; exact for plain vectors)."""
    plus = (lambda x, d: x + d) if boxplus is None else boxplus
    minus = (lambda a, b: a - b) if boxminus is None else boxminus
    T = y.shape[-2]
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

