"""Synthetic demonstrations with known ground truth, from the crude model itself.

The intended trajectory is an open-loop rollout of the crude model with smooth
controls (so it satisfies the learner's dynamics exactly); each demo observes it
through its own smooth monotone time warp, a position random-walk drift, and white
sensor noise, exactly the generative model of paper section 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from heli_torch.dynamics import CrudeModel
from heli_torch.state import hover_state

D = torch.float64


@dataclass
class SyntheticDemos:
    state: torch.Tensor  # (K, N, 13)
    action: torch.Tensor  # (K, N, 4)
    lengths: torch.Tensor  # (K,)
    fps: float
    truth_state: torch.Tensor  # (Tf, 13) at truth_dt
    truth_action: torch.Tensor
    truth_dt: float
    warp: torch.Tensor  # (K, N) nominal time (s) of every demo frame, -1 padded


def make_synthetic(
    duration: float = 4.0,
    n_demos: int = 4,
    fps: float = 50.0,
    warp_amp: float = 0.12,
    drift_step: float = 0.01,
    pos_noise: float = 0.05,
    seed: int = 0,
    model: CrudeModel | None = None,
) -> SyntheticDemos:
    g = torch.Generator().manual_seed(seed)
    m = model or CrudeModel()
    dt_f = 0.5 / fps  # truth at twice the demo rate (the hidden resolution)
    Tn = int(round(duration / dt_f)) + 1
    t = torch.arange(Tn, dtype=D) * dt_f
    u = torch.zeros(Tn, 4, dtype=D)
    u[:, 3] = m.hover_collective() + 0.05 * torch.sin(2 * math.pi * t / 2.5)
    u[:, 1] = 0.15 * torch.sin(2 * math.pi * t / 2.0)
    u[:, 0] = 0.08 * torch.sin(2 * math.pi * t / 3.0 + 0.3)
    u[:, 2] = 0.05 * torch.sin(2 * math.pi * t / 3.5)
    X = m.rollout(hover_state((), 20.0), u[:-1], dt_f)
    states, acts, warps = [], [], []
    for k in range(n_demos):
        rate = 1 + warp_amp * (2 * torch.rand((), generator=g, dtype=D) - 1)
        Nk = int(duration / rate * fps)
        tt = torch.arange(Nk, dtype=D) / fps
        phase = 2 * math.pi * torch.rand((), generator=g, dtype=D)
        s = tt * rate + 0.05 * duration / (2 * math.pi) * torch.sin(2 * math.pi * tt / duration * rate + phase) * 2
        s = s - s[0]
        s = s / s[-1] * (Tn - 1) * dt_f  # demos span the whole maneuver
        s = torch.cummax(s, 0).values
        idx = s / dt_f
        i0 = idx.floor().long().clamp(max=Tn - 2)
        w = (idx - i0)[:, None]
        xs = X[i0] * (1 - w) + X[i0 + 1] * w
        xs[:, 6:10] = xs[:, 6:10] / xs[:, 6:10].norm(dim=-1, keepdim=True)
        us = u[i0] + 0.01 * torch.randn(Nk, 4, generator=g, dtype=D)
        drift = torch.cumsum(torch.randn(Nk, 3, generator=g, dtype=D) * drift_step, 0)
        xs[:, 0:3] += drift + pos_noise * torch.randn(Nk, 3, generator=g, dtype=D)
        xs[:, 3:6] += 0.05 * torch.randn(Nk, 3, generator=g, dtype=D)
        xs[:, 10:13] += 0.02 * torch.randn(Nk, 3, generator=g, dtype=D)
        states.append(xs)
        acts.append(us)
        warps.append(s)
    lens = [x.shape[0] for x in states]
    N = max(lens)
    S = torch.zeros(n_demos, N, 13, dtype=D)
    S[..., 6] = 1
    A = torch.zeros(n_demos, N, 4, dtype=D)
    Wp = torch.full((n_demos, N), -1.0, dtype=D)
    for k in range(n_demos):
        S[k, : lens[k]] = states[k]
        A[k, : lens[k]] = acts[k]
        Wp[k, : lens[k]] = warps[k]
    return SyntheticDemos(S, A, torch.tensor(lens), fps, X, u, dt_f, Wp)


def make_lagging_demo_set(duration: float = 6.0, n_demos: int = 4, fps: float = 50.0, lag_s: float = 0.6,
                          offset_m: tuple[float, float, float] = (2.0, -1.0, 0.0), seed: int = 0) -> SyntheticDemos:
    """Demos where a drift term could absorb a misalignment: as :func:`make_synthetic`
    (no random warps), but demo 0 falls ``lag_s`` behind nominal time in mid-maneuver
    (``s(t) = t - lag_s sin^2(pi t / D)``, same start and end, so a linear stretch is
    ``lag_s`` off in the middle) and its recorded positions are offset by ``offset_m``;
    the per-demo drift random walk could follow the position error a wrong alignment
    leaves. ``warp`` holds every frame's true nominal time."""
    base = make_synthetic(duration=duration, n_demos=n_demos, fps=fps, warp_amp=0.0, seed=seed)
    X, dt_f = base.truth_state, base.truth_dt
    Tn = X.shape[0]
    D_s = (Tn - 1) * dt_f
    N = int(round(D_s * fps)) + 1
    tt = torch.arange(N, dtype=D) / fps
    s = (tt - lag_s * torch.sin(math.pi * tt / D_s) ** 2).clamp(0, D_s)
    idx = s / dt_f
    i0 = idx.floor().long().clamp(max=Tn - 2)
    w = (idx - i0)[:, None]
    g = torch.Generator().manual_seed(seed + 100)
    xs = X[i0] * (1 - w) + X[i0 + 1] * w
    xs[:, 6:10] = xs[:, 6:10] / xs[:, 6:10].norm(dim=-1, keepdim=True)
    xs[:, 0:3] += torch.tensor(offset_m, dtype=D) + 0.05 * torch.randn(N, 3, generator=g, dtype=D)
    xs[:, 3:6] += 0.05 * torch.randn(N, 3, generator=g, dtype=D)
    xs[:, 10:13] += 0.02 * torch.randn(N, 3, generator=g, dtype=D)
    us = base.truth_action[i0] + 0.01 * torch.randn(N, 4, generator=g, dtype=D)
    Nmax = max(N, base.state.shape[1])
    S = torch.zeros(n_demos, Nmax, 13, dtype=D)
    S[..., 6] = 1
    A = torch.zeros(n_demos, Nmax, 4, dtype=D)
    Wp = torch.full((n_demos, Nmax), -1.0, dtype=D)
    n0 = base.state.shape[1]
    S[:, :n0], A[:, :n0], Wp[:, :n0] = base.state, base.action, base.warp
    S[0], A[0], Wp[0] = 0.0, 0.0, -1.0
    S[0, :, 6] = 1
    S[0, :N], A[0, :N], Wp[0, :N] = xs, us, s
    lengths = base.lengths.clone()
    lengths[0] = N
    return SyntheticDemos(S, A, lengths, fps, X, base.truth_action, dt_f, Wp)
