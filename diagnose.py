#!/usr/bin/env python
"""Sim-to-real discrepancy discovery: locate where the model and the recordings disagree,
name the physics that was left out, fit the augmented model and show the fit improve.

    python diagnose.py                                  # built-in demo: a concealed effect in the simulator
    python diagnose.py data.root=DIR out_dir=DIR        # any recordings in the heli_torch schema
    python diagnose.py data.root=DIR model.source=file model.params=PARAMS.json

Configuration: conf/diagnose.yaml (Hydra). Writes ``out_dir/report.json`` (schema:
heli_torch.discrepancy.REPORT_SCHEMA), ``report.md`` with figures, ``tensorboard/`` and
``augmented_model.json`` (heli_torch.discrepancy.load_augmented).
"""

import os
from pathlib import Path

import hydra
from omegaconf import DictConfig

HERE = Path(__file__).resolve().parent
os.environ.setdefault("HELI_TORCH_ROOT", str(HERE))


def run_diagnose(cfg: dict) -> dict:
    """The command body on a plain config dict (keys of conf/diagnose.yaml)."""
    import torch

    from heli_torch.discrepancy import SelectionOptions, discover, write_report
    from heli_torch.discrepancy.report import summary_lines
    from heli_torch.workflows.common import CommandError, prepare_out_dir

    out = prepare_out_dir(cfg["out_dir"], overwrite=bool(cfg.get("overwrite", False)))
    root = cfg["data"]["root"]
    truth = None
    if root is None:
        from heli_torch.discrepancy.scenarios import make_recordings

        dm = cfg["demo"]
        effects = list(dm.get("effects") or [])
        print(f"demo: flying {dm['episodes']} identification flights + {dm['low_hover']} low hovers in the simulator "
              f"with concealed effect(s) {effects or 'none'} (seed {dm['seed']}) ...")
        rec = make_recordings(effects, seed=int(dm["seed"]), episodes=int(dm["episodes"]),
                              duration_s=float(dm["duration_s"]), low_hover=int(dm["low_hover"]))
        states, actions, lengths, dt = rec.states, rec.actions, rec.lengths, rec.dt
        truth = effects
    else:
        from heli_torch.data import load_demos

        demos = load_demos(str(root))
        states, actions, lengths, dt = demos.state, demos.action, demos.lengths, demos.dt
    src = cfg["model"]["source"]
    params = None
    if src == "file":
        from heli_torch.dynamics.identify import load_params

        if not cfg["model"].get("params"):
            raise CommandError("model.source=file needs model.params=PATH (a crude-parameter JSON)")
        params = load_params(Path(str(cfg["model"]["params"])).expanduser())
    elif src == "sim":
        from heli_torch.sim import SimConfig

        # the simulator with every effect off computes exactly the crude model with `base`
        params = dict(SimConfig.from_dict(cfg["model"].get("sim") or {}).base)
    elif src != "identify":
        raise CommandError(f"model.source must be identify, file or sim; got {src!r}")
    sel = cfg.get("selection") or {}
    known = set(vars(SelectionOptions()))
    if set(sel) - known:
        raise CommandError(f"selection: unknown option(s) {sorted(set(sel) - known)}; valid: {sorted(known)}")
    try:
        d = discover(states, actions, dt, lengths, baseline_params=params, holdout=float(cfg["holdout"]),
                     horizon_s=float(cfg["horizon_s"]), candidates=cfg.get("candidates"),
                     options=SelectionOptions(**sel))
    except ValueError as e:
        raise CommandError(str(e)) from None
    d.extra["data"] = {"root": None if root is None else str(root), "demo_effects": truth,
                       "frames": int(torch.as_tensor(lengths).sum())}
    report = write_report(d, out, figures=bool(cfg.get("figures", True)))
    print("\n".join(summary_lines(report)))
    if truth is not None:
        found = [f["effect"] for f in report["findings"]]
        print(f"demo truth: {truth or 'no effect'}; found: {found or 'nothing'}")
    print(f"report: {out / 'report.json'}, {out / 'report.md'}; augmented model: {out / 'augmented_model.json'}")
    return report


@hydra.main(config_path="conf", config_name="diagnose", version_base=None)
def main(cfg: DictConfig) -> None:
    from heli_torch.workflows.common import hydra_command

    hydra_command(cfg, run_diagnose, run_subdir="report")


if __name__ == "__main__":
    main()
