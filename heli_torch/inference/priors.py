"""Prior knowledge about the intended trajectory (paper section 2.2.3).

Each prior is an extra observation ``rho_t = kappa(z_t) + omega``, ``omega ~ N(0, Sigma_rho)``,
over all or part of the trajectory. The variance is the expert's confidence: a flip
cannot be flown perfectly in place, so ``sigma`` is not zero. Built-in kappas:

* ``stay_in_place``: ``p0 = p(z_t)`` (3 rows), ``p0`` given, or the mean demo position
  over the window when ``None``;
* ``plane``: ``c = n . p(z_t)`` (1 row), unit normal ``n``; ``c`` from the demos if ``None``;
* ``altitude``: ``h0 = -p_d(z_t)`` (1 row);
* ``custom``: any differentiable ``kappa(state (..., 13)) -> (..., r)`` with its value.

Windows are in hidden-trajectory seconds from the start, ``[start, end)``; ``end=None``
means to the end. Used by :mod:`heli_torch.inference.trajectory`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from torch import Tensor

__all__ = ["Prior", "prior_from_dict", "KINDS"]

KINDS = ("stay_in_place", "plane", "altitude", "custom")


@dataclass
class Prior:
    """One prior-knowledge observation.

    Attributes:
        kind: one of :data:`KINDS`.
        sigma: standard deviation of ``omega`` (m for the position kinds).
        start, end: window in hidden seconds (``end=None``: to the end).
        value: ``p0 (3,)`` for stay_in_place, ``c`` for plane, ``h0`` for altitude, the
            feature value for custom; ``None`` = estimated from the (aligned) demos.
        normal: plane normal ``n (3,)`` in NED (normalised here).
        fn: custom ``kappa``.
    """

    kind: str
    sigma: float = 0.25
    start: float = 0.0
    end: float | None = None
    value: Sequence[float] | float | None = None
    normal: Sequence[float] | None = None
    fn: Callable[[Tensor], Tensor] | None = None
    dim_: int = field(default=0, init=False, repr=False)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"prior kind {self.kind!r} is not one of {KINDS}")
        if not (self.sigma > 0):
            raise ValueError(f"prior {self.kind}: sigma must be > 0, got {self.sigma}")
        if self.kind == "plane":
            if self.normal is None or len(self.normal) != 3:
                raise ValueError("prior 'plane' needs normal: [n_north, n_east, n_down]")
            n = torch.as_tensor(self.normal, dtype=torch.float64)
            if n.norm() == 0:
                raise ValueError("prior 'plane': normal must be non-zero")
            self.normal = (n / n.norm()).tolist()
        if self.kind == "custom" and self.fn is None:
            raise ValueError("prior 'custom' needs fn: a callable kappa(state) -> features")
        if self.kind == "custom" and self.value is None:
            raise ValueError("prior 'custom' needs value: the feature value kappa should take")
        if self.end is not None and self.end <= self.start:
            raise ValueError(f"prior {self.kind}: window end {self.end} must be after start {self.start}")

    def kappa(self, state: Tensor) -> Tensor:
        """``kappa(z) (..., r)`` of the 13-D state part."""
        p = state[..., 0:3]
        if self.kind == "stay_in_place":
            return p
        if self.kind == "plane":
            return (p * p.new_tensor(self.normal)).sum(-1, keepdim=True)
        if self.kind == "altitude":
            return -p[..., 2:3]
        return self.fn(state)

    def window_mask(self, times: Tensor) -> Tensor:
        """Boolean ``(T,)`` of hidden steps inside the window."""
        m = times >= self.start - 1e-9
        if self.end is not None:
            m = m & (times < self.end - 1e-9)
        return m

    def resolve_value(self, demo_states_in_window: Tensor) -> Tensor:
        """The target ``rho``; ``None`` values come from the demo states ``(M, 13)`` in
        the window (their mean feature), which is what an expert saying 'stay where
        you are' means."""
        if self.value is not None:
            return torch.as_tensor(self.value, dtype=demo_states_in_window.dtype).reshape(-1)
        if demo_states_in_window.numel() == 0:
            raise ValueError(f"prior {self.kind}: no demo frames inside its window to estimate its value")
        return self.kappa(demo_states_in_window).mean(0)


def prior_from_dict(d: dict) -> Prior:
    """Build a :class:`Prior` from a config mapping (``kind`` plus the fields).
    ``custom`` takes ``fn`` as a ``"module:function"`` string."""
    d = dict(d)
    kind = d.pop("kind", None)
    if kind is None:
        raise ValueError(f"prior {d}: missing 'kind' (one of {KINDS})")
    fn = d.pop("fn", None)
    if isinstance(fn, str):
        import importlib

        mod, _, attr = fn.partition(":")
        if not attr:
            raise ValueError(f"prior custom fn {fn!r}: expected 'module:function'")
        fn = getattr(importlib.import_module(mod), attr)
    allowed = {"sigma", "start", "end", "value", "normal"}
    unknown = set(d) - allowed
    if unknown:
        raise ValueError(f"prior {kind}: unknown field(s) {sorted(unknown)}; allowed {sorted(allowed | {'kind', 'fn'})}")
    return Prior(kind=kind, fn=fn, **d)
