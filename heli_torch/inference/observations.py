"""The observation model of trajectory learning (paper eqs. 8-10), linearised about the
current trajectory estimate and whitened, in information form.

Demo k's frame j observes hidden step ``tau^k_j``::

    y^k_j     = z_{tau^k_j} + (delta^k, 0) + eps^(y)     states (12-D tangent), controls
    gamma^k_j = beta_{tau^k_j} + eps^(gamma)             the observed bias
    rho_t     = kappa(z_t) + omega                        prior knowledge

with ``gamma^k_j`` the paper's observed bias ``y^k_{j+1} - f(y^k_j)`` as body
accelerations (:func:`observed_bias`). Every demo frame fills a *slot* (hidden step,
demo) (:class:`SlotData`: one frame per slot with the hard alignment, weighted
pseudo-observations with the soft one); :func:`build_observations` linearises the
slots' residuals and the priors' rows about ``zbar`` and sums them per hidden step into
``J_t = H^T H``, ``h_t = H^T y`` (whitened), all the information smoother needs, with
the slot-level residuals and Jacobians kept for the M-step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel
from ..geometry import quat_conj, quat_log, quat_mul, quat_normalize, quat_rotate_inv, so3_left_jacobian_inv
from ..state import QUAT, RATE, VEL, boxplus
from .linear_gaussian import small_matmul
from .priors import Prior
from .trajectory import OBS_DIM, HiddenTrajectory, Layout

__all__ = [
    "Observations",
    "SlotData",
    "build_observations",
    "compress_information",
    "compress_observations",
    "demo_fit",
    "observed_bias",
    "slots_from_occupancy",
    "slots_from_tau",
    "so3_left_jacobian_inv",
]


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


@dataclass
class Observations:
    """Linearised, whitened observations of the hidden steps in information form:
    ``J_t = sum H_i^T H_i (T, n, n)``, ``h_t = sum H_i^T y_i (T, n)`` over the observed
    rows ``i`` at step t (demo slots and priors), ``rows (T,)`` their number and ``yy =
    sum |y_i|^2``; this is all the smoother needs (see :func:`compress_information`).
    The slot-level residuals ``r0 (M, 22)``, the attitude blocks ``J_l^{-1}(e) (M, 3, 3)``
    of their Jacobians (:attr:`slot_H`, unwhitened, on the ``c`` columns ``cols (M, c)``
    of the tangent that a slot touches: the shared blocks and its demo's drift; the
    full Jacobian is zero elsewhere), steps ``t (M,)`` and weights ``w (M,)`` are kept
    for the M-step."""

    J: Tensor
    h: Tensor
    rows: Tensor
    yy: Tensor
    slot_r: Tensor
    slot_att: Tensor
    slot_t: Tensor
    slot_w: Tensor
    slot_cols: Tensor
    slot_k: Tensor  # (M,) the demo of each slot
    logdet_R: Tensor  # scalar: sum over observed rows of log det of their noise covariance

    @property
    def slot_H(self) -> Tensor:
        """Each slot's Jacobian ``H (M, 22, c)`` on its columns ``slot_cols``: identity
        blocks (and its demo's drift on the position rows), ``J_l^{-1}(e)`` on the
        attitude (see :func:`_demo_residuals`); formed on demand."""
        return _slot_jacobian(self.slot_att, self.slot_cols.shape[1], self.slot_r)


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
    slots' (t, k) and weights. Returns ``(r0, att, t, k, w, cols)``, ``att (M, 3, 3)`` the
    attitude block of H (the rest of H is fixed: :attr:`Observations.slot_H`)."""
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
    # H on those columns: identity blocks, and log(exp(-dphi) exp(e)) = e - J_l^{-1}(e) dphi
    att = so3_left_jacobian_inv(e)
    return r, att, tt, kk, slots.w[tt, kk], cols


def _slot_jacobian(att: Tensor, c: int, like: Tensor) -> Tensor:
    """The slot Jacobians ``H (M, 22, c)`` from their attitude blocks (module layout:
    position, velocity, attitude, rates, controls, bias rows on the 16 or 22 shared
    columns, the drift's 3 columns last: c = 16, 19, 22 or 25)."""
    M = att.shape[0]
    base = {16: 16, 19: 16, 22: 22, 25: 22}[c]
    H = like.new_zeros(M, OBS_DIM, c)
    i = torch.arange(base, device=att.device)
    H[:, i, i] = 1.0
    H[:, ATT_ROWS, ATT_ROWS] = att
    if c > base:
        H[:, torch.arange(3), base + torch.arange(3)] = 1.0
    return H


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


ATT_ROWS = slice(6, 9)  # the attitude rows of a slot's residual (and tangent columns)


def demo_maps(rows: int, n: int, K: int, like: Tensor) -> Tensor:
    """``A_k (K, rows, n)``: a slot's observation Jacobian on the tangent without its
    attitude correction (:func:`_demo_residuals`): the identity from each of the
    ``rows`` residual rows to its shared block (the first ``rows`` tangent entries), and,
    when the tangent has drift columns after them (``n > rows``: 3 per demo), demo k's
    drift added to the position rows."""
    A = like.new_zeros(K, rows, n)
    i = torch.arange(rows, device=like.device)
    A[:, i, i] = 1.0
    if n > rows:
        for k in range(K):
            A[k, i[:3], rows + 3 * k + i[:3]] = 1.0
    return A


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
    r, att, tt, kk, w, cols = _demo_residuals(z, slots, layout)
    rows = OBS_DIM if layout.bias else 16
    # With Lam = Sigma^(y)^-1, J_t = sum_slots w H^T Lam H, h_t = sum_slots w H^T Lam r0,
    # yy = sum_slots w r0^T Lam r0. A slot's H (on the tangent) is A_k + E: A_k the
    # fixed map of demo k (identity on the shared blocks, its drift added to the
    # position rows: demo_maps) and E only on the attitude block, E = J_l^{-1}(e) - I.
    # So J_t = sum_k W_kt A_k^T Lam A_k (one product over t) plus attitude rows and
    # columns per slot, never a (slots, c, c) product or scatter.
    Lam = torch.cholesky_inverse(obs_chol)
    Lam = 0.5 * (Lam + Lam.mT)
    A = demo_maps(rows, n, K, r)  # (K, rows, n)
    Wkt = r.new_zeros(K, T).index_put_((kk, tt), w, accumulate=True)
    G = A.mT @ Lam @ A  # (K, n, n)
    J = (Wkt.T @ G.reshape(K, n * n)).reshape(T, n, n)
    dJ = att - torch.eye(3, dtype=r.dtype, device=r.device)  # (M, 3, 3)
    wB = small_matmul(Lam[:, ATT_ROWS].expand(dJ.shape[0], rows, 3), dJ) * w[:, None, None]  # (M, rows, 3): w Lam[:, att] E
    # A_k^T (w Lam E): the shared rows, and demo k's drift rows from the position ones
    Jatt = r.new_zeros(T, n, 3)
    Jatt[:, :rows] = r.new_zeros(T, rows, 3).index_add_(0, tt, wB)
    if n > rows:
        Jatt[:, rows:] = r.new_zeros(T, K, 3, 3).index_put_((tt, kk), wB[:, :3], accumulate=True).reshape(T, 3 * K, 3)
    Y = small_matmul(dJ.mT, wB[:, ATT_ROWS])  # w E^T Lam E
    J[:, :, ATT_ROWS] += Jatt
    J[:, ATT_ROWS, :] += Jatt.mT
    J[:, ATT_ROWS, ATT_ROWS] += r.new_zeros(T, 3, 3).index_add_(0, tt, Y)
    Lr = r[:, :rows] @ Lam  # (M, rows)
    # A_k^T Lam r0 (+ its drift columns) + E^T Lam r0 on the attitude
    hm = torch.cat((Lr[:, : ATT_ROWS.start], Lr[:, ATT_ROWS] + (dJ.mT @ Lr[:, ATT_ROWS, None])[..., 0], Lr[:, ATT_ROWS.stop :],
                    Lr.new_zeros(Lr.shape[0], n - rows)), 1)  # fmt: skip
    if layout.drift:
        hm = hm.index_put((torch.arange(hm.shape[0], device=hm.device)[:, None], layout.base + 3 * kk[:, None] + torch.arange(3, device=hm.device)),
                          Lr[:, :3], accumulate=True)  # fmt: skip
    h = r.new_zeros(T, n).index_add_(0, tt, hm * w[:, None])
    nrows = torch.zeros(T, dtype=torch.long, device=r.device).index_add_(0, tt, torch.full_like(tt, rows))
    yy = (w * (r[:, :rows] * Lr).sum(-1)).sum()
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
    return Observations(J, h, nrows, yy, r, att, tt, w, cols, kk, logdet)


def _split_prior_masks(pm: Tensor, priors) -> list[Tensor]:
    out, i = [], 0
    for p, v, _ in priors:
        r = v.numel()
        out.append(pm[:, i : i + r])
        i += r
    return out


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
