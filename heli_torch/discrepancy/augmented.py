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
from .terms import TERMS, TermConsts, hidden_path, shifted_controls

__all__ = ["AugmentedModel", "load_augmented", "MODEL_KIND"]

MODEL_KIND = "heli_torch.augmented_model"


class AugmentedModel(DynamicsModel):
    """Crude model plus named terms (module docstring).

    Args:
        crude_params: crude parameters by name (missing: XCell defaults).
        terms: ``[{"effect": name, "eta": hyper value or None, "coefs": [J floats]}]``.
        consts: the baseline constants the terms were built with.
    """

    def __init__(
        self,
        crude_params: Mapping[str, float] | None,
        terms: list[dict],
        consts: TermConsts | Mapping[str, float],
        dtype: torch.dtype = torch.float64,
    ):
        super().__init__()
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
            nh = 0 if term.kind == "recording" else term.hidden
            self.terms.append({"term": term, "eta": eta, "slice": slice(start, start + nh), "stderr": list(t.get("stderr", [])),
                               "buffer": f"coef_{i}", "per_episode": t.get("per_episode")})  # fmt: skip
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

    def accel(self, x: Tensor, u: Tensor, t: Tensor | int | None = None) -> Tensor:
        """Body accelerations ``(..., 6)`` then hidden-state rates ``(..., hidden_dim)``."""
        x13 = x[..., :STATE_DIM]
        a = crude_accel(x13, u, self.theta.to(x.dtype))
        rates = []
        for e in self._dynamic_terms():
            term, eta = e["term"], e["eta"]
            z = x[..., e["slice"]] if term.hidden else None
            c = getattr(self, e["buffer"]).to(x.dtype)
            a = a + term.phi(x13, u, z, None, self.consts, eta)[..., :6, :] @ c
            if term.hidden:
                rates.append(term.hidden_rate(z, x13, u, self.consts, eta))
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

    def hidden_from_recording(self, states: Tensor, actions: Tensor, dt: float) -> Tensor:
        """Hidden states along recorded episodes ``(K, N, hidden_dim)`` by filtering the
        controls ``actions (K, N, 4)`` (from equilibrium at frame 0)."""
        dt_ = self.theta.dtype
        parts = [hidden_path(e["term"], actions.to(dt_), dt, self.consts, e["eta"], states[..., :STATE_DIM].to(dt_))[0]
                 for e in self._dynamic_terms() if e["term"].hidden]  # fmt: skip
        if not parts:
            return actions.new_zeros(*actions.shape[:-1], 0)
        return torch.cat(parts, -1).to(states.dtype)

    def extend_state(self, x: Tensor, u: Tensor | None = None, hidden: Tensor | None = None) -> Tensor:
        """``x (..., 13)`` -> ``(..., state_dim)``: append ``hidden`` or the equilibrium
        hidden states for ``x`` and the held control ``u (..., 4)`` (clock at 0)."""
        if hidden is None:
            if self.hidden_dim == 0:
                return x[..., :STATE_DIM]
            if u is None:
                raise ValueError("extend_state needs u (the held control) or hidden")
            hidden = torch.cat([e["term"].hidden_init(x[..., :STATE_DIM], u.to(x), self.consts, e["eta"])
                                for e in self._dynamic_terms() if e["term"].hidden], -1)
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
            terms.append(d)
        return {"kind": MODEL_KIND, "version": 1, "crude_params": self.params, "consts": self.consts.as_dict(),
                "terms": terms, "state_dim": self.state_dim}  # fmt: skip

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=2))
        return p

    @classmethod
    def from_dict(cls, d: Mapping, dtype: torch.dtype = torch.float64) -> "AugmentedModel":
        if not isinstance(d, Mapping) or d.get("kind") != MODEL_KIND:
            raise ValueError(f"expected a mapping with kind={MODEL_KIND!r}")
        return cls(d["crude_params"], list(d["terms"]), d["consts"], dtype=dtype)

    def extra_repr(self) -> str:
        return f"terms={[e['term'].name for e in self.terms]}, state_dim={self.state_dim}"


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
