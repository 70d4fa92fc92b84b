"""Trajectory learning: the alternation of paper section 3.

One iteration::

    1. E-step (tau fixed): linearise the dynamics and observations around the current
       trajectory estimate zbar and smooth:  p(dz | y, rho, gamma; tau, Sigma)  (the
       iterated extended smoother of :mod:`.extended`,
       :func:`~.extended.extended_smoother_information`, on the augmented state z as one
       manifold vector: ``active`` = the state, control and bias entries, ``curved`` =
       the attitude; on the first iteration relinearise a few times). On a CPU the
       observations go into the smoother in information form (J_t, h_t:
       kalman.information_smoother); elsewhere J_t is compressed to rows by an
       eigendecomposition (observations.compress_information) for the parallel smoother
       (config ``smoother``). A failed factorisation (the smoother's ``ok``, recorded in
       every history record as ``smoother_ok``) raises a RuntimeError;
    2. M-step: closed-form Sigma^(z), Sigma^(u), Sigma^(beta), Sigma^(delta), Sigma^(y)
       from the smoothed moments (:mod:`.mstep`, with the noise map D_t of the
       attitude); zbar <- zbar [+] E[dz];
    3. alignment: tau^k = argmax_tau log P(y^k | z, tau) + log P(tau; d^k) by dynamic
       programming against the new mean (the paper's approximation: z fixed at its
       mean), or the soft-DTW posterior; d^k in closed form.
       The hard step evaluates the cost only on a band around the previous tau
       (memory K x N x W, not K x N x T): +- band x T on the first step, then 4x the
       last step's largest move (at least band_min x T), doubled and redone whenever
       the best path touches the band's edge (:func:`~.alignment_step.hard_alignment_step`).

The objective reported per iteration is ``log P(y, rho, gamma; tau, Sigma, d)`` of the
linearised model (the smoother's marginal log-likelihood plus ``sum log d``), the
quantity of eq. (11) that the alternation ascends.
"""

from __future__ import annotations

import copy
import math
import time
from typing import Callable

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel
from ..state import boxminus, boxplus, retraction_jacobian, step_residual_rows
from .alignment import estimate_step_probs, soft_alignment_posterior
from .alignment_step import alignment_cost, alignment_view, hard_alignment_step, monotone_round
from .extended import InformationObservations, extended_smoother_information
from .model_learning import SCORE_TOL, demo_log_likelihood, fit_model_to_demos
from .mstep import demo_noise_scales, demo_second_moments, noise_blocks, observation_second_moment, process_second_moment, tie_process_noise
from .observations import build_observations, demo_fit, observed_bias, slots_from_occupancy, slots_from_tau
from .trajectory import (
    OBS_DIM,
    HiddenTrajectory,
    Layout,
    LearnedTrajectory,
    TrajectoryLearningConfig,
    hidden_steps,
    initial_alignment,
    initial_hidden,
)

__all__ = ["learn_trajectory"]


# --------------------------------------------------------------------------- z as one manifold vector
# The extended smoother sees z_t as the vector x_t = (s_t (13), u_t, beta_t, delta^1_t ..
# delta^K_t), tangent (ds (12), du, dbeta, ddelta): boxplus on the state, addition on
# the rest (Layout's tangent order).


def pack(z: HiddenTrajectory, layout: Layout) -> Tensor:
    """``(T, 13 + n - 12)`` vector form of ``z``."""
    parts = [z.state, z.action]
    if layout.bias:
        parts.append(z.bias)
    if layout.drift:
        parts.append(z.drift.transpose(0, 1).reshape(z.state.shape[0], -1))
    return torch.cat(parts, -1)


def unpack(x: Tensor, layout: Layout, like: HiddenTrajectory | None = None) -> HiddenTrajectory:
    """Inverse of :func:`pack` (blocks that ``layout`` leaves out are taken from ``like``,
    zeros without it)."""
    T = x.shape[0]
    bias = x[:, 17:23] if layout.bias else (like.bias if like is not None else x.new_zeros(T, 6))
    o = 17 + (6 if layout.bias else 0)
    if layout.drift:
        drift = x[:, o:].reshape(T, layout.n_demos, 3).transpose(0, 1)
    else:
        drift = like.drift if like is not None else x.new_zeros(layout.n_demos, T, 3)
    return HiddenTrajectory(x[:, :13], x[:, 13:17], bias, drift)


def z_boxplus(x: Tensor, d: Tensor) -> Tensor:
    return torch.cat((boxplus(x[..., :13], d[..., :12]), x[..., 13:] + d[..., 12:]), -1)


def z_boxminus(a: Tensor, b: Tensor) -> Tensor:
    return torch.cat((boxminus(a[..., :13], b[..., :13]), a[..., 13:] - b[..., 13:]), -1)


def _carried(layout: Layout, drift_mean: Tensor | None) -> Callable[[Tensor], Tensor]:
    """The blocks after the state, one step on: controls and bias unchanged, the drift
    ``a delta_t + (1 - a) mu^k`` (``a = layout.drift_decay``, mu ``(K, 3)`` each demo's
    mean drift, 0 when None)."""
    a = float(layout.drift_decay)
    d0 = 13 + layout.base - 12  # the drift's first entry in the 13 + ... vector
    if a == 1.0 or not layout.drift:
        return lambda x: x[..., 13:]

    def rest(x: Tensor) -> Tensor:
        d = a * x[..., d0:]
        if drift_mean is not None:
            d = d + (1.0 - a) * drift_mean.reshape(-1).to(x.dtype)
        return torch.cat((x[..., 13:d0], d), -1)

    return rest


def z_dynamics(model: DynamicsModel, layout: Layout, dt: float, drift_mean: Tensor | None = None) -> Callable[[Tensor, Tensor], Tensor]:
    """``f(x_t, t)`` of the augmented vector: ``s_{t+1} = f(s_t, u_t) (+ beta_t)`` (eqs.
    5-7), controls and bias carried unchanged (random walks), the drift ``a delta^k_t +
    (1 - a) mu^k`` (``a = layout.drift_decay``; 1, a random walk, is the paper's eq. 9;
    ``drift_mean`` mu (K, 3), read at every call, so EM may update it in place)."""
    rest = _carried(layout, drift_mean)

    def f(x: Tensor, t: Tensor) -> Tensor:
        b = x[..., 17:23] if layout.bias else None
        return torch.cat((model.step(x[..., :13], x[..., 13:17], dt, t, b), rest(x)), -1)

    return f


ATTITUDE = slice(6, 9)  # the tangent entries where boxplus is not addition


def z_jacobian(model: DynamicsModel, layout: Layout, dt: float, drift_mean: Tensor | None = None):
    """The ``jacobian`` hook of :func:`~.extended.linearize_dynamics` for
    :func:`z_dynamics`: the same ``(f(x_a), r0, E_a)`` from the block structure of
    z and the crude model's native central differences, or None where those cannot
    run (no native code, autograd on the parameters, not a 13-state crude model, or a
    device other than the CPU): then the forward-mode code runs.

    With x_a = zbar_t, x_b = zbar_{t+1}, y = f(s_a [+] ds, u_a + du, beta_a + dbeta)
    and its step e = y [-] f(s_a, u_a, beta_a) ~ A ds + B du + G dbeta (the native
    differences, :meth:`~heli_torch.dynamics.fast.CrudeKernel.linearize_fd`), the residual
    r = x_b [-] f(x_a [+] d) has, in the first ``active`` columns:

        state rows:  position, velocity, rates  -[A B G];
                     attitude  M [A B G]_att,  M = d/de log((q_f exp(e))^-1 q_b) at 0
        control and bias rows: -I on their own columns (random walks), drift rows -a I
                     (``carry``; only the 12 state rows are returned),

    with phi = log(q_f^-1 q_b), the SO(3) Jacobian ``M = -J_l^{-1}(phi)``
    (:func:`heli_torch.state.step_residual_rows`; D_c, the inverse right Jacobian,
    comes from :func:`heli_torch.state.retraction_jacobian`). The generic path differentiates the whole
    augmented step in 22 directions by forward mode: ~10x slower on the airshow."""
    from ..dynamics.fast import fast_kernel

    f_rest = _carried(layout, drift_mean)

    def jac(x_a: Tensor, x_b: Tensor, t: Tensor):
        if x_a.ndim != 2 or x_a.device.type != "cpu" or model.state_dim != 13:
            return None
        kern = fast_kernel(model, x_a.dtype, x_a.device)
        if kern is None or kern.time_varying and t is None:
            return None
        s_a = x_a[:, :13].contiguous()
        bias = x_a[:, 17:23].contiguous() if layout.bias else None
        lin = kern.linearize_fd(s_a, x_a[:, 13:17].contiguous(), dt, t, bias)
        if lin is None:
            return None
        fs, A, Bm = lin[:3]
        ABG = torch.cat((A, Bm) if bias is None else (A, Bm, lin[3]), -1)  # (T-1, 12, k)
        fa = torch.cat((fs, f_rest(x_a)), -1)
        r0 = z_boxminus(x_b, fa)
        Es = step_residual_rows(ABG, r0[:, ATTITUDE])  # r0's attitude: log(q_f^-1 q_b)
        if not torch.isfinite(Es).all():  # |phi| = pi exactly
            return None
        return fa, r0, Es  # the state rows; the rest of z are random walks

    return jac

# old private names (benchmarks/bench_trajectory.py imports the first)
_hard_alignment_step = hard_alignment_step
_alignment_view = alignment_view
_monotone_round = monotone_round


def _diag_var(v, dtype, device) -> Tensor:
    return torch.as_tensor(v, dtype=dtype, device=device).reshape(-1) ** 2


def _check_inputs(state: Tensor, action: Tensor, lengths: Tensor) -> None:
    if state.ndim != 3 or state.shape[-1] != 13:
        raise ValueError(f"learn_trajectory: state must be (K, N, 13), got {tuple(state.shape)}")
    if action.shape[:2] != state.shape[:2] or action.shape[-1] != 4:
        raise ValueError(f"learn_trajectory: action must be (K, N, 4) matching state, got {tuple(action.shape)}")
    if lengths.shape != (state.shape[0],):
        raise ValueError(f"learn_trajectory: lengths must be (K,), got {tuple(lengths.shape)}")
    if (lengths < 2).any():
        bad = (lengths < 2).nonzero().flatten().tolist()
        raise ValueError(f"learn_trajectory: demos {bad} have fewer than 2 frames")


def learn_trajectory(
    state: Tensor,
    action: Tensor,
    lengths: Tensor,
    dt: float,
    model: DynamicsModel | None = None,
    config: TrajectoryLearningConfig | None = None,
    callback: Callable[[int, dict], None] | None = None,
    resume: dict | None = None,
) -> LearnedTrajectory:
    """Learn the intended trajectory from K demonstrations.

    Args:
        state: (K, N_max, 13) demo states (padded), the recordings' estimator output.
        action: (K, N_max, 4) demo controls, ``action[j]`` held from frame j to j+1.
        lengths: (K,) frames per demo.
        dt: demo frame period (s).
        model: the dynamics f (any :class:`DynamicsModel`; the crude model by default).
        config: options, :class:`TrajectoryLearningConfig`.
        callback: ``callback(iteration, record)`` after every iteration (progress bars,
            TensorBoard, checkpoints); the record holds the objective, the current
            estimates and ``record["checkpoint"]``, a dict of tensors that ``resume``
            accepts to continue from that iteration.
        resume: a checkpoint dict from a previous run on the same demos.

    Returns:
        :class:`LearnedTrajectory` with the hidden trajectory at ``dt / factor``.
    """
    from ..dynamics.crude import CrudeModel

    cfg = config or TrajectoryLearningConfig()
    dtype = cfg.dtype
    dev = state.device
    state = state.to(dtype)
    action = action.to(dtype)
    lengths = torch.as_tensor(lengths, device=dev).long()
    _check_inputs(state, action, lengths)
    model = model if model is not None else CrudeModel(dtype=dtype).to(dev)
    if getattr(model, "state_dim", 13) != 13:  # the hidden state is the 13-state layout (Layout.base)
        raise ValueError(f"learn_trajectory: the model must be a 13-state one, got state_dim {model.state_dim} "
                         f"({type(model).__name__}; a rotor-speed model cannot carry a hidden trajectory here)")
    timings = {"linearize": 0.0, "observations": 0.0, "smoother": 0.0, "mstep": 0.0, "alignment": 0.0}
    t_start = time.perf_counter()

    K, N, _ = state.shape
    mask = torch.arange(N, device=dev)[None] < lengths[:, None]
    T = hidden_steps(lengths, cfg.factor)
    dt_h = dt / cfg.factor
    S = cfg.max_step
    if (lengths > T).any():
        raise ValueError(f"learn_trajectory: demos longer than the hidden trajectory T={T}; raise factor")
    # the drift's decay per hidden step (1: the paper's random walk; cfg.drift_tau)
    decay = 1.0 if cfg.drift_tau is None else math.exp(-dt_h / cfg.drift_tau)
    layout = Layout(K, cfg.bias, cfg.drift, decay)
    carry = layout.carry(dtype, dev)

    model_objective = None
    if cfg.learn_model:  # the model step: maximum likelihood of the demos as flights (model_learning)
        t0 = time.perf_counter()
        model_objective = _learn_model(model, state, action, lengths, dt, cfg)
        timings["model"] = time.perf_counter() - t0
    with torch.no_grad():
        gamma = observed_bias(model, state, action, dt, mask) if cfg.bias else state.new_zeros(K, N, 6)
    tau = initial_alignment(lengths, T, N)
    d0 = torch.as_tensor(cfg.init_step_probs if cfg.init_step_probs is not None else [1.0 / S] * S, dtype=dtype, device=dev)
    if d0.shape != (S,) or (d0 <= 0).any():
        raise ValueError(f"init_step_probs must be {S} positive numbers, got {d0.tolist()}")
    log_d = torch.log(d0 / d0.sum()).expand(K, S).clone()
    z = initial_hidden(state, action, gamma, tau, lengths, T, layout)
    z_init0 = HiddenTrajectory(z.state[:1].clone(), z.action[:1].clone(), z.bias[:1].clone(), z.drift[:, :1].clone())

    # noise covariances (variances on the diagonal)
    q_diag = [_diag_var(cfg.sigma_state, dtype, dev), _diag_var([cfg.sigma_control] * 4, dtype, dev)]
    if cfg.bias:
        q_diag.append(_diag_var(cfg.sigma_bias, dtype, dev))
    if cfg.drift:
        sigma_drift = cfg.sigma_drift if cfg.drift_rate is None else cfg.drift_rate * math.sqrt(dt_h)
        if decay < 1.0:  # the exact step of d delta = -delta / tau dt + drift_rate dW: same rate, spread rate sqrt(tau / 2)
            sigma_drift *= math.sqrt((1.0 - decay**2) * cfg.drift_tau / 2.0 / dt_h)
        q_diag.append(_diag_var([sigma_drift] * 3 * K, dtype, dev))
    Q = torch.diag(torch.cat(q_diag))
    rows = OBS_DIM if cfg.bias else 16
    r_diag = [_diag_var(cfg.sigma_obs_state, dtype, dev), _diag_var([cfg.sigma_obs_control] * 4, dtype, dev)]
    if cfg.bias:
        r_diag.append(_diag_var(cfg.sigma_obs_bias, dtype, dev))
    Sigma_y = torch.diag(torch.cat(r_diag))
    floors = {
        "state": torch.diagonal(Q)[layout.S] * cfg.noise_floor,
        "control": torch.diagonal(Q)[layout.U] * cfg.noise_floor,
    }
    if cfg.bias:
        floors["bias"] = torch.diagonal(Q)[layout.B] * cfg.noise_floor
    if cfg.drift:
        floors["drift"] = torch.diagonal(Q)[layout.D(0)] * cfg.noise_floor
    y_floor = torch.diagonal(Sigma_y) * cfg.noise_floor
    # the drift's first value: N(0, prior_drift^2); for a drift that reverts, no wider than
    # its stationary spread about mu (drift_rate^2 tau / 2), else a start far from mu and
    # its decay toward mu are free motion that a trend in the demos' positions exploits
    prior_drift_var = cfg.prior_drift**2
    if cfg.drift and decay < 1.0:
        prior_drift_var = min(prior_drift_var, float(torch.diagonal(Q)[layout.D(0)][0]) / (1.0 - decay**2))
    P0 = torch.diag(
        torch.cat(
            [
                torch.full((16,), cfg.prior_state**2, dtype=dtype, device=dev),
                torch.full((6 if cfg.bias else 0,), cfg.prior_bias**2, dtype=dtype, device=dev),
                torch.full((3 * K if cfg.drift else 0,), prior_drift_var, dtype=dtype, device=dev),
            ]
        )
    )
    times = torch.arange(T, device=dev, dtype=dtype) * dt_h
    priors = _resolve_priors(cfg.priors, times, state, tau, dt_h)

    per_demo = cfg.demo_noise == "per_demo"
    scale = state.new_ones(K)  # s_k of Sigma^(y)_k = s_k Sigma^(y) (1 unless demo_noise="per_demo")
    objective: list[float] = []
    history: list[dict] = []
    start_it = 0
    if resume is not None:
        if resume.get("T") != T or resume.get("K") != K:
            raise ValueError(f"resume: checkpoint is for K={resume.get('K')}, T={resume.get('T')}; these demos give K={K}, T={T}")
        z = HiddenTrajectory(*(resume["z"][k].to(state) for k in ("state", "action", "bias", "drift")))
        tau, log_d, Q, Sigma_y = (resume[k].to(dev) for k in ("tau", "log_d", "Q", "Sigma_y"))
        scale = resume.get("demo_scale", scale).to(scale)
        objective, history = list(resume["objective"]), list(resume["history"])
        start_it = cfg.max_iters if resume.get("converged") else int(resume["iteration"]) + 1
    band = None if cfg.band is None else max(int(round(cfg.band * T)), 2 * S)
    band_min = None if band is None else min(band, max(int(round(cfg.band_min * T)), 8 * S))
    band_now = band
    occupancy = None
    sm = None
    er = None
    if cfg.smoother not in ("auto", "information", "parallel"):
        raise ValueError(f"smoother must be 'auto', 'information' or 'parallel', got {cfg.smoother!r}")
    use_info = cfg.smoother == "information" or (cfg.smoother == "auto" and dev.type == "cpu")
    method = "information" if use_info else "parallel"
    drift_mean = state.new_zeros(K, 3)  # mu^k of a drift that reverts (M-step below)
    if resume is not None and "drift_mean" in resume:
        drift_mean.copy_(resume["drift_mean"])
    f_z = z_dynamics(model, layout, dt_h, drift_mean)
    # the E-step's smoother outputs in two reused buffers (EM keeps only its latest result)
    from ._kalman_native import SmootherWorkspace

    workspace = SmootherWorkspace() if use_info else None
    fallbacks: list[bool] = []  # set by an E-step whose parallel smoother was redone by the information one
    z_jac = z_jacobian(model, layout, dt_h, drift_mean)
    x_init0 = pack(z_init0, layout)[0]

    def e_step(z: HiddenTrajectory, slots, passes: int = 1):
        """``passes`` linearisations of the extended smoother from ``z`` (Q and Sigma_y
        are read from the enclosing loop's current values):
        ``(ExtendedSmootherResult, Observations of the last pass)``."""
        L_y = torch.linalg.cholesky(Sigma_y)

        def observe(x: Tensor) -> InformationObservations:
            o = build_observations(unpack(x, layout, z), slots, layout, L_y, priors)
            return InformationObservations(o.J, o.h, o.yy, o.rows.sum(), o.logdet_R, o)

        def run(how: str):
            with torch.no_grad():  # EM's own passes are not differentiated (learning.py is)
                return extended_smoother_information(
                    f_z, observe, x_init0, P0, Q[None], pack(z, layout), boxplus=z_boxplus, boxminus=z_boxminus,
                    iterations=passes, tol=0.0, active=layout.base, curved=ATTITUDE, method=how, timings=timings,
                    jacobian=z_jac, retraction_jacobian=retraction_jacobian, workspace=workspace, carry=carry,
                )  # fmt: skip

        r = run(method)
        if method == "parallel" and not bool(r.ok):
            # The parallel scan works in covariance form, and in float32 its combined
            # covariances can lose positive definiteness (filtered covariances with
            # eigenvalues of -4 against +5 on a 3 s synthetic flight, iteration 2); the
            # information form factorises I + U J U^T, positive definite by construction.
            # So the E-step is recovered by the sequential information smoother, and the
            # iteration's record says so (``smoother_fallback``).
            r = run("information")
            fallbacks.append(True)
        return r, r.observations.extra

    for it in range(start_it, cfg.max_iters):
        # ---------------- E-step at fixed alignment (iterated linearisation)
        slots = (
            slots_from_tau(state, action, gamma, tau, T)
            if occupancy is None
            else slots_from_occupancy(state, action, gamma, occupancy)
        )
        if per_demo:
            slots.w = slots.w / scale[None, :]
        passes = 1 + (cfg.relinearize_first if it == 0 else 0)
        fallbacks.clear()
        er, obs = e_step(z, slots, passes)
        fell_back = bool(fallbacks)
        _check_smoother(er, it)
        sm, dyn = er.linear, er.dynamics
        z_lin = unpack(er.nominal, layout, z)  # the last linearisation point
        loglik = float(er.log_likelihood)
        # ---------------- M-step
        t0 = time.perf_counter()
        if cfg.learn_noise:
            Sq = process_second_moment(dyn.F, dyn.c, sm.mean, sm.cov, sm.cross_cov, dyn_rows=layout.S.stop, D=dyn.D,
                                       curved=dyn.curved, dyn_cols=layout.base)  # fmt: skip
            Q_new = tie_process_noise(Sq, T - 1, layout, cfg.covariance == "full", floors)
            if layout.drift and not cfg.learn_drift_noise:
                for k in range(K):
                    Q_new[layout.D(k), layout.D(k)] = Q[layout.D(k), layout.D(k)]
            Q = Q_new
            Sk = demo_second_moments(obs, sm.mean, sm.cov, rows, K)  # per demo, shared by both M-steps below
            Sy, cnt = observation_second_moment(obs, sm.mean, sm.cov, rows, scale if per_demo else None, moments=Sk)
            Sy = Sy / cnt.clamp(min=1)
            Sy = 0.5 * (Sy + Sy.T)
            if cfg.covariance != "full":
                Sy = torch.diag(torch.diagonal(Sy))
            Sigma_y = Sy + torch.diag((y_floor - torch.diagonal(Sy)).clamp(min=0))
            if per_demo:
                scale = demo_noise_scales(obs, sm.mean, sm.cov, Sigma_y, scale, rows, moments=Sk)
        z = z_lin.boxplus(sm.mean, layout)
        if layout.drift and decay < 1.0:
            # mu^k: the time average of demo k's drift (posterior mean; the drift is linear
            # in z). Deviation from the M-step's maximiser, sum_t E[delta_{t+1} - a
            # delta_t] / ((1 - a)(T - 1)) = mean_t delta_t + (delta_T - delta_0) /
            # ((1 - a)(T - 1)): for tau near the flight's length (1 - a)(T - 1) ~ 1, and
            # the end-to-end change then moves mu by its own size at every iteration
            # (airshow, tau 120 s: 3.42 m against 2.75 with the random walk).
            # Centred over the demos: a common offset of every demo cannot be told from
            # the trajectory's position, and left in mu it runs away (a decay toward mu is
            # free motion, so each iteration's drifts start further from it).
            dbar = z.drift.mean(1)
            drift_mean.copy_(dbar - dbar.mean(0))
        timings["mstep"] += time.perf_counter() - t0
        # ---------------- alignment step and closed-form d
        t0 = time.perf_counter()
        log_d_term = _log_d_term(tau, lengths, log_d) if occupancy is None else float("nan")
        z_al, var_al = alignment_view(z, torch.diagonal(Sigma_y), Q, layout, cfg.alignment_drift, state, tau)
        if cfg.alignment == "hard":
            res = hard_alignment_step(z_al, state, action, gamma, var_al, layout, tau, log_d, lengths, band_now, 1.0 / scale)
            changed = int((res.tau != tau).sum())
            if band is not None and cfg.band_adapt:
                # next band: a margin around this step's largest move (the touch test widens it if needed)
                move = int((res.tau - tau).abs().max()) if changed else 0
                band_now = min(band, max(band_min, 4 * move))
            tau = res.tau
            log_d = estimate_step_probs(tau, lengths, num_steps=S).to(dtype)
        elif cfg.alignment == "soft":
            C = alignment_cost(z_al, state, action, gamma, var_al, layout) / scale[:, None, None]
            center = tau.clamp(min=0)
            post = soft_alignment_posterior(C, log_d, lengths, gamma=cfg.gamma, start="fixed", end="fixed", band=band, band_center=center)
            occupancy = post.occupancy
            new_tau = monotone_round(post.tau_mean, lengths, T)
            changed = int((new_tau != tau).sum())
            tau = new_tau
            log_d = estimate_step_probs(post.step_counts, num_steps=S).to(dtype)
        else:
            raise ValueError(f"alignment must be 'hard' or 'soft', got {cfg.alignment!r}")
        timings["alignment"] += time.perf_counter() - t0
        obj = loglik + (0.0 if math.isnan(log_d_term) else log_d_term)
        objective.append(obj)
        rec = {
            "iteration": it, "objective": obj, "loglik": loglik, "tau_changed": changed,
            "smoother_ok": bool(er.ok), "linearizations": int(er.iterations), "elapsed": time.perf_counter() - t_start,
        }  # fmt: skip
        if fell_back:
            rec["smoother_fallback"] = "information"
        history.append(rec)
        converged = False
        if it + 1 >= cfg.min_iters and len(objective) >= 2:
            rel = abs(objective[-1] - objective[-2]) / max(1.0, abs(objective[-2]))
            converged = rel < cfg.tol and changed == 0
        if callback is not None:
            ckpt = {
                "z": {"state": z.state, "action": z.action, "bias": z.bias, "drift": z.drift},
                "tau": tau, "log_d": log_d, "Q": Q, "Sigma_y": Sigma_y, "iteration": it,
                "objective": objective, "history": history, "T": T, "K": K, "converged": converged, "demo_scale": scale,
                "drift_mean": drift_mean.clone(),
            }  # fmt: skip
            callback(it, {**rec, "z": z, "tau": tau, "sigma_y": torch.diagonal(Sigma_y).sqrt(), "checkpoint": ckpt})
        if converged:
            break
    if sm is None:  # resumed from a finished run: one smoother pass for the posterior
        er = e_step(z, slots_from_tau(state, action, gamma, tau, T))[0]
        _check_smoother(er, start_it)
        sm = er.linear

    std = torch.diagonal(sm.cov, dim1=-2, dim2=-1).clamp(min=0).sqrt()
    noise = {name: torch.diagonal(Q)[sls[0]].sqrt() for name, sls in noise_blocks(layout)}
    noise["observation"] = torch.diagonal(Sigma_y).sqrt()
    timings["total"] = time.perf_counter() - t_start
    return LearnedTrajectory(
        state=z.state, action=z.action, bias=z.bias, drift=z.drift, state_std=std[:, layout.S], dt=dt_h,
        tau=tau, log_d=log_d, noise=noise, objective=objective, history=history, observed_bias=gamma, timings=timings,
        demo_scale=scale, demo_fit=demo_fit(z, state, action, gamma, tau, layout), model_objective=model_objective,
    )  # fmt: skip


def _learn_model(model: DynamicsModel, state: Tensor, action: Tensor, lengths: Tensor, dt: float, cfg) -> dict:
    """``learn_model``: the model's trainable parameters by EM on the demos as flights, each
    with its recorded controls (:func:`~.model_learning.fit_model_to_demos`), before the
    trajectory's EM, which then uses the learned model. Why before and not interleaved:
    the demos' likelihood as flights, ``sum_k log p(y^k; th, Q, R)``, does not depend on
    the intended trajectory, so its M-steps taken inside the trajectory's EM would be the
    same steps (the trajectory-level process term, which did depend on it, was biased:
    README "model learning"). Returns the objective record for ``model_objective``:
    ``L`` (nats per demo frame) with the parameters it started from and the learned ones,
    both at the learned noise, and the fit's history."""
    if not any(p.requires_grad for p in model.parameters()):
        raise ValueError(f"learn_model: the dynamics model {type(model).__name__} has no trainable parameters "
                         "(for the crude model: CrudeModel(learnable=True))")  # fmt: skip
    model0 = copy.deepcopy(model)
    score = _prediction_score(state, action, lengths, dt) if cfg.model_select == "prediction" else None
    fit = fit_model_to_demos(model, state, action, lengths, dt, iterations=cfg.model_em_iters, model_iters=cfg.model_iters,
                             score=score, sensor_colour=cfg.model_sensor_colour)  # fmt: skip
    with torch.no_grad():
        vals = [demo_log_likelihood(m, state, action, lengths, dt, fit.q_std, fit.r_std, colour=fit.colour, p0_var=fit.p0_var)
                for m in (model0, model)]
    out = {
        "initial": vals[0], "learned": vals[1], "unit": "nats per demo frame (log-likelihood of the demos as flights)",
        "iterations": fit.iterations, "converged": fit.converged, "log_likelihood": fit.log_likelihood,
        "steps": fit.model_objective, "process_std": fit.q_std.tolist(), "sensor_std": fit.r_std.tolist(),
        "select": cfg.model_select,
    }  # fmt: skip
    if fit.colour is not None:  # the sensor errors' AR(1) part, per tangent channel
        out["sensor_colour"] = {"time_s": fit.colour.time_s.tolist(), "std": fit.colour.std.tolist()}
    if score is not None:
        out["prediction_score"] = fit.scores  # log of the geometric mean 1 s error, start then each iteration
        out["kept_iteration"] = fit.kept  # 0: every iterate predicted the demos more than score_tol worse than the start
        out["score_tol"] = SCORE_TOL
    return out


def _prediction_score(state: Tensor, action: Tensor, lengths: Tensor, dt: float):
    """``model_select="prediction"``: ``score(model)``, the mean over position, velocity,
    attitude and rates of ``log e_q``, ``e_q`` the RMS open-loop 1 s prediction error on
    the demos (:func:`~heli_torch.dynamics.prediction.multistep_prediction_error`), the
    measure ``model.params=auto`` chooses by; a diverged rollout scores +inf."""
    from ..dynamics.prediction import log_mean_error, multistep_prediction_error

    def score(model) -> float:
        p = multistep_prediction_error(model, state, action, dt, 1.0, lengths)
        v = log_mean_error(p)
        return math.inf if p["n_nonfinite"] or not math.isfinite(v) else v

    return score


def _check_smoother(er, it: int) -> None:
    """A failed factorisation in the E-step (a predicted or innovation covariance that
    is not positive definite, the smoother's ``ok``) is an error, never passed over."""
    if not bool(er.ok):
        raise RuntimeError(
            f"learn_trajectory: the E-step smoother's Cholesky factorisation failed at iteration {it} "
            "(a covariance lost positive definiteness); check the demos for NaN/inf, raise noise_floor, or use float64"
        )


def _log_d_term(tau: Tensor, lengths: Tensor, log_d: Tensor) -> float:
    """``sum_k sum_j log d^k_{tau_j - tau_{j-1}}``."""
    steps = tau[:, 1:] - tau[:, :-1]
    valid = (tau[:, 1:] >= 0) & (tau[:, :-1] >= 0)
    idx = (steps - 1).clamp(0, log_d.shape[-1] - 1)
    return float(torch.where(valid, torch.gather(log_d, 1, idx), torch.zeros_like(idx, dtype=log_d.dtype)).sum())


def _resolve_priors(priors, times: Tensor, state: Tensor, tau: Tensor, dt_h: float):
    """Each prior with its value (estimated from the demo frames aligned into its
    window when not given) and its (T,) window mask."""
    out = []
    for p in priors:
        window = p.window_mask(times)
        if not window.any():
            raise ValueError(f"prior {p.kind}: window [{p.start}, {p.end}) s contains no hidden step")
        inwin = (tau >= 0) & window[tau.clamp(min=0)]
        value = p.resolve_value(state[inwin])
        out.append((p, value.to(state), window))
    return out
