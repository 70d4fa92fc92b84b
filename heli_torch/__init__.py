"""heli_torch: learning for control from multiple demonstrations (Coates, Abbeel & Ng 2008).

The top-level import is light: subpackages (``heli_torch.sim``, ``heli_torch.data``,
``heli_torch.inference``, ``heli_torch.control``, ...) are imported on first use.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "boxplus": ("heli_torch.state", "boxplus"),
    "boxminus": ("heli_torch.state", "boxminus"),
    "CrudeModel": ("heli_torch.dynamics", "CrudeModel"),
    "TimeVaryingCrudeModel": ("heli_torch.dynamics", "TimeVaryingCrudeModel"),
    "DynamicsModel": ("heli_torch.dynamics", "DynamicsModel"),
}
_SUBPACKAGES = {"dynamics", "sim", "data", "inference", "control", "models", "discrepancy", "diagnostics", "geometry", "state"}


def __getattr__(name: str):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    if name in _SUBPACKAGES:
        return importlib.import_module(f"heli_torch.{name}")
    raise AttributeError(f"module 'heli_torch' has no attribute {name!r}")
