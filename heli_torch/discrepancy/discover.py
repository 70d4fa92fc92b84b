r"""The discovery pipeline: residuals -> locate -> explain -> augmented model -> fit.

:func:`discover` takes recordings (any flights) and the simulation to diagnose, and
returns a :class:`Discovery` whose :meth:`Discovery.report` is the ``report.json``
object (schema in :data:`REPORT_SCHEMA`). The simulation is one of

* a crude model identified from the same training recordings (the default: it has
  already absorbed what it can of any effect, the concealment this must undo; its
  parameters are refitted with every term);
* a crude model given by its parameters (kept fixed: what it leaves out, and what is
  wrong with its parameters, is the residual);
* a simulator, any gymnasium env of the project's conventions (``env``,
  :mod:`.replay`): replayed at the recorded states with the recorded actions; the
  augmented model's crude part is then the crude model fitted to the simulator's own
  predictions along the recordings (a differentiable stand-in for control), and the
  augmented simulation is the env plus the terms (:mod:`.augmented_env`).

Episodes are split into training (discovery and fitting) and held-out (the fit
before and after): every ``round(1 / holdout)``-th episode is held out, counted from
the last, so held-out episodes spread over the recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..dynamics.crude import PARAM_NAMES, CrudeModel
from ..dynamics.prediction import check_episodes
from .augmented import AugmentedModel
from .design import DYN_ROWS, ROW_NAMES, Design, build_design, crude_interval_accel
from .evaluate import AXIS_KEYS, prediction_rmse
from .select import (SelectionOptions, Selection, _cv_folds, _rows_of, crude_params, fit_columns, locate, noise_level,
                     paired_block_t, select_terms)
from .terms import AXES, TERMS, TermConsts, hidden_path, rotor_input, shifted_controls, wind_ned

__all__ = ["discover", "Discovery", "REPORT_SCHEMA", "split_episodes"]

REPORT_SCHEMA = {
    "version": "2",
    "findings": "list, ordered by variance_explained (desc): {effect (one of the effect ids), kind (dynamics, "
                "sensor, recording), explanation (one sentence), axes (acc_u..acc_r, kin_p..kin_r), where {episodes, "
                "time_windows [[episode, t0_s, t1_s]], regime {variable: [lo, hi]}}, coefficients {name: {value, stderr}} "
                "(per-episode terms: their mean; per_episode [{episode, t_s, name: value}] beside), hyper {name: value}, "
                "variance_explained (fraction of the baseline residual on its axes), cv_gain (with every other "
                "finding in), wald_chi2, affected_axis (u..r, att), held_at_zero [coefficient names held at 0 by their "
                "physical sign], indistinguishable_from [{effect, eta, cv_gain, t}: other effects that explained "
                "its rows as well on these flights], fit_in_regime {baseline, augmented: multi_step_rmse}}",
    "fit": "{baseline, augmented}: {one_step_rmse, multi_step_rmse: {u, v, w (m/s), p, q, r (rad/s), att (rad)}, "
           "horizon_s, n_rollouts, n_diverged}, on held-out episodes",
    "locate": "{noise_level {row: sigma}, structured_ratio {row}, windows [...], regimes [...], axes {row: chi2/dof}}",
    "model": "{source (identify, params, env), refit, baseline_params, augmented (the saved model's dict), terms [effect]}",
    "data": "{episodes, train_episodes, test_episodes, frames, dt}",
    "selection": "{history (best candidates per step, re-chosen and removed terms), options, relinearised [{terms, "
                 "change}: one per pass re-linearising the terms at the joint model]}",
}  # fmt: skip


def split_episodes(K: int, holdout: float) -> tuple[list[int], list[int]]:
    """``(train, test)`` episode indices; every ``round(1/holdout)``-th from the last is test."""
    if holdout <= 0 or K < 2:
        return list(range(K)), list(range(K))
    step = max(2, round(1.0 / holdout))
    test = sorted(range(K - 1, -1, -step))[: max(1, K - 1)]
    test = test if len(test) < K else test[1:]
    return [k for k in range(K) if k not in test], test


@dataclass
class Discovery:
    """Result of :func:`discover`: ``findings`` (report dicts), the fitted
    ``augmented`` model, the ``baseline`` (a crude model or a simulator predictor),
    ``fit`` before/after, ``selection``, ``design`` (training; after re-linearisation the
    named effects' terms at the joint model), ``locate``, the split, and
    ``candidates_design``: every candidate term at the final constants, not composed."""

    findings: list
    augmented: AugmentedModel
    baseline: object
    fit: dict
    selection: Selection
    design: Design
    located: dict
    train: list
    test: list
    dt: float
    extra: dict = field(default_factory=dict)
    candidates_design: Design | None = None  # every candidate at the final constants, not composed (a peer's input)

    def report(self) -> dict:
        return {
            "version": REPORT_SCHEMA["version"],
            "findings": self.findings,
            "fit": self.fit,
            "locate": self.located,
            "model": {"source": self.extra.get("source"), "refit": self.design.refit,
                      "baseline_params": self.extra.get("baseline_params"), "augmented": self.augmented.to_dict(),
                      "terms": [f["effect"] for f in self.findings]},
            "data": {"episodes": len(self.train) + len(set(self.test) - set(self.train)), "train_episodes": self.train,
                     "test_episodes": self.test, "dt": self.dt, **self.extra.get("data", {})},
            "selection": {"history": self.selection.history, "options": self.extra.get("options", {}),
                          "relinearised": self.extra.get("relinearised", [])},
        }  # fmt: skip


def _where(design: Design, contrib: Tensor, top: float = 0.2) -> dict:
    """Windows where a term's contribution ``contrib (K, M)`` (noise units) is largest:
    episodes, merged time windows, regime ranges (10-90 % quantiles)."""
    v = design.valid
    c = contrib[v]
    thr = float(torch.quantile(c, 1.0 - top)) if c.numel() > 10 else 0.0
    sel = v & (contrib >= thr) & (contrib > 0.5)
    eps = sorted({int(k) for k in torch.nonzero(sel.any(1)).flatten()})
    windows = []
    gap = int(round(1.0 / design.dt))
    for k in eps:
        idx = torch.nonzero(sel[k]).flatten().tolist()
        start = prev = idx[0]
        for i in idx[1:] + [None]:
            if i is None or i - prev > gap:
                t0, t1 = float(design.t_c[start]), float(design.t_c[prev])
                if t1 - t0 >= 0.5:
                    windows.append([k, round(t0, 2), round(t1, 2)])
                if i is not None:
                    start = i
            if i is not None:
                prev = i
    windows.sort(key=lambda w: -(w[2] - w[1]))
    regime = {}
    for name, var in design.regime.items():
        z = var[sel]
        if z.numel() > 5:
            regime[name] = [round(float(torch.quantile(z, 0.1)), 3), round(float(torch.quantile(z, 0.9)), 3)]
    return {"episodes": eps, "time_windows": windows[:20], "regime": regime}


def _contribution_frames(model: AugmentedModel, i: int, x: Tensor, u: Tensor, dt: float, lengths: Tensor | None = None) -> Tensor:
    """``(K, N, 9)`` body acceleration (and kinematic rows) the ``i``-th term of ``model``
    adds along recordings (an adaptive term: with its coefficients estimated from each
    recording's past, :meth:`~.augmented.AugmentedModel.hidden_from_recording`)."""
    e = model.terms[i]
    term = e["term"]
    x13 = x[..., :13]
    if not model._own_inputs(e):  # composed: the air velocity, the rotor's inputs
        x13, u = model.recorded_inputs(x13.to(model.theta.dtype), u.to(model.theta.dtype), dt, lengths)
    z = None
    if term.sequence:
        z = shifted_controls(u, dt, e["eta"])
    elif term.hidden:
        z = hidden_path(term, u, dt, model.consts, e["eta"], x13)[0]
    Phi = term.phi(x13, u, z, None, model.consts, e["eta"])
    if e["adaptive"]:
        c = model.hidden_of(e, model.hidden_from_recording(x, u, dt, lengths))
        return (Phi @ c.to(Phi).unsqueeze(-1)).squeeze(-1)
    return Phi @ getattr(model, e["buffer"]).to(x.dtype)


def regime_mask(contribution: Tensor, lengths: Tensor, H: int, top: float = 0.2) -> Tensor:
    """``(K, N)`` bool: the start frames (inside each episode) where a term's contribution
    ``(K, N)``, averaged over the ``H`` frames ahead, is in its top ``top`` fraction (the
    regime the held-out fit is scored in)."""
    ahead = torch.nn.functional.avg_pool1d(
        torch.nn.functional.pad(contribution[:, None], (0, H), mode="replicate"), H + 1, 1)[:, 0, : contribution.shape[1]]
    valid = torch.arange(contribution.shape[1])[None] < lengths[:, None]
    return (ahead >= torch.quantile(ahead[valid], 1.0 - top)) & valid


def _crude_fit(design: Design) -> dict[str, float]:
    """The crude model fitted to a fixed baseline's own predictions (``design.Y_base``):
    weighted least squares on the crude columns of the dynamics rows."""
    w = (1.0 / design.sigma[:DYN_ROWS]).to(design.X)
    v = design.valid
    X = design.X[..., :DYN_ROWS, : design.n_crude][v] * w[:, None]
    Y = design.Y_base[v] * w
    A = torch.einsum("nrp,nrq->pq", X, X)
    b = torch.einsum("nrp,nr->p", X, Y)
    d = torch.sqrt(torch.diagonal(A)).clamp(min=1e-12)
    th = torch.linalg.lstsq(A / d[:, None] / d[None, :], (b / d)[:, None]).solution[:, 0] / d
    return crude_params(th)


def _const_change(a: TermConsts, b: TermConsts) -> float:
    """Largest relative change between two sets of term constants, ``|a - b| / max(|b|, 1)``."""
    da, db = a.as_dict(), b.as_dict()
    return max(abs(da[k] - db[k]) / max(abs(db[k]), 1.0) for k in db)


def _composition(terms: list, coefs: dict) -> tuple[list, Tensor | None]:
    """What the terms ``[(name, eta)]`` with coefficients ``{name: (J,)}`` do to the other
    terms' inputs (:mod:`.terms`, ``on_input``): ``([(term, eta, f)], wind (3,) NED or None)``."""
    effects = [(TERMS[n], eta, float(coefs[n][0])) for n, eta in terms if TERMS[n].on_input]
    wind = wind_ned(coefs["wind"]) if "wind" in coefs else None
    return [e for e in effects if e[2] != 0.0], wind


def _state_change(a: tuple, b: tuple) -> float:
    """Largest change between two linearisation points ``(consts, effects, wind)``: the
    constants relative (:func:`_const_change`), the input fractions and the wind (m/s)."""
    ch = _const_change(a[0], b[0])
    fa, fb = {(t.name, e): f for t, e, f in a[1]}, {(t.name, e): f for t, e, f in b[1]}
    ch = max([ch] + [abs(fa.get(k, 0.0) - fb.get(k, 0.0)) for k in set(fa) | set(fb)])
    if (a[2] is None) != (b[2] is None):
        return max(ch, 1.0)
    if a[2] is not None:
        ch = max(ch, float((a[2] - b[2]).abs().max()))
    return ch


def _linearised_design(xt, ut, dt, lt, point: tuple, terms, sigma, y_base) -> Design:
    consts, effects, wind = point
    inputs = rotor_input(ut, dt, effects, consts, xt, lt) if effects else None
    return build_design(xt, ut, dt, lt, consts, terms, sigma=sigma, baseline=y_base, inputs=inputs, wind=wind)


def _self_consistent(xt, ut, dt, lt, design: Design, sel: Selection, point: tuple, y_base, opts: SelectionOptions) -> tuple:
    """The fixed point of the plug-in for the selected terms (their hyper-parameters and
    sign-held coefficients kept): the linearisation point ``(consts, effects, wind)`` at
    which the fit of the terms built there returns that point. The constants move only
    with a refitted baseline (``theta_0 <- theta^``); the on-input effects' fractions
    and the wind always do."""
    keys = list(sel.terms)
    if design.refit:
        point = (TermConsts.from_params(crude_params(sel.theta)), *_composition(keys, sel.coefs))
    else:
        point = (point[0], *_composition(keys, sel.coefs))
    for _ in range(opts.relinearise_iters):
        d = _linearised_design(xt, ut, dt, lt, point, keys, design.sigma, y_base)
        d.dropped = {k: v for k, v in design.dropped.items() if k in d.blocks}
        cols = d.columns(keys)
        th = fit_columns(d, cols, opts.ridge)[0]
        coefs = {}
        for key in keys:
            s0, J = d.blocks[key]
            coefs[key[0]] = torch.stack([th[cols.index(s0 + j)] if s0 + j in cols else th.new_zeros(()) for j in range(J)])
        consts = TermConsts.from_params(crude_params(th[: d.n_crude])) if d.refit else point[0]
        new = (consts, *_composition(keys, coefs))
        done = _state_change(new, point) < 0.1 * opts.relinearise_tol
        point = new
        if done:
            break
    return point


def _relinearise(xt, ut, dt, lt, candidates, design: Design, sel: Selection, consts: TermConsts, y_base,
                 opts: SelectionOptions):  # fmt: skip
    r"""Remove the plug-in's deviation from the joint model.

    The terms are linear in their coefficients because what they share with the crude
    model and with each other is plugged in. (1) The crude constants: ``C_i`` in a servo
    lag or a logging delay, ``T^ = -(C_4 u_4 + D_4)`` in the rotor terms, ``A`` in the
    wind; at first from the crude model identified before discovery, which has absorbed
    what it could of the effect. With a 60 ms logging delay the roll gain ``C_1`` is
    identified at 18.6 against the true 33.0 (heave ``C_4`` at 39.4 against 42.2), so a
    term whose one coefficient scales all four ``C_i (u_i(t - delta) - u_i)`` cannot fit
    every axis, and the refitted crude parameters take up the rest (roll damping -10.5
    against -12.8; the 1 s error only 0.58x the baseline's). (2) The composition of
    effects: in the helicopter the rotor, its torque and its thrust act on the servo
    positions, not the stick, and on the air, not the ground, velocity. So once a servo
    lag (or a logging delay) is in the model every other term reads the rotor's inputs
    ``u_r = u + f (z - u)`` (:func:`.terms.rotor_input`), and once a wind is, the velocity
    relative to it. Without (2), in wind + servo lag + collective-yaw coupling the yaw
    term's induced power is computed at the ground speed and the commanded collective, the
    yaw residual stays structured (4.9x white: ``unexplained``) and the 30 ms lag fits
    better than the true 50 ms; with both, the 50 ms lag wins (fraction 0.99) and the
    refitted crude parameters are within 2 % of the truth (yaw damping -8.00 against
    -8.16).

    So: with the terms chosen, the linearisation point ``(consts, effects, wind)`` is
    iterated to the plug-in's fixed point (:func:`_self_consistent`). Then the selection
    is run again: first over every candidate at the new constants, without composition
    (a candidate built on the rotor inputs or the air velocity of an effect that is not in
    the model would stand in for it: an inertia error read at the lagged inputs is a
    second servo lag), then over the effects it named, each at every hyper-parameter
    value, composed at the new point (the effects it did not name dropped from the point),
    where the hyper-parameters are re-chosen and what is left unexplained is judged (with
    a servo lag or a logging delay named, both compete there: which one it is shows only
    composed; a refinement, the changing wind, brings its base). This
    repeats until the point moves less than ``opts.relinearise_tol`` or for
    ``opts.relinearise`` passes. On that delay: ``C_1`` 32.2, ``B_x`` -12.4, the fraction
    1.00, the 1 s error 0.06-0.09x.

    Returns ``(design, selection, point, history, full)``: history one record per pass,
    ``full`` the last design over every candidate (at the final constants, not composed).
    """
    history = []
    point = (consts, [], None)
    full = design
    for _ in range(opts.relinearise):
        if not sel.terms:
            break
        new = _self_consistent(xt, ut, dt, lt, design, sel, point, y_base, opts)
        change = _state_change(new, point)
        history.append({"terms": [[n, list(e) if isinstance(e, tuple) else e] for n, e in sel.terms],
                        "change": round(change, 5)})  # fmt: skip
        if change < opts.relinearise_tol:
            break
        point = new
        full = _linearised_design(xt, ut, dt, lt, (point[0], [], None), candidates, design.sigma, y_base)
        sel = select_terms(full, None, opts)
        design = full
        if not sel.terms:
            break
        design, sel, point = _composed_stage(xt, ut, dt, lt, candidates, full, sel, point, y_base, opts)
        if not sel.terms:
            break
    return design, sel, point, history, full


def _composed_stage(xt, ut, dt, lt, candidates, full: Design, named: Selection, point: tuple, y_base,
                    opts: SelectionOptions):  # fmt: skip
    r"""The named effects re-chosen composed (:func:`_relinearise`): ``(design, selection, point)``.

    A servo lag and a logging delay both act on the rotor's inputs, and which one it is
    shows only composed: with one of them in the model every other term reads its
    ``u_r = u + f (z - u)``. So each on-input alternative ``a`` (every such candidate, when
    one is named) is its own composed model, the other terms composed with ``a``'s inputs
    only, not with the named one's: the one named keeps the linearisation point it has
    (``point``), a rival gets its own, the plug-in's fixed point of the named terms with
    ``a`` in place of the on-input one (selected on ``full``, :func:`_self_consistent`).
    Each is re-selected on its composed design and the lowest total block-CV wins (same
    targets, rows and blocks: comparable). Composing every term with the named
    alternative's inputs let that alternative win by construction: in wind + a 50 ms lag
    + collective-yaw coupling (seed 4) the forward step took a logging delay first by
    0.003 of CV gain and the yaw term, composed with the delay's inputs, kept it named.
    A rival within the blocks' noise (paired per-block CV differences, ``t < 2``) is
    reported beside the winner as indistinguishable."""
    names = {n for n, _ in named.terms}
    on_input = sorted(n for n, t in TERMS.items() if t.on_input and (candidates is None or n in candidates))
    rivals = on_input if names & set(on_input) else [None]
    tried = []
    for a in rivals:
        na = {n for n in names if not TERMS[n].on_input} | ({a} if a else set())
        na = sorted(na | {TERMS[n].refines for n in na if TERMS[n].refines})  # a refinement needs its base
        if a is None or any(e[0].name == a for e in point[1]):
            pt = (point[0], [e for e in point[1] if e[0].name in na], point[2] if "wind" in na else None)
        else:
            pt = _self_consistent(xt, ut, dt, lt, full, select_terms(full, na, opts), (point[0], [], None), y_base, opts)
        d = _linearised_design(xt, ut, dt, lt, pt, na, full.sigma, y_base)
        s = select_terms(d, None, opts)
        s.history = named.history + [[{"composed": na}]] + s.history  # the naming, then the composed re-choice
        tried.append((float(s.cv["final"].sum()), a, d, s, pt))
    tried.sort(key=lambda r: r[0])
    _, win, design, sel, point = tried[0]
    if len(tried) > 1:
        rows = sorted({r for n in on_input for r in _rows_of(n)})
        folds = lambda d_, s_: _cv_folds(d_, d_.columns(s_.terms), opts.ridge)[:, rows].sum(-1)  # noqa: E731
        f0 = folds(design, sel)
        for cv, a, d, s, _ in tried[1:]:
            t = paired_block_t(folds(d, s) - f0)
            sel.history.append([{"rival": a, "cv": round(cv, 2), "winner": win, "cv_winner": round(tried[0][0], 2), "t": round(t, 2)}])
            eta = next((e for n, e in s.terms if n == a), None)
            if t < 2.0 and eta is not None and win in {n for n, _ in sel.terms}:
                sel.alternatives.setdefault(win, []).append(
                    {"effect": a, "eta": eta, "cv_gain": round(s.gain.get(a, 0.0), 5), "t": round(t, 2)})
    return design, sel, point


def _per_episode(design: Design, key, c: Tensor, train: list) -> tuple[Tensor, list]:
    """Mean coefficients ``(J,)`` of a per-episode term and its values per (episode, knot)."""
    name, eta = key
    J = len(TERMS[name].coef_names)
    nb = design.n_basis[key]
    vals = c.reshape(-1, nb, J)
    rows = []
    for k in range(vals.shape[0]):
        for b in range(nb):
            t_s = 0.0 if eta is None else b * float(eta)
            rows.append({"episode": train[k], "t_s": t_s, **{n: round(float(v), 4) for n, v in zip(TERMS[name].coef_names, vals[k, b])}})
    return vals.mean((0, 1)), rows


def discover(
    states: Tensor,
    actions: Tensor,
    dt: float,
    lengths: Tensor | None = None,
    baseline_params: dict | None = None,
    holdout: float = 0.25,
    horizon_s: float = 1.0,
    candidates: list[str] | None = None,
    options: SelectionOptions | None = None,
    evaluate: bool = True,
    refit: bool | None = None,
    env=None,
) -> Discovery:
    """Run the whole pipeline (module docstring).

    Args:
        states: ``(K, N, 13)`` recorded states; actions ``(K, N, 4)``; dt frame period (s);
            lengths ``(K,)`` or None.
        baseline_params: crude parameters of the simulation model to diagnose; None:
            identified from the training episodes.
        holdout: fraction of episodes held out for the fit before/after (0: in-sample).
        horizon_s: multi-step prediction horizon (s).
        candidates: effect ids to consider (default all of :data:`.terms.TERMS`).
        options: :class:`~.select.SelectionOptions`.
        evaluate: compute the held-out fit (rollouts; the slowest part).
        refit: refit the crude parameters with every term (default: only when they
            were identified here; given parameters or a simulator are kept fixed).
        env: a simulator to diagnose instead of a crude model: an
            :class:`~.replay.EnvReplay`, a gymnasium env, or ``{"id", "entry_point",
            "kwargs"}`` (:mod:`.replay`; conventions checked, :class:`~.replay.EnvError`).
    """
    opts = options or SelectionOptions()
    if candidates is not None:
        bad = sorted(set(candidates) - set(TERMS))
        if bad:
            raise ValueError(f"candidates has unknown effect(s) {bad}; expected among {list(TERMS)}")
    x, u, lengths = check_episodes(states, actions, lengths)
    x = x[..., :13]
    K = x.shape[0]
    train, test = split_episodes(K, holdout)
    tr, te = torch.tensor(train), torch.tensor(test)
    xt, ut, lt = x[tr], u[tr], lengths[tr]
    y_base, replay, source = None, None, "identify"
    if env is not None:
        from .replay import EnvPredictor, EnvReplay, replay_interval_accel

        replay = env if isinstance(env, EnvReplay) else EnvReplay(env)
        source = f"env:{replay.name}"
        if refit:
            raise ValueError("refit=True needs a crude baseline, not an env (a simulator's parameters are not refitted)")
        y_base = replay_interval_accel(replay, xt, ut, dt, lt)
        baseline_params = _crude_fit(build_design(xt, ut, dt, lt, TermConsts.from_params(dict(zip(PARAM_NAMES, [0.0] * 18))),
                                                  terms=[], baseline=y_base))  # fmt: skip
        refit = False
    elif baseline_params is None:
        from ..dynamics.identify import identify

        if refit is False:
            raise ValueError("refit=False needs the simulation model's parameters (baseline_params) or an env")
        baseline_params = identify(xt, ut, dt, lt).params
        refit = True
    else:
        source = "params"
        refit = bool(refit) if refit is not None else False
        if not refit:
            y_base = crude_interval_accel(xt, ut, baseline_params)
    crude = CrudeModel(baseline_params)
    consts = TermConsts.from_params(crude.params)
    design = build_design(xt, ut, dt, lt, consts, candidates, baseline=y_base)
    sel = select_terms(design, None, opts)
    # the terms re-linearised at the joint model: constants (refitted baseline), inputs, wind
    design, sel, point, relinearised, full = _relinearise(xt, ut, dt, lt, candidates, design, sel, consts, y_base, opts)
    consts, composed = point[0], opts.relinearise > 0
    sig_n, _ = noise_level(design, sel.residual_baseline)
    located = locate(design, sel.residual_baseline, sig_n, opts)
    located["noise_level"] = {n: float(s * w) for n, s, w in zip(ROW_NAMES, sig_n, design.sigma)}
    located["structured_ratio"] = {k: round(v, 3) for k, v in sel.structured_ratio.items()}
    terms, per_ep = [], {}
    for n, eta in sel.terms:
        c, se = sel.coefs[n], sel.stderr[n]
        if TERMS[n].per_episode:
            c, per_ep[n] = _per_episode(design, (n, eta), c, train)
            se = se.reshape(-1, len(TERMS[n].coef_names)).pow(2).mean(0).sqrt() / max(1, se.numel() // len(c)) ** 0.5
        terms.append({"effect": n, "eta": list(eta) if isinstance(eta, tuple) else eta, "coefs": c.tolist(),
                      "stderr": se.tolist(), **({"per_episode": per_ep[n]} if n in per_ep else {})})  # fmt: skip
    aug_params = crude_params(sel.theta) if refit else dict(crude.params)
    per_flight = any(TERMS[n].per_episode for n, _ in sel.terms)
    if per_flight:  # the noise level its filter needs, from the training flights
        for i, sd in AugmentedModel(aug_params, terms, consts, adaptive=True, composed=composed).residual_noise(xt, ut, dt, lt).items():
            terms[i]["noise_std"] = sd
    augmented = AugmentedModel(aug_params, terms, consts, composed=composed)
    # per-flight terms (a changing wind) on held-out flights: estimated from each flight's past
    adaptive = AugmentedModel(aug_params, terms, consts, adaptive=True, composed=composed) if per_flight else None
    findings = []
    w = 1.0 / design.sigma
    for i, (name, eta) in enumerate(sel.terms):
        term = TERMS[name]
        s0, J = design.blocks[(name, eta)]
        contrib = ((design.X[..., s0 : s0 + J] @ sel.coefs[name]) * w).norm(dim=-1)
        cf = _contribution_frames(augmented, i, xt, ut, dt)
        mag = cf.abs().mean((0, 1)) / design.sigma
        top = max(term.axes, key=lambda a: float(mag[a]))
        affected = term.primary_axis or (AXIS_KEYS[top] if top < 6 else "att")
        t = terms[i]
        f = {
            "effect": name, "kind": term.kind, "explanation": term.explanation, "axes": [AXES[a] for a in term.axes],
            "where": _where(design, contrib),
            "coefficients": {cn: {"value": float(v), "stderr": float(s_)}
                             for cn, v, s_ in zip(term.coef_names, t["coefs"], t["stderr"])},
            "hyper": {term.hyper_name: list(eta) if isinstance(eta, tuple) else eta} if term.hyper_name else {},
            "variance_explained": round(sel.variance_explained[name], 5), "cv_gain": round(sel.gain.get(name, 0.0), 5),
            "wald_chi2": round(sel.wald[name], 2), "affected_axis": affected,
            "held_at_zero": [term.coef_names[j] for j in sorted(design.dropped.get((name, eta), ()))],
            "indistinguishable_from": [{**a, "eta": list(a["eta"]) if isinstance(a["eta"], tuple) else a["eta"]}
                                       for a in sel.alternatives.get(name, [])],
        }  # fmt: skip
        if name in per_ep:
            f["per_episode"] = per_ep[name]
        findings.append(f)
    for row in sel.unexplained:
        ratio, frac = sel.structured_ratio[row], sel.unexplained_fraction[row]
        j = ROW_NAMES.index(row)
        r = sel.residual_final[..., j] / design.sigma[j]
        ax = {"vel_n": "acc_u", "vel_e": "acc_v", "vel_d": "acc_w"}.get(row, "acc_" + row[-1] if j < 6 else row)
        findings.append({
            "effect": "unexplained", "kind": None, "axes": [ax],
            "explanation": f"A structured residual on {row} remains ({ratio:.1f}x the white-noise variance, "
                           f"{frac:.0%} of the baseline residual) that no candidate effect explains.",
            "where": _where(design, r.abs()), "coefficients": {}, "hyper": {},
            "variance_explained": round(frac, 5), "cv_gain": 0.0, "wald_chi2": 0.0,
            "affected_axis": None,
        })  # fmt: skip
    findings.sort(key=lambda f: -f["variance_explained"])
    # episode numbers of the training design -> episodes of the recordings
    for f in findings:
        f["where"]["episodes"] = [train[k] for k in f["where"]["episodes"]]
        f["where"]["time_windows"] = [[train[w[0]], w[1], w[2]] for w in f["where"]["time_windows"]]
    for win in located["windows"]:
        win["episode"] = train[win["episode"]]
    baseline = crude
    aug_pred = augmented if adaptive is None else adaptive
    if replay is not None:
        from .replay import EnvPredictor

        baseline, aug_pred = EnvPredictor(replay), EnvPredictor(replay, aug_pred)
    fit = {}
    if evaluate:
        xs, us, ls = x[te], u[te], lengths[te]
        stride = None if replay is None else max(1, int(round(horizon_s / dt)) // 2)  # simulators: fewer starts
        H = max(1, int(round(horizon_s / dt)))
        masks = {}
        for f in findings:  # an effect's regime: the 20 % of start frames where its term adds most over the horizon
            if f["effect"] == "unexplained":
                continue
            i = [n for n, _ in sel.terms].index(f["effect"])
            cf = (_contribution_frames(augmented if adaptive is None else adaptive, i, xs, us, dt, ls) / design.sigma).norm(dim=-1)
            masks[f["effect"]] = regime_mask(cf, ls, H)
        fit = {"baseline": prediction_rmse(baseline, xs, us, dt, ls, horizon_s, stride=stride, masks=masks),
               "augmented": prediction_rmse(aug_pred, xs, us, dt, ls, horizon_s, stride=stride, masks=masks)}  # fmt: skip
        if adaptive is not None:
            fit["adaptive_terms"] = [e["term"].name for e in adaptive.terms if e["adaptive"]]
        for f in findings:
            if f["effect"] in masks:
                f["fit_in_regime"] = {k: fit[k]["in_mask"][f["effect"]] for k in ("baseline", "augmented")}
        for k in ("baseline", "augmented"):
            fit[k].pop("in_mask", None)
    extra = {"options": vars(opts).copy(), "data": {"frames": int(lengths.sum())}, "source": source,
             "relinearised": relinearised,
             "baseline_params": dict(crude.params), "replay": replay,
             "env_deterministic": None if replay is None else replay.deterministic}  # fmt: skip
    return Discovery(findings, augmented, baseline, fit, sel, design, located, train, test, float(dt), extra, full)


_ = fit_columns
