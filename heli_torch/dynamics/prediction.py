"""How well a dynamics model predicts recorded flights: open-loop rollouts from many
start points of (held-out) data, all in one batch, errors in the tangent space.

For a start frame ``t0`` and horizon ``H`` frames the model is rolled out from the
recorded ``x_{t0}`` under the recorded controls (zero-order hold) and compared with the
recording, ``e_j = x^pred_{t0+j} [-] x_{t0+j}`` (``boxminus``: m, m/s, rad, rad/s).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..state import ROTOR_STATE_DIM, STATE_DIM, TANGENT_NAMES, boxminus
from .base import DynamicsModel

__all__ = ["multistep_prediction_error", "one_step_error", "check_episodes", "log_mean_error"]

_D = torch.float64


def check_episodes(states: Tensor, actions: Tensor, lengths, need_dim: int | None = None):
    """Validate; return ``(states (K,N,n) f64, actions (K,N,4) f64, lengths (K,) long)``
    with frames past ``lengths`` replaced by copies of frame 0 (masked out later)."""
    if not isinstance(states, Tensor) or not isinstance(actions, Tensor):
        raise ValueError("states and actions must be torch tensors")
    if states.ndim == 2 and actions.ndim == 2:
        states, actions = states[None], actions[None]
    if states.ndim != 3 or states.shape[-1] not in (STATE_DIM, ROTOR_STATE_DIM):
        raise ValueError(f"states must have shape (K, N, 13 or 14), got {tuple(states.shape)}")
    if need_dim is not None and states.shape[-1] < need_dim:
        raise ValueError(f"states must have {need_dim} values per frame (rotor speed last), got {states.shape[-1]}")
    K, N = states.shape[:2]
    if actions.shape != (K, N, 4):
        raise ValueError(f"actions must have shape ({K}, {N}, 4) like states, got {tuple(actions.shape)}")
    dev = states.device
    if lengths is None:
        lengths = torch.full((K,), N, dtype=torch.long, device=dev)
    else:
        lengths = torch.as_tensor(lengths, device=dev).long().reshape(-1)
        if lengths.shape != (K,) or (lengths < 1).any() or (lengths > N).any():
            raise ValueError(f"lengths must be {K} integers in [1, {N}], got {lengths.tolist()}")
    x, u = states.to(_D), actions.to(_D)
    fm = torch.arange(N, device=dev)[None, :] < lengths[:, None]  # (K, N) valid frames
    if not torch.isfinite(x[fm]).all():
        raise ValueError("states contain non-finite values inside the episode lengths")
    if not torch.isfinite(u[fm]).all():
        raise ValueError("actions contain non-finite values inside the episode lengths")
    x = torch.where(fm[..., None], x, x[:, :1])
    u = torch.where(fm[..., None], u, u[:, :1])
    return x, u, lengths



def _rollout_errors(model: DynamicsModel, states, actions, dt, H: int, lengths, stride: int, chunk: int = 4096,
                    time_indexed: bool = False):  # fmt: skip
    x, u, lengths = check_episodes(states, actions, lengths)
    n = model.state_dim
    if x.shape[-1] < n:
        raise ValueError(f"the model needs {n}-D states, got {x.shape[-1]}")
    x = x[..., :n]
    if H < 1 or stride < 1:
        raise ValueError(f"horizon and stride must be >= 1 frame, got {H}, {stride}")
    K = x.shape[0]
    ep, t0 = [], []
    for k_ in range(K):
        s = torch.arange(0, int(lengths[k_]) - H, stride)
        ep.append(torch.full_like(s, k_))
        t0.append(s)
    ep, t0 = torch.cat(ep).to(x.device), torch.cat(t0).to(x.device)
    if ep.numel() == 0:
        raise ValueError(f"no episode is longer than the horizon of {H} frames")
    steps = torch.arange(H + 1, device=x.device)
    errs = []
    with torch.no_grad():
        for c in range(0, ep.numel(), chunk):
            e, s = ep[c : c + chunk], t0[c : c + chunk]
            tt = s[:, None] + steps  # (B, H+1)
            meas = x[e[:, None], tt]  # (B, H+1, n)
            uu = u[e[:, None], tt[:, :-1]]
            pred = model.rollout(meas[:, 0], uu, dt, t0=s if time_indexed else 0).to(_D)  # float64 states, any model
            errs.append(boxminus(pred, meas))
    return torch.cat(errs)  # (M, H+1, n-1)


def _summarise(err: Tensor, horizon_s: float) -> dict:
    """RMS errors: at the horizon (last step) and averaged over the horizon."""
    finite = torch.isfinite(err).all(-1).all(-1)
    e = err[finite]
    names = TANGENT_NAMES + (("rotor",) if err.shape[-1] == 13 else ())

    def groups(z):  # z (..., n-1) -> dict of RMS (norms within groups)
        def rms(v):
            return float(torch.sqrt((v * v).sum(-1).mean())) if v.numel() else float("nan")

        out = {
            "pos_m": rms(z[..., 0:3]),
            "vel_m_s": rms(z[..., 3:6]),
            "att_deg": math.degrees(rms(z[..., 6:9])),
            "rate_rad_s": rms(z[..., 9:12]),
        }
        if z.shape[-1] == 13:
            out["rotor_rad_s"] = rms(z[..., 12:13])
        return out

    end = e[:, -1]
    per_axis = {}
    for i, nme in enumerate(names):
        v = float(torch.sqrt((end[:, i] ** 2).mean())) if end.numel() else float("nan")
        per_axis[nme + ("_deg" if 6 <= i < 9 else "")] = math.degrees(v) if 6 <= i < 9 else v
    return {
        "horizon_s": float(horizon_s),
        "n_rollouts": int(finite.sum()),
        "n_nonfinite": int((~finite).sum()),
        **groups(end),
        "per_axis": per_axis,
        "mean_over_horizon": groups(e[:, 1:]),
    }


def multistep_prediction_error(
    model: DynamicsModel,
    states: Tensor,
    actions: Tensor,
    dt: float,
    horizon_s: float = 1.0,
    lengths: Tensor | None = None,
    stride: int | None = None,
    time_indexed: bool = False,
) -> dict:
    """Open-loop prediction error of ``model`` on (held-out) recorded flights.

    From every ``stride``-th frame ``t0`` of every episode (with ``t0 + H`` inside it,
    ``H = round(horizon_s / dt)``) the model is rolled out from the recorded
    ``x_{t0}`` under the recorded controls, all start points in one batch, and

        e_j = x^pred_{t0+j} [-] x_{t0+j}        (tangent: m, m/s, rad, rad/s)

    Returns:
        dict with RMS of the error norms at the horizon, ``pos_m``, ``vel_m_s``,
        ``att_deg``, ``rate_rad_s`` (and ``rotor_rad_s``), ``per_axis`` (each tangent
        component at the horizon, attitude in deg), ``mean_over_horizon`` (the same
        norms over steps 1..H), ``n_rollouts`` and ``n_nonfinite`` (diverged
        rollouts, left out of the RMS). Default ``stride = max(1, H // 4)``.
        ``time_indexed``: a time-varying model indexed by the recording's frame (its
        ``t`` is ``t0 + j``, not ``j``), e.g. local models mapped onto the frames.
    """
    H = max(1, int(round(horizon_s / dt)))
    stride = max(1, H // 4) if stride is None else int(stride)
    return _summarise(_rollout_errors(model, states, actions, dt, H, lengths, stride, time_indexed=time_indexed), H * dt)


def log_mean_error(p: dict) -> float:
    """``mean_q log e_q`` over position, velocity, attitude and rates of a
    :func:`multistep_prediction_error` result (the log of their geometric mean; each
    floored at 1e-12): the single number models are compared by (train.py's
    ``model.params=auto``, ``model.learn``'s guard)."""
    keys = ("pos_m", "vel_m_s", "att_deg", "rate_rad_s")
    return sum(math.log(max(p[k], 1e-12)) for k in keys) / len(keys)


def one_step_error(
    model: DynamicsModel, states: Tensor, actions: Tensor, dt: float, lengths: Tensor | None = None
) -> dict:
    """One-frame prediction error ``step(x_t, u_t) [-] x_{t+1}`` over every frame, as
    :func:`multistep_prediction_error` with ``H = 1``."""
    return _summarise(_rollout_errors(model, states, actions, dt, 1, lengths, 1), dt)
