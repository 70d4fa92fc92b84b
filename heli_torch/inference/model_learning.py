"""``model.learn=true``: maximum-likelihood identification of the dynamics model from the
demonstrations themselves, through the project's extended smoother (issue 13 item 2).

**The model.** Each demo k is a flight that the physics actually produced, with its own
recorded controls ``u^k_t`` as known inputs: a state-space model on the state manifold

    x^k_0     = y^k_0 [+] u,                   u   ~ N(0, P0)
    x^k_{t+1} = f_th(x^k_t, u^k_t) [+] w^k_t,  w   ~ N(0, Q),   Q = diag(q)
    y^k_t     = x^k_t [+] v^k_t,               v   ~ N(0, R),   R = diag(r)

(``f_th`` the RK4 step of the crude model over the frame period, ``y^k_t`` the demo's
recorded state). The parameters ``(th, Q, R)`` maximise the marginal likelihood of all
demos, ``L(th, Q, R) = sum_k log p(y^k_{0:N_k}; th, Q, R)``, by ECME (Liu & Rubin 1994, an
EM whose th step maximises the likelihood itself):

* E-step: per demo, the iterated extended smoother of :mod:`.extended`
  (:func:`~.extended.linearize_dynamics` about the nominal xbar^k, batched over the
  demos; :func:`~.kalman.information_smoother` per demo) gives the tangent posterior
  ``q(dx^k) = N(m, P, C)`` with x = xbar [+] dx. The observation is linearised with
  ``H = I`` (``y [-] (xbar [+] dx) ~ (y [-] xbar) - dx``: exact off the attitude, and on
  it to first order in the sensor-sized residual ``y [-] xbar``), so in information form
  ``J_t = R^-1``, ``h_t = R^-1 (y_t [-] xbar_t)``.
* th step (ECME: the likelihood itself, not its EM bound, is maximised over th). With the
  nominal xbar and (Q, R) fixed, the linearised model's ``L_lin(th)`` is the smoother's
  log-likelihood, and by Fisher's identity its gradient is that of the expected
  complete-data log-likelihood at the posterior ``q_th`` of the same th, where only the
  process term depends on th:

      dL_lin/dth = dG(th'; q_th)/dth' at th' = th,
      G(th'; q) = sum_k [ -1/2 tr(Q^-1 W^k(th')) + sum_t log |det D^k_t(th')| ]
      W^k(th') = sum_t E_q[w w^T],  w_t = D_t (dx_{t+1} - F_t dx_t - c_t)

  with ``F_t, c_t, D_t`` the linearisation of f_th' about xbar
  (:func:`~.mstep.process_second_moment`). ``model_iters`` L-BFGS iterations (strong
  Wolfe) on ``L_lin``, each evaluation one E-step (value, posterior) and one backward
  pass through G (gradient); a step that lowers L_lin is undone, so neither step lowers
  L_lin at the iteration's nominal (across iterations L is re-evaluated about the new
  nominal; it rose monotonically in every run measured, and the tests check it).
* Q, R step (EM, closed form under the posterior at the new th):
  ``q_i = [sum_k W^k]_ii / sum_k (N_k - 1)`` and
  ``r_i = sum_{k,t} [(y [-] xbar - m_t)_i^2 + (P_t)_ii] / sum_k N_k``, both floored.
* the nominal moves to the smoothed states, xbar <- xbar [+] m, and the next E-step
  relinearises there.

**Why this and not the trajectory-level objective.** The earlier model step maximised the
same process term of the *intended* trajectory (hidden controls, bias states, an average
of time-warped demos) and was biased: the hidden controls are loosely tied to the
recorded ones (a control gain and the hidden control trade off), the bias random walk
absorbs model error, and the intended trajectory is not a flight the physics produced.
Here the controls are the recorded ones, there is no bias state, and every transition
is a real one, so the estimate is the maximum-likelihood one of the flights (consistent
as the data grow, where least squares on differenced noisy states has noise in its
regressors). It starts from the least-squares fit on the same demos
(:func:`heli_torch.dynamics.identify.identify`). The trajectory learning that follows
uses the learned model (fixed): the demos' likelihood as flights does not depend on the
intended trajectory, so fitting it before EM is the same as taking its M-steps inside
EM, at a fraction of the cost.

**The th step, preconditioned** (``precondition``): L-BFGS runs on phi, ``th = th_it +
S phi``, ``S S^T = H^-1``, H the Gauss-Newton matrix of the process term in th,
``sum_{k,t} J^T Q^-1 J``, ``J = d f_th(xbar_t) / d th`` (forward differences, once per
iteration): the parameters differ in scale by 10^3, and without it 10 L-BFGS iterations
per M-step left them where they started (README "model learning").

**Coloured sensor errors** (``sensor_colour``; train.py's default): ``y = x [+] (e + v)``
with ``e_{t+1} = diag(phi) e_t + eta``, ``eta ~ N(0, diag(s))``, v white; the smoother
runs on ``z = (dx, e)`` and (phi, s) are learned with (Q, R) (:class:`SensorColour`,
:func:`_estep`).

**A guard, not a second estimator** (``score``; train.py's ``learning.model_select=
prediction``): the 1 s open-loop prediction error on the demos is evaluated at the start
and after every iteration, and the last iterate that scores within ``score_tol`` of the
start is returned (else the start). Where the crude form lacks physics the data has (the
full simulator's flips) the likelihood's maximum predicted 12 % worse than least squares;
where the form is right it is the better estimate and is kept.

Deviation, measured in the README: with ``sensor_colour=False`` the model's v_t is
white, and the simulator's sensor errors are coloured (Ornstein-Uhlenbeck, 0.3-1 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel
from ..state import boxminus, boxplus, retraction_jacobian, step_residual_rows
from .extended import linearize_dynamics, linearize_prior
from .kalman import information_smoother
from .mstep import process_second_moment

__all__ = ["DemoModelFit", "SensorColour", "fit_model_to_demos", "demo_log_likelihood"]

ATTITUDE = slice(6, 9)


SCORE_TOL = 0.05  # fit_model_to_demos's default score_tol (its docstring says why)


@dataclass
class DemoModelFit:
    """Result of :func:`fit_model_to_demos` (the model itself is updated in place).

    Attributes:
        params: the learned parameters by name.
        q_std, r_std: (n,) the learned process / observation noise stds (tangent order).
        log_likelihood: L per EM iteration (before its M-step), nats per demo frame.
        model_objective: per EM iteration, L_lin (nats per demo frame) before / after the th step.
        iterations: EM iterations run.
        converged: the last relative change of L was below ``tol``.
        scores: with ``score``: its value at the start (index 0) and after every
            iteration; ``kept``: the index of the parameters returned (0: the start;
            ``fit_model_to_demos``'s ``score``).
        colour: the learned AR(1) sensor errors (``sensor_colour``), else None.
        p0_var: (n,) the first frame's prior variance the fit ended with (``100 r``:
            with white sensor noise at the last R, with ``sensor_colour`` at the start's,
            held fixed); :func:`demo_log_likelihood` takes it to score under the fit's
            own prior.
    """

    params: dict
    q_std: Tensor
    r_std: Tensor
    log_likelihood: list = field(default_factory=list)
    model_objective: list = field(default_factory=list)
    iterations: int = 0
    converged: bool = False
    scores: list = field(default_factory=list)
    kept: int | None = None
    colour: "SensorColour | None" = None
    p0_var: Tensor | None = None


@dataclass
class SensorColour:
    """Coloured sensor errors (``sensor_colour=True``): per tangent channel i an AR(1)
    ``e_{t+1,i} = phi_i e_{t,i} + eta_i``, ``eta_i ~ N(0, s_i)``, under the white part
    ``v ~ N(0, R)``: ``y = x [+] (e + v)``. ``time_s``: the correlation time
    ``-dt / log phi`` per channel; ``std``: the stationary std ``sqrt(s / (1 - phi^2))``."""

    phi: Tensor
    s: Tensor
    dt: float
    e0: Tensor | None = None  # e_0's prior variance (None: the stationary one)

    @property
    def time_s(self) -> Tensor:
        return -self.dt / torch.log(self.phi.clamp(min=1e-12, max=1 - 1e-12))

    @property
    def std(self) -> Tensor:
        return (self.s / (1 - self.phi**2).clamp(min=1e-12)).sqrt()


def _check(state: Tensor, action: Tensor, lengths: Tensor, model: DynamicsModel) -> None:
    if state.ndim != 3 or state.shape[-1] != model.state_dim:
        raise ValueError(f"model learning: state must be (K, N, {model.state_dim}), got {tuple(state.shape)}")
    if action.shape[:2] != state.shape[:2] or action.shape[-1] != 4:
        raise ValueError(f"model learning: action must be (K, N, 4) matching state, got {tuple(action.shape)}")
    if lengths.shape != (state.shape[0],) or bool((lengths < 3).any()) or bool((lengths > state.shape[1]).any()):
        raise ValueError(f"model learning: lengths must be (K,) with 3 <= N_k <= {state.shape[1]}, got {lengths.tolist()}")
    if not bool(torch.isfinite(torch.stack([state[k, : int(n)].sum() for k, n in enumerate(lengths)])).all()):
        raise ValueError("model learning: the demos' states hold NaN/inf")


def _padded(state: Tensor, lengths: Tensor) -> Tensor:
    """Frames at or past a demo's length replaced by its last frame (inert: those
    transitions are never used)."""
    N = state.shape[1]
    idx = torch.minimum(torch.arange(N, device=state.device)[None], (lengths - 1)[:, None])
    return torch.gather(state, 1, idx[..., None].expand(-1, -1, state.shape[-1]))


class _Demos:
    def __init__(self, model, state, action, lengths, dt):
        self.model, self.dt = model, float(dt)
        self.lengths = [int(n) for n in lengths]
        self.y = _padded(state, lengths)
        self.u = action[:, :-1]
        self.n = model.tangent_dim

    def f(self, x: Tensor, t: Tensor) -> Tensor:  # x (K, N-1, nx): frame t of demo k under u^k_t
        return self.model.step(x, self.u, self.dt)

    def linearize(self, nominal: Tensor, q: Tensor):
        Q = torch.diag(q)[None]
        return linearize_dynamics(self.f, nominal, Q, boxplus, boxminus, active=self.n, curved=ATTITUDE,
                                  jacobian=self._native_jacobian, retraction_jacobian=retraction_jacobian)  # fmt: skip

    def _native_jacobian(self, x_a: Tensor, x_b: Tensor, t: Tensor):
        """``(f(x_a), x_b [-] f(x_a), E)`` by the crude model's native central differences
        (as :func:`~.em.z_jacobian`, without bias or control rows): ``E = -A`` off the
        attitude, ``-J_l^{-1}(phi) A`` on it (phi the attitude of x_b [-] f(x_a)); None
        under autograd on th (the th step), off the CPU or without native code."""
        from ..dynamics.fast import fast_kernel

        kern = fast_kernel(self.model, x_a.dtype, x_a.device)
        if kern is None or kern.time_varying or x_a.device.type != "cpu" or self.model.state_dim != 13:
            return None
        lead = x_a.shape[:-1]
        u = self.u.expand(*lead, self.u.shape[-1])
        lin = kern.linearize_fd(x_a.reshape(-1, 13).contiguous(), u.reshape(-1, 4).contiguous(), self.dt)
        if lin is None:
            return None
        fa = lin[0].reshape(*lead, 13)
        A = lin[1].reshape(*lead, 12, 12)
        r0 = boxminus(x_b, fa)
        E = step_residual_rows(A, r0[..., ATTITUDE])
        if not bool(torch.isfinite(E).all()):
            return None
        return fa, r0, E


def _estep(d: _Demos, nominal: Tensor, q: Tensor, r: Tensor, p0: Tensor, dyn=None, colour: SensorColour | None = None):
    """Per demo: the smoothed tangent posterior about ``nominal`` and log p(y^k) (nats);
    ``dyn`` the linearisation about ``nominal`` when already made (used detached).
    Each entry: ``(mean, cov, cross, res, ll, obs, e_stats)``, the state's moments (n),
    ``res = y [-] xbar``, ``obs = sum_t E[(res_t - dx_t - e_t)^2]`` per channel (the white
    sensor part's sufficient statistic) and, with ``colour``, the sensor error's
    ``(sum_{t<N-1} E[e_t^2], sum_{t>0} E[e_t^2], sum_t E[e_{t+1} e_t], N - 1)``.

    With ``colour`` the smoother runs on ``z = (dx, e)`` (2n tangent entries):
    ``F_z = [[F, 0], [0, diag(phi)]]``, ``Q_z = diag(Q, s)``, and the observation
    ``res = [I I] z + v``, in information form ``J_z = [[R^-1, R^-1], [R^-1, R^-1]]``,
    ``h_z = [R^-1 res; R^-1 res]``; e_0 ~ N(0, colour.e0) (fixed at the start: a prior
    that does not depend on (phi, s), so that their M-step is exact)."""
    n = d.n
    with torch.no_grad():
        dyn = d.linearize(nominal, q) if dyn is None else dyn
        F, c, Qt = dyn.F.detach(), dyn.c.detach(), dyn.Q.detach()
        m0, P0 = linearize_prior(d.y[:, 0], torch.diag(p0), nominal[:, 0], boxplus, boxminus, curved=ATTITUDE,
                                 retraction_jacobian=retraction_jacobian)  # fmt: skip
        Rinv = torch.diag(1.0 / r)
        if colour is not None:
            Jz = torch.cat((torch.cat((Rinv, Rinv), 1), torch.cat((Rinv, Rinv), 1)), 0)
            e0 = torch.diag(colour.std**2 if colour.e0 is None else colour.e0)
        out = []
        for k, N in enumerate(d.lengths):
            res = boxminus(d.y[k, :N], nominal[k, :N])  # (N, n)
            if colour is None:
                sm = information_smoother(F[k, : N - 1], c[k, : N - 1], Qt[k, : N - 1], Rinv.expand(N, n, n), res / r,
                                          m0[k], P0[k], (res * res / r).sum(), N * n)  # fmt: skip
                mean, cov, cross = sm.mean, sm.cov, sm.cross_cov
                obs = ((res - mean) ** 2 + torch.diagonal(cov, dim1=-2, dim2=-1)).sum(0)
                stats = None
            else:
                Fz = F.new_zeros(N - 1, 2 * n, 2 * n)
                Fz[:, :n, :n] = F[k, : N - 1]
                Fz[:, n:, n:] = torch.diag(colour.phi)
                Qz = F.new_zeros(N - 1, 2 * n, 2 * n)
                Qz[:, :n, :n] = Qt[k, : N - 1]
                Qz[:, n:, n:] = torch.diag(colour.s)
                cz = torch.cat((c[k, : N - 1], c.new_zeros(N - 1, n)), -1)
                m0z = torch.cat((m0[k], m0.new_zeros(n)))
                P0z = torch.block_diag(P0[k], e0)
                hz = torch.cat((res / r, res / r), -1)
                sm = information_smoother(Fz, cz, Qz, Jz.expand(N, 2 * n, 2 * n), hz, m0z, P0z, (res * res / r).sum(), N * n)
                mean, cov, cross = sm.mean[:, :n], sm.cov[:, :n, :n], sm.cross_cov[:, :n, :n]
                me = sm.mean[:, n:]
                ve = torch.diagonal(sm.cov[:, n:, n:], dim1=-2, dim2=-1)
                cxe = torch.diagonal(sm.cov[:, :n, n:], dim1=-2, dim2=-1)
                obs = ((res - mean - me) ** 2 + torch.diagonal(cov, dim1=-2, dim2=-1) + ve + 2 * cxe).sum(0)
                e2 = me**2 + ve
                ec = me[1:] * me[:-1] + torch.diagonal(sm.cross_cov[:, n:, n:], dim1=-2, dim2=-1)
                stats = (e2[:-1].sum(0), e2[1:].sum(0), ec.sum(0), N - 1)
            if not bool(sm.ok):
                raise RuntimeError(f"model learning: the smoother's Cholesky factorisation failed on demo {k}")
            ll = sm.log_likelihood - 0.5 * N * torch.log(r).sum()
            out.append((mean, cov, cross, res, float(ll), obs, stats))
    return out


def _colour_sums(post) -> tuple[Tensor, Tensor, Tensor, int]:
    """:func:`_estep`'s sensor-error statistics summed over the demos: ``(A, B, C, M) =
    (sum E[e_t^2], sum E[e_{t+1}^2], sum E[e_{t+1} e_t], transitions)``."""
    A, B, C, M = (sum(p[6][j] for p in post) for j in range(4))
    return A, B, C, M


def _ar_residual(sums, phi: Tensor) -> Tensor:
    """``sum E[(e_{t+1} - phi e_t)^2] = B - 2 phi C + phi^2 A`` per channel."""
    A, B, C, _ = sums
    return B - 2 * phi * C + phi**2 * A


def _colour_term(post, colour: SensorColour) -> Tensor:
    """The part of ``E_q[log p(z, y)]`` that depends on (phi, s), differentiable in them:
    ``sum_i -1/2 [(B_i - 2 phi_i C_i + phi_i^2 A_i) / s_i + M log s_i]`` (the statistics of
    :func:`_estep`)."""
    sums = _colour_sums(post)
    return -0.5 * ((_ar_residual(sums, colour.phi) / colour.s).sum() + sums[3] * colour.s.log().sum())


def _colour_step(post, colour: SensorColour, floor: float) -> SensorColour:
    """The AR(1) sensor errors' M-step in closed form: ``phi = sum E[e_{t+1} e_t] / sum
    E[e_t^2]`` (in [0, 0.999]), ``s = mean E[(e_{t+1} - phi e_t)^2]``."""
    sums = _colour_sums(post)
    A, _, C, M = sums
    phi = (C / A.clamp(min=1e-300)).clamp(0.0, 0.999)
    return SensorColour(phi, (_ar_residual(sums, phi) / M).clamp(min=floor), colour.dt, colour.e0)


def _process_term(d: _Demos, dyn, q: Tensor, post) -> tuple[Tensor, Tensor]:
    """``G(th)`` (module docstring) and ``sum_k W^k``, from the linearisation ``dyn``
    (differentiable in th when made with grad) and the posterior moments ``post``."""
    G = dyn.F.new_zeros(())
    Wsum = dyn.F.new_zeros(d.n, d.n)
    for k, N in enumerate(d.lengths):
        mean, cov, cross = (x.detach() for x in post[k][:3])
        W = process_second_moment(dyn.F[k, : N - 1], dyn.c[k, : N - 1], mean, cov, cross, None, dyn.D[k, : N - 1], dyn.curved)
        G = G - 0.5 * (torch.diagonal(W) / q).sum() + torch.linalg.slogdet(dyn.D[k, : N - 1])[1].sum()
        Wsum = Wsum + W
    return G, Wsum


def _observation_term(d: _Demos, r: Tensor, post) -> Tensor:
    """The part of ``E_q[log p(dx, y)]`` that depends on R:
    ``sum_k -1/2 [sum_t sum_i E[(y [-] xbar - dx)_i^2] / r_i + N_k sum_i log r_i]``."""
    S = sum(p[5] for p in post)
    return -0.5 * ((S / r).sum() + sum(d.lengths) * torch.log(r).sum())


def demo_log_likelihood(model: DynamicsModel, state: Tensor, action: Tensor, lengths: Tensor, dt: float,
                        q_std: Tensor, r_std: Tensor, passes: int = 3, colour: SensorColour | None = None,
                        p0_var: Tensor | None = None) -> float:
    """``L = sum_k log p(y^k; th, Q, R)`` (module docstring) in nats per demo frame, for a
    given model and noise (``colour``: with coloured sensor errors, as
    :func:`fit_model_to_demos` learned them): ``passes`` linearisations of the extended
    smoother from the recorded states. ``p0_var``: the first frame's prior variance (a
    fit's ``DemoModelFit.p0_var``, so that L is the fit's own); None: 100 times the
    sensor's whole variance (the white part plus the coloured part's stationary one)."""
    lengths = torch.as_tensor(lengths).long()
    _check(state, action, lengths, model)
    d = _Demos(model, state, action, lengths, dt)
    q, r = q_std**2, r_std**2
    p0 = p0_var if p0_var is not None else _prior_var(r if colour is None else r + colour.std**2)
    nominal = d.y
    for _ in range(passes):
        post = _estep(d, nominal, q, r, p0, colour=colour)
        nominal = torch.stack([_advance(nominal[k], post[k][0], d.lengths[k]) for k in range(len(d.lengths))])
    return sum(p[4] for p in post) / sum(d.lengths)


def _advance(nom_k: Tensor, mean: Tensor, N: int) -> Tensor:
    x = boxplus(nom_k[:N], mean)
    return torch.cat((x, x[-1:].expand(nom_k.shape[0] - N, -1)), 0)


def _gauss_newton_scale(d: _Demos, nominal: Tensor, q: Tensor, theta: Tensor, frames: int) -> Tensor | None:
    """``S`` with ``S S^T = H^-1``, ``H`` the Gauss-Newton matrix of ``-G / frames`` in th:
    ``H = sum_{k,t} J_kt^T Q^-1 J_kt / frames``, ``J_kt = d (f_th(xbar^k_t) [-] f_th0(xbar^k_t)) / d th``
    (12 x P per transition, by forward differences of the step in each parameter). With
    th = th0 + S phi, L-BFGS sees an objective whose Hessian in phi is about I: the crude
    model's parameters differ in scale by 10^3 (a rate damping against a control gain), and
    on a problem that ill-conditioned 10 L-BFGS iterations per M-step moved th by 1e-3
    where the likelihood's maximum was 0.1 away (README "model learning"). None if H is not
    positive definite (a parameter the demos do not excite)."""
    with torch.no_grad():
        xs = nominal[:, :-1]
        valid = torch.arange(xs.shape[1], device=xs.device)[None] < torch.tensor(d.lengths, device=xs.device)[:, None] - 1
        f0 = d.model.step(xs, d.u, d.dt)
        base = theta.detach().clone()
        cols = []
        # the relative step: 1e-6, or sqrt(eps) where that is larger (float32); the step is
        # near linear in th, so a larger step costs nothing and keeps f's rounding small
        rel = max(1e-6, torch.finfo(base.dtype).eps ** 0.5)
        for i in range(base.numel()):
            h = rel * max(abs(float(base[i])), 1.0)
            theta.copy_(base)
            theta[i] += h
            cols.append(boxminus(d.model.step(xs, d.u, d.dt), f0)[valid] / h)  # (M, 12)
        theta.copy_(base)
        Jm = torch.stack(cols, -1)  # (M, 12, P)
        H = torch.einsum("mip,i,miq->pq", Jm, 1.0 / q, Jm) / frames
        L, info = torch.linalg.cholesky_ex(H)
        if int(info) != 0:
            return None
        eye = torch.eye(H.shape[0], dtype=H.dtype, device=H.device)
        return torch.linalg.solve_triangular(L.mT, eye, upper=True)  # L^-T: (L^-T)(L^-T)^T = H^-1


def _prior_var(r: Tensor) -> Tensor:
    """P0: the first frame's state is known to 10x the sensor's std (weakly informative)."""
    return 100.0 * r


def _initial_noise(d: _Demos) -> tuple[Tensor, Tensor]:
    """Starting (q, r): r from the one-step residuals' spread, split equally between
    process and sensor noise (EM then separates them)."""
    with torch.no_grad():
        pred = d.model.step(d.y[:, :-1], d.u, d.dt)
        e = boxminus(d.y[:, 1:], pred)
        valid = torch.arange(e.shape[1], device=e.device)[None] < torch.tensor(d.lengths, device=e.device)[:, None] - 1
        v = (e[valid] ** 2).mean(0)
    return 0.5 * v, 0.25 * v


def fit_model_to_demos(
    model: DynamicsModel,
    state: Tensor,
    action: Tensor,
    lengths: Tensor,
    dt: float,
    iterations: int = 20,
    model_iters: int = 10,
    tol: float = 1e-6,
    noise_floor: float = 1e-10,
    joint_noise: bool = True,
    callback=None,
    score=None,
    score_tol: float = SCORE_TOL,
    patience: int = 3,
    precondition: bool = True,
    sensor_colour: bool = False,
) -> DemoModelFit:
    """EM on the demos as flights (module docstring): ``model``'s trainable parameters
    (e.g. ``CrudeModel(learnable=True)``) are updated in place, from where they are.

    Args:
        state: (K, N, nx) recorded states (padded past ``lengths``); action (K, N, 4).
        lengths: (K,) frames per demo, >= 3 each. dt: frame period (s).
        iterations: EM iterations at most; ``model_iters``: L-BFGS iterations per M-step.
        tol: stop when L (per frame) changes by less than ``tol`` relative.
        noise_floor: floor of every q_i and r_i (variance).
        joint_noise: the L-BFGS step also moves ``log q, log r`` on L_lin (module
            docstring); without it only th, and (q, r) by the EM step alone.
        callback: ``callback(iteration, fit)`` after every iteration (progress).
        score: ``score(model) -> float``, lower is better (train.py: the log of the
            geometric-mean 1 s prediction error on the demos), evaluated at the start and
            after every iteration: a guard, not the estimator. The parameters returned
            are the last iterate whose score is within ``score_tol`` of the start's (the
            start itself if none is, ``fit.kept``). Why: the likelihood of a model with
            white process noise is the consistent estimator when the model's form is
            right (the quiet simulator: closer to the truth than least squares, with the
            same prediction), but where the model lacks physics the data has, its maximum
            can predict worse than where it started (the full simulator's flips: 1.38
            against 1.23 m; README "model learning"). None: the last iterate.
        score_tol: how much worse than the start an iterate may score and still count
            (0.05, about 5 % in the geometric-mean error: where the likelihood is right,
            the quiet simulator's flips, and on the foreign racetrack the iterates' 1 s
            scores swing by up to 4 % and 3 % about the start's; on the full
            simulator's flips, which the crude form cannot fit, they are 8-18 % worse).
        patience: with ``score``, stop after this many iterations in a row that do not
            count (early stopping).
        precondition: the crude model's parameter vector ``theta`` (alone, or with a
            residual's weights, which are not preconditioned): L-BFGS runs on ``phi``,
            ``th = th_it + S phi``, ``S S^T`` the inverse
            Gauss-Newton matrix of the process term at the iteration's nominal
            (:func:`_gauss_newton_scale`); the same maximum, reached in fewer steps.
        sensor_colour: model each sensor channel's error as an AR(1) process under a
            white part (:class:`SensorColour`, learned by EM with the rest; the smoother
            then runs on 2n tangent entries). Why: with white sensor noise in the model,
            errors correlated over 0.3-1 s (the simulator's, a GPS's) bias th (README
            "model learning").
    """
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError(f"model learning: the dynamics model {type(model).__name__} has no trainable parameters "
                         "(for the crude model: CrudeModel(learnable=True))")  # fmt: skip
    if iterations < 1 or model_iters < 1:
        raise ValueError(f"model learning: iterations and model_iters must be >= 1, got {iterations}, {model_iters}")
    lengths = torch.as_tensor(lengths, device=state.device).long()
    _check(state, action, lengths, model)
    d = _Demos(model, state.detach(), action.detach(), lengths, dt)
    q, r = _initial_noise(d)
    q, r = q.clamp(min=noise_floor), r.clamp(min=noise_floor)
    p0 = _prior_var(r)
    colour = r_floor = None
    if sensor_colour:
        # start: half of the sensor's share of the one-step residual white, half an AR(1)
        # of 0.5 s, whose increments e_{t+1} - e_t (variance 2 (1 - phi) var e) carry it
        phi0 = torch.full_like(r, math.exp(-d.dt / 0.5))
        var_e = 0.5 * r / (2 * (1 - phi0))
        # e_0's prior variance, fixed (so that the (phi, s) M-step is exact)
        colour = SensorColour(phi0, var_e * (1 - phi0**2), d.dt, e0=10.0 * var_e)
        r_floor = 1e-3 * r  # a white part of at least 3 % of the start's sensor std keeps J_z finite
        r = 0.5 * r
    nominal = d.y
    frames = sum(d.lengths)
    trans = frames - len(d.lengths)
    out = DemoModelFit({}, q, r)
    # the parameter vector preconditioned: the crude model's th (also inside a residual model)
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    pi = next((i for i, (n, p) in enumerate(zip(names, params)) if n == "theta" and p.ndim == 1 and p.numel() <= 64), None)
    pi = pi if precondition else None
    best = None
    if score is not None:
        with torch.no_grad():
            out.scores.append(float(score(model)))
        best = (0, [p.detach().clone() for p in params], q, r, colour)
    for it in range(iterations):
        post = _estep(d, nominal, q, r, p0, colour=colour)
        if it == 0:  # relinearise once at the smoothed states before the first M-step
            nominal = torch.stack([_advance(nominal[k], post[k][0], N) for k, N in enumerate(d.lengths)])
            post = _estep(d, nominal, q, r, p0, colour=colour)
        L = sum(p[4] for p in post) / frames
        out.log_likelihood.append(L)
        # ---- th (and log q, log r with joint_noise): L-BFGS on L_lin (ECME), Fisher's identity for the gradient
        saved = [p.detach().clone() for p in params]
        before = L
        logq, logr = q.log().requires_grad_(joint_noise), r.log().requires_grad_(joint_noise)
        S = _gauss_newton_scale(d, nominal, q, params[pi], frames) if pi is not None else None
        # th = th_it + S phi (S None: th itself); L-BFGS moves phi, the gradient is S^T dL/dth
        phi = params[pi].new_zeros(params[pi].numel(), requires_grad=True) if S is not None else None
        th0 = saved[pi] if pi is not None else None
        moved = [phi] + [p for j, p in enumerate(params) if j != pi] if S is not None else params
        noise = [logq, logr] if joint_noise else []
        if colour is not None and joint_noise:  # the AR(1) sensor errors too, as logit phi and log s
            lphi = torch.logit(colour.phi.clamp(1e-6, 0.999)).requires_grad_(True)
            ls = colour.s.log().requires_grad_(True)
            noise += [lphi, ls]

        def colour_of(detach: bool) -> SensorColour | None:
            if colour is None or not joint_noise:
                return colour
            ph, sv = torch.sigmoid(lphi).clamp(max=0.999), ls.exp()
            return SensorColour(ph.detach() if detach else ph, sv.detach() if detach else sv, colour.dt, colour.e0)

        opt = torch.optim.LBFGS(moved + noise, lr=1.0, max_iter=model_iters,
                                line_search_fn="strong_wolfe")  # fmt: skip

        def closure():
            if S is not None:
                with torch.no_grad():
                    params[pi].copy_(th0 + S @ phi)
            q_, r_ = logq.exp(), logr.exp()
            dyn = d.linearize(nominal, q_)  # with grad in th (and q)
            post_c = _estep(d, nominal, q_.detach(), r_.detach(), p0, dyn, colour_of(True))  # the posterior at the current values
            opt.zero_grad()
            for p in params:
                p.grad = None
            G = _process_term(d, dyn, q_, post_c)[0]
            if joint_noise:
                G = G - 0.5 * trans * logq.sum() + _observation_term(d, r_, post_c)
                if colour is not None:
                    G = G + _colour_term(post_c, colour_of(False))
            (-G / frames).backward()  # d L_lin / d th = d G / d th at q = p(dx | y; th) (Fisher)
            if S is not None:
                phi.grad = S.mT @ params[pi].grad
            return torch.tensor(-sum(p[4] for p in post_c) / frames)

        opt.step(closure)
        if S is not None:
            with torch.no_grad():
                params[pi].copy_(th0 + S @ phi.detach())
        with torch.no_grad():
            q1 = logq.detach().exp().clamp(min=noise_floor)
            r1 = logr.detach().exp().clamp(min=noise_floor)
            if r_floor is not None:
                r1 = torch.maximum(r1, r_floor)
            colour1 = colour_of(True)
            if colour1 is not None:
                colour1 = SensorColour(colour1.phi, colour1.s.clamp(min=noise_floor), colour1.dt, colour1.e0)
            dyn = d.linearize(nominal, q1)
            post = _estep(d, nominal, q1, r1, p0, dyn, colour1)
            after = sum(p[4] for p in post) / frames
            if not (math.isfinite(after) and after >= before):
                for p, s in zip(params, saved):
                    p.copy_(s)
                dyn = d.linearize(nominal, q)
                post = _estep(d, nominal, q, r, p0, dyn, colour)
                after = before
            else:
                q, r, colour = q1, r1, colour1
            for p in params:
                p.grad = None
            out.model_objective.append({"before": before, "after": after})
            # ---- Q, R in closed form at the new th
            W = _process_term(d, dyn, q, post)[1]
            q = (torch.diagonal(W) / trans).clamp(min=noise_floor)
            rs = sum(p[5] for p in post)
            r = (rs / frames).clamp(min=noise_floor)
            if colour is not None:
                r = torch.maximum(r, r_floor)
                colour = _colour_step(post, colour, noise_floor)
            else:
                p0 = _prior_var(r)
            nominal = torch.stack([_advance(nominal[k], post[k][0], N) for k, N in enumerate(d.lengths)])
        out.iterations = it + 1
        if score is not None:
            with torch.no_grad():
                out.scores.append(float(score(model)))
            if out.scores[-1] <= out.scores[0] + score_tol:
                best = (it + 1, [p.detach().clone() for p in params], q, r, colour)
        if callback is not None:
            callback(it, out)
        if score is not None and it + 1 - best[0] >= patience:
            break
        if len(out.log_likelihood) >= 2 and abs(out.log_likelihood[-1] - out.log_likelihood[-2]) < tol * max(1.0, abs(out.log_likelihood[-2])):
            out.converged = True
            break
    if best is not None:
        out.kept = best[0]
        with torch.no_grad():
            for p, s in zip(params, best[1]):
                p.copy_(s)
        q, r, colour = best[2], best[3], best[4]
    out.q_std, out.r_std = q.sqrt(), r.sqrt()
    out.colour = colour
    out.p0_var = p0
    out.params = {k: float(v) for k, v in model.params.items()} if hasattr(model, "params") else {}
    return out
