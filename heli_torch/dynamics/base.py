"""The one dynamics interface every model of heli_torch answers.

A model predicts body-frame *accelerations* ``a = (a_u, a_v, a_w, pdot, qdot, rdot)``
from state and control: ``a_u, a_v, a_w`` is the specific force per unit mass in the
body frame (m/s^2, without gravity and without the ``-w x v`` transport term), and
``pdot, qdot, rdot`` the angular accelerations (rad/s^2). The rigid-body kinematics
that turn accelerations into a next state are shared by all models:

    pdot_ned = v_ned
    vdot_ned = R(q) a_uvw + g e_down
    qdot     = 1/2 q * (0, w)
    wdot     = a_pqr
    Omegadot = a_Omega            (models with rotor speed, 14-D state)

``step`` integrates these over ``dt`` with classical RK4 under a zero-order hold of
the control (``u`` constant over the step), then renormalises the quaternion.

Shapes: batch first, ``x (..., n)``, ``u (..., 4)``, ``t`` (time index of
time-varying models) an integer tensor broadcastable to the batch, or ``None``.
Every function is differentiable and works in float32 and float64 on any device.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..geometry import quat_normalize, quat_rotate
from ..state import GRAVITY, QUAT, RATE, STATE_DIM, boxminus, boxplus

__all__ = ["DynamicsModel", "rigid_body_derivative", "rk4_step"]


def rigid_body_derivative(x: Tensor, accel: Tensor) -> Tensor:
    """Continuous-time ``xdot (..., n)`` from state ``x (..., n)`` and model output
    ``accel (..., n-7)``: 6 body accelerations, then the rotor acceleration if n = 14.

    ``qdot = 1/2 q * (0, w)`` keeps the quaternion on the unit sphere to first order.
    """
    q = x[..., QUAT]
    w = x[..., RATE]
    vdot = quat_rotate(q, accel[..., 0:3])
    vdot = vdot + vdot.new_tensor([0.0, 0.0, GRAVITY])
    # q * (0, w) = (-v.w, q_w w + v x w), written out (fewer ops than quat_mul)
    qv = q[..., 1:]
    qdot = 0.5 * torch.cat((-(qv * w).sum(-1, keepdim=True), q[..., :1] * w + torch.linalg.cross(qv, w)), dim=-1)
    return torch.cat((x[..., 3:6], vdot, qdot, accel[..., 3:6], accel[..., 6:]), dim=-1)


def rk4_step(deriv, x: Tensor, dt: float | Tensor) -> Tensor:
    """One classical Runge-Kutta step of ``xdot = deriv(x)`` (order 4), then the
    quaternion is renormalised (a projection that keeps the order)."""
    k1 = deriv(x)
    k2 = deriv(x + (0.5 * dt) * k1)
    k3 = deriv(x + (0.5 * dt) * k2)
    k4 = deriv(x + dt * k3)
    xn = x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return torch.cat((xn[..., :6], quat_normalize(xn[..., QUAT]), xn[..., 10:]), dim=-1)


class DynamicsModel(nn.Module):
    """Base class: subclasses implement :meth:`accel`; the rest follows.

    Attributes:
        state_dim: 13, or 14 with rotor speed.
        control_dim: 4.
        accel_dim: number of predicted accelerations (6, or 7 with rotor speed).
    """

    state_dim: int = STATE_DIM
    control_dim: int = 4

    @property
    def accel_dim(self) -> int:
        return self.state_dim - 7

    @property
    def tangent_dim(self) -> int:
        return self.state_dim - 1

    def accel(self, x: Tensor, u: Tensor, t: Tensor | int | None = None) -> Tensor:
        """Predicted accelerations ``(..., accel_dim)``; see the module docstring."""
        raise NotImplementedError

    def derivative(
        self, x: Tensor, u: Tensor, t: Tensor | int | None = None, bias: Tensor | None = None
    ) -> Tensor:
        """``xdot (..., n)``. ``bias (..., accel_dim)`` (the paper's beta_t) adds to the
        predicted accelerations."""
        a = self.accel(x, u, t)
        if bias is not None:
            a = a + bias
        return rigid_body_derivative(x, a)

    def step(
        self,
        x: Tensor,
        u: Tensor,
        dt: float,
        t: Tensor | int | None = None,
        bias: Tensor | None = None,
        substeps: int = 1,
    ) -> Tensor:
        """``x_{t+1} = f(x_t, u_t) (+ beta_t)``: RK4 over ``dt`` seconds in ``substeps``
        equal steps, control held constant (zero-order hold)."""
        h = dt / substeps
        for _ in range(substeps):
            x = rk4_step(lambda s: self.derivative(s, u, t, bias), x, h)
        return x

    def rollout(
        self, x0: Tensor, u: Tensor, dt: float, t0: int = 0, bias: Tensor | None = None
    ) -> Tensor:
        """Open-loop rollout: ``x0 (..., n)``, ``u (..., T, 4)`` -> states ``(..., T+1, n)``.
        ``bias (..., T, accel_dim)`` optional; time-varying models use ``t = t0 + k``."""
        xs = [x0]
        x = x0
        for k in range(u.shape[-2]):
            x = self.step(x, u[..., k, :], dt, t0 + k, None if bias is None else bias[..., k, :])
            xs.append(x)
        return torch.stack(xs, dim=-2)

    def linearize(
        self,
        x: Tensor,
        u: Tensor,
        dt: float,
        t: Tensor | int | None = None,
        bias: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Tangent-space Jacobians of the discrete step, batched over leading dims.

        With ``x' = step(x [+] dx, u + du)``: ``x' [-] step(x, u) ~ A dx + B du``.

        Returns ``(x_next (..., n), A (..., n-1, n-1), B (..., n-1, m))``, by
        forward-mode ``torch.func.jacfwd`` under ``vmap`` (checked against
        ``jacrev`` in the tests).
        """
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        n, m = x.shape[-1], u.shape[-1]
        xf = x.expand(*batch, n).reshape(-1, n)
        uf = u.expand(*batch, m).reshape(-1, m)
        tf = None
        if t is not None:
            tf = torch.as_tensor(t, device=x.device).expand(batch).reshape(-1)
        bf = None if bias is None else bias.expand(*batch, bias.shape[-1]).reshape(-1, bias.shape[-1])
        x_next = self.step(xf, uf, dt, tf, bf)

        def f(dx, du, x0, u0, xn, ti, bi):
            xp = self.step(boxplus(x0, dx), u0 + du, dt, ti, bi)
            return boxminus(xp, xn)

        zx = xf.new_zeros(xf.shape[0], n - 1)
        zu = uf.new_zeros(uf.shape[0], m)
        jac = torch.func.vmap(
            torch.func.jacfwd(f, argnums=(0, 1)),
            in_dims=(0, 0, 0, 0, 0, None if tf is None else 0, None if bf is None else 0),
        )(zx, zu, xf, uf, x_next.detach(), tf, bf)
        A, B = jac
        return (
            x_next.reshape(*batch, n),
            A.reshape(*batch, n - 1, n - 1),
            B.reshape(*batch, n - 1, m),
        )
