"""Figures of trajectory learning, in the style of the paper's Fig. 4.

All functions take plain tensors and return a matplotlib ``Figure`` (Agg backend, no
display needed); :mod:`heli_torch.diagnostics.tensorboard` logs them.

Demo frames are placed on the hidden time axis through an alignment ``tau``:
"before" uses the linear stretch (the naive time normalisation), "after" the learned
``tau``, so the two panels show what the alignment did.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from ..state import ACCEL_NAMES, CONTROL_NAMES  # noqa: E402

__all__ = ["demos_vs_learned", "path_plots", "bias_plots", "alignment_paths", "objective_plot"]

_LEARNED = dict(color="k", linestyle=":", linewidth=2.0, label="learned")


def _frames_on_hidden_axis(tau: Tensor, lengths: Tensor, dt_h: float) -> list[Tensor]:
    return [tau[k, : int(lengths[k])].double() * dt_h for k in range(len(lengths))]


def _series(state: Tensor, action: Tensor, what: str) -> tuple[Tensor, list[str]]:
    if what == "position":
        return state[..., 0:3], ["north (m)", "east (m)", "down (m)"]
    if what == "attitude":
        # quaternion components, sign-continuous along each series (Euler angles jump by
        # 360 deg through the vertical in flips and loops)
        q = state[..., 6:10]
        qs = q if q.ndim == 3 else q[None]
        d = (qs[:, 1:] * qs[:, :-1]).sum(-1)
        flips = torch.cumsum((d < 0).to(torch.int64), 1) % 2
        sign = torch.cat((torch.ones_like(flips[:, :1]), 1 - 2 * flips), 1).to(q)
        qs = qs * sign[..., None]
        return (qs if q.ndim == 3 else qs[0]), ["quat_w", "quat_x", "quat_y", "quat_z"]
    if what == "controls":
        return action, list(CONTROL_NAMES)
    raise ValueError(f"unknown series {what!r}")


def demos_vs_learned(
    demo_state: Tensor,
    demo_action: Tensor,
    lengths: Tensor,
    tau_before: Tensor,
    tau_after: Tensor,
    learned_state: Tensor,
    learned_action: Tensor,
    dt_h: float,
    what: str = "position",
):
    """Each demo before (left) and after (right) alignment against the learned
    trajectory, one row per component of ``what`` (position, attitude or controls)."""
    demo_vals, labels = _series(demo_state, demo_action, what)
    lv, _ = _series(learned_state, learned_action, what)
    th = torch.arange(lv.shape[0], dtype=torch.float64) * dt_h
    rows = len(labels)
    fig, axes = plt.subplots(rows, 2, figsize=(12, 2.2 * rows), sharex=True, squeeze=False)
    for col, (tau, title) in enumerate(((tau_before, "before alignment"), (tau_after, "after alignment"))):
        ts = _frames_on_hidden_axis(tau, lengths, dt_h)
        for r in range(rows):
            ax = axes[r, col]
            for k, t in enumerate(ts):
                ax.plot(t, demo_vals[k, : len(t), r], linewidth=1.0, alpha=0.8, label=f"demo {k}")
            ax.plot(th, lv[:, r], **_LEARNED)
            ax.set_ylabel(labels[r])
            if r == 0:
                ax.set_title(f"{what}: {title}")
        axes[-1, col].set_xlabel("hidden time (s)")
    axes[0, 1].legend(fontsize=7, loc="upper right")  # not "best": it scans every vertex (seconds per figure)
    fig.tight_layout()
    return fig


def path_plots(demo_state: Tensor, lengths: Tensor, learned_state: Tensor):
    """Paper Fig. 4(a, b): side view (north vs altitude) and top view (east vs north)."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    for k in range(len(lengths)):
        p = demo_state[k, : int(lengths[k]), 0:3]
        a.plot(p[:, 0], -p[:, 2], linewidth=1.0, label=f"demo {k}")
        b.plot(p[:, 1], p[:, 0], linewidth=1.0)
    a.plot(learned_state[:, 0], -learned_state[:, 2], **_LEARNED)
    b.plot(learned_state[:, 1], learned_state[:, 0], **_LEARNED)
    a.set_xlabel("north (m)")
    a.set_ylabel("altitude (m)")
    a.set_title("side view")
    b.set_xlabel("east (m)")
    b.set_ylabel("north (m)")
    b.set_title("top view")
    for ax in (a, b):
        ax.set_aspect("equal", adjustable="datalim")
    a.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


def bias_plots(gamma: Tensor, lengths: Tensor, tau_before: Tensor, tau_after: Tensor, learned_bias: Tensor, dt_h: float,
               axes_idx: tuple[int, ...] | int = (0, 1, 2, 3, 4, 5)):
    """Paper Fig. 4(c, d): the observed bias (model prediction error) of the acceleration
    axes ``axes_idx`` (one row each, all six by default, in one figure: a figure per axis
    cost as much as the flip's learning), before alignment and after, with the learned
    bias ``beta_t``."""
    idx = (axes_idx,) if isinstance(axes_idx, int) else tuple(axes_idx)
    fig, axes = plt.subplots(len(idx), 2, figsize=(12, 2.4 * len(idx)), sharex=True, squeeze=False)
    th = torch.arange(learned_bias.shape[0], dtype=torch.float64) * dt_h
    for r, axis in enumerate(idx):
        for c, (tau, title) in enumerate(((tau_before, "before alignment"), (tau_after, "after alignment"))):
            ax = axes[r, c]
            for k, t in enumerate(_frames_on_hidden_axis(tau, lengths, dt_h)):
                ax.plot(t, gamma[k, : len(t), axis], linewidth=0.8, alpha=0.7)
            ax.set_title(f"{ACCEL_NAMES[axis]} model error: {title}", fontsize=9)
        axes[r, 1].sharey(axes[r, 0])
        axes[r, 1].plot(th, learned_bias[:, axis], **_LEARNED)
        axes[r, 0].set_ylabel("m/s^2" if axis < 3 else "rad/s^2")
    for c in range(2):
        axes[-1, c].set_xlabel("hidden time (s)")
    axes[0, 1].legend(loc="upper right")
    fig.tight_layout()
    return fig


def alignment_paths(tau: Tensor, lengths: Tensor, T: int):
    """The alignment path ``tau(j)`` of each demo (with the diagonal for reference)."""
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for k in range(len(lengths)):
        n = int(lengths[k])
        ax.plot(torch.arange(n), tau[k, :n], linewidth=1.0, label=f"demo {k}")
    ax.plot([0, int(lengths.max()) - 1], [0, T - 1], color="0.6", linestyle="--", linewidth=0.8, label="linear")
    ax.set_xlabel("demo frame j")
    ax.set_ylabel("hidden step tau_j")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def objective_plot(objective: list[float]):
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(range(len(objective)), objective, marker="o")
    ax.set_xlabel("EM iteration")
    ax.set_ylabel("log P(y, rho; tau, Sigma, d)")
    fig.tight_layout()
    return fig
