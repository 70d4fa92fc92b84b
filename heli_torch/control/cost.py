"""The tracking cost of paper section 5.3, quadratised in the tangent space.

Stage cost at horizon step k (absolute time index ``tau = t0 + k``)::

    l_k = 1/2 e_k^T Q_tau e_k + 1/2 du_k^T R_tau du_k + 1/2 r_k^T S_tau r_k
    e_k = x_k [-] s*_tau,   du_k = u_k - u*_tau,   r_k = (u_k - u_{k-1}) - (u*_tau - u*_{tau-1})

and at the end ``l_H = 1/2 e_H^T Q_f e_H`` (or a :class:`QuadraticValue`, the cost-to-go
of a longer solve). ``[-]`` is :func:`heli_torch.state.boxminus` (12-D tangent error) or
plain subtraction (:class:`EuclideanSpace`).

Control rate: the cost-to-go depends on the previous control, so the controller works
on the state augmented with it, ``z_k = (x_k, u_{k-1})``, tangent ``dz = (dx, du_prev)``
of size ``D = d + m``. The rate term penalises the deviation from the *desired* control
rate (the paper: "deviation from the desired controls, u*_t, and the desired control
velocities, u*_{t+1} - u*_t"), so a feasible reference is a zero-cost solution; with a
constant reference it is the plain rate penalty. That keeps the dynamic programme exact and the backward pass a
plain LQ recursion (a lag term folded into the backward pass alone would ignore the
coupling of u_k to the next stage). The stage is quadratised in ``w = (dx, du_prev, du)``
(size ``d + 2m``), Gauss-Newton style::

    l(w) ~ l + g^T w + 1/2 w^T H w,  H = [[J^T Q J, 0,   0  ],
                                         [0,       S,  -S  ],
                                         [0,      -S,  R+S ]]
    g = [J^T Q e; -S r; R du + S r]

with ``J = d e / d dx`` the Jacobian of the error under a right perturbation
``x [+] dx``: identity except the rotation block ``J_r^{-1}(e_rot)``, the inverse right
Jacobian of SO(3). Deviation (standard in iLQR): ``H`` drops the curvature of the log
map (it is exact where the attitude error is zero, and always positive semi-definite).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ..geometry import skew
from ..state import T_ROT, boxplus

__all__ = [
    "StateSpace",
    "HeliStateSpace",
    "EuclideanSpace",
    "TrackingCost",
    "QuadraticValue",
    "so3_right_jacobian_inv",
]


def so3_right_jacobian_inv(phi: Tensor) -> Tensor:
    """``J_r^{-1}(phi) (..., 3, 3)`` with ``log(exp(phi) exp(d)) = phi + J_r^{-1}(phi) d + O(d^2)``.

    ``J_r^{-1} = I + 1/2 [phi]_x + c [phi]_x^2``, ``c = 1/th^2 - cot(th/2) / (2 th)``
    (``c -> 1/12 + th^2/720`` near zero, ``1/pi^2`` at ``th = pi``).
    """
    th2 = (phi * phi).sum(-1)[..., None, None]
    small = th2 < 1e-6
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = torch.sqrt(th2s)
    c_big = 1.0 / th2s - torch.cos(0.5 * th) / (2.0 * th * torch.sin(0.5 * th))
    c = torch.where(small, 1.0 / 12.0 + th2 / 720.0, c_big)
    W = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + 0.5 * W + c * (W @ W)


class StateSpace:
    """Where states live: ``minus(x1, x0)`` (tangent ``d``), ``plus(x, dx)``, and
    ``minus_jacobian(e) = d[(x [+] dx) [-] x_ref]/d dx`` at ``dx = 0`` as a function of
    the error ``e = x [-] x_ref``."""

    def tangent_dim(self, n: int) -> int:
        raise NotImplementedError

    def minus(self, x1: Tensor, x0: Tensor) -> Tensor:
        raise NotImplementedError

    def plus(self, x: Tensor, dx: Tensor) -> Tensor:
        raise NotImplementedError

    def minus_jacobian(self, e: Tensor) -> Tensor:
        raise NotImplementedError


def _conj_mul_base() -> Tensor:
    """``C (16, 4)`` with ``conj(q0) * q1 = vec(q0 q1^T) @ C`` (Hamilton product, bilinear)."""
    from ..geometry import quat_conj, quat_mul

    e = torch.eye(4, dtype=torch.float64)
    return torch.stack([torch.stack([quat_mul(quat_conj(e[i]), e[j]) for j in range(4)]) for i in range(4)]).reshape(16, 4)


# built at import: a constant first made inside a torch.func transform would be cached as
# that transform's wrapped tensor
_CONJ_MUL: dict = {(torch.float64, torch.device("cpu")): _conj_mul_base()}


def _conj_mul_tensor(dtype, device) -> Tensor:
    key = (dtype, torch.device(device))
    if key not in _CONJ_MUL:
        _CONJ_MUL[key] = _CONJ_MUL[(torch.float64, torch.device("cpu"))].to(dtype=dtype, device=device)
    return _CONJ_MUL[key]


def fast_boxminus(x1: Tensor, x0: Tensor) -> Tensor:
    """:func:`~heli_torch.state.boxminus` in fewer tensor ops (the same values to
    rounding): ``q_e = conj(q0) * q1`` as one product with a constant tensor, then
    ``log(q_e) = 2 atan2(|v|, w) v / |v|`` on the representative with ``w >= 0``, with
    the Taylor series ``2 v / w (1 - |v|^2 / 3w^2)`` where ``|v|^2 < 1e-10``, as
    :func:`~heli_torch.geometry.quat_log` (smooth, so its derivatives through autograd
    are right at zero error too)."""
    q0, q1 = x0[..., 6:10], x1[..., 6:10]
    qe = (q0[..., :, None] * q1[..., None, :]).flatten(-2) @ _conj_mul_tensor(x1.dtype, x1.device)
    w, v = qe[..., :1], qe[..., 1:]
    sign = torch.where(w < 0, -1.0, 1.0).to(qe.dtype)
    w = w * sign
    n2 = (v * v).sum(-1, keepdim=True)
    small = n2 < 1e-10
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    k = torch.where(small, 2.0 / w * (1 - n2 / (3 * w * w)), 2.0 * torch.atan2(n, w) / n)
    d = x1 - x0
    return torch.cat((d[..., :6], (k * sign) * v, d[..., 10:]), -1)


class HeliStateSpace(StateSpace):
    """The heli_torch state (13-D, or 14-D with rotor speed): quaternion attitude,
    errors by :func:`~heli_torch.state.boxminus` (computed as :func:`fast_boxminus`)."""

    def tangent_dim(self, n: int) -> int:
        return n - 1

    def minus(self, x1: Tensor, x0: Tensor) -> Tensor:
        return fast_boxminus(x1, x0)

    def plus(self, x: Tensor, dx: Tensor) -> Tensor:
        return boxplus(x, dx)

    def minus_jacobian(self, e: Tensor) -> Tensor:
        d = e.shape[-1]
        J = torch.eye(d, dtype=e.dtype, device=e.device).expand(*e.shape[:-1], d, d).clone()
        J[..., T_ROT, T_ROT] = so3_right_jacobian_inv(e[..., T_ROT])
        return J


class EuclideanSpace(StateSpace):
    """States in R^n: ``minus`` is subtraction (for linear test systems)."""

    def tangent_dim(self, n: int) -> int:
        return n

    def minus(self, x1: Tensor, x0: Tensor) -> Tensor:
        return x1 - x0

    def plus(self, x: Tensor, dx: Tensor) -> Tensor:
        return x + dx

    def minus_jacobian(self, e: Tensor) -> Tensor:
        d = e.shape[-1]
        return torch.eye(d, dtype=e.dtype, device=e.device).expand(*e.shape[:-1], d, d)


def _weight(w: Tensor | float, dim: int, name: str, like: Tensor) -> Tensor:
    """Weights as matrices ``(Tw, dim, dim)``: ``(dim,)`` diagonal, ``(dim, dim)`` full,
    ``(Tw, dim, dim)`` time-varying (for time-varying diagonal pass ``diag_embed``)."""
    w = torch.as_tensor(w, device=like.device, dtype=None if isinstance(w, Tensor) else like.dtype)
    if w.ndim == 0:
        w = w.expand(dim)
    if w.ndim == 1 and w.shape[0] == dim:
        w = torch.diag_embed(w)
    if w.ndim == 2 and w.shape == (dim, dim):
        w = w[None]
    if w.ndim != 3 or w.shape[-2:] != (dim, dim):
        raise ValueError(
            f"{name} must be a scalar, ({dim},) diagonal, ({dim}, {dim}) full or (T, {dim}, {dim}) "
            f"time-varying weights, got shape {tuple(w.shape)}"
        )
    return 0.5 * (w + w.mT)


def _at(w: Tensor, tau: Tensor) -> Tensor:
    """Weights ``w (Tw, a, a)`` at time indices ``tau (...)`` (clamped) -> ``(..., a, a)``."""
    if w.shape[0] == 1:
        return w[0].expand(*tau.shape, *w.shape[1:])
    return w[tau.clamp(0, w.shape[0] - 1)]


def _ref_at(ref: Tensor, tau: Tensor) -> Tensor:
    """Reference ``ref (Br, T, k)`` at ``tau (B, K)`` (clamped to [0, T-1]) -> ``(B, K, k)``."""
    idx = tau.clamp(0, ref.shape[-2] - 1)[..., None]
    return torch.take_along_dim(ref, idx, dim=-2)


def _quad(W: Tensor, v: Tensor) -> Tensor:
    """``v^T W v`` over the last dims."""
    return (v * (W @ v[..., None])[..., 0]).sum(-1)


class QuadraticValue(NamedTuple):
    """A quadratic cost-to-go about ``(x, u)`` (the paper's precomputed cost-to-go
    after the horizon)::

        V(x', u') = V_x^T dz + 1/2 dz^T V_xx dz,    dz = (x' [-] x, u' - u)

    ``u'`` is the previous control (the augmented state of :mod:`.cost`).

    Fields: ``x (B, n)``, ``u (B, m)``, ``V_x (B, D)``, ``V_xx (B, D, D)``, ``D = d + m``.
    """

    x: Tensor
    u: Tensor
    V_x: Tensor
    V_xx: Tensor

    def value(self, x: Tensor, u_prev: Tensor, space: StateSpace) -> Tensor:
        """``V (B, K)`` at ``x (B, K, n)``, ``u_prev (B, K, m)``."""
        dz = torch.cat((space.minus(x, self.x[:, None]), u_prev - self.u[:, None]), -1)
        return (self.V_x[:, None] * dz).sum(-1) + 0.5 * _quad(self.V_xx[:, None], dz)

    def quadratize(self, x: Tensor, u_prev: Tensor, space: StateSpace) -> tuple[Tensor, Tensor, Tensor]:
        """``(V (B,), g (B, D), H (B, D, D))`` in the tangent of ``(x (B, n), u_prev (B, m))``:
        ``g = J^T (V_x + V_xx dz)``, ``H = J^T V_xx J`` (Gauss-Newton, as the stages),
        ``J = blockdiag(minus_jacobian, I)``."""
        ex = space.minus(x, self.x)
        dz = torch.cat((ex, u_prev - self.u), -1)
        m, D = u_prev.shape[-1], dz.shape[-1]
        J = torch.zeros(*dz.shape[:-1], D, D, dtype=dz.dtype, device=dz.device)
        J[..., : D - m, : D - m] = space.minus_jacobian(ex)
        J[..., D - m :, D - m :] = torch.eye(m, dtype=dz.dtype, device=dz.device)
        grad = self.V_x + (self.V_xx @ dz[..., None])[..., 0]
        V = (self.V_x * dz).sum(-1) + 0.5 * _quad(self.V_xx, dz)
        return V, (J.mT @ grad[..., None])[..., 0], J.mT @ self.V_xx @ J


class TrackingCost:
    """Quadratic tracking cost on the tangent error (see the module docstring).

    Args:
        x_ref: target states ``s*_t``, ``(T, n)`` or ``(B, T, n)``.
        u_ref: target controls ``u*_t``, ``(T, m)`` or ``(B, T, m)``.
        Q: state weights on the tangent error (``d = n - 1`` for the helicopter).
        R: control-deviation weights (size m).
        S: control-rate weights on ``(u_t - u_{t-1}) - (u*_t - u*_{t-1})``, or None.
        Q_terminal: weights of the final state, or None to use ``Q`` at that time.
        space: the state space (:class:`HeliStateSpace` by default).

    Weights are a scalar, ``(k,)`` diagonal, ``(k, k)`` full or ``(T, k, k)``
    time-varying (indexed by absolute time, clamped); they are symmetrised.
    Time indices past the end of the references hold the last entry.
    """

    def __init__(
        self,
        x_ref: Tensor,
        u_ref: Tensor,
        Q: Tensor | float,
        R: Tensor | float,
        S: Tensor | float | None = None,
        Q_terminal: Tensor | float | None = None,
        space: StateSpace | None = None,
    ):
        self.space = space if space is not None else HeliStateSpace()
        if x_ref.ndim not in (2, 3) or u_ref.ndim != x_ref.ndim:
            raise ValueError(
                f"x_ref and u_ref must be (T, n) and (T, m), or (B, T, n) and (B, T, m); "
                f"got {tuple(x_ref.shape)} and {tuple(u_ref.shape)}"
            )
        self.x_ref = x_ref if x_ref.ndim == 3 else x_ref[None]
        self.u_ref = u_ref if u_ref.ndim == 3 else u_ref[None]
        if self.x_ref.shape[:2] != self.u_ref.shape[:2]:
            raise ValueError(
                f"x_ref and u_ref must share batch and time sizes, got {tuple(x_ref.shape)} and {tuple(u_ref.shape)}"
            )
        n, m = self.x_ref.shape[-1], self.u_ref.shape[-1]
        d = self.space.tangent_dim(n)
        dt = dict(dtype=x_ref.dtype, device=x_ref.device)
        self.Q = _weight(Q, d, "Q", x_ref).to(**dt)
        self.R = _weight(R, m, "R", x_ref).to(**dt)
        self.S = None if S is None else _weight(S, m, "S", x_ref).to(**dt)
        self.Q_terminal = None if Q_terminal is None else _weight(Q_terminal, d, "Q_terminal", x_ref)[0].to(**dt)

    @property
    def state_dim(self) -> int:
        return self.x_ref.shape[-1]

    @property
    def control_dim(self) -> int:
        return self.u_ref.shape[-1]

    @property
    def tangent_dim(self) -> int:
        return self.space.tangent_dim(self.state_dim)

    @property
    def horizon(self) -> int:
        """Number of reference time steps T."""
        return self.x_ref.shape[-2]

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "TrackingCost":
        """A copy with every tensor moved to ``dtype`` / ``device``."""
        new = object.__new__(TrackingCost)
        new.space = self.space
        for k in ("x_ref", "u_ref", "Q", "R", "S", "Q_terminal"):
            v = getattr(self, k)
            setattr(new, k, None if v is None else v.to(dtype=dtype, device=device))
        return new

    # ---- stages -----------------------------------------------------------------
    def _rate_weight(self, tau: Tensor, rate_mask: Tensor | None) -> Tensor | None:
        if self.S is None:
            return None
        S = _at(self.S, tau)
        if rate_mask is not None:
            S = S * rate_mask[..., None, None].to(S.dtype)
        return S

    def stage(self, x: Tensor, u: Tensor, u_prev: Tensor, tau: Tensor, rate_mask: Tensor | None = None) -> Tensor:
        """Stage costs ``l (B, K)`` at ``x (B, K, n)``, ``u, u_prev (B, K, m)``, time
        indices ``tau (B, K)``; ``rate_mask (B, K)`` (0/1) switches the rate term off
        (where no previous control is known)."""
        e = self.space.minus(x, _ref_at(self.x_ref, tau))
        du = u - _ref_at(self.u_ref, tau)
        c = 0.5 * (_quad(_at(self.Q, tau), e) + _quad(_at(self.R, tau), du))
        S = self._rate_weight(tau, rate_mask)
        if S is not None:
            c = c + 0.5 * _quad(S, self._rate_error(u, u_prev, tau))
        return c

    def _rate_error(self, u: Tensor, u_prev: Tensor, tau: Tensor) -> Tensor:
        """``r = (u - u_prev) - (u*_tau - u*_{tau-1})`` (the reference rate is 0 at tau = 0)."""
        return (u - u_prev) - (_ref_at(self.u_ref, tau) - _ref_at(self.u_ref, tau - 1))

    def quadratize(
        self, x: Tensor, u: Tensor, u_prev: Tensor, tau: Tensor, rate_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(l (B,K), g (B,K,d+2m), H (B,K,d+2m,d+2m))`` in ``w = (dx, du_prev, du)``;
        arguments as :meth:`stage`."""
        e = self.space.minus(x, _ref_at(self.x_ref, tau))
        du = u - _ref_at(self.u_ref, tau)
        Q, R = _at(self.Q, tau), _at(self.R, tau)
        J = self.space.minus_jacobian(e)
        Qe = (Q @ e[..., None])[..., 0]
        Rdu = (R @ du[..., None])[..., 0]
        l = 0.5 * ((e * Qe).sum(-1) + (du * Rdu).sum(-1))
        Hxx = J.mT @ Q @ J
        gx = (J.mT @ Qe[..., None])[..., 0]
        S = self._rate_weight(tau, rate_mask)
        if S is None:
            S = torch.zeros_like(R)
        dr = self._rate_error(u, u_prev, tau)
        Sdr = (S @ dr[..., None])[..., 0]
        l = l + 0.5 * (dr * Sdr).sum(-1)
        g = torch.cat((gx, -Sdr, Rdu + Sdr), -1)
        d, m = e.shape[-1], u.shape[-1]
        z_dm = Hxx.new_zeros(*Hxx.shape[:-2], d, m)
        H = torch.cat(
            (
                torch.cat((Hxx, z_dm, z_dm), -1),
                torch.cat((z_dm.mT, S, -S), -1),
                torch.cat((z_dm.mT, -S, R + S), -1),
            ),
            -2,
        )
        return l, g, H

    # ---- terminal ---------------------------------------------------------------
    def _terminal_weight(self, tau: Tensor) -> Tensor:
        if self.Q_terminal is not None:
            return self.Q_terminal.expand(*tau.shape, *self.Q_terminal.shape)
        return _at(self.Q, tau)

    def terminal(self, x: Tensor, tau: Tensor) -> Tensor:
        """Terminal costs ``1/2 e^T Q_f e (B, K)`` at ``x (B, K, n)``, ``tau (B, K)``."""
        e = self.space.minus(x, _ref_at(self.x_ref, tau))
        return 0.5 * _quad(self._terminal_weight(tau), e)

    def quadratize_terminal(self, x: Tensor, tau: Tensor, m: int) -> tuple[Tensor, Tensor, Tensor]:
        """``(l (B,), g (B, d+m), H (B, d+m, d+m))`` of the terminal cost at ``x (B, n)``,
        ``tau (B,)``, in the augmented tangent ``(dx, du_prev)`` (zero in du_prev)."""
        e = self.space.minus(x, _ref_at(self.x_ref, tau[:, None])[:, 0])
        Qf = self._terminal_weight(tau)
        J = self.space.minus_jacobian(e)
        Qe = (Qf @ e[..., None])[..., 0]
        l = 0.5 * (e * Qe).sum(-1)
        g = torch.cat(((J.mT @ Qe[..., None])[..., 0], Qe.new_zeros(*Qe.shape[:-1], m)), -1)
        Hxx = J.mT @ Qf @ J
        H = torch.nn.functional.pad(Hxx, (0, m, 0, m))
        return l, g, H
