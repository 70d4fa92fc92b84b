r"""Residual regression design: the crude model's integral equations plus candidate terms.

The equations are those of :mod:`heli_torch.dynamics.identify` (``rk4_consistent`` with
``iterations=0``): between frames ``t`` and ``t+1`` with ``u_t`` held,

    (v_{t+1} - v_t)/h - g e_down = avg_[t,t+h] R(q) a_uvw,    (w_{t+1} - w_t)/h = avg a_pqr

and both sides are filtered with the box kernel over ``k`` intervals (``y_m``, ``Phi_m``).
The crude part ``a = Phi_crude theta`` is integrated by the trapezoid, each candidate
term by Simpson's rule (:func:`.terms.term_features`), so the joint model is::

    y_m = Phi_crude,m theta + sum_terms Phi_term,m c_term + e_m        (9 rows per sample)

rows ``vel_n, vel_e, vel_d`` (NED, m/s^2), ``p, q, r`` (rad/s^2), then three kinematic
rows ``kin_p, kin_q, kin_r`` (rad/s): the attitude change minus the recorded rates,
``log(q_t^-1 q_{t+1}) / h - (w_t + w_{t+1}) / 2`` (body axes; zero for a consistent
state estimate up to the trapezoid's error, third order; no crude column enters them).
The residual of the crude-only fit is the paper's bias beta seen per window; the terms
explain it.

Two baselines:

* **refitted** (``baseline=None``, the crude model identified on these recordings): the
  18 crude columns enter every fit, so parameters that absorbed part of an effect give
  it back when its term is added (concealment undone);
* **fixed** (``baseline`` given: the simulation model's own interval-average prediction
  ``y1_base`` of every interval, from a crude model's parameters or from replaying a
  simulator, :mod:`.replay`): ``y := y - y_base`` on the dynamics rows and the model
  is the terms alone. What the simulation model leaves out, including errors of its own
  parameters (the ``mass_offset``, ``inertia_offset``, ``control_scaling`` terms), is
  what the residual holds.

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

from ..dynamics._lsq import column_spectra, kernel_weights, window_filter
from ..dynamics.crude import AXIS_TERMS, PARAM_NAMES, crude_features
from ..dynamics.prediction import check_episodes
from ..geometry import quat_conj, quat_log, quat_mul, quat_rotate_inv, quat_to_rotmat
from ..state import GRAVITY, QUAT, STATE_DIM
from .terms import N_ROWS, TERMS, TermConsts, air_relative, term_features

__all__ = ["Design", "build_design", "ROW_NAMES", "DYN_ROWS", "crude_interval_accel", "episode_basis"]

ROW_NAMES = ("vel_n", "vel_e", "vel_d", "rate_p", "rate_q", "rate_r", "kin_p", "kin_q", "kin_r")
DYN_ROWS = 6
_D = torch.float64


@dataclass
class Design:
    """Everything the selection needs. ``K`` episodes, ``M`` windows, ``P`` columns.

    Attributes:
        Y: ``(K, M, 9)`` window-average residual targets (rows :data:`ROW_NAMES`).
        X: ``(K, M, 9, P)`` all columns: 18 crude (``PARAM_NAMES`` order) then each
            candidate block. valid: ``(K, M)`` windows inside episodes and off the ground.
        blocks: ``(term, eta) -> (first column, number of columns)``; a per-episode
            term has ``K * n_basis * J`` columns, ordered (episode, knot, coefficient).
        n_basis: ``(term, eta) -> knots per episode`` of per-episode terms.
        sigma: ``(9,)`` row scales.
        quat_c: ``(K, M, 4)`` attitude at each window's centre. t_c: ``(M,)`` centre time (s).
        regime: ``name -> (K, M)`` flight-regime variables at window centres.
        seg: ``(K, M)`` block (fold) index of each window, -1 where invalid.
        refit: the crude columns enter every fit (refitted baseline) or none (fixed).
        Y_base: ``(K, M, 6)`` the fixed baseline's own window-average prediction
            (``None`` when refitted).
        dropped: ``(term, eta) -> frozenset`` of the block's coefficients held at 0 by
            their physical sign (set by :func:`.select.select_terms`; the selection's
            fits leave those columns out).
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
    refit: bool = True
    Y_base: Tensor | None = None
    n_basis: dict = field(default_factory=dict)
    grams: dict = field(default_factory=dict)
    dropped: dict = field(default_factory=dict)
    spectra_cache: dict = field(default_factory=dict)

    @property
    def n_crude(self) -> int:
        return len(PARAM_NAMES)

    @property
    def base_cols(self) -> list[int]:
        """The baseline's columns in every fit: the crude ones if refitted, else none."""
        return list(range(self.n_crude)) if self.refit else []

    def kept(self, key) -> list[int]:
        """The coefficients of block ``key`` that its fits estimate (not :attr:`dropped`)."""
        drop = self.dropped.get(key, ())
        return [j for j in range(self.blocks[key][1]) if j not in drop]

    def columns(self, keys, full: bool = False) -> list[int]:
        """Baseline columns then those of the blocks ``keys`` (``full``: with the
        coefficients held at 0 by their sign too)."""
        cols = self.base_cols
        for key in keys:
            s, J = self.blocks[key]
            cols += [s + j for j in (range(J) if full else self.kept(key))]
        return cols

    def spectra(self, cols: list[int]) -> Tensor:
        """Half-spectrum DFT ``(K, M + 1, 9, C)`` of the weighted columns ``cols``
        (:func:`heli_torch.dynamics._lsq.column_spectra`, for the sandwich covariance);
        the baseline's columns, in every such fit, are transformed once."""
        w = (1.0 / self.sigma).to(self.X)[:, None]
        base = self.base_cols
        if not base or cols[: len(base)] != base:
            return column_spectra(self.X[..., cols] * w, self.valid)
        if "base" not in self.spectra_cache:
            self.spectra_cache["base"] = column_spectra(self.X[..., base] * w, self.valid)
        rest = cols[len(base) :]
        if not rest:
            return self.spectra_cache["base"]
        return torch.cat((self.spectra_cache["base"], column_spectra(self.X[..., rest] * w, self.valid)), -1)

    def stats(self):
        """Per-segment weighted sufficient statistics ``(G (S, 9, P, P), b (S, 9, P),
        yy (S, 9))``, cached (one Gram per segment: each window is in exactly one)."""
        if not self.grams:
            w = (1.0 / self.sigma).to(self.X)
            S, P = self.n_segments, self.X.shape[-1]
            G = self.X.new_zeros(S, N_ROWS, P, P)
            b = self.X.new_zeros(S, N_ROWS, P)
            yy = self.X.new_zeros(S, N_ROWS)
            seg = torch.where(self.valid, self.seg, torch.full_like(self.seg, -1))
            for s in range(S):
                m = seg == s
                Xs = self.X[m] * w[:, None]  # (n, 9, P)
                Ys = self.Y[m] * w
                G[s] = torch.einsum("nrp,nrq->rpq", Xs, Xs)
                b[s] = torch.einsum("nrp,nr->rp", Xs, Ys)
                yy[s] = (Ys * Ys).sum(0)
            self.grams.update(G=G, b=b, yy=yy)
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


def crude_interval_accel(states: Tensor, actions: Tensor, params) -> Tensor:
    """A crude model's interval-average prediction ``(K, N-1, 6)`` along recordings
    (NED specific force then angular accelerations, the design's rows), the fixed
    baseline of ``model.source=file/sim``."""
    from ..dynamics.crude import params_to_tensor, DEFAULT_PARAMS

    x = states[..., :STATE_DIM].to(_D)
    th = params_to_tensor(params, PARAM_NAMES, DEFAULT_PARAMS, _D)
    return _crude_columns(x[:, :-1], x[:, 1:], actions[:, :-1].to(_D)) @ th


def _kinematic_rows(x0: Tensor, x1: Tensor, h: float) -> Tensor:
    """``log(q_0^-1 q_1) / h - (w_0 + w_1) / 2`` ``(K, N-1, 3)`` (rad/s, body)."""
    dq = quat_mul(quat_conj(x0[..., QUAT]), x1[..., QUAT])
    return quat_log(dq) / h - 0.5 * (x0[..., 10:13] + x1[..., 10:13])


def episode_basis(n_steps: int, dt: float, spacing: float | None, dtype=_D) -> Tensor:
    """Time basis ``(n_steps, n_basis)`` of a per-episode term at interval midpoints:
    one constant (``spacing=None``) or hat functions on knots ``0, spacing, 2 spacing, ..``
    (piecewise linear in time, summing to one)."""
    t = (torch.arange(n_steps, dtype=dtype) + 0.5) * dt
    if spacing is None:
        return torch.ones(n_steps, 1, dtype=dtype)
    nk = max(2, int(math.ceil(float(t[-1]) / spacing)) + 1)
    knots = torch.arange(nk, dtype=dtype) * spacing
    return (1.0 - (t[:, None] - knots[None, :]).abs() / spacing).clamp(min=0.0)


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
    baseline: Tensor | None = None,
    burn_in_s: float = 1.0,
    inputs: Tensor | None = None,
    wind: Tensor | None = None,
) -> Design:
    """Build the joint design of the crude model and the candidate ``terms`` (default
    all of :data:`.terms.TERMS`, each at every grid value; an entry ``(name, eta)`` at
    that value only).

    Args:
        states: ``(K, N, 13)`` recorded states (rotor speed, if present, is ignored).
        actions: ``(K, N, 4)``. dt: frame period (s). lengths: ``(K,)`` or None.
        consts: baseline crude constants the terms use.
        window: box-filter intervals ``k`` (default 0.2 s worth).
        segment_s: length of the cross-validation blocks (s).
        min_height: windows with a recorded height below this (m) are left out: ground
            contact is not aerodynamics.
        sigma: ``(9,)`` row scales; default from the baseline residual (MAD).
        baseline: ``(K, N-1, 6)`` a fixed simulation model's interval-average prediction
            (:func:`crude_interval_accel`, :func:`.replay.replay_interval_accel`); None:
            the crude model is refitted with every term.
        inputs: ``(K, N, 4)`` the controls the candidate terms read (default the recorded
            ``actions``): the rotor's inputs with a servo lag or a logging delay in the
            model (:func:`.terms.rotor_input`).
        wind: ``(3,)`` NED m/s, a steady wind in the model: the candidate terms read the
            velocity relative to the air (:func:`.terms.air_relative`). The terms that are
            the composition (:attr:`.terms.Term.composes`: the servo lag, the logging
            delay, the wind) and the crude columns read the recorded state and controls.
        burn_in_s: the first seconds of every episode are left out: the hidden states
            (servo positions, rotor speed) start from an equilibrium with the first
            recorded input, which a recording need not have begun in (measured: a
            servo lag's residual is 20x larger in the first second of excitation
            flights than after it).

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
    if baseline is not None and tuple(baseline.shape) != (K, N - 1, 6):
        raise ValueError(f"baseline must have shape {(K, N - 1, 6)} (one prediction per interval), got {tuple(baseline.shape)}")
    dev = x.device
    frame = torch.arange(N, device=dev)[None, :]
    fvalid = (frame < lengths[:, None]) & (frame * h >= burn_in_s) & (-x[..., 2] > min_height)
    ivalid = (fvalid[:, :-1] & fvalid[:, 1:]).to(_D)
    wk = kernel_weights("box", k, _D, dev)
    valid = window_filter(ivalid, wk) > 1.0 - 1e-9  # (K, M)
    if int(valid.sum()) < 50:
        raise ValueError(f"only {int(valid.sum())} valid windows (episodes too short, or on the ground)")
    x0, x1, u0 = x[:, :-1], x[:, 1:], u[:, :-1]
    g_down = x.new_tensor([0.0, 0.0, GRAVITY])
    y1 = torch.cat((x1[..., 3:6] - x0[..., 3:6] - g_down * h, x1[..., 10:13] - x0[..., 10:13]), -1) / h
    Y_base = None
    if baseline is not None:
        b = baseline.to(y1).nan_to_num(0.0)
        Y_base = window_filter(b, wk)
        y1 = y1 - b
    y1 = torch.cat((y1, _kinematic_rows(x0, x1, h)), -1)
    Y = window_filter(y1, wk)
    crude = window_filter(_crude_columns(x0, x1, u0), wk)
    cols = [torch.cat((crude, crude.new_zeros(K, M, N_ROWS - 6, crude.shape[-1])), -2)]
    blocks, n_basis = {}, {}
    start = len(PARAM_NAMES)
    x_air = None if wind is None else air_relative(x, wind)
    for item in terms if terms is not None else list(TERMS):
        name, grid = (item, TERMS[item].grid) if isinstance(item, str) else (item[0], (item[1],))
        term = TERMS[name]
        for eta in grid:
            ut = u if inputs is None or term.composes else inputs.to(u)  # as AugmentedModel.compose
            xt = x if wind is None or term.composes else x_air
            f = term_features(term, xt, ut, h, consts, eta, lengths)  # (K, N-1, 9, J)
            if term.per_episode:
                B = episode_basis(N - 1, h, eta, f.dtype).to(dev)  # (N-1, nb)
                eye = torch.eye(K, dtype=f.dtype, device=dev)
                f = torch.einsum("knrj,kl,nb->knrlbj", f, eye, B).reshape(K, N - 1, N_ROWS, -1)
                n_basis[(name, eta)] = B.shape[1]
            f = window_filter(f, wk)
            blocks[(name, eta)] = (start, f.shape[-1])
            start += f.shape[-1]
            cols.append(f)
    X = torch.cat(cols, -1)
    del cols
    if sigma is None:
        r = Y.clone()
        if baseline is None:
            vm = valid.to(_D)
            Xc = X[..., : len(PARAM_NAMES)]
            A = torch.einsum("kmrp,kmrq,km->pq", Xc, Xc, vm)
            bb = torch.einsum("kmrp,kmr,km->p", Xc, Y, vm)
            th = torch.linalg.lstsq(A, bb[:, None]).solution[:, 0]
            r = Y - Xc @ th
        sigma = torch.stack([1.4826 * (r[..., i][valid] - r[..., i][valid].median()).abs().median() for i in range(N_ROWS)])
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
    # drop empty segments
    seg[~valid] = -1
    used = torch.unique(seg[seg >= 0])
    remap = torch.full((K * n_per,), -1, dtype=torch.long, device=dev)
    remap[used] = torch.arange(used.numel(), device=dev)
    seg = torch.where(seg >= 0, remap[seg.clamp(min=0)], seg)
    return Design(Y, X, valid, blocks, sigma.to(_D), q, torch.arange(M, dtype=_D) * h + 0.5 * k * h,
                  regime, seg, h, k, consts, int(used.numel()), refit=baseline is None, Y_base=Y_base,
                  n_basis=n_basis)  # fmt: skip
