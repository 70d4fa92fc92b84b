r"""The augmented model: the crude model plus the selected physical terms.

    a(x, u, z) = crude(x, u; theta) + sum_terms Phi_term(x, u, z; eta)[:6] c_term
    zdot       = A z + B v_term(x, u)           (hidden states, :mod:`.terms`)

The state is the 13-D rigid-body state with the hidden states appended,
``x = (x_13, z)``, ``state_dim = 13 + hidden_dim``; :meth:`accel` returns the six body
accelerations followed by ``zdot``, so :class:`heli_torch.dynamics.base.DynamicsModel`'s
RK4 step, rollout and tangent-space linearisation apply unchanged (hidden states are
plain vector parts of the tangent). With no hidden term ``state_dim = 13`` and it is a
drop-in replacement of :class:`~heli_torch.dynamics.crude.CrudeModel`.

The model works in the *recorded* coordinates: ``"sensor"`` terms (a gyro bias, an
attitude offset) enter its accelerations and the rates its attitude kinematics
integrate (:meth:`derivative`: ``qdot = 1/2 q * (0, w_kin)``, ``w_kin`` the recorded
rates corrected, :meth:`.terms.Term.kinematic_rates`), so it predicts what the sensors
will read. ``"recording"`` terms (an action-timing offset of the log) are not dynamics:
:meth:`correct_actions` applies them to recorded actions (for predictions along
recordings); a controller's own actions are never shifted. Per-episode terms (the
changing wind) keep their per-flight values for the report and predict with their
mean (a new flight's wind is not known in advance).

``adaptive=True`` makes a per-episode term's coefficients ``c`` hidden states instead
(``cdot = 0`` over a prediction), estimated along a recording from its own past only: a
Kalman filter on the random walk ``c_{s+1} = c_s + w_s``, ``w_s ~ N(0, Q dt)``, observing
the one-step residual of the body accelerations on the term's axes::

    e_s = [R(q_s)^T (v_{s+1} - v^_{s+1}), w_{s+1} - w^_{s+1}] / dt ~= Phi(x_s, u_s)[:6] c_s + n_s,
    n_s ~ N(0, diag(sigma^2))

(``v^, w^`` the model's one-step prediction without the term), from the prior
``N(c_mean, diag(s^2))``: ``s`` the spread of the fitted per-flight (and per-knot)
values, ``Q`` from their change between knots (0 with one value per flight), ``sigma``
the residual's white-noise level (``"noise_std"``, set by discovery from the training
flights; else from the recording's first differences). The state at frame ``t`` uses
the intervals before ``t`` only, so a held-out flight's wind is estimated as a
controller could, from what has been flown so far.

Hidden states from recordings: :meth:`AugmentedModel.hidden_from_recording` filters the
recorded controls (no rotor speed or servo position needs recording);
:meth:`AugmentedModel.extend_state` appends them (or their equilibrium values) to 13-D states.

Saved as one JSON file (:meth:`save` / :func:`load_augmented`)::

    {"kind": "heli_torch.augmented_model", "version": 1, "crude_params": {...},
     "consts": {...}, "terms": [{"effect", "eta", "coef_names", "coefs", "stderr",
     "per_episode" (optional)}]}
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import torch
from torch import Tensor

from ..dynamics.base import DynamicsModel, rigid_body_derivative
from ..dynamics.crude import DEFAULT_PARAMS, PARAM_NAMES, crude_accel, params_to_tensor
from ..state import STATE_DIM
from .terms import TERMS, TermConsts, air_relative, hidden_path, rotor_input, shifted_controls, wind_ned

__all__ = ["AugmentedModel", "load_augmented", "MODEL_KIND"]

MODEL_KIND = "heli_torch.augmented_model"


class AugmentedModel(DynamicsModel):
    """Crude model plus named terms (module docstring).

    Args:
        crude_params: crude parameters by name (missing: XCell defaults).
        terms: ``[{"effect": name, "eta": hyper value or None, "coefs": [J floats]}]``.
        consts: the baseline constants the terms were built with.
        adaptive: per-episode terms carry their coefficients as hidden states estimated
            from each recording's past (module docstring); default: their mean.
        composed: the effects compose (:meth:`compose`; what discovery fits); False: every
            term reads the recorded state and controls (files written before).
    """

    def __init__(
        self,
        crude_params: Mapping[str, float] | None,
        terms: list[dict],
        consts: TermConsts | Mapping[str, float],
        dtype: torch.dtype = torch.float64,
        adaptive: bool = False,
        composed: bool = False,
    ):
        super().__init__()
        self.adaptive = bool(adaptive)
        self.composed = bool(composed)
        self.register_buffer("theta", params_to_tensor(crude_params, PARAM_NAMES, DEFAULT_PARAMS, dtype))
        self.consts = consts if isinstance(consts, TermConsts) else TermConsts(**dict(consts))
        self.terms = []
        start = STATE_DIM
        for i, t in enumerate(terms):
            if t["effect"] not in TERMS:
                raise ValueError(f"terms[{i}].effect must be one of {list(TERMS)}, got {t['effect']!r}")
            term = TERMS[t["effect"]]
            eta = tuple(t["eta"]) if isinstance(t.get("eta"), list) else t.get("eta")
            c = torch.as_tensor(t["coefs"], dtype=dtype).reshape(-1)
            if c.numel() != len(term.coef_names):
                raise ValueError(f"terms[{i}].coefs must have {len(term.coef_names)} values for {term.name}, got {c.numel()}")
            self.register_buffer(f"coef_{i}", c)
            adapt = self.adaptive and term.per_episode
            nh = c.numel() if adapt else 0 if term.kind == "recording" else term.hidden
            self.terms.append({"term": term, "eta": eta, "slice": slice(start, start + nh), "stderr": list(t.get("stderr", [])),
                               "buffer": f"coef_{i}", "per_episode": t.get("per_episode"), "adaptive": adapt,
                               "noise_std": t.get("noise_std")})  # fmt: skip
            start += nh
        self.state_dim = start

    @property
    def hidden_dim(self) -> int:
        return self.state_dim - STATE_DIM

    @property
    def params(self) -> dict[str, float]:
        return dict(zip(PARAM_NAMES, self.theta.tolist()))

    def _dynamic_terms(self):
        return [e for e in self.terms if e["term"].kind != "recording"]

    def term_accel(self, e: dict, x13: Tensor, u: Tensor, z: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """One dynamic term's body accelerations ``(..., 6)`` and its hidden-state rates
        (``None`` without hidden states); ``z`` its slice of the hidden states."""
        term, eta = e["term"], e["eta"]
        if e["adaptive"]:  # the coefficients are the hidden state, constant over a prediction
            a = (term.phi(x13, u, None, None, self.consts, eta)[..., :6, :] @ z.unsqueeze(-1)).squeeze(-1)
            return a, torch.zeros_like(z)
        c = getattr(self, e["buffer"]).to(x13.dtype)
        a = term.phi(x13, u, z if term.hidden else None, None, self.consts, eta)[..., :6, :] @ c
        return a, (term.hidden_rate(z, x13, u, self.consts, eta) if term.hidden else None)

    @staticmethod
    def _own_inputs(e: dict) -> bool:
        """The term reads the recorded state and controls even when composed
        (:attr:`.terms.Term.composes`)."""
        return e["term"].composes

    def compose(self, x13: Tensor, u: Tensor, hidden: Tensor | None) -> tuple[Tensor, Tensor]:
        r"""``(x_a, u_r)``: the state and controls every other term reads when the effects
        compose (:mod:`.terms`, ``on_input``): the velocity relative to the steady wind,
        ``v - (c_n, c_e, 0)``, and the rotor's inputs ``u_r = u + f (z - u)`` of a servo
        lag (``z`` its hidden servo positions, ``f`` its fraction). A logging delay is
        applied to the recorded actions themselves (:meth:`correct_actions`), so every
        part already reads them."""
        if not self.composed:
            return x13, u
        xa, ur = x13, u
        for e in self._dynamic_terms():
            term, c = e["term"], getattr(self, e["buffer"]).to(x13.dtype)
            if term.on_input and term.hidden and hidden is not None:
                ur = ur + c[0] * (self.hidden_of(e, hidden) - u)
            elif term.name == "wind":
                xa = air_relative(xa, wind_ned(c))
        return xa, ur

    def accel(self, x: Tensor, u: Tensor, t: Tensor | int | None = None) -> Tensor:
        """Body accelerations ``(..., 6)`` then hidden-state rates ``(..., hidden_dim)``."""
        x13 = x[..., :STATE_DIM]
        a = crude_accel(x13, u, self.theta.to(x.dtype))
        xa, ur = self.compose(x13, u, x[..., STATE_DIM:])
        rates = []
        for e in self._dynamic_terms():
            own = self._own_inputs(e)
            ae, rate = self.term_accel(e, x13 if own else xa, u if own else ur, x[..., e["slice"]])
            a = a + ae
            if rate is not None:
                rates.append(rate)
        return torch.cat((a, *rates), -1)

    def derivative(self, x: Tensor, u: Tensor, t: Tensor | int | None = None, bias: Tensor | None = None) -> Tensor:
        """As :meth:`DynamicsModel.derivative`, the attitude kinematics integrating the
        sensor terms' corrected rates (module docstring)."""
        a = self.accel(x, u, t)
        if bias is not None:
            a = a + bias
        xk = x
        for e in self.terms:
            if e["term"].kind == "sensor":
                w = e["term"].kinematic_rates(xk, getattr(self, e["buffer"]))
                if w is not None:
                    xk = torch.cat((xk[..., :10], w, xk[..., 13:]), -1)
        return rigid_body_derivative(xk, a)  # the rate derivative is a's, whatever the kinematics read

    def correct_actions(self, actions: Tensor, dt: float, lengths: Tensor | None = None) -> Tensor:
        """The controls that acted over each recorded interval ``(K, N, 4)``: the
        ``"recording"`` terms (an action-timing offset) applied to recorded ``actions``."""
        out = actions
        for e in self.terms:
            if e["term"].kind == "recording" and e["term"].sequence:
                c = float(getattr(self, e["buffer"])[0])  # the fraction of the control that is offset
                out = (1.0 - c) * out + c * shifted_controls(out, dt, e["eta"], lengths)
        return out

    def hidden_from_recording(self, states: Tensor, actions: Tensor, dt: float, lengths: Tensor | None = None) -> Tensor:
        """Hidden states along recorded episodes ``(K, N, hidden_dim)``: the filtered
        controls ``actions (K, N, 4)`` (from equilibrium at frame 0), and the adaptive
        coefficients estimated from each episode's past frames (module docstring)."""
        x13, u, parts = self._hidden_parts(states, actions, dt)
        if not parts:
            return actions.new_zeros(*actions.shape[:-1], 0)
        for j, e in enumerate(self._dynamic_terms()):
            if e["adaptive"]:
                parts[j] = self._adapt_filter(j, e, x13, u, dt, parts, lengths)
        return torch.cat([parts[j] for j in sorted(parts)], -1).to(states.dtype)

    def _hidden_parts(self, states: Tensor, actions: Tensor, dt: float) -> tuple[Tensor, Tensor, dict]:
        """``(x13, u, parts)`` in the model's dtype: per dynamic term with hidden states (by
        index), those filtered from the recorded controls, an adaptive term's its prior
        mean (a placeholder until :meth:`_adapt_filter` fills it in)."""
        dt_ = self.theta.dtype
        x13, u = states[..., :STATE_DIM].to(dt_), actions.to(dt_)
        xa, ur = self.recorded_inputs(x13, u, dt)
        parts = {}
        for j, e in enumerate(self._dynamic_terms()):
            own = self._own_inputs(e)
            if e["adaptive"]:
                parts[j] = getattr(self, e["buffer"]).to(dt_).expand(*u.shape[:-1], -1).clone()
            elif e["term"].hidden:
                parts[j] = hidden_path(e["term"], u if own else ur, dt, self.consts, e["eta"], x13 if own else xa)[0]
        return x13, u, parts

    def recorded_inputs(self, x13: Tensor, u: Tensor, dt: float, lengths: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """:meth:`compose` along recordings ``(K, N, .)``: the servo positions filtered from
        the recorded controls (:func:`.terms.rotor_input`, their interval values)."""
        if not self.composed:
            return x13, u
        xa, _ = self.compose(x13, u, None)
        effects = [(e["term"], e["eta"], float(getattr(self, e["buffer"])[0])) for e in self._dynamic_terms()
                   if e["term"].on_input and e["term"].hidden]  # fmt: skip
        return xa, (rotor_input(u, dt, effects, self.consts, x13, lengths) if effects else u)

    @staticmethod
    def hidden_of(e: dict, hidden: Tensor) -> Tensor:
        """Term entry ``e``'s part of the hidden states ``hidden (..., hidden_dim)``."""
        return hidden[..., e["slice"].start - STATE_DIM : e["slice"].stop - STATE_DIM]

    def adaptive_residual(self, j: int, x13: Tensor, u: Tensor, dt: float, parts: dict) -> tuple[Tensor, Tensor, list]:
        """One-step residual ``e (K, N-1, r)`` of the body accelerations on the rows of the
        ``j``-th dynamic term (adaptive), its columns ``Phi (K, N-1, r, J)`` and the rows:
        the model's prediction from each recorded state with that term's coefficients at
        zero and the other hidden states ``parts`` (module docstring)."""
        from ..geometry import quat_rotate_inv

        e = self._dynamic_terms()[j]
        z = torch.cat([parts[i] if i != j else torch.zeros_like(parts[i]) for i in sorted(parts)], -1)
        xf = torch.cat((x13, z), -1)[:, :-1]
        nxt = self.step(xf, u[:, :-1], dt)
        dv = quat_rotate_inv(x13[:, :-1, 6:10], x13[:, 1:, 3:6] - nxt[..., 3:6]) / dt
        dw = (x13[:, 1:, 10:13] - nxt[..., 10:13]) / dt
        rows = [a for a in e["term"].axes if a < 6]
        res = torch.cat((dv, dw), -1)[..., rows]
        Phi = e["term"].phi(x13[:, :-1], u[:, :-1], None, None, self.consts, e["eta"])[..., rows, :]
        return res, Phi, rows

    def _masked_residual(self, j, x13, u, dt, parts, lengths):
        """:meth:`adaptive_residual` with the usable intervals ``ok (K, N-1)`` (inside the
        episode, finite, in the air: no ground contact) and zeros elsewhere."""
        K, N = u.shape[:2]
        res, Phi, rows = self.adaptive_residual(j, x13, u, dt, parts)
        L = torch.full((K,), N) if lengths is None else torch.as_tensor(lengths).reshape(K)
        ok = (torch.arange(N - 1)[None] < (L[:, None] - 1)) & torch.isfinite(res).all(-1) & torch.isfinite(Phi).flatten(-2).all(-1)
        ok = ok & (-x13[:, :-1, 2] > 0.3) & (-x13[:, 1:, 2] > 0.3)
        return torch.where(ok[..., None], res, 0.0), torch.where(ok[..., None, None], Phi, 0.0), rows, ok

    def residual_noise(self, states: Tensor, actions: Tensor, dt: float, lengths: Tensor | None = None) -> dict[int, list]:
        """White-noise level ``(6,)`` of the one-step residual on each adaptive term's rows
        (0 on the others), by term index, from recordings (discovery: the training
        flights), for the terms' ``"noise_std"``."""
        x13, u, parts = self._hidden_parts(states, actions, dt)
        out = {}
        for j, e in enumerate(self._dynamic_terms()):
            if e["adaptive"]:
                res, _, rows, ok = self._masked_residual(j, x13, u, dt, parts, lengths)
                full = [0.0] * 6
                for r, v in zip(rows, _white_level(res, ok).tolist()):
                    full[r] = v
                out[self.terms.index(e)] = full
        return out

    def _adapt_filter(self, j, e, x13, u, dt, parts, lengths) -> Tensor:
        """Kalman filter of an adaptive term's coefficients along each episode ``(K, N, J)``:
        the value at frame ``t`` from the intervals before ``t`` (module docstring)."""
        K, N = u.shape[:2]
        c0 = getattr(self, e["buffer"]).to(x13.dtype)
        J = c0.numel()
        res, Phi, rows, ok = self._masked_residual(j, x13, u, dt, parts, lengths)
        prior_var, walk_var = self._adapt_prior(e, c0)
        if e.get("noise_std") is not None:
            sig = x13.new_tensor(e["noise_std"])[rows]
        else:
            sig = _white_level(res, ok)
        Rinv = 1.0 / sig.clamp(min=1e-6) ** 2
        HtRH = torch.einsum("knri,r,knrj->knij", Phi, Rinv, Phi)  # (K, N-1, J, J)
        HtRy = torch.einsum("knri,r,knr->kni", Phi, Rinv, res)
        m = c0.expand(K, J).clone()
        P = torch.diag_embed(prior_var.expand(K, J)).clone()
        Q = torch.diag_embed(walk_var * dt).expand(K, J, J)
        out = torch.empty(K, N, J, dtype=x13.dtype)
        out[:, 0] = m
        eye = torch.eye(J, dtype=x13.dtype)
        for s in range(N - 1):  # information-form update, then the random-walk prediction
            Pinv = torch.linalg.inv(P) + HtRH[:, s]
            P = torch.linalg.inv(Pinv)
            m = m + (P @ (HtRy[:, s] - (HtRH[:, s] @ m.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1)
            P = P + Q + 1e-12 * eye
            out[:, s + 1] = m
        return out

    @staticmethod
    def _adapt_prior(e: dict, c0: Tensor) -> tuple[Tensor, Tensor]:
        """Prior variance ``(J,)`` of an adaptive term's coefficients (the spread of its
        fitted per-flight and per-knot values, at least their standard error squared)
        and its random-walk variance rate ``(J,)`` per second (the knots' changes over
        the spacing; 0 with one value per flight)."""
        names = e["term"].coef_names
        se = c0.new_tensor(e["stderr"]) if len(e["stderr"]) == len(names) else torch.zeros_like(c0)
        rows = e.get("per_episode") or []
        vals = c0.new_tensor([[r[n] for n in names] for r in rows]) if rows else c0[None]
        var = vals.var(0, unbiased=True) if vals.shape[0] > 1 else c0.abs().clamp(min=1.0) ** 2
        var = torch.maximum(var, se**2).clamp(min=1e-6)
        walk = torch.zeros_like(c0)
        if e["eta"] is not None and rows:
            by_ep: dict = {}
            for r, v in zip(rows, vals):
                by_ep.setdefault(r["episode"], []).append(v)
            diffs = [b - a for vs in by_ep.values() for a, b in zip(vs, vs[1:])]
            if diffs:
                walk = torch.stack(diffs).pow(2).mean(0) / float(e["eta"])
        return var, walk

    def extend_state(self, x: Tensor, u: Tensor | None = None, hidden: Tensor | None = None) -> Tensor:
        """``x (..., 13)`` -> ``(..., state_dim)``: append ``hidden`` or the equilibrium
        hidden states for ``x`` and the held control ``u (..., 4)`` (clock at 0)."""
        if hidden is None:
            if self.hidden_dim == 0:
                return x[..., :STATE_DIM]
            if u is None:
                raise ValueError("extend_state needs u (the held control) or hidden")
            hidden = torch.cat([getattr(self, e["buffer"]).to(x).expand(*x.shape[:-1], -1) if e["adaptive"]
                                else e["term"].hidden_init(x[..., :STATE_DIM], u.to(x), self.consts, e["eta"])
                                for e in self._dynamic_terms() if e["term"].hidden or e["adaptive"]], -1)
        return torch.cat((x[..., :STATE_DIM], hidden.to(x)), -1)

    # ---- files -----------------------------------------------------------------
    def to_dict(self) -> dict:
        terms = []
        for e in self.terms:
            eta = e["eta"]
            d = {"effect": e["term"].name, "eta": list(eta) if isinstance(eta, tuple) else eta, "kind": e["term"].kind,
                 "hyper_name": e["term"].hyper_name, "coef_names": list(e["term"].coef_names),
                 "coefs": getattr(self, e["buffer"]).tolist(), "stderr": e["stderr"]}  # fmt: skip
            if e.get("per_episode") is not None:
                d["per_episode"] = e["per_episode"]
            if e.get("noise_std") is not None:
                d["noise_std"] = e["noise_std"]
            terms.append(d)
        return {"kind": MODEL_KIND, "version": 1, "crude_params": self.params, "consts": self.consts.as_dict(),
                "terms": terms, "state_dim": self.state_dim, "composed": self.composed}  # fmt: skip

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=2))
        return p

    @classmethod
    def from_dict(cls, d: Mapping, dtype: torch.dtype = torch.float64, adaptive: bool = False) -> "AugmentedModel":
        if not isinstance(d, Mapping) or d.get("kind") != MODEL_KIND:
            raise ValueError(f"expected a mapping with kind={MODEL_KIND!r}")
        return cls(d["crude_params"], list(d["terms"]), d["consts"], dtype=dtype, adaptive=adaptive,
                   composed=bool(d.get("composed", False)))

    def extra_repr(self) -> str:
        return f"terms={[e['term'].name for e in self.terms]}, state_dim={self.state_dim}"


def _white_level(res: Tensor, ok: Tensor) -> Tensor:
    """White-noise standard deviation ``(r,)`` of residual rows ``res (K, M, r)`` on the
    usable intervals ``ok``: from first differences (a slowly varying part cancels),
    robustly (median absolute deviation, / sqrt 2 for the difference)."""
    d = (res[:, 1:] - res[:, :-1])[ok[:, 1:] & ok[:, :-1]]
    if d.shape[0] <= 10:
        return res.new_ones(res.shape[-1])
    return (1.4826 * (d - d.median(0).values).abs().median(0).values / 2**0.5).clamp(min=1e-6)


def load_augmented(path: str | Path, dtype: torch.dtype = torch.float64) -> AugmentedModel:
    """An :class:`AugmentedModel` from its JSON file.

    Raises:
        ValueError: not JSON, or not an augmented-model file. FileNotFoundError: no file.
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    try:
        return AugmentedModel.from_dict(d, dtype)
    except (KeyError, TypeError) as e:
        raise ValueError(f"{p}: malformed augmented model ({e})") from None
