"""Helpers shared by the workflows: output directories that never overwrite silently,
JSON artefacts, and the one-line error reporting of the commands."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Callable

# no top-level torch import: a command that refuses its options exits before torch loads

__all__ = ["CommandError", "prepare_out_dir", "write_json", "run_cli", "preflight", "to_jsonable", "set_threads"]


class CommandError(RuntimeError):
    """An error a command reports as one line (no traceback)."""


def prepare_out_dir(path: str | Path, overwrite: bool = False, resume: bool = False, marker: str | None = None) -> Path:
    """Create ``path``; an existing non-empty directory is an error unless ``overwrite``
    (its contents are then replaced piece by piece as outputs are written, never
    deleted up front) or ``resume`` (a previous run of the same command, recognised by
    ``marker``, is continued)."""
    p = Path(path).expanduser().resolve()
    if p.exists() and not p.is_dir():
        raise CommandError(f"out_dir {p} exists and is not a directory")
    if p.exists() and any(p.iterdir()):
        if resume and marker is not None and (p / marker).exists():
            return p
        if not overwrite:
            raise CommandError(
                f"out_dir {p} already exists and is not empty; pass overwrite=true to replace its outputs"
                + (" or resume=true to continue it" if marker else "")
            )
    p.mkdir(parents=True, exist_ok=True)
    return p


def to_jsonable(x):
    torch = sys.modules.get("torch")  # a Tensor exists only once torch is loaded; not imported here
    if torch is not None and isinstance(x, torch.Tensor):
        return to_jsonable(x.detach().cpu().tolist())
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def write_json(path: str | Path, obj) -> Path:
    """Write JSON atomically (temporary file, then rename)."""
    p = Path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(obj), indent=2) + "\n")
    os.replace(tmp, p)
    return p


def set_threads(n: int | None, native_threads: int | None = None) -> None:
    """torch's intra-op threads (``threads``; None: torch's default) and the native
    kernels' (``native_threads``, see :func:`heli_torch.native.threads`; None: the CPUs
    this process may run on)."""
    for key, v in (("threads", n), ("native_threads", native_threads)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise CommandError(f"{key}: expected an integer >= 1 or null, got {v!r}")
    if n:
        import torch

        torch.set_num_threads(int(n))
    from .. import native

    native.set_threads(native_threads)


def hydra_command(cfg, body: Callable[[dict], object], run_subdir: str = "run", prepare: Callable[[dict], None] | None = None) -> None:
    """What every Hydra entry point (train.py, eval.py, diagnose.py) does with its
    config: resolve it to a plain dict, default ``out_dir`` to ``<Hydra run dir>/<run_subdir>``,
    let ``prepare`` fill in what the command needs from the repository (e.g. the prior
    sets), set the torch threads (``threads``), run ``body(dict)`` under :func:`run_cli`
    and exit with its status."""
    import logging

    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    logging.getLogger("matplotlib").setLevel(logging.WARNING)
    d = OmegaConf.to_container(cfg, resolve=True)
    if d.get("out_dir") is None:
        d["out_dir"] = str(Path(HydraConfig.get().runtime.output_dir) / run_subdir)
    if prepare is not None:
        prepare(d)
    def run():
        set_threads(d.get("threads"), d.get("native_threads"))  # a bad value: a one-line error
        return body(d)

    rc = run_cli(run)
    if rc:
        sys.exit(rc)


def preflight(config_dir: str | Path, config_name: str, argv: list[str]) -> int:
    """Compose ``config_name`` with the command line's ``key=value`` overrides before
    Hydra's own entry runs, so that a bad override (an unknown key, a value of the wrong
    type) is reported as one line on stderr with exit status 2, not Hydra's multi-line
    hint. Flags (``-m``, ``--help``, ...) and ``hydra.*`` overrides are left to Hydra.
    Returns 0 when the command line composes."""
    if any(a.startswith("-") for a in argv):
        return 0
    overrides = [a for a in argv if not a.lstrip("+~").startswith("hydra")]
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    try:
        with initialize_config_dir(config_dir=str(Path(config_dir).resolve()), version_base=None):
            compose(config_name=config_name, overrides=overrides)
    except Exception as e:  # noqa: BLE001 - Hydra's override, composition and validation errors
        skip = ("full_key", "object_type", "reference_type", "To append", "Set the environment")
        lines = []
        while e is not None and len(lines) < 3:
            lines += [ln.strip() for ln in str(e).strip().splitlines() if ln.strip() and not ln.strip().startswith(skip) and "$VALUE" not in ln][:1]
            e = e.__cause__ or e.__context__
        print(f"error: {': '.join(dict.fromkeys(lines)) or 'bad command line'}", file=sys.stderr)
        return 2
    finally:
        GlobalHydra.instance().clear()
    return 0


def run_cli(fn: Callable[[], object]) -> int:
    """Run a command body; known errors print one line to stderr and exit 2."""
    try:
        fn()
    except (CommandError, FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - a bad dataset (imported here, not before: torch loads with it)
        from ..data.validate import DatasetError

        if not isinstance(e, DatasetError):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0
