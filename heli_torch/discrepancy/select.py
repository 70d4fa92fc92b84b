r"""Locate the mismatch, explain it with named physics, and fit the augmented model.

**Noise level.** Per row, the residual ``e_j`` of non-overlapping windows (stride
``k``) has a white part of variance ``sigma_n^2`` estimated from its second
difference, which cancels slow (structured) model error::

    sigma_n^2 = median-based var(e_j - (e_{j-1} + e_{j+1})/2) / 1.5

**Locate.** Windows of ``locate_s`` seconds: ``chi2 = sum_j e_j^2 / sigma_n^2`` over
their ``n`` samples, flagged where its chi-square tail probability is below
``alpha / n_windows`` (Bonferroni); regimes: quartile bins of airspeed, height,
collective, tilt and rates with their mean ``e^2 / sigma_n^2``.

**Explain** (stepwise group selection, forward with a backward re-test, robust to
noise, collinearity and closed-loop correlation). Start from the baseline (the crude
model refitted, 18 parameters, or a fixed simulation model: no parameters). At each
step, every remaining term at every grid value ``eta`` is added and the *whole* model
refitted (so parameters that had absorbed an effect give it back: concealment is
undone), and scored by block cross-validation: the data are cut into ``segment_s``
pieces, each held out in turn,

    CV_row = sum_folds || W (y_f - X_f theta_{-f}) ||^2_row

Physical signs are constraints, not a pass/fail on the free fit: before the search, each
candidate's coefficients are fitted with the baseline alone, and one whose estimate has
the unphysical sign is held at 0 (the boundary of the feasible set; the most significant
violation first, then the fit is redone, an active set), so a term with one mechanism
absent (a rotor droop with no cyclic profile load) is scored on the mechanisms present
(:func:`_sign_constrain`). The best term is accepted if its estimated coefficients have
their physical signs in the model it joins (a lag or a lift gain is positive), if it lowers ``CV`` on its own rows by at least ``min_gain``
(relative to the model without it), if it is *material*: in sample it removes at least
``min_gain`` of the baseline's residual on those rows (the bar ``unexplained`` uses; a
gain relative to what is left after a large effect can be a few per cent of almost
nothing: measured, an inertia offset taking 7 % of the residual left after a servo lag
against a fixed simulator, 0.03 % of the baseline's, the closed-loop correlation of
rate noise with the model's inputs), *and* its coefficients pass a Wald test
``c^T Cov(c)^-1 c > chi2_{J, 1 - alpha}`` with the sandwich covariance whose score
covariance comes from the residual spectrum (:func:`heli_torch.dynamics._lsq.spectral_meat`,
valid for the strongly correlated residuals of overlapping windows and colored sensor
noise). Held-out scoring is what makes closed-loop data safe: a term that only fits the
pilot's correlation of inputs with the state does not predict held-out blocks.
(Deviation from instrumental variables: not used; the block CV plays their role.)

**Backward re-test.** After each acceptance every term in the model is tested again
with all the others in: its ``eta`` re-chosen on the grid (the best CV among the values
that pass every acceptance test, else the value it has), then the same tests
against the model without it (for a refinement, the model with the term it refined);
a term that fails is removed (the weakest first, then the test repeats) and never
re-enters. A term that was accepted only because another effect was missing (a
ground-effect term standing in for a mass that changes while flights hover low, a
quadratic drag standing in for rotor droop) loses its gain once that effect's own term
is in, and is not reported. Refinements (:attr:`.terms.Term.refines`, the changing
wind) are candidates only once the term they refine is in, and replace it.

**Unexplained.** After selection, a row whose residual is still structured, significantly
(total variance above ``unexplained_ratio`` times its white-noise level) *and* materially
(the structured part ``tot_final^2 - sigma_n^2`` at least ``min_gain`` of the baseline
residual variance ``tot_base^2`` on that row: the size every accepted term must explain),
is reported as ``unexplained``, its ``variance_explained`` that fraction (the terms' scale).

**Alternatives.** When a term is accepted, every other effect of that step that passes
the acceptance tests too and predicts the held-out blocks on the accepted term's rows as
well within the blocks' noise (paired per-block CV differences, ``t < 2``) is reported beside
it: on these flights the data cannot tell them apart (a servo lag of 30 ms and a
recording latency of 60 ms, with gusts and a wind on top), and the finding says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..dynamics._lsq import spectral_meat
from ..dynamics.crude import PARAM_NAMES
from .design import ROW_NAMES, Design
from .terms import AXES, TERMS

__all__ = ["SelectionOptions", "Selection", "select_terms", "noise_level", "locate", "fit_columns"]


@dataclass
class SelectionOptions:
    """Knobs of :func:`select_terms` (defaults tuned on the benchmark's null cases)."""

    min_gain: float = 0.04  # relative CV improvement on the term's rows
    alpha: float = 1e-6  # Wald test level
    max_terms: int = 4
    unexplained_ratio: float = 4.0  # structured / white residual variance
    ridge: float = 1e-8  # relative ridge of each solve (numerical only)
    locate_s: float = 2.0
    locate_alpha: float = 1e-3
    # a refitted baseline: passes re-linearising the terms' crude constants at the joint fit
    # (0: the constants of the crude model identified before discovery), and their tolerance
    relinearise: int = 4
    relinearise_tol: float = 0.01
    relinearise_iters: int = 12  # fixed-point iterations per pass


@dataclass
class Selection:
    """What :func:`select_terms` found.

    Attributes:
        terms: ``[(name, eta)]`` accepted, in acceptance order.
        theta: ``(18,)`` refitted crude parameters (None with a fixed baseline);
            coefs: ``{name: (J,)}``;
            stderr: ``{name: (J,)}``; wald: ``{name: chi2}``.
        cv: ``{"baseline": (6,), "final": (6,)}`` CV sums of squares per row (noise units).
        gain: ``{name: relative CV gain when accepted}``.
        variance_explained: ``{name: fraction of the baseline residual (on its rows) the
            term removes, drop-one in the final model}``.
        unexplained: rows (names) with structured residual left; unexplained_fraction:
            ``{row: structured final variance / baseline variance}``.
        residual_baseline, residual_final: ``(K, M, 9)`` residuals (row units).
        history: per step, the best candidates' scores (for the report).
    """

    terms: list
    theta: Tensor | None
    coefs: dict
    stderr: dict
    wald: dict
    cv: dict
    gain: dict
    variance_explained: dict
    unexplained: list
    residual_baseline: Tensor
    residual_final: Tensor
    structured_ratio: dict
    history: list = field(default_factory=list)
    unexplained_fraction: dict = field(default_factory=dict)
    # {name: [{"effect", "eta", "cv_gain", "t"}]}: other terms that, when it was accepted,
    # explained its rows as well as it did within the folds' noise (:func:`_indistinguishable`)
    alternatives: dict = field(default_factory=dict)


def _solve(G: Tensor, b: Tensor, ridge: float) -> Tensor:
    """Batched ``(G + ridge diag(G)) theta = b`` with unit-diagonal scaling; columns with no
    data get 0."""
    if G.shape[-1] == 0:
        return b.clone()
    d = torch.diagonal(G, dim1=-2, dim2=-1)
    good = d > 1e-12 * d.amax(-1, keepdim=True).clamp(min=1e-300)
    s = torch.where(good, d, torch.ones_like(d)).rsqrt()
    A = G * s[..., :, None] * s[..., None, :]
    A = A + torch.diag_embed(torch.where(good, ridge + 0 * d, torch.ones_like(d)))
    th = torch.linalg.solve(A, (b * s)[..., None])[..., 0] * s
    return torch.where(good, th, torch.zeros_like(th))


def fit_columns(design: Design, cols: list[int], ridge: float = 1e-8) -> tuple[Tensor, Tensor]:
    """In-sample weighted least squares on columns ``cols``: ``(theta (C,), residual
    (K, M, 9))`` (residual in row units, zero on invalid windows)."""
    th = _theta(design, cols, ridge)
    ci = torch.tensor(cols, device=th.device, dtype=torch.long)
    r = (design.Y - design.X[..., ci] @ th) * design.valid[..., None]
    return th, r


def _theta(design: Design, cols: list[int], ridge: float) -> Tensor:
    """The weighted least-squares coefficients ``(C,)`` on columns ``cols``, from the
    cached Grams (no residuals)."""
    G, b, _ = design.stats()
    ci = torch.tensor(cols, device=G.device, dtype=torch.long)
    return _solve(G.sum((0, 1))[ci][:, ci], b.sum((0, 1))[ci], ridge)


def _cv_folds(design: Design, cols: list[int], ridge: float) -> Tensor:
    """Leave-one-block-out CV sum of squares per held-out block and row ``(S, 9)``."""
    G, b, yy = design.stats()
    if not cols:
        return yy
    ci = torch.tensor(cols, device=G.device, dtype=torch.long)
    Gs, bs = G[:, :, ci][..., ci], b[:, :, ci]  # (S, 9, C, C), (S, 9, C)
    Gt, bt = Gs.sum((0, 1)), bs.sum((0, 1))
    Gf, bf = Gs.sum(1), bs.sum(1)
    th = _solve(Gt - Gf, bt - bf, ridge)  # (S, C) trained without fold s
    return yy - 2 * (bs * th[:, None]).sum(-1) + torch.einsum("sp,srpq,sq->sr", th, Gs, th)


def _indistinguishable(st: "_Stepwise", accepted: list, rival: list, rows: list[int], z: float = 2.0) -> tuple[bool, float]:
    """Whether the model ``rival`` predicts the held-out blocks on ``rows`` (the accepted
    term's) as well as ``accepted`` within the blocks' noise: the paired per-block CV differences ``D_s``
    (rival minus accepted), ``t = sum D / (sqrt(S) sd(D))`` below ``z``; with ``t``."""
    t = paired_block_t((st.cvf(rival)[:, rows] - st.cvf(accepted)[:, rows]).sum(-1))
    return t < z, t


def paired_block_t(D: Tensor) -> float:
    """``t = sum D / (sqrt(S) sd(D))`` of the paired per-block CV differences ``D (S,)``
    (rival minus accepted; 0 with a single block, where the noise is unknown)."""
    S = D.shape[0]
    sd = float(D.std()) if S > 1 else float("inf")
    return float(D.sum()) / max(math.sqrt(S) * sd, 1e-300)


def _sse_rows(design: Design, cols: list[int], ridge: float) -> Tensor:
    """In-sample sum of squares per row ``(9,)`` (noise units) of the fit on all blocks."""
    G, b, yy = design.stats()
    if not cols:
        return yy.sum(0)
    ci = torch.tensor(cols, device=G.device, dtype=torch.long)
    Gs, bs = G[:, :, ci][..., ci].sum(0), b[:, :, ci].sum(0)  # (9, C, C), (9, C)
    th = _solve(Gs.sum(0), bs.sum(0), ridge)
    return yy.sum(0) - 2 * bs @ th + torch.einsum("p,rpq,q->r", th, Gs, th)


def _wald(design: Design, cols: list[int], sub: list[int], ridge: float) -> tuple[Tensor, Tensor, float]:
    """Coefficients, standard errors and Wald chi2 of positions ``sub`` of ``cols``
    (sandwich covariance, spectral score covariance)."""
    w = (1.0 / design.sigma).to(design.X)
    ci = torch.tensor(cols, device=design.X.device, dtype=torch.long)
    th, r = fit_columns(design, cols, ridge)
    G, _, _ = design.stats()
    A = G.sum((0, 1))[ci][:, ci]
    Ainv = torch.linalg.pinv(A)
    S = spectral_meat(None, r * w, design.valid, Xf=design.spectra(cols))
    cov = Ainv @ S @ Ainv
    si = torch.tensor(sub, device=A.device, dtype=torch.long)
    c, C = th[si], cov[si][:, si]
    chi2 = float(c @ torch.linalg.pinv(C) @ c)
    return c, torch.sqrt(torch.diagonal(C).clamp(min=0)), chi2


def _chi2_quantile(J: int, alpha: float) -> float:
    from scipy.stats import chi2

    return float(chi2.isf(alpha, J))


def noise_level(design: Design, r: Tensor) -> tuple[Tensor, Tensor]:
    """White noise ``sigma_n (9,)`` and total RMS ``(9,)`` of the residual ``r (K, M, 9)``
    on non-overlapping windows (row units; see the module docstring)."""
    k = design.window
    e = r[:, ::k]
    v = design.valid[:, ::k]
    d = e[:, 1:-1] - 0.5 * (e[:, :-2] + e[:, 2:])
    dv = v[:, 1:-1] & v[:, :-2] & v[:, 2:]
    sig, tot = [], []
    for i in range(r.shape[-1]):
        di = d[..., i][dv]
        sig.append(1.4826 * (di - di.median()).abs().median() / math.sqrt(1.5))
        ei = e[..., i][v]
        tot.append(torch.sqrt((ei * ei).mean()))
    return torch.stack(sig).clamp(min=1e-12), torch.stack(tot)


def locate(design: Design, r: Tensor, sigma_n: Tensor, opts: SelectionOptions | None = None) -> dict:
    """Where the residual ``r (K, M, 9)`` exceeds the noise: flagged windows and regimes.

    Returns:
        ``{"windows": [{"episode", "t0_s", "t1_s", "axes", "chi2_per_dof"}], "regimes":
        [{"variable", "range", "axes", "excess"}], "axes": {row: chi2_per_dof}}``.
    """
    from scipy.stats import chi2 as chi2d

    opts = opts or SelectionOptions()
    k = design.window
    nr = r.shape[-1]
    e = (r / sigma_n)[:, ::k]
    v = design.valid[:, ::k]
    K, J = v.shape
    per = max(1, int(round(opts.locate_s / (k * design.dt))))
    nwin = max(1, J // per)
    windows = []
    tests = K * nwin * nr
    for ep in range(K):
        for wi in range(nwin):
            sl = slice(wi * per, (wi + 1) * per)
            vv = v[ep, sl]
            n = int(vv.sum())
            if n < 3:
                continue
            axes = []
            ratio = 0.0
            for i in range(nr):
                c2 = float((e[ep, sl, i][vv] ** 2).sum())
                if chi2d.sf(c2, n) < opts.locate_alpha / tests:
                    axes.append(ROW_NAMES[i])
                    ratio = max(ratio, c2 / n)
            if axes:
                t0 = float(design.t_c[::k][sl][0]) - 0.5 * k * design.dt
                windows.append({"episode": ep, "t0_s": round(t0, 3), "t1_s": round(t0 + per * k * design.dt, 3),
                                "axes": axes, "chi2_per_dof": round(ratio, 2)})  # fmt: skip
    regimes = []
    for name, var in design.regime.items():
        if name == "time_s":
            continue
        z = var[:, ::k][v]
        ee = e[v]
        qs = torch.quantile(z, torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0], dtype=z.dtype))
        for b in range(4):
            m = (z >= qs[b]) & (z <= qs[b + 1])
            if int(m.sum()) < 5:
                continue
            ex = (ee[m] ** 2).mean(0)
            bad = [ROW_NAMES[i] for i in range(nr) if float(ex[i]) > 2.0]
            if bad:
                regimes.append({"variable": name, "range": [round(float(qs[b]), 3), round(float(qs[b + 1]), 3)],
                                "axes": bad, "excess": round(float(ex.max()), 2)})  # fmt: skip
    tot = (e[v] ** 2).mean(0)
    return {"windows": windows, "regimes": regimes, "axes": {ROW_NAMES[i]: round(float(tot[i]), 3) for i in range(nr)}}


def _rows_of(name: str) -> list[int]:
    """Residual rows a term's axes map to (linear body axes -> the three NED rows)."""
    axes = TERMS[name].axes
    return sorted({i for a in axes if a < 3 for i in range(3)} | {a for a in axes if a >= 3})


def _gain(cv_from: Tensor, cv_to: Tensor, rows: list[int]) -> float:
    return float((cv_from[rows] - cv_to[rows]).sum() / cv_from[rows].sum().clamp(min=1e-300))


class _Stepwise:
    """State of :func:`select_terms`: the model (``chosen`` keys), the terms each
    refinement replaced, and the scores of a model (cached)."""

    def __init__(self, design: Design, opts: SelectionOptions):
        self.d, self.o = design, opts
        self.chosen: list = []
        self.replaced: dict = {}  # refinement name -> the key it replaced
        self._cv: dict = {}

    def cvf(self, keys) -> Tensor:
        """Per held-out block and row ``(S, 9)`` (cached)."""
        k = ("folds",) + tuple(sorted(keys, key=str))
        if k not in self._cv:
            self._cv[k] = _cv_folds(self.d, self.d.columns(list(keys)), self.o.ridge)
        return self._cv[k]

    def cv(self, keys) -> Tensor:
        return self.cvf(keys).sum(0)

    def sse(self, keys) -> Tensor:
        k = ("sse",) + tuple(sorted(keys, key=str))
        if k not in self._cv:
            self._cv[k] = _sse_rows(self.d, self.d.columns(list(keys)), self.o.ridge)
        return self._cv[k]

    def gains(self, without: list, with_: list, name: str) -> tuple[float, float]:
        """Improvement on ``name``'s rows of ``with_`` over ``without``: held out (block CV,
        relative to ``without``) and in sample, relative to the baseline's residual."""
        rows = _rows_of(name)
        s0, s1, sb = self.sse(without), self.sse(with_), self.sse([])
        return _gain(self.cv(without), self.cv(with_), rows), float((s0[rows] - s1[rows]).sum() / sb[rows].sum().clamp(min=1e-300))

    def without(self, key) -> list:
        """The model with ``key`` taken out (a refinement reverts to what it replaced)."""
        rest = [k for k in self.chosen if k != key]
        if key[0] in self.replaced:
            rest.append(self.replaced[key[0]])
        return rest

    def accepts(self, without: list, with_: list, key) -> tuple[bool, float]:
        """Every acceptance test of ``key`` in the model ``with_`` against ``without``
        (module docstring): CV gain, materiality, physical signs and Wald; with the CV gain."""
        g, g_in = self.gains(without, with_, key[0])
        return g >= self.o.min_gain and g_in >= self.o.min_gain and self.test(with_, key)[0], g

    def test(self, keys: list, key) -> tuple[bool, Tensor, float]:
        """Physical signs and Wald test of ``key``'s estimated coefficients (those not
        held at 0 by their sign) in the model ``keys``."""
        cols = self.d.columns(keys)
        s0, _ = self.d.blocks[key]
        kept = self.d.kept(key)
        c, _, chi2 = _wald(self.d, cols, [cols.index(s0 + j) for j in kept], self.o.ridge)
        signs = TERMS[key[0]].signs
        physical = all(signs[j] * float(v) >= 0 for j, v in zip(kept, c)) if signs else True
        return physical and chi2 > _chi2_quantile(len(kept), self.o.alpha), c, chi2


def _sign_constrain(design: Design, opts: SelectionOptions) -> None:
    """``design.dropped``: per candidate block with physical signs, the coefficients held
    at 0 (module docstring): fitted with the baseline alone, the most significant sign
    violation (``sign * c / se`` most negative) is dropped and the fit redone, until every
    estimated coefficient has its sign (a block may keep none: it is no candidate)."""
    design.dropped = {}
    for key in design.blocks:
        signs = TERMS[key[0]].signs
        if not signs:
            continue
        drop: set = set()
        while True:
            design.dropped[key] = frozenset(drop)
            kept = design.kept(key)
            if not kept:
                break
            cols = design.columns([key])
            s0 = design.blocks[key][0]
            sub = [cols.index(s0 + j) for j in kept]
            c = _theta(design, cols, opts.ridge)[sub]
            bad = [j for j, v in zip(kept, c) if signs[j] * float(v) < 0]
            if len(bad) > 1:  # which violation is the most significant: the sandwich standard errors
                c, se, _ = _wald(design, cols, sub, opts.ridge)
                bad = [min((signs[j] * float(v) / max(float(e), 1e-300), j) for j, v, e in zip(kept, c, se) if signs[j] * float(v) < 0)[1]]
            if not bad:
                break
            drop.add(bad[0])


def select_terms(design: Design, candidates: list[str] | None = None, opts: SelectionOptions | None = None) -> Selection:
    """Stepwise selection of candidate terms (module docstring).

    Args:
        design: from :func:`.design.build_design` (holding the candidates' columns).
        candidates: term names to consider (default every term in the design).
        opts: :class:`SelectionOptions`.
    """
    opts = opts or SelectionOptions()
    names = sorted({n for n, _ in design.blocks}) if candidates is None else list(candidates)
    for n in names:
        if not any(key[0] == n for key in design.blocks):
            raise ValueError(f"candidate {n!r} has no columns in the design; built with {sorted({k[0] for k in design.blocks})}")
    _sign_constrain(design, opts)
    st = _Stepwise(design, opts)
    cv_base = st.cv([])
    gain, history, removed, alternatives = {}, [], set(), {}
    for _ in range(3 * opts.max_terms):
        if len(st.chosen) >= opts.max_terms:
            break
        cv_cur = st.cv(st.chosen)
        in_model = {k[0] for k in st.chosen}
        scores = []
        for n in names:
            t = TERMS[n]
            if n in in_model or n in removed or (t.refines and t.refines not in in_model):
                continue
            base = [k for k in st.chosen if k[0] != t.refines]
            rows = _rows_of(n)
            for key in (k for k in design.blocks if k[0] == n and design.kept(k)):
                cv = st.cv(base + [key])
                scores.append((_gain(cv_cur, cv, rows), key, base))
        if not scores:
            break
        scores.sort(key=lambda s: -s[0])
        history.append([{"term": k[0], "eta": k[1], "cv_gain": round(g, 5)} for g, k, _ in scores[:6]])
        accepted = None
        for g, key, base in scores:
            if g < opts.min_gain:
                break
            if st.accepts(st.chosen, base + [key], key)[0]:
                accepted = (g, key, base)
                break
        if accepted is None:
            break
        g, key, base = accepted
        t = TERMS[key[0]]
        alts, seen = [], {key[0]}
        for g2, key2, base2 in scores:  # other effects this step could not tell apart from it
            if key2[0] in seen or g2 < opts.min_gain:
                continue
            seen.add(key2[0])
            same, tstat = _indistinguishable(st, base + [key], base2 + [key2], _rows_of(key[0]))
            if same and st.accepts(st.chosen, base2 + [key2], key2)[0]:
                alts.append({"effect": key2[0], "eta": key2[1], "cv_gain": round(g2, 5), "t": round(tstat, 2)})
        if alts:
            alternatives[key[0]] = alts
        if t.refines:
            st.replaced[key[0]] = next(k for k in st.chosen if k[0] == t.refines)
        st.chosen = base + [key]
        gain[key[0]] = g
        _backward(st, removed, gain, history)
    cols = design.columns(st.chosen)
    th, r_fin = fit_columns(design, cols, opts.ridge)
    _, r_base = fit_columns(design, design.columns([]), opts.ridge)
    coefs, stderr, wald, ve = {}, {}, {}, {}
    w = (1.0 / design.sigma).to(r_fin)
    for key in st.chosen:
        s0, J = design.blocks[key]
        kept = design.kept(key)
        c, se, chi2 = _wald(design, cols, [cols.index(s0 + j) for j in kept], opts.ridge)
        ki = torch.tensor(kept, dtype=torch.long)
        coefs[key[0]] = c.new_zeros(J).index_copy(0, ki, c)  # held at 0 by their sign: 0 (stderr 0)
        stderr[key[0]] = se.new_zeros(J).index_copy(0, ki, se)
        wald[key[0]] = chi2
        rows = _rows_of(key[0])
        _, r_drop = fit_columns(design, design.columns(st.without(key)), opts.ridge)
        ss = lambda rr: float(((rr * w)[..., rows] ** 2).sum())  # noqa: E731
        ve[key[0]] = max(0.0, (ss(r_drop) - ss(r_fin)) / max(ss(r_base), 1e-300))
    sig_n, tot = noise_level(design, r_fin)
    _, tot_b = noise_level(design, r_base)
    nr = r_fin.shape[-1]
    ratio = {ROW_NAMES[i]: float(tot[i] ** 2 / sig_n[i] ** 2) for i in range(nr)}
    frac = {ROW_NAMES[i]: float((tot[i] ** 2 - sig_n[i] ** 2).clamp(min=0) / tot_b[i].clamp(min=1e-300) ** 2) for i in range(nr)}
    unexplained = [n for n, v in ratio.items() if v > opts.unexplained_ratio and frac[n] >= opts.min_gain]
    n_base = len(design.base_cols)
    return Selection(
        terms=st.chosen, theta=th[:n_base] if design.refit else None, coefs=coefs, stderr=stderr, wald=wald,
        cv={"baseline": cv_base, "final": st.cv(st.chosen)}, gain=gain, variance_explained=ve,
        unexplained=unexplained, residual_baseline=r_base, residual_final=r_fin,
        structured_ratio=ratio, history=history, unexplained_fraction=frac,
        alternatives={k[0]: alternatives[k[0]] for k in st.chosen if k[0] in alternatives},
    )  # fmt: skip


def _backward(st: _Stepwise, removed: set, gain: dict, history: list) -> None:
    """Re-test every term of the model with all the others in (module docstring):
    re-choose its ``eta`` (the best CV among the grid values that pass every acceptance
    test of the forward step, else the value it has), then drop the weakest failing term,
    until all pass."""
    d = st.d
    changed = True
    while changed and st.chosen:
        changed = False
        for key in list(st.chosen):  # eta re-chosen with the others in
            others = [k for k in st.chosen if k != key]
            without, rows = st.without(key), _rows_of(key[0])
            grid = sorted((k for k in d.blocks if k[0] == key[0] and d.kept(k)), key=lambda k: float(st.cv(others + [k])[rows].sum()))
            best = next((k for k in grid if st.accepts(without, others + [k], k)[0]), key)
            if best != key:
                st.chosen = [best if k == key else k for k in st.chosen]
                history.append([{"term": key[0], "eta": best[1], "re_chosen_from": key[1]}])
        fails = []
        for key in st.chosen:
            ok, g = st.accepts(st.without(key), st.chosen, key)
            gain[key[0]] = g
            if not ok:
                fails.append((g, key))
        if fails:
            g, key = min(fails, key=lambda f: f[0])
            st.chosen = st.without(key)
            st.replaced.pop(key[0], None)
            removed.add(key[0])
            gain.pop(key[0], None)
            history.append([{"term": key[0], "eta": key[1], "removed_cv_gain": round(g, 5)}])
            changed = True


def crude_params(theta: Tensor) -> dict[str, float]:
    return dict(zip(PARAM_NAMES, (float(v) for v in theta)))


AXIS_OF_ROW = {"vel_n": "acc_u", "vel_e": "acc_v", "vel_d": "acc_w", "rate_p": "acc_p", "rate_q": "acc_q",
               "rate_r": "acc_r", "kin_p": "kin_p", "kin_q": "kin_q", "kin_r": "kin_r"}  # fmt: skip
_ = AXES
