r"""The crude model plus a small learned neural residual (issue 13 item 3).

    a(x, u) = a_crude(x, u; th) + diag(s_out) g_phi((phi(x, u) - mu) / s_in)

``phi`` the 13 features the crude model's physics reads (body velocity ``R(q)^T v``,
body rates ``w``, controls ``u``, gravity's direction in the body frame ``R(q)^T e_d``),
standardised by their spread on the data it is fitted to (``mu, s_in``); ``g_phi`` an
MLP ``13 -> H -> 6`` (tanh), its last layer zero at the start, so the model starts as
the crude model exactly; ``s_out`` the spread per axis of the crude model's
acceleration residual on those data, so that ``g`` is O(1). ``th`` (the crude
parameters) and ``phi`` (the MLP) are both trainable: :func:`heli_torch.inference.
model_learning.fit_model_to_demos` fits them together by maximum likelihood of the
demos as flights through the extended smoother (``train.py model.learn=true
model.residual=H``), the same objective as the crude model's learning.

It is a :class:`~.base.DynamicsModel` of 13 states (the same interface: ``accel``,
``step``, rollouts, linearisation), so trajectory learning, the controller and
``eval.py`` take it. On the CPU its step, central-difference linearisation and the
controller's closed-loop rollouts run compiled (:class:`~.fast.ResidualKernel`: the MLP is
evaluated inside ``crude.c``'s acceleration), with this module's torch code as the
reference and the fallback (GPU, autograd, no compiler).
Saved as JSON (``kind: heli_torch.residual_model``: the crude parameters, the scalings
and the MLP's weights), loaded by :func:`load_residual` (``model.params=FILE``).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor, nn

from ..geometry import quat_rotate_inv
from ..state import QUAT, RATE, VEL
from .base import DynamicsModel
from .crude import DEFAULT_PARAMS, PARAM_NAMES, crude_accel, params_to_dict, params_to_tensor

__all__ = ["NeuralResidualModel", "load_residual", "RESIDUAL_KIND"]

RESIDUAL_KIND = "heli_torch.residual_model"
N_FEATURES = 13


def residual_features(x: Tensor, u: Tensor) -> Tensor:
    """``(..., 13)``: body velocity, body rates, controls, gravity's body direction."""
    batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])  # as the crude model's step broadcasts
    x, u = x.expand(*batch, x.shape[-1]), u.expand(*batch, u.shape[-1])
    q = x[..., QUAT]
    down = torch.zeros_like(x[..., VEL])
    down[..., 2] = 1.0
    return torch.cat((quat_rotate_inv(q, x[..., VEL]), x[..., RATE], u, quat_rotate_inv(q, down)), -1)


class NeuralResidualModel(DynamicsModel):
    """Crude model + MLP residual (module docstring).

    Args:
        params: crude parameters by name (missing: the XCell defaults).
        hidden: units of the MLP's hidden layer (H).
        learnable: the crude parameters are trainable too (the MLP always is).
        seed: of the first layer's initialisation.
    """

    def __init__(self, params=None, hidden: int = 16, learnable: bool = True, seed: int = 0, dtype: torch.dtype = torch.float64):
        super().__init__()
        if int(hidden) < 1:
            raise ValueError(f"hidden must be >= 1 unit, got {hidden}")
        theta = params_to_tensor(params, PARAM_NAMES, DEFAULT_PARAMS, dtype)
        if learnable:
            self.theta = nn.Parameter(theta)
        else:
            self.register_buffer("theta", theta)
        g = torch.Generator().manual_seed(int(seed))
        self.hidden = int(hidden)
        self.l1 = nn.Linear(N_FEATURES, self.hidden, dtype=dtype)
        self.l2 = nn.Linear(self.hidden, 6, dtype=dtype)
        with torch.no_grad():
            self.l1.weight.copy_(torch.randn(self.hidden, N_FEATURES, generator=g, dtype=dtype) / N_FEATURES**0.5)
            self.l1.bias.zero_()
            self.l2.weight.zero_()
            self.l2.bias.zero_()
        self.register_buffer("mu", torch.zeros(N_FEATURES, dtype=dtype))
        self.register_buffer("s_in", torch.ones(N_FEATURES, dtype=dtype))
        self.register_buffer("s_out", torch.ones(6, dtype=dtype))

    @property
    def params(self) -> dict[str, float]:
        return params_to_dict(self.theta, PARAM_NAMES)

    def standardize(self, states: Tensor, actions: Tensor, dt: float, lengths: Tensor | None = None, window: int = 10) -> "NeuralResidualModel":
        """Set ``mu, s_in`` from the features on recorded flights ``(K, N, 13)``, ``(K, N, 4)``
        and ``s_out`` from the crude model's acceleration error there: the spread of
        ``(y_{t+m} [-] f^m(y_t)) / (m dt)`` on the velocity and rate rows (``m = window``
        steps, so that sensor noise, differenced, does not set the scale); returns self."""
        from ..state import boxminus

        with torch.no_grad():
            x, u = states.to(self.mu), actions.to(self.mu)
            K, N = x.shape[:2]
            lengths = torch.full((K,), N) if lengths is None else torch.as_tensor(lengths)
            valid = torch.arange(N)[None] < lengths[:, None]
            f = residual_features(x, u)[valid]
            self.mu.copy_(f.mean(0))
            self.s_in.copy_(f.std(0).clamp(min=1e-3))
            m = max(1, min(int(window), N - 1))
            crude = self._crude_view()
            xs = x[:, : N - m]
            for k in range(m):
                xs = crude.step(xs, u[:, k : N - m + k], dt)
            e = boxminus(x[:, m:], xs)[..., [3, 4, 5, 9, 10, 11]] / (m * dt)
            ok = torch.arange(N - m)[None] + m < lengths[:, None]
            self.s_out.copy_(e[ok].std(0).clamp(min=1e-6))
        return self

    def _crude_view(self):
        """The crude part alone, as a model (for :meth:`standardize`)."""
        from .crude import CrudeModel

        return CrudeModel(self.params, dtype=self.theta.dtype)

    def residual(self, x: Tensor, u: Tensor) -> Tensor:
        """``diag(s_out) g((phi - mu) / s_in)``, ``(..., 6)``."""
        z = (residual_features(x, u) - self.mu.to(x)) / self.s_in.to(x)
        return self.s_out.to(x) * self.l2(torch.tanh(self.l1(z)))

    def accel(self, x: Tensor, u: Tensor, t: Tensor | int | None = None) -> Tensor:
        return crude_accel(x, u, self.theta.to(x.dtype)) + self.residual(x, u)

    # ---- files -----------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"kind": RESIDUAL_KIND, "params": self.params, "hidden": self.hidden,
                "scaling": {"mu": self.mu.tolist(), "s_in": self.s_in.tolist(), "s_out": self.s_out.tolist()},
                "weights": {k: v.detach().tolist() for k, v in (("l1.weight", self.l1.weight), ("l1.bias", self.l1.bias),
                                                                ("l2.weight", self.l2.weight), ("l2.bias", self.l2.bias))}}  # fmt: skip

    def save(self, path: str | Path, extra: dict | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**self.to_dict(), **(extra or {})}, indent=1))
        return path


def load_residual(path: str | Path, dtype: torch.dtype = torch.float64) -> NeuralResidualModel:
    """A :class:`NeuralResidualModel` from its JSON (``kind: heli_torch.residual_model``);
    a file of another kind or with missing entries is named in one line."""
    d = json.loads(Path(path).read_text())
    if d.get("kind") != RESIDUAL_KIND:
        raise ValueError(f"{path}: kind must be {RESIDUAL_KIND!r}, got {d.get('kind')!r}")
    try:
        m = NeuralResidualModel(d["params"], hidden=int(d["hidden"]), learnable=False, dtype=dtype)
        with torch.no_grad():
            for k in ("mu", "s_in", "s_out"):
                getattr(m, k).copy_(torch.tensor(d["scaling"][k], dtype=dtype))
            for k, v in d["weights"].items():
                m.get_parameter(k).copy_(torch.tensor(v, dtype=dtype))
    except (KeyError, RuntimeError, TypeError) as e:
        raise ValueError(f"{path}: not a complete residual model ({type(e).__name__}: {e})") from None
    for p in m.parameters():
        p.requires_grad_(False)
    return m
