"""Trajectory learning: the alternation of paper section 3.

One iteration::

    1. E-step (tau fixed): linearise the dynamics and observations around the current
       trajectory estimate zbar and smooth:  p(dz | y, rho, gamma; tau, Sigma)  (Kalman
       smoother; on the first iteration relinearise a few times: iterated EKS). On a CPU
       the observations go into the smoother in information form (J_t, h_t:
       kalman.information_smoother); elsewhere J_t is compressed to rows by an
       eigendecomposition (trajectory.compress_information) for the parallel smoother
       (config ``smoother``);
    2. M-step: closed-form Sigma^(z), Sigma^(u), Sigma^(beta), Sigma^(delta), Sigma^(y)
       from the smoothed moments; zbar <- zbar [+] E[dz];
    3. alignment: tau^k = argmax_tau log P(y^k | z, tau) + log P(tau; d^k) by dynamic
       programming against the new mean (the paper's approximation: z fixed at its
       mean), or the soft-DTW posterior; d^k in closed form.
       The hard step evaluates the cost only on a band around the previous tau
       (memory K x N x W, not K x N x T): +- band x T on the first step, then 4x the
       last step's largest move (at least band_min x T), doubled and redone whenever
       the best path touches the band's edge (:func:`_hard_alignment_step`).

The objective reported per iteration is ``log P(y, rho, gamma; tau, Sigma, d)`` of the
linearised model (the smoother's marginal log-likelihood plus ``sum log d``), the
quantity of eq. (11) that the alternation ascends.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel
from ..state import boxminus
from .alignment import estimate_step_probs, hard_align, soft_alignment_posterior
from .kalman import LinearGaussianSSM, information_smoother, kalman_smoother
from .trajectory import (
    OBS_DIM,
    HiddenTrajectory,
    Layout,
    LearnedTrajectory,
    TrajectoryLearningConfig,
    _blocks,
    _observation_second_moment,
    _process_second_moment,
    _tie,
    alignment_cost,
    demo_fit,
    demo_noise_scales,
    alignment_cost_banded,
    build_observations,
    compress_information,
    initial_alignment,
    initial_hidden,
    linearize_transitions,
    observed_bias,
    slots_from_occupancy,
    slots_from_tau,
)

__all__ = ["learn_trajectory"]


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
    timings = {"linearize": 0.0, "observations": 0.0, "smoother": 0.0, "mstep": 0.0, "alignment": 0.0}
    t_start = time.perf_counter()

    K, N, _ = state.shape
    mask = torch.arange(N, device=dev)[None] < lengths[:, None]
    T = int(round(cfg.factor * (lengths.to(torch.float64).mean().item() - 1))) + 1
    dt_h = dt / cfg.factor
    S = cfg.max_step
    if (lengths > T).any():
        raise ValueError(f"learn_trajectory: demos longer than the hidden trajectory T={T}; raise factor")
    layout = Layout(K, cfg.bias, cfg.drift)
    n = layout.dim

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
    P0 = torch.diag(
        torch.cat(
            [
                torch.full((16,), cfg.prior_state**2, dtype=dtype, device=dev),
                torch.full((6 if cfg.bias else 0,), cfg.prior_bias**2, dtype=dtype, device=dev),
                torch.full((3 * K if cfg.drift else 0,), cfg.prior_drift**2, dtype=dtype, device=dev),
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
    if cfg.smoother not in ("auto", "information", "parallel"):
        raise ValueError(f"smoother must be 'auto', 'information' or 'parallel', got {cfg.smoother!r}")
    use_info = cfg.smoother == "information" or (cfg.smoother == "auto" and dev.type == "cpu")
    def e_step(z: HiddenTrajectory, slots):
        """One smoother pass linearised at ``z``: ``(F, c, obs, smoothed, loglik correction)``
        (Q and Sigma_y are read from the enclosing loop's current values)."""
        t0 = time.perf_counter()
        F, c = linearize_transitions(model, z, layout, dt_h)
        timings["linearize"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        obs = build_observations(z, slots, layout, torch.linalg.cholesky(Sigma_y), priors)
        m0 = _prior_mean(z_init0, z, layout)
        if use_info:
            # information form straight into the filter (no eigendecomposition of J_t):
            # its log-likelihood is already that of all the whitened rows
            timings["observations"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            sm = information_smoother(F, c, Q[None], obs.J, obs.h, m0, P0, obs.yy, obs.rows.sum())
            corr = 0.0
        else:
            yc, Hc, mc, corr = compress_information(obs.J, obs.h, obs.rows, obs.yy)
            ssm = LinearGaussianSSM(
                F=F, c=c, Q=Q[None], H=Hc, e=yc.new_zeros(1, n),  # shared over time: no (T, n, n) copies
                R=torch.eye(n, dtype=dtype, device=dev)[None], m0=m0, P0=P0,
            )  # fmt: skip
            timings["observations"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            sm = kalman_smoother(ssm, yc, mc)
        timings["smoother"] += time.perf_counter() - t0
        return F, c, obs, sm, corr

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
        for p in range(passes):
            F, c, obs, sm, corr = e_step(z, slots)
            if p < passes - 1:
                z = z.boxplus(sm.mean, layout)
        loglik = (sm.log_likelihood + corr - 0.5 * obs.logdet_R).item()
        # ---------------- M-step
        t0 = time.perf_counter()
        if cfg.learn_noise:
            Sq = _process_second_moment(F, c, sm.mean, sm.cov, sm.cross_cov, dyn_rows=layout.S.stop)
            Q_new = _tie(Sq, T - 1, layout, cfg.covariance == "full", floors)
            if layout.drift and not cfg.learn_drift_noise:
                for k in range(K):
                    Q_new[layout.D(k), layout.D(k)] = Q[layout.D(k), layout.D(k)]
            Q = Q_new
            Sy, cnt = _observation_second_moment(obs, sm.mean, sm.cov, rows, scale if per_demo else None)
            Sy = Sy / cnt.clamp(min=1)
            Sy = 0.5 * (Sy + Sy.T)
            if cfg.covariance != "full":
                Sy = torch.diag(torch.diagonal(Sy))
            Sigma_y = Sy + torch.diag((y_floor - torch.diagonal(Sy)).clamp(min=0))
            if per_demo:
                scale = demo_noise_scales(obs, sm.mean, sm.cov, Sigma_y, scale, rows)
        z = z.boxplus(sm.mean, layout)
        timings["mstep"] += time.perf_counter() - t0
        # ---------------- alignment step and closed-form d
        t0 = time.perf_counter()
        log_d_term = _log_d_term(tau, lengths, log_d) if occupancy is None else float("nan")
        z_al, var_al = _alignment_view(z, torch.diagonal(Sigma_y), Q, layout, cfg.alignment_drift)
        if cfg.alignment == "hard":
            res = _hard_alignment_step(z_al, state, action, gamma, var_al, layout, tau, log_d, lengths, band_now, 1.0 / scale)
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
            new_tau = _monotone_round(post.tau_mean, lengths, T)
            changed = int((new_tau != tau).sum())
            tau = new_tau
            log_d = estimate_step_probs(post.step_counts, num_steps=S).to(dtype)
        else:
            raise ValueError(f"alignment must be 'hard' or 'soft', got {cfg.alignment!r}")
        timings["alignment"] += time.perf_counter() - t0
        obj = loglik + (0.0 if math.isnan(log_d_term) else log_d_term)
        objective.append(obj)
        rec = {"iteration": it, "objective": obj, "loglik": loglik, "tau_changed": changed, "elapsed": time.perf_counter() - t_start}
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
            }  # fmt: skip
            callback(it, {**rec, "z": z, "tau": tau, "sigma_y": torch.diagonal(Sigma_y).sqrt(), "checkpoint": ckpt})
        if converged:
            break
    if sm is None:  # resumed from a finished run: one smoother pass for the posterior
        sm = e_step(z, slots_from_tau(state, action, gamma, tau, T))[3]

    std = torch.diagonal(sm.cov, dim1=-2, dim2=-1).clamp(min=0).sqrt()
    noise = {name: torch.diagonal(Q)[sls[0]].sqrt() for name, sls in _blocks(layout)}
    noise["observation"] = torch.diagonal(Sigma_y).sqrt()
    timings["total"] = time.perf_counter() - t_start
    return LearnedTrajectory(
        state=z.state, action=z.action, bias=z.bias, drift=z.drift, state_std=std[:, layout.S], dt=dt_h,
        tau=tau, log_d=log_d, noise=noise, objective=objective, history=history, observed_bias=gamma, timings=timings,
        demo_scale=scale, demo_fit=demo_fit(z, state, action, gamma, tau, layout),
    )  # fmt: skip


def _alignment_view(z: HiddenTrajectory, obs_var: Tensor, Q: Tensor, layout: Layout, mode: str):
    """The trajectory and observation variances the alignment step scores the demos
    against: ``(z', var')`` for :func:`alignment_cost`.

    Deviation from the paper, which aligns against z at its posterior mean, drift
    included (``mode="estimate"``). The drift estimate delta^k_t was smoothed under the
    previous alignment, so it has already absorbed whatever position error that
    alignment left: a demo flown 1 s late at 8 m/s is 8 m off, the drift walks there,
    and against ``zbar + deltabar`` the wrong alignment then looks right (and the learned
    position noise collapses to the sensor's, so positions outweigh every drift-free
    quantity). ``mode="centered"`` (default) keeps only the part of the drift that no
    alignment can move, each demo's mean ``mean_t deltabar^k_t``, and treats the rest as
    unknown under its prior: for the random walk ``delta_{t+1} = delta_t + eps``, eps ~
    N(0, q), the deviation from its time average has variance ``q (t^2/T - t + T/3)``
    at step t, on average ``q T / 6``, added to the position variance (frames treated as
    independent, as the DP needs). So positions inform the alignment only at the scale
    the drift model allows, and velocities, attitude, rates, controls and observed bias
    (drift-free) are weighed by their learned noise. ``mode="none"`` leaves positions
    out of the alignment cost (an ablation)."""
    if mode == "estimate" or not layout.drift:
        return z, obs_var
    var = obs_var.clone()
    if mode == "none":
        var[0:3] = math.inf
        return z, var
    if mode != "centered":
        raise ValueError(f"alignment_drift must be 'centered', 'estimate' or 'none', got {mode!r}")
    T = z.state.shape[0]
    q = torch.diagonal(Q)[layout.D(0)]  # the drift block, shared by the demos (_tie)
    var[0:3] = var[0:3] + q * T / 6.0
    drift = z.drift.mean(1, keepdim=True).expand_as(z.drift)
    return HiddenTrajectory(z.state, z.action, z.bias, drift), var


def _hard_alignment_step(z, state, action, gamma, obs_var, layout, tau, log_d, lengths, band, weight=None):
    """The hard alignment step ``tau = argmin_tau J(tau)`` against ``z`` with the cost
    evaluated only on a band of ``W = 2 band + 1`` cells per frame around the previous
    alignment (:func:`alignment_cost_banded`; memory ``K x N x W``, not ``K x N x T``).

    The banded DP is the full DP restricted to paths inside the band, so it returns the
    full DP's optimum whenever that lies in the band. When the best banded path touches
    an edge of the band that is not an edge of the grid (where a better path might have
    left it), or holds no path at all, the band is doubled and the step redone;
    ``band=None`` is the full DP. ``weight (K,)``: each demo's cost is multiplied by it
    (``1 / s_k``, its observation noise scale).
    """
    T = z.state.shape[0]
    center = tau.cummax(1).values.clamp(min=0)  # padded frames keep their demo's last step
    valid = tau >= 0
    while True:
        if band is None or 2 * band + 1 >= T:
            C = alignment_cost(z, state, action, gamma, obs_var, layout)
            if weight is not None:
                C = C * weight[:, None, None]
            return hard_align(C, log_d, lengths, start="fixed", end="fixed")
        W = 2 * band + 1
        start = (center - band).clamp(0, T - W)
        C = alignment_cost_banded(z, state, action, gamma, obs_var, layout, start, W)
        if weight is not None:
            C = C._replace(values=C.values * weight[:, None, None])
        try:
            res = hard_align(C, log_d, lengths, start="fixed", end="fixed")
        except ValueError:  # no path inside the band (cannot happen around a previous alignment)
            band *= 2
            continue
        off = res.tau - start
        touch = valid & (((off == 0) & (start > 0)) | ((off == W - 1) & (start + W < T)))
        if not bool(touch.any()):
            return res
        band *= 2


def _prior_mean(z0: HiddenTrajectory, z: HiddenTrajectory, layout: Layout) -> Tensor:
    """The initial-state prior ``N(z_init_0, P0)`` expressed in the tangent at ``zbar_0``."""
    m = z.state.new_zeros(layout.dim)
    m[layout.S] = boxminus(z0.state[0], z.state[0])
    m[layout.U] = z0.action[0] - z.action[0]
    if layout.bias:
        m[layout.B] = z0.bias[0] - z.bias[0]
    if layout.drift:
        for k in range(layout.n_demos):
            m[layout.D(k)] = z0.drift[k, 0] - z.drift[k, 0]
    return m


def _log_d_term(tau: Tensor, lengths: Tensor, log_d: Tensor) -> float:
    """``sum_k sum_j log d^k_{tau_j - tau_{j-1}}``."""
    steps = tau[:, 1:] - tau[:, :-1]
    valid = (tau[:, 1:] >= 0) & (tau[:, :-1] >= 0)
    idx = (steps - 1).clamp(0, log_d.shape[-1] - 1)
    return float(torch.where(valid, torch.gather(log_d, 1, idx), torch.zeros_like(idx, dtype=log_d.dtype)).sum())


def _monotone_round(tau_mean: Tensor, lengths: Tensor, T: int) -> Tensor:
    """Round expected indices to integers keeping ``tau_{j+1} > tau_j`` and in ``[0, T)``."""
    tau = torch.round(tau_mean).long()
    K, N = tau.shape
    for k in range(K):
        n = int(lengths[k])
        t = tau[k, :n]
        t = torch.maximum(t, torch.arange(n, device=t.device))  # room for earlier frames
        t = torch.cummax(t - torch.arange(n, device=t.device), 0).values + torch.arange(n, device=t.device)
        tau[k, :n] = t.clamp(max=T - 1)
        tau[k, n:] = -1
    return tau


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
