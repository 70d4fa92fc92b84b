r"""Residual regression design: the crude model's integral equations plus candidate terms.

The equations are those of :mod:`heli_torch.dynamics.identify` (``rk4_consistent`` with
``iterations=0``): between frames ``t`` and ``t+1`` with ``u_t`` held,

    (v_{t+1} - v_t)/h - g e_down = avg_[t,t+h] R(q) a_uvw,    (w_{t+1} - w_t)/h = avg a_pqr

and both sides are filtered with the box kernel over ``k`` intervals (``y_m``, ``Phi_m``).
The crude part ``a = Phi_crude theta`` is integrated by the trapezoid, each candidate
term by Simpson's rule (:func:`.terms.term_features`), so the joint model is::

    y_m = Phi_crude,m theta + sum_terms Phi_term,m c_term + e_m        (6 rows per sample)

rows ``vel_n, vel_e, vel_d`` (NED, m/s^2) then ``p, q, r`` (rad/s^2). The residual of
the crude-only fit is the paper's bias beta seen per window; the terms explain it.

Rows are weighted by ``1 / sigma_row`` (a robust scale of the baseline residual) so
that every sum of squares below is in noise units. Sufficient statistics per block
(contiguous ``segment_s`` pieces of each episode: the cross-validation folds) make
every refit and held-out score a small solve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..dynamics._lsq import kernel_weights, window_filter
from ..dynamics.crude import AXIS_TERMS, PARAM_NAMES, crude_features
from ..dynamics.prediction import check_episodes
from ..geometry import quat_rotate_inv, quat_to_rotmat
from ..state import GRAVITY, QUAT, STATE_DIM
from .terms import TERMS, TermConsts, term_features

__all__ = ["Design", "build_design", "ROW_NAMES"]

ROW_NAMES = ("vel_n", "vel_e", "vel_d", "rate_p", "rate_q", "rate_r")
_D = torch.float64


@dataclass
class Design:
    """Everything the selection needs. ``K`` episodes, ``M`` windows, ``P`` columns.

    Attributes:
        Y: ``(K, M, 6)`` window-average accelerations (rows :data:`ROW_NAMES`).
        X: ``(K, M, 6, P)`` all columns: 18 crude (``PARAM_NAMES`` order) then each
            candidate block. valid: ``(K, M)`` windows inside episodes and off the ground.
        blocks: ``(term, eta) -> (first column, J)``. sigma: ``(6,)`` row scales.
        quat_c: ``(K, M, 4)`` attitude at each window's centre. t_c: ``(M,)`` centre time (s).
        regime: ``name -> (K, M)`` flight-regime variables at window centres.
        seg: ``(K, M)`` block (fold) index of each window, -1 where invalid.
    """

    Y: Tensor
    X: Tensor
    valid: Tensor
    blocks: dict
    sigma: Tensor
    quat_c: Tensor
    t_c: Tensor
    regime: dict
    seg: Tensor
    dt: float
    window: int
    consts: TermConsts
    n_segments: int
    grams: dict = field(default_factory=dict)

    @property
    def n_crude(self) -> int:
        return len(PARAM_NAMES)

    def columns(self, keys) -> list[int]:
        """Crude columns then those of the blocks ``keys``."""
        cols = list(range(self.n_crude))
        for key in keys:
            s, J = self.blocks[key]
            cols += list(range(s, s + J))
        return cols

    def stats(self):
        """Per-segment weighted sufficient statistics ``(G (S, 6, P, P), b (S, 6, P),
        yy (S, 6))``, cached."""
        if not self.grams:
            w = (1.0 / self.sigma).to(self.X)
            Xw = self.X * w[:, None]
            Yw = self.Y * w
            S = self.n_segments
            oh = torch.nn.functional.one_hot(self.seg.clamp(min=0), S).to(self.X) * self.valid[..., None].to(self.X)
            self.grams["G"] = torch.einsum("kms,kmrp,kmrq->srpq", oh, Xw, Xw)
            self.grams["b"] = torch.einsum("kms,kmrp,kmr->srp", oh, Xw, Yw)
            self.grams["yy"] = torch.einsum("kms,kmr->sr", oh, Yw * Yw)
        return self.grams["G"], self.grams["b"], self.grams["yy"]


def _crude_at(x: Tensor, u: Tensor) -> Tensor:
    """Crude design at one node ``(..., 6, 18)``: body rows rotated to NED (``R(q) Phi_b``)."""
    f = crude_features(x, u)
    out = x.new_zeros(*x.shape[:-1], 6, len(PARAM_NAMES))
    for a in range(6):
        for j, name in enumerate(AXIS_TERMS[a]):
            out[..., a, PARAM_NAMES.index(name)] = f[a][..., j]
    return torch.cat((quat_to_rotmat(x[..., QUAT]) @ out[..., 0:3, :], out[..., 3:6, :]), -2)


def _crude_columns(x0: Tensor, x1: Tensor, u0: Tensor) -> Tensor:
    """Trapezoid interval average of the crude design ``(K, N-1, 6, 18)``."""
    return 0.5 * (_crude_at(x0, u0) + _crude_at(x1, u0))


def build_design(
    states: Tensor,
    actions: Tensor,
    dt: float,
    lengths: Tensor | None,
    consts: TermConsts,
    terms: list[str] | None = None,
    window: int | None = None,
    segment_s: float = 10.0,
    min_height: float = 0.3,
    sigma: Tensor | None = None,
) -> Design:
    """Build the joint design of the crude model and the candidate ``terms`` (default
    all of :data:`.terms.TERMS`, each at every grid value).

    Args:
        states: ``(K, N, 13)`` recorded states (rotor speed, if present, is ignored).
        actions: ``(K, N, 4)``. dt: frame period (s). lengths: ``(K,)`` or None.
        consts: baseline crude constants the terms use.
        window: box-filter intervals ``k`` (default 0.2 s worth).
        segment_s: length of the cross-validation blocks (s).
        min_height: windows with a recorded height below this (m) are left out: ground
            contact is not aerodynamics.
        sigma: ``(6,)`` row scales; default from the crude-only residual (MAD).

    Raises:
        ValueError: bad shapes or values (from the shared checks), or too few windows.
    """
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    x, u, lengths = check_episodes(states, actions, lengths)
    x = x[..., :STATE_DIM]
    h = float(dt)
    k = max(1, round(0.2 / h)) if window is None else int(window)
    K, N = x.shape[:2]
    M = N - k
    if M < 2:
        raise ValueError(f"episodes of {N} frames are too short for a window of {k} intervals")
    dev = x.device
    fvalid = (torch.arange(N, device=dev)[None, :] < lengths[:, None]) & (-x[..., 2] > min_height)
    ivalid = (fvalid[:, :-1] & fvalid[:, 1:]).to(_D)
    wk = kernel_weights("box", k, _D, dev)
    valid = window_filter(ivalid, wk) > 1.0 - 1e-9  # (K, M)
    if int(valid.sum()) < 50:
        raise ValueError(f"only {int(valid.sum())} valid windows (episodes too short, or on the ground)")
    x0, x1, u0 = x[:, :-1], x[:, 1:], u[:, :-1]
    g_down = x.new_tensor([0.0, 0.0, GRAVITY])
    y1 = torch.cat((x1[..., 3:6] - x0[..., 3:6] - g_down * h, x1[..., 10:13] - x0[..., 10:13]), -1) / h
    Y = window_filter(y1, wk)
    cols = [window_filter(_crude_columns(x0, x1, u0), wk)]
    blocks = {}
    start = len(PARAM_NAMES)
    for name in terms if terms is not None else list(TERMS):
        term = TERMS[name]
        for eta in term.grid:
            f = window_filter(term_features(term, x, u, h, consts, eta), wk)
            blocks[(name, eta)] = (start, f.shape[-1])
            start += f.shape[-1]
            cols.append(f)
    X = torch.cat(cols, -1)
    vm = valid.to(_D)
    if sigma is None:
        Xc = X[..., : len(PARAM_NAMES)]
        A = torch.einsum("kmrp,kmrq,km->pq", Xc, Xc, vm)
        b = torch.einsum("kmrp,kmr,km->p", Xc, Y, vm)
        th = torch.linalg.lstsq(A, b[:, None]).solution[:, 0]
        r = Y - Xc @ th
        sigma = torch.stack([1.4826 * (r[..., i][valid] - r[..., i][valid].median()).abs().median() for i in range(6)])
        sigma = sigma.clamp(min=1e-9)
    centre = x[:, k // 2 : k // 2 + M]
    vb = quat_rotate_inv(centre[..., QUAT], centre[..., 3:6])
    q = centre[..., QUAT]
    tilt = torch.rad2deg(torch.acos((1 - 2 * (q[..., 1] ** 2 + q[..., 2] ** 2)).clamp(-1, 1)))
    regime = {
        "airspeed_m_s": torch.sqrt(vb[..., 0] ** 2 + vb[..., 1] ** 2),
        "height_m": -centre[..., 2],
        "collective": window_filter(u0[..., 3], wk),
        "tilt_deg": tilt,
        "rate_rad_s": centre[..., 10:13].norm(dim=-1),
        "time_s": (torch.arange(M, device=dev, dtype=_D) * h + 0.5 * k * h)[None].expand(K, M),
    }
    per = max(1, int(round(segment_s / h)))
    seg_in_ep = torch.arange(M, device=dev) // per
    n_per = int(seg_in_ep.max()) + 1
    seg = (torch.arange(K, device=dev)[:, None] * n_per + seg_in_ep[None, :]).expand(K, M).clone()
    # merge a short last piece into its predecessor; drop empty segments
    seg[~valid] = -1
    used = torch.unique(seg[seg >= 0])
    remap = torch.full((K * n_per,), -1, dtype=torch.long, device=dev)
    remap[used] = torch.arange(used.numel(), device=dev)
    seg = torch.where(seg >= 0, remap[seg.clamp(min=0)], seg)
    return Design(Y, X, valid, blocks, sigma.to(_D), q, torch.arange(M, dtype=_D) * h + 0.5 * k * h,
                  regime, seg, h, k, consts, int(used.numel()))  # fmt: skip
