r"""The discovery pipeline: residuals -> locate -> explain -> augmented model -> fit.

:func:`discover` takes recordings (any flights) and a baseline crude model (by default
identified from the same training recordings, so it has already absorbed what it can
of any effect: the concealment this must undo), and returns a :class:`Discovery`
whose :meth:`Discovery.report` is the ``report.json`` object (schema in
:data:`REPORT_SCHEMA`).

Episodes are split into training (discovery and fitting) and held-out (the fit
before and after): every ``round(1 / holdout)``-th episode is held out, counted from
the last, so held-out episodes spread over the recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..dynamics.crude import CrudeModel
from ..dynamics.prediction import check_episodes
from .augmented import AugmentedModel
from .design import ROW_NAMES, Design, build_design
from .evaluate import AXIS_KEYS, prediction_rmse
from .select import SelectionOptions, Selection, crude_params, locate, noise_level, select_terms
from .terms import AXES, TERMS, TermConsts, hidden_path

__all__ = ["discover", "Discovery", "REPORT_SCHEMA", "split_episodes"]

REPORT_SCHEMA = {
    "version": "1",
    "findings": "list, ordered by variance_explained (desc): {effect (one of the effect ids), explanation "
                "(one sentence), axes (acc_u..acc_r), where {episodes, time_windows [[episode, t0_s, t1_s]], "
                "regime {variable: [lo, hi]}}, coefficients {name: {value, stderr}}, hyper {name: value}, "
                "variance_explained (fraction of the baseline residual on its axes), cv_gain, wald_chi2, "
                "affected_axis (u..r), fit_in_regime {baseline, augmented: multi_step_rmse}}",
    "fit": "{baseline, augmented}: {one_step_rmse, multi_step_rmse: {u, v, w (m/s), p, q, r (rad/s)}, "
           "horizon_s, n_rollouts, n_diverged}, on held-out episodes",
    "locate": "{noise_level {row: sigma}, structured_ratio {row}, windows [...], regimes [...], axes {row: chi2/dof}}",
    "model": "{baseline_params, augmented (the saved model's dict), terms [effect]}",
    "data": "{episodes, train_episodes, test_episodes, frames, dt}",
    "selection": "{history (best candidates per step), options}",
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
    ``augmented`` model, the ``baseline`` model, ``fit`` before/after, ``selection``,
    ``design`` (training), ``locate`` and the split."""

    findings: list
    augmented: AugmentedModel
    baseline: CrudeModel
    fit: dict
    selection: Selection
    design: Design
    located: dict
    train: list
    test: list
    dt: float
    extra: dict = field(default_factory=dict)

    def report(self) -> dict:
        return {
            "version": REPORT_SCHEMA["version"],
            "findings": self.findings,
            "fit": self.fit,
            "locate": self.located,
            "model": {"baseline_params": self.baseline.params, "augmented": self.augmented.to_dict(),
                      "terms": [f["effect"] for f in self.findings]},
            "data": {"episodes": len(self.train) + len(set(self.test) - set(self.train)), "train_episodes": self.train,
                     "test_episodes": self.test, "dt": self.dt, **self.extra.get("data", {})},
            "selection": {"history": self.selection.history, "options": self.extra.get("options", {})},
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


def _contribution_frames(model: AugmentedModel, i: int, x: Tensor, u: Tensor, dt: float) -> Tensor:
    """``(K, N, 6)`` body acceleration the ``i``-th term of ``model`` adds along recordings."""
    e = model.terms[i]
    term = e["term"]
    z = hidden_path(term, u, dt, model.consts, e["eta"], x[..., :13])[0] if term.hidden else None
    c = getattr(model, e["buffer"]).to(x.dtype)
    return term.phi(x[..., :13], u, z, None, model.consts, e["eta"]) @ c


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
    if baseline_params is None:
        from ..dynamics.identify import identify

        baseline_params = identify(x[tr], u[tr], dt, lengths[tr]).params
    baseline = CrudeModel(baseline_params)
    consts = TermConsts.from_params(baseline.params)
    design = build_design(x[tr], u[tr], dt, lengths[tr], consts, candidates)
    sel = select_terms(design, None, opts)
    sig_n, _ = noise_level(design, sel.residual_baseline)
    located = locate(design, sel.residual_baseline, sig_n, opts)
    located["noise_level"] = {n: float(s * w) for n, s, w in zip(ROW_NAMES, sig_n, design.sigma)}
    located["structured_ratio"] = {k: round(v, 3) for k, v in sel.structured_ratio.items()}
    terms = [{"effect": n, "eta": list(eta) if isinstance(eta, tuple) else eta, "coefs": sel.coefs[n].tolist(),
              "stderr": sel.stderr[n].tolist()} for n, eta in sel.terms]  # fmt: skip
    augmented = AugmentedModel(crude_params(sel.theta), terms, consts)
    findings = []
    w = 1.0 / design.sigma
    for i, (name, eta) in enumerate(sel.terms):
        term = TERMS[name]
        s0, J = design.blocks[(name, eta)]
        contrib = ((design.X[..., s0 : s0 + J] @ sel.coefs[name]) * w).norm(dim=-1)
        cf = _contribution_frames(augmented, i, x[tr], u[tr], dt)
        scale = torch.cat((design.sigma[:3], design.sigma[3:]))
        mag = (cf.abs().mean((0, 1)) / scale)
        affected = AXIS_KEYS[max(term.axes, key=lambda a: float(mag[a]))]
        findings.append({
            "effect": name, "explanation": term.explanation, "axes": [AXES[a] for a in term.axes],
            "where": _where(design, contrib),
            "coefficients": {cn: {"value": float(v), "stderr": float(s)}
                             for cn, v, s in zip(term.coef_names, sel.coefs[name], sel.stderr[name])},
            "hyper": {term.hyper_name: list(eta) if isinstance(eta, tuple) else eta} if term.hyper_name else {},
            "variance_explained": round(sel.variance_explained[name], 5), "cv_gain": round(sel.gain[name], 5),
            "wald_chi2": round(sel.wald[name], 2), "affected_axis": affected,
        })  # fmt: skip
    for row in sel.unexplained:
        ratio, frac = sel.structured_ratio[row], sel.unexplained_fraction[row]
        r = sel.residual_final[..., ROW_NAMES.index(row)] / design.sigma[ROW_NAMES.index(row)]
        findings.append({
            "effect": "unexplained", "axes": [{"vel_n": "acc_u", "vel_e": "acc_v", "vel_d": "acc_w"}.get(row, "acc_" + row[-1])],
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
    for w in located["windows"]:
        w["episode"] = train[w["episode"]]
    fit = {}
    if evaluate:
        xs, us, ls = x[te], u[te], lengths[te]
        fit = {"baseline": prediction_rmse(baseline, xs, us, dt, ls, horizon_s),
               "augmented": prediction_rmse(augmented, xs, us, dt, ls, horizon_s)}  # fmt: skip
        H = max(1, int(round(horizon_s / dt)))
        for f in findings:
            if f["effect"] == "unexplained":
                continue
            i = [n for n, _ in sel.terms].index(f["effect"])
            cf = _contribution_frames(augmented, i, xs, us, dt).norm(dim=-1)  # (K', N)
            ahead = torch.nn.functional.avg_pool1d(
                torch.nn.functional.pad(cf[:, None], (0, H), mode="replicate"), H + 1, 1)[:, 0, : cf.shape[1]]
            valid = torch.arange(cf.shape[1])[None] < ls[:, None]
            thr = torch.quantile(ahead[valid], 0.8)
            mask = (ahead >= thr) & valid
            f["fit_in_regime"] = {
                "baseline": prediction_rmse(baseline, xs, us, dt, ls, horizon_s, mask)["multi_step_rmse"],
                "augmented": prediction_rmse(augmented, xs, us, dt, ls, horizon_s, mask)["multi_step_rmse"],
            }
    return Discovery(findings, augmented, baseline, fit, sel, design, located, train, test, float(dt),
                     {"options": vars(opts).copy(), "data": {"frames": int(lengths.sum())}})  # fmt: skip
