r"""Identification of the crude model from recorded flights.

:func:`identify` fits, :func:`fit_and_score` fits on some episodes and scores the
open-loop prediction on the others (:mod:`.prediction`), :func:`load_params` reads the
parameter files the command ``python -m heli_torch.workflows.identify`` writes.

The crude model (:mod:`.crude`) is linear in its parameters ``theta``, so identification
is least squares once the *kinematic* part of the motion (gravity, the ``-w x v``
transport of body velocities, quaternion kinematics) is removed exactly, and once the
noisy recorded states are differentiated in a way that neither biases the fit nor
hides the correlation of its residuals.

**Integral (increment) equations** (``method="rk4_consistent"``, the default). Between
frames ``t`` and ``t+1`` the control ``u_t`` is held (zero-order hold). Written in NED,
the rigid-body equations of :mod:`.base` have no transport term,
``vdot = R(q) a_uvw + g e_down``, ``wdot = a_pqr``, ``Omegadot = a_Omega``; with the
crude model ``a_uvw = Phi_b(x, u) theta_lin`` (``Phi_b`` the 3 x 6 body design of
``A_x | A_y, D_0 | A_z, C_4, D_4``), integrating over one interval gives *exactly*::

    v_{t+1} - v_t - g e_down h = [ int_t^{t+h} R(q(s)) Phi_b(x(s), u_t) ds ] theta_lin
    w_{t+1} - w_t              = [ int_t^{t+h} Phi_pqr(x(s), u_t) ds ]       theta_pqr
    Omega_{t+1} - Omega_t      = [ int_t^{t+h} Phi_Omega(x(s), u_t) ds ]     theta_Omega

so the interval-average acceleration is regressed on the interval average of the
features, gravity and the rotation of thrust into NED taken along the path (attitude
at both ends). The three linear axes share one regression (3 equations per sample).
The integrals use the Euler-Maclaurin corrected trapezoid on the two recorded ends,
``G`` the integrand and ``Gdot = dG/dx . xdot`` its rate under the *held* ``u_t``::

    int G ds = h/2 (G_t + G_{t+1}) + h^2/12 (Gdot_t - Gdot_{t+1}) + O(h^5)

the local order of the RK4 step the model is flown with (hence the name). The plain
trapezoid (``iterations=0``) leaves a relative bias of about ``h^2 B^2 / 12`` (0.5 % on
the roll axis at 50 Hz). ``Gdot`` needs ``xdot``, hence ``theta``: a fixed point,
``iterations`` passes after the first (one suffices: it leaves ``(h^2 B^2 / 12)^2``).

**Noise.** Differencing noisy states amplifies the noise (``sqrt 2 sigma / h``), and
features taken at one end only correlate with it (errors in variables). Both sides
are filtered with one kernel ``w_j`` (``sum w_j = 1``) over ``k = window`` consecutive
intervals, which keeps the equation exact::

    y_m = sum_j w_j (x_{m+j+1} - x_{m+j}) / h,     Phi_m = sum_j w_j (int_j G ds) / h

``kernel="box"`` is the long-baseline difference ``(x_{m+k} - x_m) / (k h)`` with
integrated features; ``kernel="savgol"`` (``w_j ∝ (j+1)(k-j)``) is exactly the order-2
Savitzky-Golay derivative over ``k+1`` frames. With white noise, the trapezoid's equal
weight on both ends leaves target and feature noise uncorrelated. Then::

    theta = (Phi^T Phi + Lambda)^-1 (Phi^T y + Lambda theta_0)
    Cov   = M/(M-P) (Phi^T Phi + Lambda)^-1 S (Phi^T Phi + Lambda)^-1

Overlapping windows of differenced noise make the residuals strongly (negatively)
correlated; ``S`` is the covariance of the score ``sum_m Phi_m^T r_m`` from the residual
spectrum (``stderr="spectral"``, :func:`._lsq.spectral_meat`), or a truncated-kernel
HAC (``"hac"``), which is noisy on slow regressors because it sums near-cancelling
autocovariances (see ``benchmarks/identify_bias.py``).

``method="finite_difference"`` is the classical alternative kept for comparison: the
Savitzky-Golay derivative (same increments, so the same ZOH-consistent averaged
control) regressed per body axis on features of the Savitzky-Golay *smoothed* state
at the window centre, ``a_b = R(q~)^T (vdot - g e_down)``; biased by the smoothing.

``Lambda = diag(lambda_i)`` is the ridge (``ridge``) toward ``theta_0`` (``prior``, 0
where not given): the Gaussian prior ``theta_i ~ N(theta_0i, s^2 / lambda_i)`` with
``s^2`` the residual variance of one sample, so ``lambda_i`` counts "samples of unit
regressor" the prior is worth.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import torch
from torch import Tensor

from ..geometry import quat_normalize, quat_rotate_inv, quat_to_rotmat
from ..state import ACCEL_NAMES, GRAVITY, QUAT, ROTOR_STATE_DIM, STATE_DIM
from ._lsq import KERNELS, hac_meat, kernel_weights, ridge_solve, smoothing_weights, spectral_meat, window_filter
from .base import DynamicsModel
from .crude import (
    AXIS_TERMS,
    NOMINAL_ROTOR_SPEED,
    PARAM_NAMES,
    ROTOR_AXIS_TERMS,
    ROTOR_PARAM_NAMES,
    CrudeModel,
    crude_features,
)
from .prediction import check_episodes, multistep_prediction_error, one_step_error

__all__ = [
    "IdentificationResult",
    "RegressionSystem",
    "regression_system",
    "identify",
    "multistep_prediction_error",
    "one_step_error",
    "fit_and_score",
    "load_params",
    "kernel_weights",
]

METHODS = ("rk4_consistent", "finite_difference")
STDERRS = ("spectral", "hac")
LIN_NAMES: tuple[str, ...] = AXIS_TERMS[0] + AXIS_TERMS[1] + AXIS_TERMS[2]
ROTOR_ACCEL_NAME = "acc_omega"
DEFAULT_WINDOW_S = 0.5  # s, default baseline k h (see benchmarks/identify_bias.py)
_D = torch.float64
# residual channels of each regression block (state components whose increments it fits)
_CHANNELS = {"lin": ("vel_n", "vel_e", "vel_d"), "p": ("rate_p",), "q": ("rate_q",), "r": ("rate_r",),
             "omega": ("rotor",)}  # fmt: skip


@dataclass
class IdentificationResult:
    """What :func:`identify` found.

    Attributes:
        params, stderr: by parameter name (:data:`PARAM_NAMES`, then the rotor terms);
            ``stderr`` is ``inf`` for parameters the data cannot determine.
        residual_std: RMS residual per acceleration axis (``acc_u .. acc_r``, and
            ``acc_omega``), body frame, of the window-averaged accelerations (m/s^2,
            rad/s^2).
        n_samples: regression samples (windows) used.
        model: a :class:`CrudeModel` with ``params``.
        theta, cov: ``(P,)`` and ``(P, P)`` in :attr:`CrudeModel.param_names` order.
        gram: ``Phi^T Phi (P, P)`` without the ridge (block diagonal).
        noise: per residual channel (``vel_n .. vel_d, rate_p .. rate_r, rotor``) of
            ``rk4_consistent``: ``meas_std``, the white measurement-noise std (state
            units) implied by the lag-1 autocovariance of the per-interval residuals,
            ``g_1 = -sigma^2 / h^2``, and ``eq_std``, the rest of their variance
            (acceleration units: model error, noise in the features).
        rank_deficient: names the data could not separate (solved by pseudo-inverse).
    """

    params: dict[str, float]
    stderr: dict[str, float]
    residual_std: dict[str, float]
    n_samples: int
    model: CrudeModel
    theta: Tensor
    cov: Tensor
    gram: Tensor
    method: str
    window: int
    kernel: str
    stderr_method: str
    iterations: int
    noise: dict[str, dict[str, float]] = field(default_factory=dict)
    rank_deficient: tuple[str, ...] = ()
    options: dict = field(default_factory=dict)

    def z_scores(self, truth: Mapping[str, float]) -> dict[str, float]:
        """``(theta_hat - theta_true) / stderr`` for the names in ``truth``."""
        return {k: (self.params[k] - float(v)) / self.stderr[k] for k, v in truth.items() if k in self.params}


# ----------------------------------------------------------------------------- inputs


def _per_name(value, names: tuple[str, ...], what: str) -> Tensor:
    """A float (every name) or a dict by name (others 0) -> ``(P,)``."""
    if value is None:
        return torch.zeros(len(names), dtype=_D)
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ValueError(f"{what} has unknown parameter name(s) {unknown}; expected names among {list(names)}")
        return torch.tensor([float(value.get(k, 0.0)) for k in names], dtype=_D)
    return torch.full((len(names),), float(value), dtype=_D)


# ----------------------------------------------------------------------------- integrals


def _integrand(x: Tensor, u: Tensor, rotor: bool, omega0: float) -> Tensor:
    """``G(x, u) (..., F)``: the NED design ``R(q) Phi_b`` (3 x 6, flattened), then the
    regressors of p, q, r (4 each) and, with ``rotor``, of Omega (6)."""
    f = crude_features(x, u, rotor, omega0)
    z = torch.zeros_like(f[0])
    Pb = torch.stack(
        (torch.cat((f[0], z, z, z, z, z), -1), torch.cat((z, f[1], z, z, z), -1), torch.cat((z, z, z, f[2]), -1)),
        -2,
    )  # (..., 3 body rows u v w, 6 params)
    return torch.cat(((quat_to_rotmat(x[..., QUAT]) @ Pb).flatten(-2), *f[3:]), -1)


def _integrand_rate(x: Tensor, u: Tensor, xdot: Tensor, rotor: bool, omega0: float, eps: float = 1e-5) -> Tensor:
    """``Gdot = dG/dx . xdot`` at fixed ``u`` by a central difference over ``+-eps`` s
    (relative error ~1e-10, far below what the ``h^2/12`` term needs; forward-mode AD
    would import torch._dynamo here, seconds at first use)."""
    return (_integrand(x + eps * xdot, u, rotor, omega0) - _integrand(x - eps * xdot, u, rotor, omega0)) / (2 * eps)


def _increments(x: Tensor, h: float) -> Tensor:
    """Interval-average accelerations ``(K, N-1, 6|7)``: ``(v_{t+1} - v_t)/h - g e_down``
    (NED) and ``(w, Omega)`` increments over h."""
    g_down = x.new_tensor([0.0, 0.0, GRAVITY])
    return torch.cat((x[:, 1:, 3:6] - x[:, :-1, 3:6] - g_down * h, x[:, 1:, 10:] - x[:, :-1, 10:]), -1) / h


def _interval_features(x: Tensor, u: Tensor, h: float, rotor: bool, omega0: float, model: DynamicsModel | None = None) -> Tensor:
    """Interval-average features ``(K, N-1, F)``: the trapezoid of the integrand over each
    held-control interval, with the Euler-Maclaurin end correction when ``model``
    supplies ``xdot`` (module doc)."""
    x0, x1, uu = x[:, :-1], x[:, 1:], u[:, :-1]
    trap = 0.5 * h * (_integrand(x0, uu, rotor, omega0) + _integrand(x1, uu, rotor, omega0))
    if model is not None:
        trap = trap + (h * h / 12.0) * (
            _integrand_rate(x0, uu, model.derivative(x0, uu), rotor, omega0)
            - _integrand_rate(x1, uu, model.derivative(x1, uu), rotor, omega0)
        )
    return trap / h


def _integral_blocks(Y: Tensor, Phi: Tensor, rotor: bool) -> dict:
    """Regression blocks of ``rk4_consistent`` from targets ``Y (K, M, 6|7)`` and
    filtered integrals ``Phi (K, M, F)`` (any leading ``(K, M)``, e.g. per interval)."""
    K, M = Phi.shape[:2]
    blocks = {"lin": (LIN_NAMES, Y[..., 0:3], Phi[..., :18].reshape(K, M, 3, 6))}
    axes = [("p", AXIS_TERMS[3]), ("q", AXIS_TERMS[4]), ("r", AXIS_TERMS[5])] + ([("omega", ROTOR_AXIS_TERMS)] if rotor else [])
    for j, (key, terms) in enumerate(axes):
        blocks[key] = (terms, Y[..., 3 + j : 4 + j], Phi[..., None, 18 + 4 * j : 18 + 4 * j + len(terms)])
    return blocks


def _fd_blocks(x: Tensor, u: Tensor, Y: Tensor, w: Tensor, rotor: bool, omega0: float) -> dict:
    """Per-body-axis blocks of ``finite_difference``: targets ``a_b = R(q~)^T (vdot - g)``,
    ``wdot``, ``Omegadot`` on features of the SG-smoothed window centre ``x~`` and the
    kernel-averaged control (what the derivative kernel sees under the ZOH)."""
    k = w.numel()
    xs = window_filter(x, smoothing_weights(k, x.dtype, x.device))  # (K, M, n)
    xs = torch.cat((xs[..., :6], quat_normalize(xs[..., QUAT]), xs[..., 10:]), -1)
    feats = crude_features(xs, window_filter(u, w), rotor, omega0)
    targets = list(quat_rotate_inv(xs[..., QUAT], Y[..., 0:3]).unbind(-1)) + list(Y[..., 3:].unbind(-1))
    keys = ["u", "v", "w", "p", "q", "r", "omega"]
    terms = list(AXIS_TERMS) + [ROTOR_AXIS_TERMS]
    return {key: (t, y[..., None], f[..., None, :]) for key, t, y, f in zip(keys, terms, targets, feats)}


def _noise_diagnostics(blocks: dict, theta: Tensor, idx: dict, valid: Tensor, h: float) -> dict:
    """Per channel, from the per-interval residuals ``rho`` (blocks with ``M = N-1``):
    white measurement noise ``sigma = h sqrt(-g_1)`` (``g_l`` the lag-l autocovariance;
    differenced white noise has ``g_1 = -sigma^2 / h^2``) and the rest of the variance,
    ``eq_std = sqrt(g_0 - 2 sigma^2 / h^2)``."""
    v = valid.to(theta)
    vv = v[:, :-1] * v[:, 1:]
    out = {}
    for key, (terms, Yb, Xb) in blocks.items():
        rho = Yb - torch.einsum("kmrp,p->kmr", Xb, theta[[idx[n] for n in terms]])
        for c, ch in enumerate(_CHANNELS[key]):
            e = rho[..., c]
            g0 = float((e * e * v).sum() / v.sum())
            g1 = float((e[:, :-1] * e[:, 1:] * vv).sum() / vv.sum().clamp(min=1))
            s2 = max(-g1 * h * h, 0.0)
            out[ch] = {"meas_std": math.sqrt(s2), "eq_std": math.sqrt(max(g0 - 2 * s2 / (h * h), 0.0))}
    return out


# ----------------------------------------------------------------------------- identify


def identify(
    states: Tensor,
    actions: Tensor,
    dt: float,
    lengths: Tensor | None = None,
    rotor: bool = False,
    ridge: float | Mapping[str, float] = 0.0,
    prior: Mapping[str, float] | None = None,
    method: str = "rk4_consistent",
    window: int | None = None,
    kernel: str = "box",
    stderr: str = "spectral",
    hac_lag: int | None = None,
    iterations: int = 1,
    omega0: float = NOMINAL_ROTOR_SPEED,
) -> IdentificationResult:
    """Least-squares crude-model parameters from recorded flights (equations: module doc).

    Args:
        states: ``(K, N, 13)`` (14 with rotor speed, rad/s, last) recorded states, or
            ``(N, n)`` for one episode. Frames at or past ``lengths`` are ignored.
        actions: ``(K, N, 4)``, ``actions[:, t]`` held over ``[t, t+dt]``.
        dt: frame period (s).
        lengths: ``(K,)`` valid frames per episode (default all ``N``); no difference or
            window crosses an episode boundary or end.
        rotor: also fit the rotor-speed equation (survey eq. 12, 14-D states), thrust
            scaled by ``s = (Omega / omega0)^2``.
        ridge: ``lambda_i >= 0`` for every parameter, or a dict by name (others 0).
        prior: ``theta_0`` by name that the ridge pulls toward (others 0).
        method: ``"rk4_consistent"`` or ``"finite_difference"``.
        window: intervals per sample ``k`` (default ``round(0.5 s / dt)``).
        kernel: ``"box"`` or ``"savgol"`` (``finite_difference`` always uses savgol).
        stderr: ``"spectral"`` or ``"hac"``.
        hac_lag: truncation lag of ``"hac"`` in windows (default ``k + 5``).
        iterations: Euler-Maclaurin passes of ``rk4_consistent`` (0: plain trapezoid).

    Returns:
        :class:`IdentificationResult`.

    Raises:
        ValueError: bad shapes, lengths, names or options, or no more samples than
            parameters.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    if stderr not in STDERRS:
        raise ValueError(f"stderr must be one of {STDERRS}, got {stderr!r}")
    if isinstance(dt, bool) or not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    x, u, lengths = check_episodes(states, actions, lengths, ROTOR_STATE_DIM if rotor else None)
    x = x[..., : ROTOR_STATE_DIM if rotor else STATE_DIM]
    h = float(dt)
    k = max(1, round(DEFAULT_WINDOW_S / h)) if window is None else int(window)
    if k < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    names = CrudeModel.param_names_for(rotor)
    P = len(names)
    dev = x.device
    lam = _per_name(ridge, names, "ridge").to(dev)
    if (lam < 0).any() or not torch.isfinite(lam).all():
        raise ValueError(f"ridge must be finite and >= 0, got {ridge}")
    theta0 = _per_name(prior, names, "prior").to(dev)
    K, N = x.shape[:2]
    M = N - k  # windows per episode: intervals m .. m+k-1, frames m .. m+k
    valid = torch.arange(max(M, 0), device=dev)[None, :] + k <= lengths[:, None] - 1
    n_valid = int(valid.sum())
    if n_valid <= P:
        raise ValueError(f"only {n_valid} samples of window {k} for {P} parameters; need longer episodes or a shorter window")
    if method == "finite_difference":
        kernel, iterations = "savgol", 0
    lag = k + 5 if hac_lag is None else int(hac_lag)

    w = kernel_weights(kernel, k, _D, dev)
    uu = u[:, :-1]
    y1 = _increments(x, h)
    Y = window_filter(y1, w)  # (K, M, 6|7) window-average accelerations (linear ones in NED)
    idx = {n: i for i, n in enumerate(names)}

    def solve(blocks):  # blocks: key -> (names, Y (K, M, r), X (K, M, r, P_b))
        sols = {key: ridge_solve(Xb, Yb, valid, lam[[idx[n] for n in t]], theta0[[idx[n] for n in t]])
                for key, (t, Yb, Xb) in blocks.items()}  # fmt: skip
        theta = torch.zeros(P, dtype=_D, device=dev)
        for key, (t, _, _) in blocks.items():
            theta[[idx[n] for n in t]] = sols[key].theta
        return theta, sols

    noise = {}
    if method == "rk4_consistent":
        X1 = _interval_features(x, u, h, rotor, omega0)  # (K, N-1, F) interval-average features
        for it in range(iterations + 1):
            blocks = _integral_blocks(Y, window_filter(X1, w), rotor)
            theta, sols = solve(blocks)
            if it < iterations:  # Euler-Maclaurin end correction, xdot from the current theta
                mdl = CrudeModel(dict(zip(names, theta.tolist())), rotor=rotor, omega0=omega0).to(dev)
                X1 = _interval_features(x, u, h, rotor, omega0, mdl)
        centre = x[:, k // 2 : k // 2 + M]  # frame at (or just before) each window's centre
        acc_res = list(quat_rotate_inv(centre[..., QUAT], sols["lin"].residual).unbind(-1))
        vi = torch.arange(N - 1, device=dev)[None, :] <= lengths[:, None] - 2
        noise = _noise_diagnostics(_integral_blocks(y1, X1, rotor), theta, idx, vi, h)
    else:
        blocks = _fd_blocks(x, uu, Y, w, rotor, omega0)
        theta, sols = solve(blocks)
        acc_res = [sols[key].residual[..., 0] for key in ("u", "v", "w")]
    acc_res += [sols[key].residual[..., 0] for key in ("p", "q", "r", "omega") if key in sols]

    cov = torch.zeros(P, P, dtype=_D, device=dev)
    gram = torch.zeros(P, P, dtype=_D, device=dev)
    bad = []
    for key, (terms, _, Xb) in blocks.items():
        sol = sols[key]
        if stderr == "spectral":
            S = spectral_meat(Xb, sol.residual, valid)
        else:
            S = hac_meat(Xb, sol.residual, valid, lag)
        cv = sol.bread @ S @ sol.bread * (n_valid / max(n_valid - len(terms), 1))
        for i in sol.deficient:
            cv[i, i] = float("inf")
            bad.append(terms[i])
        ii = torch.tensor([idx[n] for n in terms], device=dev)
        cov[ii[:, None], ii[None, :]] = cv
        gram[ii[:, None], ii[None, :]] = sol.gram
    vm = valid.to(_D)
    acc_names = ACCEL_NAMES + ((ROTOR_ACCEL_NAME,) if rotor else ())
    residual_std = {n: float(torch.sqrt((r * r * vm).sum() / vm.sum())) for n, r in zip(acc_names, acc_res)}
    params = dict(zip(names, theta.tolist()))
    return IdentificationResult(
        params=params,
        stderr=dict(zip(names, torch.sqrt(torch.diagonal(cov).clamp(min=0)).tolist())),
        residual_std=residual_std,
        n_samples=n_valid,
        model=CrudeModel(params, rotor=rotor, omega0=omega0),
        theta=theta,
        cov=cov,
        gram=gram,
        method=method,
        window=k,
        kernel=kernel,
        stderr_method=stderr,
        iterations=iterations,
        noise=noise,
        rank_deficient=tuple(bad),
        options={"dt": h, "hac_lag": lag, "omega0": omega0, "ridge": lam.tolist(), "prior": theta0.tolist()},
    )


@dataclass
class RegressionSystem:
    """The least-squares system of ``rk4_consistent`` without solving it, for weighted
    variants (the local models of paper section 4 weight every sample by its aligned
    time): ``blocks[key] = (names, Y (K, M, r), X (K, M, r, P_b))`` with the block's
    equations ``Y = X theta_b``; ``valid (K, M)``; ``centre (K, M)`` the frame index at
    each window's centre; ``window`` k."""

    blocks: dict
    valid: Tensor
    centre: Tensor
    window: int
    names: tuple[str, ...]


def regression_system(
    states: Tensor,
    actions: Tensor,
    dt: float,
    lengths: Tensor | None = None,
    rotor: bool = False,
    window: int | None = None,
    kernel: str = "box",
    omega0: float = NOMINAL_ROTOR_SPEED,
    correction_model: DynamicsModel | None = None,
) -> RegressionSystem:
    """Build the ``rk4_consistent`` regression (module doc) of recorded flights.

    ``correction_model`` supplies ``xdot`` for the Euler-Maclaurin end correction of the
    feature integrals (``None``: plain trapezoid).
    """
    x, u, lengths = check_episodes(states, actions, lengths, ROTOR_STATE_DIM if rotor else None)
    x = x[..., : ROTOR_STATE_DIM if rotor else STATE_DIM]
    h = float(dt)
    k = max(1, round(DEFAULT_WINDOW_S / h)) if window is None else int(window)
    K, N = x.shape[:2]
    M = N - k
    dev = x.device
    valid = torch.arange(max(M, 0), device=dev)[None, :] + k <= lengths[:, None] - 1
    w = kernel_weights(kernel, k, _D, dev)
    Y = window_filter(_increments(x, h), w)
    blocks = _integral_blocks(Y, window_filter(_interval_features(x, u, h, rotor, omega0, correction_model), w), rotor)
    centre = torch.arange(max(M, 0), device=dev)[None, :].expand(K, -1) + k // 2
    return RegressionSystem(blocks, valid, centre, k, CrudeModel.param_names_for(rotor))


# ----------------------------------------------------------------------------- fit and score


def fit_and_score(
    states: Tensor,
    actions: Tensor,
    dt: float,
    lengths: Tensor | None = None,
    holdout: float = 0.2,
    horizon_s: float = 1.0,
    **identify_kwargs,
) -> tuple[IdentificationResult, dict]:
    """Identify on part of the flights and score open-loop prediction on the rest.

    With ``K >= 2`` episodes the last ``max(1, round(holdout K))`` (at most ``K - 1``)
    are held out; with one episode its last ``holdout`` fraction is. ``holdout = 0``
    scores the training data (``"in_sample": True``).

    Returns:
        ``(result, fit)`` with ``fit = {"holdout", "in_sample", "train_episodes",
        "test_episodes", "prediction" (:func:`multistep_prediction_error` at
        ``horizon_s``), "one_step" (:func:`one_step_error`), "residual_std", "noise",
        "n_samples"}``.
    """
    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"holdout must be in [0, 1), got {holdout}")
    x, u, lengths = check_episodes(states, actions, lengths)
    K = x.shape[0]
    train_ep = test_ep = list(range(K))
    if holdout == 0:
        fit_data = test_data = (x, u, lengths)
    elif K >= 2:
        n_test = min(K - 1, max(1, round(holdout * K)))
        train_ep, test_ep = list(range(K - n_test)), list(range(K - n_test, K))
        fit_data = (x[: K - n_test], u[: K - n_test], lengths[: K - n_test])
        test_data = (x[K - n_test :], u[K - n_test :], lengths[K - n_test :])
    else:
        n = int(lengths[0])
        cut = int(round((1 - holdout) * n))
        fit_data = (x[:, :cut], u[:, :cut], lengths.clamp(max=cut))
        test_data = (x[:, cut:n], u[:, cut:n], None)
    res = identify(*fit_data[:2], dt, fit_data[2], **identify_kwargs)
    fit = {
        "holdout": float(holdout),
        "in_sample": holdout == 0,
        "train_episodes": train_ep,
        "test_episodes": test_ep,
        "prediction": multistep_prediction_error(res.model, *test_data[:2], dt, horizon_s, test_data[2]),
        "one_step": one_step_error(res.model, *test_data[:2], dt, test_data[2]),
        "residual_std": res.residual_std,
        "noise": res.noise,
        "n_samples": res.n_samples,
    }
    return res, fit


# ----------------------------------------------------------------------------- parameter files


def load_params(path: str | Path) -> dict[str, float]:
    """Crude-model parameters from a JSON file: a flat ``{"A_x": ..., ...}`` object or one
    with a ``"params"`` object (what ``python -m heli_torch.workflows.identify`` writes).

    Raises:
        ValueError: unreadable JSON, unknown names (listed), or non-numeric values.
        FileNotFoundError: no such file.
    """
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if isinstance(obj, dict) and isinstance(obj.get("params"), dict):
        obj = obj["params"]
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object of parameters by name")
    allowed = PARAM_NAMES + ROTOR_PARAM_NAMES
    unknown = sorted(set(obj) - set(allowed))
    if unknown:
        raise ValueError(f"{path}: unknown parameter name(s) {unknown}; expected names among {list(allowed)}")
    out = {}
    for k, v in obj.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{path}: parameter {k} must be a finite number, got {v!r}")
        out[k] = float(v)
    return out
