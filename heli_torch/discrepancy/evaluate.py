r"""Prediction error of a model on recordings: one-step and multi-step, per axis.

From start frames ``t0`` (every ``stride``-th frame from ``burn_in_s`` on, with
``t0 + H`` inside the episode and the helicopter off the ground) the model is rolled out ``H = round(horizon_s / dt)``
frames from the recorded state under the recorded controls (corrected by the model's
``"recording"`` terms, :meth:`~.augmented.AugmentedModel.correct_actions`); hidden
states of an :class:`~.augmented.AugmentedModel` start from their values filtered from
the recorded controls up to ``t0``, and an adaptive model's per-flight coefficients
(a changing wind) from the recording's frames before ``t0`` (never from anything
unrecorded, nor from the frames being predicted). The model is a
:class:`~heli_torch.dynamics.base.DynamicsModel` or a simulator
(:class:`~.replay.EnvPredictor`, anything with ``predict(x0, u, dt, hidden0)``). The
error at the horizon is taken per body axis::

    e_uvw = R(q_meas)^T (v_pred - v_meas)   (m/s),     e_pqr = w_pred - w_meas  (rad/s)
    e_att = angle(q_pred, q_meas)           (rad)

named ``u, v, w, p, q, r, att`` (the axes of ``acc_u .. acc_r`` that drive them; the
attitude for the sensor terms).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel
from ..dynamics.prediction import check_episodes
from ..geometry import quat_angle_between, quat_rotate_inv
from ..state import QUAT, STATE_DIM

__all__ = ["rollout_errors", "prediction_rmse", "AXIS_KEYS"]

AXIS_KEYS = ("u", "v", "w", "p", "q", "r", "att")


def rollout_errors(
    model: DynamicsModel,
    states: Tensor,
    actions: Tensor,
    dt: float,
    lengths: Tensor | None = None,
    horizon_s: float = 1.0,
    stride: int | None = None,
    min_height: float = 0.3,
    chunk: int = 2048,
    burn_in_s: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Horizon errors ``(B, 7)`` with the episode ``(B,)`` and start frame ``(B,)`` of
    each rollout (module docstring). Rollouts that diverge give non-finite rows."""
    x, u, lengths = check_episodes(states, actions, lengths)
    x = x[..., :STATE_DIM]
    H = max(1, int(round(horizon_s / dt)))
    stride = max(1, H // 4) if stride is None else int(stride)
    if hasattr(model, "correct_actions"):
        u = model.correct_actions(u, dt, lengths)
    hid = model.hidden_from_recording(x, u, dt, lengths) if hasattr(model, "hidden_from_recording") else None
    simulator = hasattr(model, "predict")
    ok = -x[..., 2] > min_height  # (K, N)
    ep, t0 = [], []
    for k in range(x.shape[0]):
        L = int(lengths[k])
        if L <= H:
            continue
        okc = torch.cumsum((~ok[k, :L]).to(torch.long), 0)
        s = torch.arange(min(int(round(burn_in_s / dt)), max(L - H - 1, 0)), L - H, stride)
        good = (okc[s + H] - okc[s] + (~ok[k, s]).long()) == 0
        s = s[good]
        ep.append(torch.full_like(s, k))
        t0.append(s)
    if not ep or sum(e.numel() for e in ep) == 0:
        raise ValueError(f"no episode has {H + 1} frames in the air for a {horizon_s} s horizon")
    ep, t0 = torch.cat(ep), torch.cat(t0)
    steps = torch.arange(H + 1)
    dtype = model.theta.dtype if hasattr(model, "theta") else x.dtype
    errs = []
    with torch.no_grad():
        for c in range(0, ep.numel(), chunk):
            e, s = ep[c : c + chunk], t0[c : c + chunk]
            meas0 = x[e, s]
            uu = u[e[:, None], s[:, None] + steps[:-1]]
            h0 = hid[e, s] if hid is not None and hid.shape[-1] > 0 else None
            if simulator:
                pred = model.predict(meas0.double(), uu.double(), dt, h0)[:, -1, :STATE_DIM].to(x.dtype)
            else:
                if h0 is not None:
                    meas0 = torch.cat((meas0, h0), -1)
                pred = model.rollout(meas0.to(dtype), uu.to(dtype), dt)[:, -1, :STATE_DIM].to(x.dtype)
            meas = x[e, s + H]
            ev = quat_rotate_inv(meas[:, QUAT], pred[:, 3:6] - meas[:, 3:6])
            att = quat_angle_between(pred[:, QUAT], meas[:, QUAT])[:, None]
            errs.append(torch.cat((ev, pred[:, 10:13] - meas[:, 10:13], att), -1))
    return torch.cat(errs), ep, t0


def _rms(err: Tensor, mask: Tensor | None = None) -> dict[str, float]:
    finite = torch.isfinite(err).all(-1)
    if mask is not None:
        finite = finite & mask
    e = err[finite]
    if e.shape[0] == 0:
        return {k: float("nan") for k in AXIS_KEYS}
    return {k: float(torch.sqrt((e[:, i] ** 2).mean())) for i, k in enumerate(AXIS_KEYS)}


def prediction_rmse(
    model,
    states: Tensor,
    actions: Tensor,
    dt: float,
    lengths: Tensor | None = None,
    horizon_s: float = 1.0,
    frame_mask: Tensor | None = None,
    stride: int | None = None,
    masks: dict | None = None,
) -> dict:
    """``{"one_step_rmse": {axis: RMS}, "multi_step_rmse": {axis: RMS}, "horizon_s",
    "n_rollouts", "n_diverged"}``; with ``frame_mask (K, N)`` bool, only rollouts
    starting where it is True count (an effect's regime); ``masks`` ``{name: (K, N)}``
    adds ``"in_mask": {name: multi_step_rmse}`` from the same rollouts. ``stride``: of
    the multi-step start frames (default a quarter of the horizon)."""
    out = {"horizon_s": float(horizon_s)}
    for key, hs, st in (("one_step_rmse", dt, 1), ("multi_step_rmse", horizon_s, stride)):
        err, ep, t0 = rollout_errors(model, states, actions, dt, lengths, hs, st)
        m = None if frame_mask is None else frame_mask[ep, t0].to(torch.bool)
        out[key] = _rms(err, m)
        if key == "multi_step_rmse":
            out["n_rollouts"] = int(err.shape[0] if m is None else m.sum())
            out["n_diverged"] = int((~torch.isfinite(err).all(-1)).sum())
            if masks:
                out["in_mask"] = {n: _rms(err, mk[ep, t0].to(torch.bool)) for n, mk in masks.items()}
    return out


_ = math
