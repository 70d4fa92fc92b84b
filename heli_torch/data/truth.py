"""Ground-truth sidecar of a simulated dataset: ``<root>.truth.safetensors`` + ``<root>.truth.json``.

The tensors (intended trajectory, true time warps tau, effects switched on, ...) are for
scoring and benchmarks only; learning code never reads them. The JSON says what the
tensors are (name, shape, dtype) and carries the caller's ``meta``.
"""

from __future__ import annotations

import json
import os
import stat
import uuid
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .schema import TRUTH_JSON_SUFFIX, TRUTH_TENSORS_SUFFIX

__all__ = ["truth_paths", "write_ground_truth", "read_ground_truth"]

FORMAT = "heli_torch.truth/1"


def truth_paths(root: str | Path) -> tuple[Path, Path]:
    """(``<root>.truth.safetensors``, ``<root>.truth.json``) next to the dataset root."""
    root = Path(root).expanduser().absolute()
    return root.with_name(root.name + TRUTH_TENSORS_SUFFIX), root.with_name(root.name + TRUTH_JSON_SUFFIX)


def write_ground_truth(root: str | Path, tensors: dict, meta: dict, overwrite: bool = False) -> tuple[Path, Path]:
    """Write the sidecar of dataset ``root``; returns (safetensors path, json path).

    Args:
        tensors: name -> Tensor or ndarray (any shape, numeric).
        meta: JSON-serializable dict (e.g. seeds, effects switched on, units).
        overwrite: replace existing sidecar files.

    Raises:
        FileExistsError: a sidecar file exists and ``overwrite`` is False.
        ValueError: non-string names, non-numeric tensors, meta not JSON-serializable.
    """
    from safetensors.torch import save_file

    st_path, json_path = truth_paths(root)
    if not overwrite:
        for p in (st_path, json_path):
            if p.exists():
                raise FileExistsError(f"{p} already exists (pass overwrite=True to replace it)")
    if not isinstance(tensors, dict):
        raise ValueError(f"tensors: expected a dict name -> tensor, got {type(tensors).__name__}")
    flat = {}
    for name, t in tensors.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"tensors: names must be non-empty strings, got {name!r}")
        if isinstance(t, np.ndarray):
            t = torch.from_numpy(np.ascontiguousarray(t))
        if not isinstance(t, Tensor):
            raise ValueError(f"tensors[{name!r}]: expected a Tensor or ndarray, got {type(t).__name__}")
        flat[name] = t.detach().cpu().contiguous()
    if not isinstance(meta, dict):
        raise ValueError(f"meta: expected a dict, got {type(meta).__name__}")
    doc = {
        "format": FORMAT,
        "dataset": Path(root).name,
        "tensors": {k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in flat.items()},
        "meta": meta,
    }
    try:
        text = json.dumps(doc, indent=2, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"meta: expected JSON-serializable values ({exc})") from exc

    st_path.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:8]
    st_tmp = st_path.with_name(f".{st_path.name}.tmp-{tag}")
    json_tmp = json_path.with_name(f".{json_path.name}.tmp-{tag}")
    try:
        save_file(flat, str(st_tmp), metadata={"format": FORMAT})
        json_tmp.write_text(text)
        os.chmod(st_tmp, stat.S_IMODE(json_tmp.stat().st_mode))  # safetensors writes 0600; match the umask
        os.replace(st_tmp, st_path)
        os.replace(json_tmp, json_path)
    finally:
        for p in (st_tmp, json_tmp):
            p.unlink(missing_ok=True)
    return st_path, json_path


def read_ground_truth(root: str | Path, device: torch.device | str | None = None) -> tuple[dict[str, Tensor], dict]:
    """Read the sidecar of dataset ``root``: (name -> Tensor, meta). Scoring only, never learning.

    Raises:
        FileNotFoundError: a sidecar file is missing (named).
        ValueError: the JSON is not a heli_torch truth sidecar.
    """
    from safetensors.torch import load_file

    st_path, json_path = truth_paths(root)
    for p in (st_path, json_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no ground-truth sidecar of dataset {Path(root)}")
    doc = json.loads(json_path.read_text())
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{json_path}: expected a sidecar with format {FORMAT!r}")
    tensors = load_file(str(st_path), device=str(device) if device is not None else "cpu")
    return tensors, doc.get("meta", {})
