"""Gradients through trajectory learning: the E-step's marginal log-likelihood and the
EM objective as differentiable torch functions of the dynamics model's parameters,
the noise covariances and the bias / drift prior scales.

With the alignment tau fixed and the model linearised about a nominal trajectory
zbar (one pass of :func:`~.extended.extended_smoother_information`), the E-step's
model is linear-Gaussian in the tangent dz, and

    log p(y; th) = log N(y; linearised model(th))              (:func:`marginal_log_likelihood`)

is a torch function of ``th = (f's parameters, Q, Sigma^(y), P0)``: the linearisation
differentiates f by forward mode (``torch.func.jvp``), the smoother runs in torch ops
whenever autograd is recording (the native kernels step aside), so reverse mode goes
through both. The EM objective of paper eq. (11) is ``log p(y; th) + sum_k sum_j log
d^k_{tau_j - tau_{j-1}}`` (:func:`em_objective`).

By Fisher's identity

    d log p(y; th) / d th = d E_q[log p(dz, y; th)] / d th   at q = p(dz | y; th)

(:func:`expected_log_likelihood`, q held fixed). ``model.learn=true`` does not ascend this
trajectory-level objective in th: its optimum is biased (README "model learning"; the
hidden controls trade off against the control gains, the bias states absorb model
error, the intended trajectory is no flight). It learns th from the demos as flights
instead, :mod:`.model_learning`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel
from .extended import InformationObservations, extended_smoother_information, linearize_dynamics, linearize_prior
from .mstep import expected_log_likelihood_information
from .observations import SlotData, build_observations
from .trajectory import Layout

__all__ = ["EStepInputs", "marginal_log_likelihood", "expected_log_likelihood", "em_objective", "log_d_term"]


@dataclass
class EStepInputs:
    """Everything the E-step needs besides the parameters: the augmented layout, the
    hidden step ``dt`` (s), the nominal ``(T, nx)`` (``em.pack``), the initial-state
    prior mean ``x_init0 (nx,)``, the demo slots (alignment and frames) and the resolved
    priors."""

    layout: Layout
    dt: float
    nominal: Tensor
    x_init0: Tensor
    slots: SlotData
    priors: list
    drift_mean: Tensor | None = None  # (K, 3) mu^k of a drift that reverts (layout.drift_decay < 1); None: 0


def _observe(inp: EStepInputs, Sigma_y: Tensor):
    from .em import unpack

    L = torch.linalg.cholesky(Sigma_y)
    like = unpack(inp.nominal, inp.layout, None)

    def observe(x: Tensor) -> InformationObservations:
        o = build_observations(unpack(x, inp.layout, like), inp.slots, inp.layout, L, inp.priors)
        return InformationObservations(o.J, o.h, o.yy, o.rows.sum(), o.logdet_R, o)

    return observe


def _ops(model: DynamicsModel, inp: EStepInputs):
    from .em import ATTITUDE, z_boxminus, z_boxplus, z_dynamics

    return z_dynamics(model, inp.layout, inp.dt, inp.drift_mean), z_boxplus, z_boxminus, ATTITUDE


def marginal_log_likelihood(
    model: DynamicsModel, inp: EStepInputs, Q: Tensor, Sigma_y: Tensor, P0: Tensor, method: str = "information"
) -> Tensor:
    """``log p(y, rho, gamma; th)`` (nats, 0-d tensor) of the model linearised about
    ``inp.nominal``: the E-step's marginal log-likelihood (module docstring),
    differentiable in ``model``'s parameters, ``Q (n, n)``, ``Sigma_y (rows, rows)`` and
    ``P0 (n, n)``.

    ``method="information"`` (default) is the differentiable path. ``"parallel"``
    (the observations compressed by an eigendecomposition of J_t first) gives the same
    value, but its gradient in ``Sigma_y`` is NaN: J_t is rank-deficient (repeated zero
    eigenvalues), where ``eigh``'s backward is undefined."""
    f, plus, minus, curved = _ops(model, inp)
    r = extended_smoother_information(
        f, _observe(inp, Sigma_y), inp.x_init0, P0, Q[None], inp.nominal, boxplus=plus, boxminus=minus,
        iterations=1, tol=0.0, active=inp.layout.base, curved=curved, method=method,
        carry=inp.layout.carry(inp.nominal.dtype, inp.nominal.device),
    )  # fmt: skip
    return r.log_likelihood


def log_d_term(tau: Tensor, lengths: Tensor, log_d: Tensor) -> Tensor:
    """``sum_k sum_j log d^k_{tau_j - tau_{j-1}}`` (differentiable in ``log_d (K, S)``)."""
    steps = tau[:, 1:] - tau[:, :-1]
    valid = (tau[:, 1:] >= 0) & (tau[:, :-1] >= 0)
    idx = (steps - 1).clamp(0, log_d.shape[-1] - 1)
    return torch.where(valid, torch.gather(log_d, 1, idx), torch.zeros((), dtype=log_d.dtype, device=log_d.device)).sum()


def em_objective(
    model: DynamicsModel, inp: EStepInputs, Q: Tensor, Sigma_y: Tensor, P0: Tensor, tau: Tensor, lengths: Tensor,
    log_d: Tensor, method: str = "information",
) -> Tensor:
    """The objective EM ascends (paper eq. 11, hard alignment): ``log p(y; th) + sum log
    d`` at alignment ``tau``, a differentiable 0-d tensor (it equals the ``objective``
    of EM's history record for the same inputs)."""
    return marginal_log_likelihood(model, inp, Q, Sigma_y, P0, method) + log_d_term(tau, lengths, log_d)


def expected_log_likelihood(
    model: DynamicsModel, inp: EStepInputs, Q: Tensor, Sigma_y: Tensor, P0: Tensor, posterior: tuple[Tensor, Tensor, Tensor]
) -> Tensor:
    """``E_q[log p(dz, y; th)]`` with ``q`` given by its moments ``posterior = (mean (T, n),
    cov (T, n, n), cross (T-1, n, n))`` (held fixed), of the model linearised about
    ``inp.nominal``; differentiable in the same parameters as
    :func:`marginal_log_likelihood`, with the same gradient when q is the posterior
    at those parameters (Fisher's identity)."""
    f, plus, minus, curved = _ops(model, inp)
    dyn = linearize_dynamics(f, inp.nominal, Q[None], plus, minus, active=inp.layout.base, curved=curved,
                             carry=inp.layout.carry(inp.nominal.dtype, inp.nominal.device))  # fmt: skip
    m0, P0t = linearize_prior(inp.x_init0, P0, inp.nominal[0], plus, minus, curved=curved)
    obs = _observe(inp, Sigma_y)(inp.nominal)
    mean, cov, cross = (x.detach() for x in posterior)
    return expected_log_likelihood_information(
        dyn.F, dyn.c, Q, obs.J, obs.h, obs.yy, obs.rows, obs.logdet, m0, P0t, mean, cov, cross,
        D=dyn.D, curved=dyn.curved, dyn_rows=inp.layout.S.stop,
    )  # fmt: skip
