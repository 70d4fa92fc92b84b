"""The generative model of multiple demonstrations (paper section 2) and its EM (section 3).

Hidden trajectory, t = 0..T-1, hidden step ``dt_h = dt_demo / factor`` (T = factor x
mean demo length, factor 2 by default as in the paper)::

    z_t = (s_t, u_t, beta_t, delta^1_t .. delta^K_t)        tangent size 12 + 4 + 6 + 3K

    s_{t+1}       = f(s_t, u_t) + beta_t + eps^(z)     (eq. 5-6; beta adds to the accelerations)
    u_{t+1}       = u_t + eps^(u)                       (footnote 1)
    beta_{t+1}    = beta_t + eps^(beta)                 (eq. 7, slow random walk)
    delta^k_{t+1} = delta^k_t + eps^(delta)             (eq. 9, drift of demo k, position only)
    rho_t         = kappa(z_t) + omega                  (eq. 8, prior knowledge)
    y^k_j         = z_{tau^k_j} + (delta^k, 0) + eps^(y)  (eq. 10; states, controls)
    gamma^k_j     = beta_{tau^k_j} + eps^(gamma)        (the "observed bias")
    P(tau^k_{j+1} - tau^k_j = s) = d^k_s, s in {1, 2, 3}  (eq. 3)

The observed bias of a demo transition is the paper's ``y^k_{j+1} - f(y^k_j)``
expressed as accelerations: ``gamma^k_j = (v_b, w)(y_{j+1}) - (v_b, w)(f(y_j, u_j))``
divided by the demo's frame period (body-frame velocity change, rates).

E-step: with tau fixed, the model is a nonlinear Gaussian state-space model; we
linearise it around the current trajectory estimate (iterated extended Kalman
smoother: the linearisation point is the previous smoothed mean) and run the
batched smoother of :mod:`heli_torch.inference.kalman` in the tangent space.
M-step: closed-form covariance updates from the smoothed moments (diagonal by
default) and the closed-form d. Alignment: tau by dynamic programming on the
observation log-likelihoods against the current mean (hard DP of
:mod:`heli_torch.inference.alignment`, or its soft-DTW posterior). As in the paper
we alternate one EM iteration with one alignment step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel
from ..geometry import quat_conj, quat_log, quat_mul, quat_normalize, quat_rotate_inv
from ..state import QUAT, RATE, VEL, boxminus, boxplus
from .priors import Prior

__all__ = [
    "TrajectoryLearningConfig",
    "demo_fit",
    "HiddenTrajectory",
    "LearnedTrajectory",
    "Layout",
    "observed_bias",
    "initial_alignment",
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
    # What the alignment step compares the demos' positions with (em._alignment_view):
    # "centered" = the hidden positions plus each demo's mean drift, with the drift's
    # prior spread about its mean added to the position variance (default: the drift
    # estimate of the last E-step cannot hold a misalignment in place); "estimate" = the
    # paper's, z at its posterior mean including the drift; "none" = no positions.
    alignment_drift: str = "centered"
    # Observation noise of the demos: "shared" (the paper's one Sigma^(y)) or "per_demo"
    # (Sigma^(y)_k = s_k Sigma^(y), s_k learned: a demo flown worse than the others,
    # crashed or aborted, is trusted less; trajectory.demo_noise_scales).
    demo_noise: str = "shared"
    gamma: float = 1.0  # soft-DTW temperature
    band: float | None = 0.15  # DP band: +- this fraction of T around the previous tau (None = full)
    # After the first alignment step the band shrinks to 4x the largest move of tau in the
    # previous step, at least band_min * T (and 8 max_step); a path touching its edge
    # doubles it and redoes the step (em._hard_alignment_step). Hard alignment only.
    band_adapt: bool = True
    band_min: float = 0.01
    bias: bool = True
    drift: bool = True
    covariance: str = "diag"  # "diag" | "full" (process and observation noise)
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

    _CHOICES = {
        "alignment": ("hard", "soft"),
        "alignment_drift": ("centered", "estimate", "none"),
        "demo_noise": ("shared", "per_demo"),
        "covariance": ("diag", "full"),
        "smoother": ("auto", "information", "parallel"),
    }

    def __post_init__(self):
        for name, allowed in self._CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")
        if self.drift_rate is not None and not self.drift_rate > 0:
            raise ValueError(f"drift_rate must be null or > 0 (m/sqrt(s)), got {self.drift_rate}")
        if int(self.factor) < 1 or int(self.max_step) < 1:
            raise ValueError(f"factor and max_step must be integers >= 1, got {self.factor}, {self.max_step}")


@dataclass
class Layout:
    """Positions of the blocks in the augmented tangent vector."""

    n_demos: int
    bias: bool = True
    drift: bool = True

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

    @property
    def fps(self) -> float:
        return 1.0 / self.dt


# --------------------------------------------------------------------------- helpers


def observed_bias(model: DynamicsModel, state: Tensor, action: Tensor, dt: float, mask: Tensor) -> Tensor:
    """The paper's observed bias ``y_{j+1} - f(y_j)`` as body accelerations.

    ``gamma_j = ([R(q_{j+1})^T v_{j+1} - R(qhat)^T vhat], w_{j+1} - what) / dt`` with
    ``(vhat, qhat, what) = f(y_j, u_j)``. ``state (K, N, 13)``, ``action (K, N, 4)``,
    ``mask (K, N)``; returns ``(K, N, 6)``, zero where frame j+1 is missing.
    """
    pred = model.step(state[:, :-1], action[:, :-1], dt)
    vb_next = quat_rotate_inv(state[:, 1:, QUAT], state[:, 1:, VEL])
    vb_pred = quat_rotate_inv(pred[..., QUAT], pred[..., VEL])
    g = torch.cat((vb_next - vb_pred, state[:, 1:, RATE] - pred[..., RATE]), -1) / dt
    valid = mask[:, 1:] & mask[:, :-1]
    g = torch.where(valid[..., None], g, torch.zeros_like(g))
    return torch.cat((g, torch.zeros_like(g[:, :1])), 1)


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


def so3_left_jacobian_inv(e: Tensor) -> Tensor:
    """``J_l^{-1}(e) = I - 1/2 [e]x + (1/th^2 - (1 + cos th) / (2 th sin th)) [e]x^2``,
    with the series ``1/12 + th^2/720`` for the last coefficient near zero.
    ``log(exp(a) exp(e)) = e + J_l^{-1}(e) a + O(a^2)``."""
    from ..geometry import skew

    th2 = (e * e).sum(-1)
    small = th2 < 1e-8
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    coef = torch.where(
        small,
        1.0 / 12 + th2 / 720,
        1.0 / torch.where(small, torch.ones_like(th2), th2) - (1 + torch.cos(th)) / (2 * th * torch.sin(th)),
    )
    S = skew(e)
    eye = torch.eye(3, dtype=e.dtype, device=e.device)
    return eye - 0.5 * S + coef[..., None, None] * (S @ S)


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


def linearize_transitions(model: DynamicsModel, z: HiddenTrajectory, layout: Layout, dt: float):
    """Linear-Gaussian transition in the tangent around ``z``:
    ``dz_{t+1} = F_t dz_t + c_t + eps``, where for the state block
    ``F = [A B G]`` (A, B, G: Jacobians of ``s_{t+1} [-] sbar_{t+1}`` with respect to the
    state tangent, controls and bias) and ``c = f(zbar_t) [-] sbar_{t+1}`` (the defect);
    the other blocks are random walks (identity, ``c = zbar_t - zbar_{t+1}``).
    Returns ``F (T-1, n, n)``, ``c (T-1, n)``, computed in one batched ``jacfwd``."""
    T = z.state.shape[0]
    n = layout.dim
    s0, u0, b0, s1 = z.state[:-1], z.action[:-1], z.bias[:-1], z.state[1:]
    tt = torch.arange(T - 1, device=z.state.device)
    use_bias = layout.bias

    def g(ds, du, db, s, u, b, sn, ti):
        xn = model.step(boxplus(s, ds), u + du, dt, ti, (b + db) if use_bias else None)
        return boxminus(xn, sn)

    zs = s0.new_zeros(T - 1, 12)
    zu = s0.new_zeros(T - 1, 4)
    zb = s0.new_zeros(T - 1, 6)
    c_s = torch.func.vmap(g)(zs, zu, zb, s0, u0, b0, s1, tt)
    A, B, G = torch.func.vmap(torch.func.jacfwd(g, argnums=(0, 1, 2)))(zs, zu, zb, s0, u0, b0, s1, tt)
    F = torch.eye(n, dtype=s0.dtype, device=s0.device).repeat(T - 1, 1, 1)
    F[:, layout.S, layout.S] = A
    F[:, layout.S, layout.U] = B
    if use_bias:
        F[:, layout.S, layout.B] = G
    c = s0.new_zeros(T - 1, n)
    c[:, layout.S] = c_s
    c[:, layout.U] = u0 - z.action[1:]
    if use_bias:
        c[:, layout.B] = b0 - z.bias[1:]
    if layout.drift:
        for k in range(layout.n_demos):
            c[:, layout.D(k)] = z.drift[k, :-1] - z.drift[k, 1:]
    return F, c


@dataclass
class Observations:
    """Linearised, whitened observations of the hidden steps in information form:
    ``J_t = sum H_i^T H_i (T, n, n)``, ``h_t = sum H_i^T y_i (T, n)`` over the observed
    rows ``i`` at step t (demo slots and priors), ``rows (T,)`` their number and ``yy =
    sum |y_i|^2``; this is all the smoother needs (see :func:`compress_information`).
    The slot-level residuals ``r0 (M, 22)``, Jacobians ``H (M, 22, c)`` (unwhitened, on
    the ``c`` columns ``cols (M, c)`` of the tangent that a slot touches: the shared
    blocks and its demo's drift; the full Jacobian is zero elsewhere), steps ``t (M,)``
    and weights ``w (M,)`` are kept for the M-step."""

    J: Tensor
    h: Tensor
    rows: Tensor
    yy: Tensor
    slot_r: Tensor
    slot_H: Tensor
    slot_t: Tensor
    slot_w: Tensor
    slot_cols: Tensor
    slot_k: Tensor  # (M,) the demo of each slot
    logdet_R: Tensor  # scalar: sum over observed rows of log det of their noise covariance


@dataclass
class SlotData:
    """What each demo says about each hidden step: ``state (T, K, 13)``, ``action (T, K, 4)``,
    ``gamma (T, K, 6)`` and a weight ``w (T, K)`` (0 = no observation).

    Hard alignment: frame j of demo k fills slot ``(tau^k_j, k)`` with weight 1 (at most
    one frame per slot since steps are >= 1). Soft alignment: with occupancies
    ``w_jt = P(tau_j = t)``, ``sum_j w_jt log N(y_j | z_t, Sigma) = W_t log N(ybar_t | z_t,
    Sigma / W_t) + const`` with ``W_t = sum_j w_jt`` and ``ybar_t`` the weighted mean, so
    the expected complete-data log-likelihood is that of one pseudo-observation per slot
    with precision scaled by ``W_t`` (deviation from the paper, which aligns hard only).
    """

    state: Tensor
    action: Tensor
    gamma: Tensor
    w: Tensor


def slots_from_tau(demo_state, demo_action, gamma, tau, T: int) -> SlotData:
    K = tau.shape[0]
    kk, jj = (tau >= 0).nonzero(as_tuple=True)
    tt = tau[kk, jj]
    st = demo_state.new_zeros(T, K, demo_state.shape[-1])
    st[..., 6] = 1.0
    ac = demo_action.new_zeros(T, K, 4)
    ga = gamma.new_zeros(T, K, 6)
    w = demo_state.new_zeros(T, K)
    st[tt, kk] = demo_state[kk, jj]
    ac[tt, kk] = demo_action[kk, jj]
    ga[tt, kk] = gamma[kk, jj]
    w[tt, kk] = 1.0
    return SlotData(st, ac, ga, w)


def slots_from_occupancy(demo_state, demo_action, gamma, occ: Tensor, min_weight: float = 1e-3) -> SlotData:
    """``occ (K, N, T)`` soft occupancies -> weighted pseudo-observations per slot."""
    W = occ.sum(1)  # (K, T)
    Wc = W.clamp(min=1e-12)[..., None]
    vec = torch.cat((demo_state[..., 0:6], demo_state[..., 10:13]), -1)
    mean_vec = occ.transpose(1, 2) @ vec / Wc  # (K, T, 9)
    q = demo_state[..., QUAT]
    # chordal mean of quaternions: signs aligned to each demo's first frame, continuous per demo
    q = _continuous_quats(q)
    mean_q = quat_normalize(occ.transpose(1, 2) @ q + 1e-12)
    st = torch.cat((mean_vec[..., 0:6], mean_q, mean_vec[..., 6:9]), -1)
    ac = occ.transpose(1, 2) @ demo_action / Wc
    ga = occ.transpose(1, 2) @ gamma / Wc
    w = torch.where(W > min_weight, W, torch.zeros_like(W))
    return SlotData(st.transpose(0, 1), ac.transpose(0, 1), ga.transpose(0, 1), w.transpose(0, 1))


def _continuous_quats(q: Tensor) -> Tensor:
    """Flip signs along each sequence ``(K, N, 4)`` so neighbours have ``q_j . q_{j-1} >= 0``."""
    d = (q[:, 1:] * q[:, :-1]).sum(-1)
    flips = torch.cumsum((d < 0).to(torch.int64), 1) % 2
    sign = torch.cat((torch.ones_like(flips[:, :1]), 1 - 2 * flips), 1).to(q)
    return q * sign[..., None]


def _demo_residuals(z: HiddenTrajectory, slots: SlotData, layout: Layout):
    """Residuals ``r0`` (M, 22) and Jacobians ``H`` (M, 22, c) of every observed slot
    about the nominal ``z``, ``r(dz) = r0 - H dz[cols]``, on the columns ``cols (M, c)``
    it touches (the ``base`` shared ones, then its demo's 3 drift columns), with the
    slots' (t, k) and weights. Returns ``(r0, H, t, k, w, cols)``."""
    tt, kk = (slots.w > 0).nonzero(as_tuple=True)
    y = slots.state[tt, kk]
    s = z.state[tt]
    M = kk.shape[0]
    r = y.new_zeros(M, OBS_DIM)
    dpos = y[:, 0:3] - s[:, 0:3]
    if layout.drift:
        dpos = dpos - z.drift[kk, tt]
    r[:, 0:3] = dpos
    r[:, 3:6] = y[:, 3:6] - s[:, 3:6]
    e = quat_log(quat_mul(quat_conj(s[:, QUAT]), y[:, QUAT]))
    r[:, 6:9] = e
    r[:, 9:12] = y[:, RATE] - s[:, RATE]
    r[:, 12:16] = slots.action[tt, kk] - z.action[tt]
    if layout.bias:
        r[:, 16:22] = slots.gamma[tt, kk] - z.bias[tt]
    base = layout.base
    cols = torch.arange(base, device=y.device).expand(M, base)
    if layout.drift:
        cols = torch.cat((cols, base + 3 * kk[:, None] + torch.arange(3, device=y.device)), 1)
    H = y.new_zeros(M, OBS_DIM, cols.shape[1])
    eye3 = torch.eye(3, dtype=y.dtype, device=y.device)
    H[:, 0:3, 0:3] = eye3
    H[:, 3:6, 3:6] = eye3
    # log(exp(-dphi) exp(e)) = e - J_l^{-1}(e) dphi
    H[:, 6:9, 6:9] = so3_left_jacobian_inv(e)
    H[:, 9:12, 9:12] = eye3
    H[:, 12:16, layout.U] = torch.eye(4, dtype=y.dtype, device=y.device)
    if layout.bias:
        H[:, 16:22, layout.B] = torch.eye(6, dtype=y.dtype, device=y.device)
    if layout.drift:
        H[:, 0:3, base : base + 3] = eye3
    return r, H, tt, kk, slots.w[tt, kk], cols


def demo_fit(z: HiddenTrajectory, demo_state, demo_action, gamma, tau, layout: Layout) -> list[dict]:
    """How well each demo agrees with the trajectory ``z`` at its alignment ``tau``: RMS
    over its frames of the residuals of :func:`build_observations` (position with its
    drift, m; velocity m/s; attitude deg; rates rad/s; controls), the position residual
    without its drift (m), the drift's largest excursion (m) and the demo's mean time
    rate (hidden steps per frame / factor: 1 = nominal tempo)."""
    T = z.state.shape[0]
    slots = slots_from_tau(demo_state, demo_action, gamma, tau, T)
    r, _, tt, kk, _, _ = _demo_residuals(z, slots, layout)
    K = tau.shape[0]
    out = []
    for k in range(K):
        m = kk == k
        rk = r[m]
        rms = lambda a: float(a.pow(2).sum(-1).mean().sqrt()) if a.numel() else float("nan")  # noqa: E731
        n = int((tau[k] >= 0).sum())
        tk = tau[k, :n]
        no_drift = rk[:, 0:3] + (z.drift[k, tt[m]] if layout.drift else 0.0)
        out.append({
            "frames": n,
            "pos_m": rms(rk[:, 0:3]), "vel_m_s": rms(rk[:, 3:6]), "att_deg": math.degrees(rms(rk[:, 6:9])),
            "rate_rad_s": rms(rk[:, 9:12]), "control": rms(rk[:, 12:16]),
            "pos_without_drift_m": rms(no_drift),
            "drift_max_m": float(z.drift[k].norm(dim=-1).max()) if layout.drift else 0.0,
            "time_rate": float((tk[-1] - tk[0]) / max(n - 1, 1)),
        })  # fmt: skip
    return out


def _prior_rows(z: HiddenTrajectory, priors: list[tuple[Prior, Tensor, Tensor]], layout: Layout):
    """Rows of the prior observations ``rho = kappa(z_t) + omega`` linearised at ``z``:
    residual ``rho - kappa(sbar_t)`` and ``H = d kappa(sbar [+] ds) / d ds``, whitened by
    ``1/sigma``; ``(T, P)``, ``(T, P, n)``, mask ``(T, P)``."""
    T = z.state.shape[0]
    n = layout.dim
    ys, Hs, ms = [], [], []
    for prior, value, window in priors:
        def kap(ds, s, prior=prior):
            return prior.kappa(boxplus(s, ds))

        zs = z.state.new_zeros(T, 12)
        k0 = torch.func.vmap(kap)(zs, z.state)
        J = torch.func.vmap(torch.func.jacfwd(kap))(zs, z.state)  # (T, r, 12)
        r = k0.shape[-1]
        Hp = z.state.new_zeros(T, r, n)
        Hp[:, :, layout.S] = J
        ys.append((value.to(k0) - k0) / prior.sigma)
        Hs.append(Hp / prior.sigma)
        ms.append(window[:, None].expand(T, r))
    if not ys:
        e = z.state.new_zeros(T, 0)
        return e, z.state.new_zeros(T, 0, n), torch.zeros(T, 0, dtype=torch.bool, device=z.state.device)
    return torch.cat(ys, 1), torch.cat(Hs, 1), torch.cat(ms, 1)


def build_observations(z: HiddenTrajectory, slots: SlotData, layout: Layout, obs_chol: Tensor, priors) -> Observations:
    """Assemble the whitened observation model in information form.

    Each slot is whitened by ``sqrt(w) L^{-1}`` with ``Sigma^(y) = L L^T`` the observation
    covariance (state, control and bias noise): ``y' = sqrt(w) L^{-1} r0``,
    ``H' = sqrt(w) L^{-1} H``, so the smoother sees unit noise; prior rows are whitened
    by ``1/sigma``. Only the per-step sums ``J_t, h_t`` are formed (no dense
    ``(T, 22 K, n)`` matrix).
    """
    T, K = slots.w.shape
    n = layout.dim
    r, H, tt, kk, w, cols = _demo_residuals(z, slots, layout)
    rows = OBS_DIM if layout.bias else 16
    sw = w.sqrt()[:, None]
    yw = torch.linalg.solve_triangular(obs_chol, r[:, :rows, None], upper=False)[..., 0] * sw
    Hw = torch.linalg.solve_triangular(obs_chol, H[:, :rows, :], upper=False) * sw[..., None]
    # J_t[cols, cols] += H'^T H', h_t[cols] += H'^T y' on each slot's c columns only
    c = cols.shape[1]
    J = r.new_zeros(T, n, n).index_put_(
        (tt[:, None, None].expand(-1, c, c), cols[:, :, None].expand(-1, c, c), cols[:, None, :].expand(-1, c, c)),
        Hw.transpose(-1, -2) @ Hw, accumulate=True,
    )  # fmt: skip
    h = r.new_zeros(T, n).index_put_((tt[:, None].expand(-1, c), cols), (Hw.transpose(-1, -2) @ yw[..., None])[..., 0], accumulate=True)
    nrows = torch.zeros(T, dtype=torch.long, device=r.device).index_add_(0, tt, torch.full_like(tt, rows))
    yy = (yw * yw).sum()
    py, pH, pm = _prior_rows(z, priors, layout)
    if py.shape[1]:
        pHm = pH * pm[..., None]
        pym = py * pm
        J = J + pHm.transpose(-1, -2) @ pHm
        h = h + (pHm.transpose(-1, -2) @ pym[..., None])[..., 0]
        nrows = nrows + pm.sum(1)
        yy = yy + (pym * pym).sum()
    # log det of the unwhitened noise covariance of every observed row (the likelihood
    # of the residuals is that of the whitened ones times |det(whitening)|)
    logdet = 2 * torch.log(torch.diagonal(obs_chol)).sum() * tt.numel() - rows * torch.log(w).sum()
    for (p, v, _), m in zip(priors, _split_prior_masks(pm, priors)):
        logdet = logdet + 2 * math.log(p.sigma) * m.sum()
    return Observations(J, h, nrows, yy, r, H, tt, w, cols, kk, logdet)


def _split_prior_masks(pm: Tensor, priors) -> list[Tensor]:
    out, i = [], 0
    for p, v, _ in priors:
        r = v.numel()
        out.append(pm[:, i : i + r])
        i += r
    return out


# --------------------------------------------------------------------------- M-step


def _process_second_moment(F, c, mean, cov, cross, dyn_rows: int | None = None) -> Tensor:
    """``sum_t E[e_t e_t^T]`` with ``e_t = dz_{t+1} - F_t dz_t - c_t`` under the smoothed
    posterior: ``(m_{t+1} - F m_t - c)(.)^T + P_{t+1} - F C_t^T - C_t F^T + F P_t F^T``,
    ``C_t = Cov(dz_{t+1}, dz_t)``. Returns ``(n, n)``.

    ``dyn_rows = r``: only the first r rows of every F_t differ from the identity's
    (:func:`linearize_transitions`: the state block; the rest are random walks), so with
    ``F = [Fs; 0 I]``, ``F X = [Fs X; X_{r:}]`` and ``F P F^T = [[Fs P Fs^T, (Fs P)_{:, r:}],
    [., P_{r:, r:}]]``: the products cost r/n of the dense ones (same sums to rounding)."""
    res = mean[1:] - (F @ mean[:-1, :, None])[..., 0] - c
    if dyn_rows is None:
        FC = F @ cross.transpose(-1, -2)
        S = res[:, :, None] * res[:, None, :] + cov[1:] - FC - FC.transpose(-1, -2) + F @ cov[:-1] @ F.transpose(-1, -2)
        return S.sum(0)
    r = dyn_rows
    Fs = F[:, :r]  # (T-1, r, n)
    P = cov[:-1]
    FsP = Fs @ P  # (T-1, r, n)
    FPF = P.sum(0)
    FPF[:r] = FsP.sum(0)
    FPF[:, :r] = FPF[:r].T.clone()  # symmetric: the column block is the row block's transpose
    FPF[:r, :r] = (FsP @ Fs.transpose(-1, -2)).sum(0)
    Ct = cross.transpose(-1, -2)
    FC = Ct.sum(0)
    FC[:r] = (Fs @ Ct).sum(0)
    S = res.T @ res + cov[1:].sum(0) - FC - FC.T + FPF
    return S
def _slot_second_moments(obs: Observations, mean, cov, rows: int) -> Tensor:
    """``E[(r0 - H dz)(.)^T]`` of every observed slot under the smoothed posterior,
    ``(M, rows, rows)``. (With soft alignment the scatter of the frames around their slot
    mean is not included: a slight underestimate of the observation noise.)"""
    Hm = obs.slot_H[:, :rows]  # (M, rows, c) on the columns obs.slot_cols (M, c)
    tt, cols = obs.slot_t, obs.slot_cols
    c = cols.shape[1]
    mean_c = mean[tt[:, None], cols]  # (M, c)
    cov_c = cov[tt[:, None, None].expand(-1, c, c), cols[:, :, None].expand(-1, c, c), cols[:, None, :].expand(-1, c, c)]
    res = obs.slot_r[:, :rows] - (Hm @ mean_c[:, :, None])[..., 0]
    return res[:, :, None] * res[:, None, :] + Hm @ cov_c @ Hm.transpose(-1, -2)


def _observation_second_moment(obs: Observations, mean, cov, rows: int, demo_scale: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``sum_slots (w / s_k) E[(r0 - H dz)(.)^T]`` over observed slots, ``(rows, rows)``, and
    the slot count ``sum w`` (``obs.slot_w`` already carries ``1 / s_k``, the per-demo
    noise scale of :func:`demo_noise_scales`, when ``demo_scale`` is given): the M-step
    ``Sigma^(y) = (1 / n) sum_slots E[r r^T] / s_k`` of ``Sigma^(y)_k = s_k Sigma^(y)``."""
    S = _slot_second_moments(obs, mean, cov, rows)
    w = obs.slot_w
    n = w.sum() if demo_scale is None else (w * demo_scale[obs.slot_k]).sum()
    return (S * w[:, None, None]).sum(0), n


def demo_noise_scales(obs: Observations, mean, cov, Sigma_y: Tensor, demo_scale: Tensor, rows: int) -> Tensor:
    """M-step of the per-demo observation noise scale ``s_k`` in ``Sigma^(y)_k = s_k
    Sigma^(y)`` (a demo flown worse than the others is trusted less):
    ``s_k = sum_{slots of k} w tr(Sigma^(y)^-1 E[r r^T]) / (rows sum w)``, then divided by
    their geometric mean (``Sigma^(y)`` holds the common scale). ``(K,)``."""
    S = _slot_second_moments(obs, mean, cov, rows)
    Li = torch.linalg.inv(torch.linalg.cholesky(Sigma_y[:rows, :rows]))
    e = (Li @ S @ Li.T).diagonal(dim1=-2, dim2=-1).sum(-1)  # tr(Sigma^-1 E[r r^T]) per slot
    w = obs.slot_w * demo_scale[obs.slot_k]  # the alignment's weights (without 1/s_k)
    K = demo_scale.shape[0]
    num = torch.zeros(K, dtype=e.dtype, device=e.device).index_add_(0, obs.slot_k, w * e)
    den = torch.zeros(K, dtype=e.dtype, device=e.device).index_add_(0, obs.slot_k, w) * rows
    s = num / den.clamp(min=1e-12)
    s = torch.where(den > 0, s, torch.ones_like(s)).clamp(min=1e-6)
    return s / s.log().mean().exp()


def _blocks(layout: Layout) -> list[tuple[str, list[slice]]]:
    """Tied covariance blocks of the process noise: drift shares one 3x3 over demos."""
    b = [("state", [layout.S]), ("control", [layout.U])]
    if layout.bias:
        b.append(("bias", [layout.B]))
    if layout.drift:
        b.append(("drift", [layout.D(k) for k in range(layout.n_demos)]))
    return b


def _tie(S: Tensor, count: float, layout: Layout, full: bool, floor: dict[str, Tensor]) -> Tensor:
    """The tied process covariance ``(n, n)`` from the summed second moment: one block
    per kind (state, control, bias; the drift block shared by all demos), diagonal
    unless ``full``, with its diagonal floored."""
    n = layout.dim
    Q = S.new_zeros(n, n)
    for name, sls in _blocks(layout):
        blk = sum(S[sl, sl] for sl in sls) / (count * len(sls))
        blk = 0.5 * (blk + blk.T)
        if not full:
            blk = torch.diag(torch.diagonal(blk))
        blk = blk + torch.diag((floor[name] - torch.diagonal(blk)).clamp(min=0))
        for sl in sls:
            Q[sl, sl] = blk
    return Q


# --------------------------------------------------------------------------- alignment cost


def _alignment_features(z: HiddenTrajectory, demo_state, demo_action, gamma, obs_var: Tensor, layout: Layout):
    """Feature vectors ``fy (K, N, D)`` of the demo frames and ``fz (K, T, D)`` of the
    hidden steps (per demo: with its drift) with ``C = 1/2 |fy_j - fz_t|^2``
    (see :func:`alignment_cost`). ``obs_var``: ``(22,)`` variances shared by the demos, or
    ``(K, 22)`` per demo."""
    sd = obs_var.sqrt()
    sd = sd[:, None, :] if sd.ndim == 2 else sd  # (K, 1, 22) broadcasts over frames / steps
    rows = OBS_DIM if layout.bias else 16

    def feats(state, action, gam, pos):
        q = state[..., QUAT]
        qq = (q[..., :, None] * q[..., None, :]).flatten(-2)
        rot_sd = sd[..., 6:9].pow(2).mean(-1, keepdim=True).sqrt()
        parts = [
            pos / sd[..., 0:3],
            state[..., 3:6] / sd[..., 3:6],
            state[..., RATE] / sd[..., 9:12],
            action / sd[..., 12:16],
            qq * (math.sqrt(2.0) / rot_sd),
        ]
        if layout.bias:
            parts.append(gam / sd[..., 16:rows])
        return torch.cat(parts, -1)

    fy = feats(demo_state, demo_action, gamma, demo_state[..., 0:3])  # (K, N, D)
    K = demo_state.shape[0]
    pos_z = z.state[None, :, 0:3].expand(K, -1, -1)  # (K, T, 3)
    if layout.drift:
        pos_z = pos_z + z.drift
    fz = feats(z.state[None].expand(K, -1, -1), z.action[None].expand(K, -1, -1), z.bias[None].expand(K, -1, -1), pos_z)
    return fy, fz


def alignment_cost(z: HiddenTrajectory, demo_state, demo_action, gamma, obs_var: Tensor, layout: Layout) -> Tensor:
    """``C[k, j, t] = 1/2 |r(y^k_j, z_t)|^2_{Sigma^(y)}``, the negative log-likelihood (up
    to a constant per frame) of frame j of demo k at hidden step t, ``(K, N, T)``.

    Every part of the residual is a difference of feature vectors, so C is a batched
    squared distance (one matmul, like ``torch.cdist``): positions (with demo k's drift
    ``delta^k_t``), velocities, rates, controls and observed bias, each over its std;
    attitude by the chordal metric ``|q1 q1^T - q2 q2^T|_F^2 = 2 sin^2(theta/2) ~
    theta^2/2`` of the rotation angle, scaled by the mean attitude variance (the exact
    log map would not factor into a matmul). :func:`alignment_cost_banded` computes
    the same numbers on a band only.
    """
    fy, fz = _alignment_features(z, demo_state, demo_action, gamma, obs_var, layout)
    d2 = (fy * fy).sum(-1, keepdim=True) + (fz * fz).sum(-1)[:, None, :] - 2 * fy @ fz.transpose(1, 2)
    return 0.5 * d2.clamp(min=0)


def alignment_cost_banded(
    z: HiddenTrajectory, demo_state, demo_action, gamma, obs_var: Tensor, layout: Layout, start: Tensor, width: int, rows: int = 256
):
    """:func:`alignment_cost` on a band: ``values[k, j, w] = C[k, j, start[k, j] + w]``,
    ``w < width``, returned as :class:`~heli_torch.inference.alignment.BandedCost`
    (memory ``K x N x W`` instead of ``K x N x T``).

    Computed ``rows`` frames at a time: one matmul ``fy[j0:j1] fz[a:b]^T`` over the union
    ``[a, b)`` of their windows (``start`` is near-monotone in j, so ``b - a`` is about
    ``W + 3 rows``), then the band is gathered out of it:
    ``C = 1/2 (|fy_j|^2 + |fz_t|^2 - 2 fy_j . fz_t)``, clamped at 0.

    Args:
        start: (K, N) long first hidden step of each row's window, ``0 <= start <= T - width``.
        width: W, cells per row.
    """
    from .alignment import BandedCost

    fy, fz = _alignment_features(z, demo_state, demo_action, gamma, obs_var, layout)
    K, N, _ = fy.shape
    T = fz.shape[1]
    if start.shape != (K, N) or not 1 <= width <= T or int(start.min()) < 0 or int(start.max()) > T - width:
        raise ValueError(f"alignment_cost_banded: start must be ({K}, {N}) in 0..T-width with 1 <= width <= T = {T}; "
                         f"got start {tuple(start.shape)}, width {width}")  # fmt: skip
    ny = (fy * fy).sum(-1)  # (K, N)
    nz = (fz * fz).sum(-1)  # (K, T)
    out = fy.new_empty(K, N, width)
    w = torch.arange(width, device=fy.device)
    lo_all, hi_all = start.cpu(), (start + width).cpu()
    for k in range(K):
        for j0 in range(0, N, rows):
            j1 = min(N, j0 + rows)
            a, b = int(lo_all[k, j0:j1].min()), int(hi_all[k, j0:j1].max())
            M = fy[k, j0:j1] @ fz[k, a:b].T  # (B, b-a)
            idx = start[k, j0:j1, None] - a + w  # (B, W)
            blk = out[k, j0:j1]
            torch.gather(M, 1, idx, out=blk)
            blk.mul_(-2.0).add_(ny[k, j0:j1, None]).add_(nz[k, a:b][idx])
            blk.clamp_(min=0).mul_(0.5)
    return BandedCost(out, start, T)


def compress_information(J: Tensor, h: Tensor, rows: Tensor, yy: Tensor, rel_tol: float = 1e-12):
    """Exact compression of whitened observations ``y = H x + v``, ``v ~ N(0, I_m)``, given
    in information form ``J = H^T H``, ``h = H^T y``, to at most ``n`` rows per step.

    With ``J = V diag(lam) V^T``, the pseudo-observation ``y' = lam^{-1/2} V^T h =
    lam^{1/2} V^T x + v'``, ``v' ~ N(0, I_r)`` (rows with ``lam > 0``), has the same
    likelihood function of ``x`` (``h`` lies in the range of ``J``), and
    ``log p(y) = log p(y') - 1/2 (|y|^2 - |y'|^2) - 1/2 (m - r) log(2 pi)``. Returns
    ``y' (T, n)``, ``H' (T, n, n)``, ``mask' (T, n)`` and that correction (summed over t).
    """
    lam, V = torch.linalg.eigh(0.5 * (J + J.transpose(-1, -2)))
    keep = lam > rel_tol * lam.amax(-1, keepdim=True).clamp(min=1e-300)
    lam_k = torch.where(keep, lam, torch.ones_like(lam))
    yp = torch.where(keep, (V.transpose(-1, -2) @ h[..., None])[..., 0] / lam_k.sqrt(), torch.zeros_like(lam))
    Hp = torch.where(keep[..., None], lam_k.sqrt()[..., None] * V.transpose(-1, -2), torch.zeros_like(V))
    r_t = keep.sum(-1)
    corr = -0.5 * (yy - (yp * yp).sum()) - 0.5 * math.log(2 * math.pi) * (rows - r_t).sum()
    return yp, Hp, keep, corr


def compress_observations(y: Tensor, H: Tensor, mask: Tensor, rel_tol: float = 1e-12):
    """:func:`compress_information` of dense whitened observations ``y (T, m)``,
    ``H (T, m, n)`` with a row mask ``(T, m)``."""
    Hm = H * mask[..., None]
    ym = y * mask
    J = Hm.transpose(-1, -2) @ Hm
    h = (Hm.transpose(-1, -2) @ ym[..., None])[..., 0]
    return compress_information(J, h, mask.sum(-1), (ym * ym).sum(), rel_tol)
