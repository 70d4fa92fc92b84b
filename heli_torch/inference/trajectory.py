"""The generative model of multiple demonstrations (paper section 2) and its EM (section 3).

Hidden trajectory, t = 0..T-1, hidden step ``dt_h = dt_demo / factor`` (T = factor x
mean demo length, factor 2 by default as in the paper)::

    z_t = (s_t, u_t, beta_t, delta^1_t .. delta^K_t)        tangent size 12 + 4 + 6 + 3K

    s_{t+1}       = f(s_t, u_t) + beta_t + eps^(z)     (eq. 5-6; beta adds to the accelerations)
    u_{t+1}       = u_t + eps^(u)                       (footnote 1)
    beta_{t+1}    = beta_t + eps^(beta)                 (eq. 7, slow random walk)
    delta^k_{t+1} = a delta^k_t + (1-a) mu^k + eps^(delta)  (eq. 9, drift of demo k, position
                                                          only; a = exp(-dt_h / drift_tau), a = 1 the
                                                          paper's walk; mu^k its mean offset)
    rho_t         = kappa(z_t) + omega                  (eq. 8, prior knowledge)
    y^k_j         = z_{tau^k_j} + (delta^k, 0) + eps^(y)  (eq. 10; states, controls)
    gamma^k_j     = beta_{tau^k_j} + eps^(gamma)        (the "observed bias")
    P(tau^k_{j+1} - tau^k_j = s) = d^k_s, s in {1, 2, 3}  (eq. 3)

The observed bias of a demo transition is the paper's ``y^k_{j+1} - f(y^k_j)``
expressed as accelerations: ``gamma^k_j = (v_b, w)(y_{j+1}) - (v_b, w)(f(y_j, u_j))``
divided by the demo's frame period (body-frame velocity change, rates).

E-step: with tau fixed, the model is a nonlinear Gaussian state-space model; we
linearise it around the current trajectory estimate (iterated extended Kalman
smoother, :mod:`heli_torch.inference.extended`: the linearisation point is the
previous smoothed mean) with the observations of :mod:`.observations`.
M-step: closed-form covariance updates from the smoothed moments (:mod:`.mstep`,
diagonal by default) and the closed-form d. Alignment: tau by dynamic programming on
the observation log-likelihoods against the current mean (:mod:`.alignment_step`; hard
DP of :mod:`heli_torch.inference.alignment`, or its soft-DTW posterior). As in the
paper we alternate one EM iteration with one alignment step (:mod:`.em`).

This module holds the model's containers (config, :class:`Layout`,
:class:`HiddenTrajectory`, :class:`LearnedTrajectory`) and the initial values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor

from ..geometry import quat_normalize
from ..state import QUAT, boxplus
from .priors import Prior

__all__ = [
    "TrajectoryLearningConfig",
    "demo_fit",
    "HiddenTrajectory",
    "LearnedTrajectory",
    "Layout",
    "observed_bias",
    "initial_alignment",
    "hidden_steps",
]


OBS_DIM = 22  # per demo frame: 12 state tangent + 4 controls + 6 observed bias


@dataclass
class TrajectoryLearningConfig:
    """Options of :func:`learn_trajectory` (all sigmas are standard deviations; the
    process-noise ones are per hidden step)."""

    factor: int = 2  # T = factor * mean demo length; hidden dt = demo dt / factor
    max_step: int = 3  # tau steps in {1..max_step}
    init_step_probs: Sequence[float] | None = None  # default uniform
    max_iters: int = 10  # the errors against ground truth stop changing after ~10 (benchmarks/bench_trajectory.py)
    min_iters: int = 3
    tol: float = 1e-5  # relative change of the objective
    relinearize_first: int = 3  # extra smoother passes on the first iteration
    alignment: str = "hard"  # "hard" | "soft"
    # What the alignment step compares the demos' positions with (alignment_step.alignment_view):
    # "centered" = the hidden positions plus each demo's mean drift, with the drift's
    # prior spread about its mean added to the position variance (the drift estimate of
    # the last E-step cannot hold a misalignment in place); "tracking" (default) = the
    # same, with each demo's position variance no smaller than its own tracking error
    # measured across the path (blind to timing): a demo flown metres off the path
    # cannot pull its timing by its positions; "estimate" = the paper's, z at its
    # posterior mean including the drift; "none" = no positions.
    alignment_drift: str = "tracking"
    # Observation noise of the demos: "shared" (the paper's one Sigma^(y)) or "per_demo"
    # (Sigma^(y)_k = s_k Sigma^(y), s_k learned: a demo flown worse than the others,
    # crashed or aborted, is trusted less; trajectory.demo_noise_scales).
    demo_noise: str = "shared"
    gamma: float = 1.0  # soft-DTW temperature
    band: float | None = 0.15  # DP band: +- this fraction of T around the previous tau (None = full)
    # After the first alignment step the band shrinks to 4x the largest move of tau in the
    # previous step, at least band_min * T (and 8 max_step); a path touching its edge
    # doubles it and redoes the step (alignment_step.hard_alignment_step). Hard alignment only.
    band_adapt: bool = True
    band_min: float = 0.01
    bias: bool = True
    drift: bool = True
    covariance: str = "full"  # "full" | "diag" (learned process and observation noise covariances, whole or their diagonals)
    learn_noise: bool = True
    # Deviation: the drift variance Sigma^(delta) is prior knowledge (how fast a pilot
    # wanders), not learned by default: learned freely, EM lets the drift random walk
    # absorb every position residual (the position observation noise collapses to ~0)
    # and the positions stop informing the alignment.
    learn_drift_noise: bool = False
    # initial noise levels
    sigma_state: Sequence[float] = (0.005, 0.005, 0.005, 0.02, 0.02, 0.02, 0.003, 0.003, 0.003, 0.05, 0.05, 0.05)
    sigma_control: float = 0.03
    sigma_bias: Sequence[float] = (0.1, 0.1, 0.2, 0.5, 0.5, 0.5)
    # The drift's random walk per hidden step, std (m). Prior knowledge of how fast a
    # pilot wanders; ``drift_rate`` (m/sqrt(s)) states it independently of the demo rate
    # and, when set, overrides it: sigma_drift = drift_rate sqrt(dt_hidden). Default
    # 0.2 m/sqrt(s) (0.02 m per step at 50 Hz demos): our simulator's pilots wander
    # 0.1-0.5 m/sqrt(s) (default family 1.3 m over the maneuver, hard family 0.3
    # m/sqrt(s)); with 0.1 m/sqrt(s) the drift-robust alignment trusts positions more than
    # such pilots allow (bench_trajectory ablation in the README).
    sigma_drift: float = 0.01
    drift_rate: float | None = 0.2
    # Deviation: the drift's time constant (s). The paper's drift is a random walk
    # (null), whose spread grows without bound, sqrt(t) drift_rate: over a long maneuver
    # it can take up any slow position error, and EM then shrinks the position noise
    # below the sensor's. A pilot flies relative to the ground, so his wander reverts:
    # with tau, delta_{t+1} = a delta_t + (1 - a) mu + eps, a = exp(-dt_h / tau): the same
    # short-term rate, a stationary spread drift_rate sqrt(tau / 2) about mu, each demo's
    # own mean offset (its drift's time average, centred over the demos, every
    # iteration). Off by default: on random-walk drifts (the hard family, the foreign
    # demos) it costs more than it gains (README, "A drift that reverts").
    drift_tau: float | None = None
    sigma_obs_state: Sequence[float] = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.1, 0.1, 0.1, 0.3, 0.3, 0.3)
    sigma_obs_control: float = 0.1
    sigma_obs_bias: Sequence[float] = (2.0, 2.0, 3.0, 5.0, 5.0, 5.0)
    prior_state: float = 10.0  # std of the initial tangent state around its initial guess
    prior_bias: float = 2.0
    prior_drift: float = 1.0
    noise_floor: float = 1e-4  # relative floor on learned variances
    priors: list[Prior] = field(default_factory=list)
    dtype: torch.dtype = torch.float64
    # E-step smoother: "information" (sequential filter fed J_t, h_t directly,
    # kalman.information_smoother; fastest on CPU), "parallel" (J_t compressed to rows
    # by eigendecomposition, then the associative-scan smoother; fewer launches on
    # accelerators), "auto" = information on CPU, parallel elsewhere.
    smoother: str = "auto"
    # Learn the dynamics model's trainable parameters from the demos, before the
    # trajectory (model_learning.fit_model_to_demos: EM on each demo as a flight with its
    # recorded controls, ``model_em_iters`` EM iterations of ``model_iters`` L-BFGS
    # iterations each; the gradient is the demos' marginal likelihood's, Fisher's
    # identity). The model must have trainable parameters (CrudeModel(learnable=True)).
    # ``model_select``: which of the start (least squares) and the EM iterates is kept:
    # "prediction" the last whose open-loop 1 s prediction error on the demos (geometric
    # mean over position, velocity, attitude and rates) is within 5 % of the start's
    # (the start if none is; learning stops after 3 iterates in a row that are not),
    # "likelihood" the last (the likelihood's ascent alone; README "model learning").
    # ``model_sensor_colour``: the demos' sensor errors modelled as AR(1) processes under a
    # white part, learned with the rest (model_learning.SensorColour).
    learn_model: bool = False
    model_iters: int = 10
    model_em_iters: int = 10
    model_select: str = "prediction"
    model_sensor_colour: bool = True

    _CHOICES = {
        "alignment": ("hard", "soft"),
        "alignment_drift": ("centered", "tracking", "estimate", "none"),
        "demo_noise": ("shared", "per_demo"),
        "covariance": ("diag", "full"),
        "smoother": ("auto", "information", "parallel"),
        "model_select": ("prediction", "likelihood"),
    }

    def __post_init__(self):
        for name, allowed in self._CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")
        if self.drift_rate is not None and not self.drift_rate > 0:
            raise ValueError(f"drift_rate must be null or > 0 (m/sqrt(s)), got {self.drift_rate}")
        if self.drift_tau is not None and not self.drift_tau > 0:
            raise ValueError(f"drift_tau must be null or > 0 (s), got {self.drift_tau}")
        if int(self.factor) < 1 or int(self.max_step) < 1:
            raise ValueError(f"factor and max_step must be integers >= 1, got {self.factor}, {self.max_step}")
        if int(self.model_iters) < 1 or int(self.model_em_iters) < 1:
            raise ValueError(f"model_iters and model_em_iters must be integers >= 1, got {self.model_iters}, {self.model_em_iters}")


@dataclass
class Layout:
    """Positions of the blocks in the augmented tangent vector."""

    n_demos: int
    bias: bool = True
    drift: bool = True
    # a of delta_{t+1} = a delta_t + eps: 1 for the paper's random walk, exp(-dt_h /
    # tau) for a drift that reverts to 0 with time constant tau (TrajectoryLearningConfig.drift_tau)
    drift_decay: float = 1.0

    S = slice(0, 12)
    U = slice(12, 16)

    @property
    def B(self) -> slice:
        return slice(16, 22) if self.bias else slice(16, 16)

    @property
    def base(self) -> int:
        return 22 if self.bias else 16

    def D(self, k: int) -> slice:
        if not self.drift:
            return slice(self.base, self.base)
        return slice(self.base + 3 * k, self.base + 3 * k + 3)

    @property
    def dim(self) -> int:
        return self.base + (3 * self.n_demos if self.drift else 0)

    def carry(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``(dim,)``: the diagonal of F_t on the blocks that only carry themselves
        (controls and bias: 1, random walks; drift: ``drift_decay``), the ``carry`` of
        :func:`~.extended.linearize_dynamics`. The 12 state entries are 1 (unused: the
        dynamics fill those rows)."""
        c = torch.ones(self.dim, dtype=dtype, device=device)
        c[self.base :] = self.drift_decay
        return c


@dataclass
class HiddenTrajectory:
    """The linearisation point / estimate of z: ``state (T,13)``, ``action (T,4)``,
    ``bias (T,6)``, ``drift (K,T,3)``."""

    state: Tensor
    action: Tensor
    bias: Tensor
    drift: Tensor

    def boxplus(self, dz: Tensor, layout: Layout) -> "HiddenTrajectory":
        """``z [+] dz`` for a tangent trajectory ``dz (T, n)``."""
        state = boxplus(self.state, dz[:, layout.S])
        action = self.action + dz[:, layout.U]
        bias = self.bias + dz[:, layout.B] if layout.bias else self.bias
        if layout.drift:
            drift = self.drift + torch.stack([dz[:, layout.D(k)] for k in range(layout.n_demos)], 0)
        else:
            drift = self.drift
        return HiddenTrajectory(state, action, bias, drift)


@dataclass
class LearnedTrajectory:
    """What trajectory learning returns (all tensors on the input device)."""

    state: Tensor  # (T, 13)
    action: Tensor  # (T, 4)
    bias: Tensor  # (T, 6) beta_t, body accelerations m/s^2, rad/s^2
    drift: Tensor  # (K, T, 3) delta^k_t, m
    state_std: Tensor  # (T, 12) posterior std of the state tangent
    dt: float  # hidden step, s
    tau: Tensor  # (K, N_max) long, -1 padded
    log_d: Tensor  # (K, S)
    noise: dict[str, Tensor]  # learned std per block
    objective: list[float]
    history: list[dict]
    observed_bias: Tensor  # (K, N_max, 6) gamma^k_j
    timings: dict[str, float]
    demo_scale: Tensor | None = None  # (K,) s_k, the demos' learned noise scales (1: demo_noise="shared")
    demo_fit: list | None = None  # per demo: RMS residuals against the learned trajectory (:func:`demo_fit`)
    # learn_model: the model objective (the demos' log-likelihood as flights, nats per demo
    # frame) with the initial and the learned parameters, and the fit's history
    model_objective: dict | None = None

    @property
    def fps(self) -> float:
        return 1.0 / self.dt


# --------------------------------------------------------------------------- initial values


def hidden_steps(lengths, factor: int) -> int:
    """T, the hidden trajectory's length: ``factor`` hidden steps per demo frame over the
    demos' mean length, ``round(factor (mean N_k - 1)) + 1``."""
    return int(round(factor * (torch.as_tensor(lengths).to(torch.float64).mean().item() - 1))) + 1


def initial_alignment(lengths: Tensor, T: int, n_max: int) -> Tensor:
    """Linear stretch ``tau^k_j = round(j (T-1)/(N_k-1))``; ``(K, N_max)`` long, -1 padded."""
    K = lengths.shape[0]
    j = torch.arange(n_max, device=lengths.device)[None].expand(K, n_max).to(torch.float64)
    scale = (T - 1) / (lengths.to(torch.float64) - 1).clamp(min=1)
    tau = torch.round(j * scale[:, None]).long()
    return torch.where(j < lengths[:, None], tau, torch.full_like(tau, -1))


def average_quaternions(q: Tensor, w: Tensor) -> Tensor:
    """Weighted mean rotation of ``q (..., M, 4)`` with weights ``w (..., M)``: signs are
    aligned to the first then the weighted sum is normalised (chordal mean)."""
    ref = q[..., :1, :]
    sign = torch.where((q * ref).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q)
    s = (q * sign * w[..., None]).sum(-2)
    return quat_normalize(s + 1e-12 * ref[..., 0, :])


def interpolate_demos_on_grid(state: Tensor, tau: Tensor, lengths: Tensor, T: int) -> tuple[Tensor, Tensor]:
    """Each demo resampled on the hidden grid through its alignment: for hidden t,
    the fractional frame ``j(t)`` inverts ``tau`` piecewise linearly; vectors are
    interpolated linearly, quaternions by normalised lerp. Returns ``(K, T, D)`` values
    and a ``(K, T)`` mask of t inside ``[tau_0, tau_last]``."""
    K, N, Dm = state.shape
    t = torch.arange(T, device=state.device, dtype=torch.float64)
    out = state.new_zeros(K, T, Dm)
    inside = torch.zeros(K, T, dtype=torch.bool, device=state.device)
    for k in range(K):
        n = int(lengths[k])
        tk = tau[k, :n].to(torch.float64)
        idx = torch.searchsorted(tk, t, right=True).clamp(1, n - 1)
        t0, t1 = tk[idx - 1], tk[idx]
        w = ((t - t0) / (t1 - t0).clamp(min=1e-9)).clamp(0, 1).to(state.dtype)[:, None]
        a, b = state[k, idx - 1], state[k, idx]
        v = a + w * (b - a)
        if Dm >= 10:
            qa, qb = a[:, QUAT], b[:, QUAT]
            qb = torch.where((qa * qb).sum(-1, keepdim=True) < 0, -qb, qb)
            v[:, QUAT] = quat_normalize(qa + w * (qb - qa))
        out[k] = v
        inside[k] = (t >= tk[0]) & (t <= tk[-1])
    return out, inside


def initial_hidden(demo_state, demo_action, gamma, tau, lengths, T, layout: Layout) -> HiddenTrajectory:
    """Initial estimate of z: the mean of the demos resampled through ``tau`` (the
    naive time-normalised average), zero drift; the bias starts at the mean observed bias."""
    xs, inside = interpolate_demos_on_grid(demo_state, tau, lengths, T)
    us, _ = interpolate_demos_on_grid(demo_action, tau, lengths, T)
    gs, _ = interpolate_demos_on_grid(gamma, tau, lengths, T)
    w = inside.to(xs.dtype)
    wsum = w.sum(0).clamp(min=1e-9)[:, None]
    mean = (xs * w[..., None]).sum(0) / wsum
    mean[:, QUAT] = average_quaternions(xs[..., QUAT].transpose(0, 1), w.transpose(0, 1))
    action = (us * w[..., None]).sum(0) / wsum
    bias = (gs * w[..., None]).sum(0) / wsum if layout.bias else mean.new_zeros(T, 6)
    drift = mean.new_zeros(layout.n_demos, T, 3)
    return HiddenTrajectory(mean, action, bias, drift)


# --------------------------------------------------------------------------- moved names
# The observation model, the alignment cost and the M-step pieces live in their own
# modules now; importing them from here still works (PEP 562).
_MOVED = {
    "observations": ("Observations", "SlotData", "build_observations", "compress_information", "compress_observations",
                     "demo_fit", "observed_bias", "slots_from_occupancy", "slots_from_tau", "so3_left_jacobian_inv"),
    "alignment_step": ("alignment_cost", "alignment_cost_banded", "alignment_view"),
    "mstep": ("demo_noise_scales",),
}


def __getattr__(name: str):
    for mod, names in _MOVED.items():
        if name in names:
            import importlib

            return getattr(importlib.import_module(f"{__package__}.{mod}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
