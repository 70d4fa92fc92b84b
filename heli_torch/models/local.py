"""Local models along the learned trajectory (paper section 4).

For every hidden step t, a model of the crude model's form is fitted by weighted least
squares on the time-aligned demonstration data, the weight of a sample at aligned time
t' being (paper, section 4)::

    W_t(t') = exp(-(t - t')^2 / sigma^2)          sigma ~ 1-2 s

and regularised toward the crude model ``theta_0`` (paper footnote 9: along a short
segment the data lie in a low-dimensional subspace, so the plain problem is
ill-conditioned)::

    theta_t = argmin sum_s W_t(t'_s) |Y_s - X_s theta|^2 + sum_i lambda_i (theta_i - theta_0i)^2
            = (X^T W_t X + Lambda)^-1 (X^T W_t Y + Lambda theta_0)

The samples ``(X_s, Y_s)`` are the ZOH-consistent integral equations of
:func:`heli_torch.dynamics.identify.regression_system`; a sample's aligned time is the
hidden step ``tau`` of its window's centre frame. ``lambda_i = ridge * mean_s X_si^2``
makes ``ridge`` the number of (unit-weight) samples the prior is worth, whatever the
units of regressor i. All T models come from one batched solve, so they are
precomputed, as the paper's controller needs.

Choosing ``ridge`` (measured, ``benchmarks/bench_paper.py`` maneuvers, RMS tracking of
the learned trajectory in the full simulator): the demos are flown in closed loop, so
the pilot's corrections correlate the controls with the state, and a weak prior lets
the local control gains collapse (ridge 20: the roll's C_3 fell from 45 to 2.5 and the
controller tracked the roll 3.4 m / 107 deg off). Leave-one-demo-out cross-validation of
the acceleration residual (``ridge="cv"``) still picks 10-30: demo-like data predict
demo-like data, the bias only shows when the controller flies. ridge 100 / 300 / 1000 /
crude-only tracked flip 0.40 / 0.41 / 0.44 / 0.47 m, tic-toc 0.42 / 0.29 / 0.32 / 0.38,
loop 0.31 / 0.32 / 0.34 / 0.42, roll (200) 1.41 vs 1.46; the default is 300. Refitting
with the controller's own flights (paper section 6) adds data whose inputs do not
follow the pilot's feedback.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from ..dynamics.crude import CrudeModel, TimeVaryingCrudeModel
from ..dynamics.identify import regression_system

__all__ = ["AlignedRecording", "LocalModelConfig", "LocalModels", "fit_local_models", "save_local_models", "load_local_models"]


@dataclass
class LocalModelConfig:
    sigma_s: float = 1.0  # time bandwidth sigma (s)
    ridge: float | str = 300.0  # prior strength toward the crude model, in samples; "cv": chosen per axis block
    ridge_grid: tuple[float, ...] = (10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)  # candidates of ridge="cv"
    window: int | None = None  # regression window (frames), default identify's 0.5 s
    correct: bool = True  # Euler-Maclaurin end correction of the feature integrals (xdot from the crude model)

    def __post_init__(self):
        if isinstance(self.ridge, str):
            if self.ridge != "cv":
                raise ValueError(f"local_models.ridge must be a number of samples >= 0 or 'cv', got {self.ridge!r}")
        elif not (isinstance(self.ridge, (int, float)) and self.ridge >= 0):
            raise ValueError(f"local_models.ridge must be a number of samples >= 0 or 'cv', got {self.ridge!r}")
        if not (isinstance(self.sigma_s, (int, float)) and self.sigma_s > 0):
            raise ValueError(f"local_models.sigma_s must be a time bandwidth > 0 (s), got {self.sigma_s!r}")
        if not self.ridge_grid or any(float(r) < 0 for r in self.ridge_grid):
            raise ValueError(f"local_models.ridge_grid must be ridges >= 0, got {self.ridge_grid!r}")
        if self.window is not None and (not isinstance(self.window, int) or self.window < 1):
            raise ValueError(f"local_models.window must be a number of frames >= 1 or null, got {self.window!r}")


@dataclass
class LocalModels:
    """``theta (T, P)`` local parameters, ``model`` the :class:`TimeVaryingCrudeModel`,
    ``n_eff (T,)`` effective sample count ``sum_s W_t(s)``, ``dt`` the hidden step (s)."""

    theta: Tensor
    model: TimeVaryingCrudeModel
    n_eff: Tensor
    dt: float
    sigma_s: float
    ridge: float | dict  # the prior strength used (by axis block when chosen by cross-validation)
    names: tuple[str, ...]


@dataclass
class AlignedRecording:
    """Flights time-aligned to the trajectory: ``state (K, N, 13)``, ``action (K, N, 4)``,
    ``lengths (K,)``, ``tau (K, N)`` the hidden step of every frame, ``dt`` the frame
    period (s). The demos with the learned alignment are one; the controller's own
    flights (paper section 6: the local models are refitted with them) are another,
    aligned on the clock, ``tau = t / dt_hidden``, since the controller tracks the
    trajectory in time."""

    state: Tensor
    action: Tensor
    lengths: Tensor
    tau: Tensor
    dt: float


def fit_local_models(
    state: Tensor,
    action: Tensor,
    lengths: Tensor,
    tau: Tensor,
    dt: float,
    dt_hidden: float,
    T: int,
    crude: CrudeModel,
    config: LocalModelConfig | None = None,
    extra: "list[AlignedRecording] | tuple[AlignedRecording, ...]" = (),
) -> LocalModels:
    """Fit the T local models.

    Args:
        state, action: ``(K, N, 13)``, ``(K, N, 4)`` demo recordings; lengths ``(K,)``.
        tau: ``(K, N)`` hidden step of every demo frame (the learned alignment).
        dt: demo frame period (s); dt_hidden: hidden step (s); T: hidden steps.
        crude: the crude model, the prior ``theta_0`` and the model form.
        config: ``ridge = "cv"`` chooses the prior strength of every axis block (u, v,
            w, p, q, r) from ``ridge_grid`` by leave-one-demo-out cross-validation: the
            held-out demo's squared residual ``|Y_s - X_s theta_{t(s)}|^2`` summed over
            its samples, the models fitted on the other demos (and ``extra``).
        extra: more aligned recordings (any frame rate), pooled with the demos, every
            sample weighted alike: ``X^T W_t X`` sums over all of them.
    """
    cfg = config or LocalModelConfig()
    if cfg.sigma_s <= 0:
        raise ValueError(f"sigma_s must be > 0 s, got {cfg.sigma_s}")
    cv = isinstance(cfg.ridge, str)  # "cv" (LocalModelConfig refuses any other string)
    if cv and state.shape[0] < 2:
        raise ValueError("ridge='cv' needs at least 2 demos (leave-one-demo-out)")
    sources = [AlignedRecording(state, action, lengths, tau, dt), *extra]
    dtype = state.dtype
    theta0 = crude.theta.to(dtype)
    pooled: dict = {}  # block key -> (terms, [Y], [X], [t_s], [demo id: k for the demos, -1 for extra])
    names = None
    for i, src in enumerate(sources):
        what = "tau" if i == 0 else f"extra[{i - 1}].tau"
        if src.tau.shape != src.state.shape[:2]:
            raise ValueError(f"{what} must be (K, N) = {tuple(src.state.shape[:2])}, got {tuple(src.tau.shape)}")
        sysm = regression_system(src.state.to(dtype), src.action.to(dtype), src.dt, src.lengths, rotor=crude.rotor,
                                 window=cfg.window, omega0=crude.omega0, correction_model=crude if cfg.correct else None)  # fmt: skip
        names = sysm.names
        valid = sysm.valid
        t_s = torch.gather(src.tau.to(dtype), 1, sysm.centre.clamp(max=src.tau.shape[1] - 1)) * dt_hidden  # (K, M) aligned time (s)
        who = torch.arange(valid.shape[0], device=valid.device)[:, None].expand_as(valid) if i == 0 else torch.full_like(valid, -1, dtype=torch.long)
        for key, (terms, Yb, Xb) in sysm.blocks.items():
            ent = pooled.setdefault(key, (terms, [], [], [], []))
            ent[1].append(Yb[valid])
            ent[2].append(Xb[valid])
            ent[3].append(t_s[valid])
            ent[4].append(who[valid])
    idx = {n: i for i, n in enumerate(names)}
    theta = theta0.expand(T, -1).clone()
    n_eff = None
    chosen: dict[str, float] = {}
    for key, (terms, Ys, Xs, ts, ws) in pooled.items():
        X = torch.cat(Xs)  # (S, r, P_b)
        Y = torch.cat(Ys)  # (S, r)
        t_all = torch.cat(ts)
        who = torch.cat(ws)
        ii = torch.tensor([idx[n] for n in terms], device=state.device)
        XtX = torch.einsum("sri,srj->sij", X, X)  # (S, P_b, P_b)
        XtY = torch.einsum("sri,sr->si", X, Y)
        scale = torch.diagonal(XtX, dim1=-2, dim2=-1).mean(0).clamp(min=1e-12)
        Pb = XtX.shape[-1]
        Z = torch.cat((XtX.flatten(1), XtY, torch.ones_like(XtY[:, :1])), 1)  # (S, P_b^2 + P_b + 1)

        def solve(ridge: float, keep: Tensor | None = None) -> Tensor:
            sums = _gaussian_sums(Z if keep is None else Z * keep.to(dtype)[:, None], t_all, T, dt_hidden, cfg.sigma_s)
            lam = ridge * scale
            G = sums[:, : Pb * Pb].unflatten(1, (Pb, Pb)) + torch.diag(lam)
            rhs = sums[:, Pb * Pb : Pb * Pb + Pb] + lam * theta0[ii]
            return torch.linalg.solve(G, rhs[..., None])[..., 0]  # (T, P_b)

        if n_eff is None:
            n_eff = _gaussian_sums(Z[:, -1:], t_all, T, dt_hidden, cfg.sigma_s)[:, 0]
        if cv:
            step = (t_all / dt_hidden).round().long().clamp(0, T - 1)
            scores = []
            for ridge in cfg.ridge_grid:
                sse = 0.0
                for k in range(state.shape[0]):
                    out = who == k
                    if not bool(out.any()):
                        continue
                    th_k = solve(float(ridge), ~out)
                    r = Y[out] - (X[out] @ th_k[step[out]][..., None])[..., 0]
                    sse += float(r.pow(2).sum())
                scores.append(sse)
            best = float(cfg.ridge_grid[min(range(len(scores)), key=scores.__getitem__)])
        else:
            best = float(cfg.ridge)
        chosen["+".join(terms)] = best
        # regression_system builds its rows in float64 (like identification: normal equations lose
        # half the digits); the local models come back in the caller's dtype (float32 on a GPU)
        theta[:, ii] = solve(best).to(dtype)
    model = TimeVaryingCrudeModel(theta, rotor=crude.rotor, omega0=crude.omega0)
    return LocalModels(theta, model, n_eff, dt_hidden, cfg.sigma_s, chosen if cv else cfg.ridge, names)


def _gaussian_sums(Z: Tensor, t_s: Tensor, T: int, dt_hidden: float, sigma: float) -> Tensor:
    """``(T, F)``: ``sum_s exp(-(t - t_s)^2 / sigma^2) Z_s`` at ``t = 0, dt_hidden, ...``.

    When every ``t_s`` is on the hidden grid (the learned alignment maps frames to
    hidden steps, so demo samples always are), the samples are binned per step and the
    bins convolved with the Gaussian by FFT (kernel cut at ``6 sigma``, where it is
    ``e^-36``): ``O(T log T)`` instead of the dense ``(T, S)`` weight matrix (the airshow:
    11773 x 30000). Otherwise the dense sum."""
    step = t_s / dt_hidden
    j = step.round()
    if bool(((step - j).abs() < 1e-6).all()) and bool(((j >= 0) & (j < T)).all()):
        A = torch.zeros(T, Z.shape[1], dtype=Z.dtype, device=Z.device).index_add_(0, j.long(), Z)
        J = min(T - 1, int(math.ceil(6.0 * sigma / dt_hidden)))
        lag = torch.arange(-J, J + 1, dtype=Z.dtype, device=Z.device) * dt_hidden
        k = torch.exp(-(lag**2) / sigma**2)
        n = 1 << int(math.ceil(math.log2(T + 2 * J + 1)))
        fa = torch.fft.rfft(A, n=n, dim=0)
        fk = torch.fft.rfft(k, n=n)
        full = torch.fft.irfft(fa * fk[:, None], n=n, dim=0)  # full[m] = sum_j A[j] k[m - j]
        return full[J : J + T]
    th = torch.arange(T, dtype=Z.dtype, device=Z.device) * dt_hidden
    W = torch.exp(-((th[:, None] - t_s[None, :]) ** 2) / sigma**2)  # (T, S)
    return W @ Z


def save_local_models(path_stem: str | Path, lm: LocalModels) -> tuple[Path, Path]:
    """``<stem>.safetensors`` (theta, n_eff) and ``<stem>.json`` (names, dt, sigma, ridge)."""
    from safetensors.torch import save_file

    stem = Path(path_stem)
    t = stem.with_suffix(".safetensors")
    j = stem.with_suffix(".json")
    save_file({"theta": lm.theta.detach().cpu().contiguous(), "n_eff": lm.n_eff.detach().cpu().contiguous()}, str(t))
    j.write_text(json.dumps({
        "what": "heli_torch local models (paper section 4): crude-form parameters theta[t] per hidden step t",
        "param_names": list(lm.names), "dt_hidden_s": lm.dt, "sigma_s": lm.sigma_s, "ridge": lm.ridge,
        "rotor": "D_5" in lm.names, "steps": int(lm.theta.shape[0]),
    }, indent=2) + "\n")  # fmt: skip
    return t, j


def load_local_models(path_stem: str | Path, dtype: torch.dtype = torch.float64) -> LocalModels:
    from safetensors.torch import load_file

    stem = Path(path_stem)
    meta = json.loads(stem.with_suffix(".json").read_text())
    tens = load_file(str(stem.with_suffix(".safetensors")))
    theta = tens["theta"].to(dtype)
    names = tuple(meta["param_names"])
    if tuple(CrudeModel.param_names_for(meta["rotor"])) != names:
        raise ValueError(f"{stem}.json: param_names {names} do not match the crude model's")
    model = TimeVaryingCrudeModel(theta, rotor=meta["rotor"])
    return LocalModels(theta, model, tens["n_eff"].to(dtype), meta["dt_hidden_s"], meta["sigma_s"], meta["ridge"], names)
