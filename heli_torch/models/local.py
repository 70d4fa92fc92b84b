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
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from ..dynamics.crude import CrudeModel, TimeVaryingCrudeModel
from ..dynamics.identify import regression_system

__all__ = ["LocalModelConfig", "LocalModels", "fit_local_models", "save_local_models", "load_local_models"]


@dataclass
class LocalModelConfig:
    sigma_s: float = 1.0  # time bandwidth sigma (s)
    ridge: float = 20.0  # prior strength toward the crude model, in samples
    window: int | None = None  # regression window (frames), default identify's 0.5 s
    correct: bool = True  # Euler-Maclaurin end correction of the feature integrals (xdot from the crude model)


@dataclass
class LocalModels:
    """``theta (T, P)`` local parameters, ``model`` the :class:`TimeVaryingCrudeModel`,
    ``n_eff (T,)`` effective sample count ``sum_s W_t(s)``, ``dt`` the hidden step (s)."""

    theta: Tensor
    model: TimeVaryingCrudeModel
    n_eff: Tensor
    dt: float
    sigma_s: float
    ridge: float
    names: tuple[str, ...]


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
) -> LocalModels:
    """Fit the T local models.

    Args:
        state, action: ``(K, N, 13)``, ``(K, N, 4)`` demo recordings; lengths ``(K,)``.
        tau: ``(K, N)`` hidden step of every demo frame (the learned alignment).
        dt: demo frame period (s); dt_hidden: hidden step (s); T: hidden steps.
        crude: the crude model, the prior ``theta_0`` and the model form.
    """
    cfg = config or LocalModelConfig()
    if cfg.sigma_s <= 0:
        raise ValueError(f"sigma_s must be > 0 s, got {cfg.sigma_s}")
    if tau.shape != state.shape[:2]:
        raise ValueError(f"tau must be (K, N) = {tuple(state.shape[:2])}, got {tuple(tau.shape)}")
    dtype = state.dtype
    sysm = regression_system(state, action, dt, lengths, rotor=crude.rotor, window=cfg.window, omega0=crude.omega0,
                             correction_model=crude if cfg.correct else None)
    names = sysm.names
    theta0 = crude.theta.to(dtype)
    idx = {n: i for i, n in enumerate(names)}
    valid = sysm.valid
    t_s = torch.gather(tau.to(dtype), 1, sysm.centre.clamp(max=tau.shape[1] - 1)) * dt_hidden  # (K, M) aligned time (s)
    t_s = t_s[valid]  # (S,)
    th = torch.arange(T, dtype=dtype, device=state.device) * dt_hidden
    W = torch.exp(-((th[:, None] - t_s[None, :]) ** 2) / cfg.sigma_s**2)  # (T, S)
    theta = theta0.expand(T, -1).clone()
    for key, (terms, Yb, Xb) in sysm.blocks.items():
        X = Xb[valid]  # (S, r, P_b)
        Y = Yb[valid]  # (S, r)
        ii = torch.tensor([idx[n] for n in terms], device=state.device)
        XtX = torch.einsum("sri,srj->sij", X, X)  # (S, P_b, P_b)
        XtY = torch.einsum("sri,sr->si", X, Y)
        scale = torch.diagonal(XtX, dim1=-2, dim2=-1).mean(0).clamp(min=1e-12)
        lam = cfg.ridge * scale
        G = torch.einsum("ts,sij->tij", W, XtX) + torch.diag(lam)
        b = W @ XtY + lam * theta0[ii]
        theta[:, ii] = torch.linalg.solve(G, b[..., None])[..., 0]
    model = TimeVaryingCrudeModel(theta, rotor=crude.rotor, omega0=crude.omega0)
    return LocalModels(theta, model, W.sum(1), dt_hidden, cfg.sigma_s, cfg.ridge, names)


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
