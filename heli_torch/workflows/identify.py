"""``python -m heli_torch.workflows.identify root=DATASET out=PARAMS.json [key=value ...]``

Identify the crude model from a recorded dataset (:func:`heli_torch.dynamics.identify.identify`),
score its open-loop prediction on held-out episodes, write the parameters as JSON::

    {"params": {"A_x": ..., ...}, "stderr": {...}, "fit": {held-out prediction error,
     residuals, noise}, "dataset": {root, fps, episodes, frames}, "options": {...}}

Options (``conf/identify.yaml``): ``ridge``, ``prior`` (a parameter JSON), ``rotor``,
``holdout``, ``horizon_s``, ``method``, ``window``, ``kernel``, ``overwrite``. An existing
``out`` is refused unless ``overwrite=true``; errors print one line and exit with 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from ..dynamics.identify import fit_and_score, load_params
from .common import CommandError, run_cli, write_json

__all__ = ["main", "run_identify", "load_params"]

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"
_KEYS = ("root", "out", "overwrite", "rotor", "ridge", "prior", "holdout", "horizon_s", "method", "window", "kernel")


def _compose(argv: list[str]) -> dict:
    """Hydra compose of ``conf/identify.yaml`` with ``key=value`` overrides -> plain dict."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    from omegaconf.errors import MissingMandatoryValue

    bad = [a for a in argv if "=" not in a or a.startswith(("+", "~"))]
    if bad:
        raise CommandError(f"arguments must be key=value with key in {list(_KEYS)}; got {bad}")
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
            cfg = compose("identify", overrides=list(argv))
    except Exception as e:  # Hydra's override and composition errors
        raise CommandError(str(e).strip().splitlines()[0]) from None
    for key in ("root", "out"):
        try:
            getattr(cfg, key)
        except MissingMandatoryValue:
            raise CommandError(f"{key}=... is required (python -m heli_torch.workflows.identify root=DATASET out=PARAMS.json)") from None
    return OmegaConf.to_container(cfg, resolve=True)


def _number(cfg: dict, key: str, lo: float, hi: float | None = None) -> float:
    v = cfg[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CommandError(f"{key} must be a number, got {v!r}")
    if v < lo or (hi is not None and v >= hi):
        raise CommandError(f"{key} must be in [{lo}, {hi if hi is not None else 'inf'}), got {v}")
    return float(v)


def _flag(cfg: dict, key: str) -> bool:
    v = cfg[key]
    if not isinstance(v, bool):
        raise CommandError(f"{key} must be true or false, got {v!r}")
    return v


def run_identify(cfg: dict) -> dict:
    """The command body on a config dict (keys of ``conf/identify.yaml``); returns the
    JSON object it wrote."""
    from ..data.io import load_demos

    out = Path(str(cfg["out"])).expanduser()
    overwrite, rotor = _flag(cfg, "overwrite"), _flag(cfg, "rotor")
    if out.exists() and not overwrite:
        raise CommandError(f"out {out} already exists; pass overwrite=true to replace it")
    if out.exists() and out.is_dir():
        raise CommandError(f"out {out} is a directory; expected a JSON file path")
    ridge = _number(cfg, "ridge", 0.0)
    holdout = _number(cfg, "holdout", 0.0, 1.0)
    horizon = _number(cfg, "horizon_s", 0.0)
    window = cfg["window"]
    if window is not None and (isinstance(window, bool) or not isinstance(window, int) or window < 1):
        raise CommandError(f"window must be null or an integer >= 1, got {window!r}")
    prior = None
    if cfg["prior"] is not None:
        p = Path(str(cfg["prior"])).expanduser()
        if not p.exists():
            raise CommandError(f"prior {p} does not exist (expected a parameter JSON)")
        prior = load_params(p)

    demos = load_demos(str(cfg["root"]))
    states = demos.state
    if rotor:
        if demos.rotor_speed is None:
            raise CommandError(f"rotor=true needs observation.rotor_speed; {cfg['root']} has none")
        states = torch.cat((states, demos.rotor_speed[..., None]), -1)
    res, fit = fit_and_score(
        states, demos.action, demos.dt, demos.lengths, holdout=holdout, horizon_s=horizon,
        rotor=rotor, ridge=ridge, prior=prior, method=str(cfg["method"]), window=window, kernel=str(cfg["kernel"]),
    )  # fmt: skip
    fit["test_episodes"] = [demos.episode_index[i] for i in fit["test_episodes"]]
    fit["train_episodes"] = [demos.episode_index[i] for i in fit["train_episodes"]]
    obj = {
        "params": res.params,
        "stderr": res.stderr,
        "fit": fit,
        "dataset": {"root": str(Path(str(cfg["root"])).expanduser().resolve()), "fps": demos.fps,
                    "episodes": len(demos), "frames": int(demos.lengths.sum()), "tasks": sorted(set(demos.tasks))},
        "options": {"method": res.method, "window": res.window, "kernel": res.kernel, "stderr": res.stderr_method,
                    "ridge": ridge, "prior": cfg["prior"], "rotor": rotor, "horizon_s": horizon},
    }  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, obj)
    pe = fit["prediction"]
    print(f"identified {len(res.params)} parameters from {len(fit['train_episodes'])} episodes "
          f"({res.n_samples} samples, window {res.window} x {demos.dt:.3g} s) -> {out}")  # fmt: skip
    worst = max(res.params, key=lambda k: res.stderr[k] / max(abs(res.params[k]), 1e-12))
    print(f"  largest relative stderr: {worst} = {res.params[worst]:.4g} +- {res.stderr[worst]:.2g}")
    where = "in-sample" if fit["in_sample"] else f"{len(fit['test_episodes'])} held-out episodes"
    print(f"  {pe['horizon_s']:.2g} s open-loop prediction RMS ({where}, {pe['n_rollouts']} rollouts): "
          f"pos {pe['pos_m']:.3g} m, vel {pe['vel_m_s']:.3g} m/s, att {pe['att_deg']:.3g} deg, rates {pe['rate_rad_s']:.3g} rad/s")  # fmt: skip
    return obj


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    return run_cli(lambda: run_identify(_compose(argv)))


if __name__ == "__main__":
    sys.exit(main())
