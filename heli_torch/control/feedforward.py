"""Feedforward controls of a hand-specified reference by inverting a dynamics model.

A hand-made target (the Abbeel et al. 2007 baseline the paper compares against) gives
positions, velocities, attitudes, rates and their derivatives, but no controls. The
controls that make the model produce the reference's accelerations come from the
model's accelerations being affine in the controls (the crude model is; for any other
model this is its linearisation in ``u`` about ``u = 0``)::

    a(x, u) = a(x, 0) + J(x) u,        J_i = a(x, e_i) - a(x, 0)

with the wanted body-frame accelerations of the reference (NED acceleration ``acc``,
body angular acceleration ``ang_acc``, :func:`~heli_torch.dynamics.base.rigid_body_derivative`
``vdot = R(q) a_lin + g e_down``)::

    a_lin* = R(q)^T (acc - g e_down),      a_ang* = ang_acc

solved per time step by ridge-regularised least squares (rows the controls cannot
reach, such as the crude model's ``a_u = A_x u``, drop out of the fit)::

    u* = argmin |J u - (a* - a(x, 0))|^2 + eps |u|^2,   clamped to [u_min, u_max]
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..geometry import quat_rotate_inv
from ..state import GRAVITY

__all__ = ["inverse_controls", "maneuver_reference"]


def inverse_controls(model, x: Tensor, accel: Tensor, t: Tensor | int | None = None, eps: float = 1e-6,
                     u_min: float = -1.0, u_max: float = 1.0) -> Tensor:  # fmt: skip
    """Controls ``(..., 4)`` with ``model.accel(x, u, t)`` closest to ``accel (..., 6)``
    (the six body accelerations; a rotor row, if any, is ignored). A model with hidden
    states beyond ``x`` (an augmented model's, :meth:`extend_state`) is evaluated with them
    at their equilibrium for ``u``."""
    zero = x.new_zeros(*x.shape[:-1], 4)
    if getattr(model, "state_dim", x.shape[-1]) > x.shape[-1] and hasattr(model, "extend_state"):
        # hidden states (a servo lag's positions): at their equilibrium for the held control
        # (the servos at the stick), the steady-state inversion
        accel_of = lambda u: model.accel(model.extend_state(x, u), u, t)[..., :6]  # noqa: E731
    else:
        accel_of = lambda u: model.accel(x, u, t)[..., :6]  # noqa: E731
    a0 = accel_of(zero)
    eye = torch.eye(4, dtype=x.dtype, device=x.device)
    J = torch.stack([accel_of(zero + eye[i]) - a0 for i in range(4)], -1)  # (..., 6, 4)
    r = accel[..., :6] - a0
    G = J.transpose(-1, -2) @ J + eps * eye
    u = torch.linalg.solve(G, (J.transpose(-1, -2) @ r[..., None]))[..., 0]
    return u.clamp(u_min, u_max)


def maneuver_reference(maneuver, model, dt: float, dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
    """A maneuver program (:class:`heli_torch.sim.maneuvers.Maneuver`, the hand-made
    table a pilot flies from) as a tracking target every ``dt`` s: states ``(T, 13)``
    (position, velocity, attitude, rates of the table) and the model's feedforward
    controls ``(T, 4)`` for the table's accelerations."""
    n = int(round(maneuver.duration / dt)) + 1
    s = torch.arange(n, dtype=dtype) * dt
    ref = maneuver.at(s)
    x = torch.cat((ref.pos, ref.vel, ref.quat, ref.rate), -1)
    a_lin = quat_rotate_inv(ref.quat, ref.acc - ref.acc.new_tensor([0.0, 0.0, GRAVITY]))
    accel = torch.cat((a_lin, ref.ang_acc), -1)
    u = inverse_controls(model, x, accel)
    return x, u
