#!/usr/bin/env python
"""Sim-to-real discrepancy discovery: locate where the model and the recordings disagree,
name the physics that was left out, fit the augmented model and show the fit improve.

    python diagnose.py                                  # built-in demo: a concealed effect in the simulator
    python diagnose.py data.root=DIR out_dir=DIR        # any recordings in the heli_torch schema
    python diagnose.py data.root=DIR model.source=file model.params=PARAMS.json
    python diagnose.py data.root=DIR model.source=env env.id=ID [env.entry_point=MODULE:CLASS] [env.kwargs.KEY=VALUE]

Configuration: conf/diagnose.yaml (Hydra). Writes ``out_dir/report.json`` (schema:
heli_torch.discrepancy.REPORT_SCHEMA), ``report.md`` with figures, ``tensorboard/`` and
``augmented_model.json`` (heli_torch.discrepancy.load_augmented); with
``model.source=env`` also ``augmented_env.json``, the simulator plus the discovered
terms as a gymnasium env (heli_torch.discrepancy.augmented_env.AugmentedEnv).
"""

import os
from dataclasses import asdict
from pathlib import Path

import hydra
from omegaconf import DictConfig

HERE = Path(__file__).resolve().parent
os.environ.setdefault("HELI_TORCH_ROOT", str(HERE))

from heli_torch.workflows.config import register  # noqa: E402  (the schemas conf/*.yaml name)

register()


def run_diagnose(cfg: dict) -> dict:
    """The command body on a plain config dict (keys of conf/diagnose.yaml)."""
    from heli_torch.workflows.common import CommandError, prepare_out_dir
    from heli_torch.workflows.config import DiagnoseConfig, typed

    cfg = asdict(typed(DiagnoseConfig, cfg, "diagnose"))  # unknown keys and wrong types: one line, before torch loads
    import torch

    from heli_torch.discrepancy import SelectionOptions, discover, write_report
    from heli_torch.discrepancy.replay import EnvError
    from heli_torch.discrepancy.report import summary_lines
    model = cfg["model"]
    src = model["source"]  # one of identify, file, sim, env (DiagnoseModel checks it)
    sel = cfg["selection"] or {}
    known = set(vars(SelectionOptions()))
    if set(sel) - known:
        raise CommandError(f"selection: unknown option(s) {sorted(set(sel) - known)}; valid: {sorted(known)}")
    env_spec = None
    if src == "env":
        env_spec = dict(cfg["env"])
        if not env_spec.get("id"):
            raise CommandError("model.source=env needs env.id=ID (a gymnasium env of the project's conventions)")
    if src == "file" and not model.get("params"):
        raise CommandError("model.source=file needs model.params=PATH (a crude-parameter JSON)")
    out = prepare_out_dir(cfg["out_dir"], overwrite=bool(cfg["overwrite"]))
    root = cfg["data"]["root"]
    truth = None
    if root is None:
        from heli_torch.workflows.scenarios import make_recordings

        dm = cfg["demo"]
        effects = list(dm.get("effects") or [])
        flights = dm.get("flights", "excitation")
        print(f"demo: flying {dm['episodes']} {'missions' if flights == 'missions' else 'identification flights'}"
              + (f" + {dm['low_hover']} low hovers" if flights != "missions" else "")
              + f" in the simulator with concealed effect(s) {effects or 'none'} (seed {dm['seed']}) ...")  # fmt: skip
        try:
            rec = make_recordings(effects, seed=int(dm["seed"]), episodes=int(dm["episodes"]), duration_s=float(dm["duration_s"]),
                                  low_hover=int(dm["low_hover"]), flights=flights)  # fmt: skip
        except ValueError as e:
            raise CommandError(f"demo: {e}") from None
        states, actions, lengths, dt = rec.states, rec.actions, rec.lengths, rec.dt
        truth = effects
    else:
        from heli_torch.data import load_demos

        demos = load_demos(str(root))
        states, actions, lengths, dt = demos.state, demos.action, demos.lengths, demos.dt
    params = None
    if src == "file":
        from heli_torch.dynamics.identify import load_params

        params = load_params(Path(str(model["params"])).expanduser())
    elif src == "sim":
        from heli_torch.sim import SimConfig

        # the simulator with every effect off computes exactly the crude model with `base`
        params = dict(SimConfig.from_dict(model.get("sim") or {}).base)
    refit = model.get("refit")
    try:
        d = discover(states, actions, dt, lengths, baseline_params=params, holdout=float(cfg["holdout"]),
                     horizon_s=float(cfg["horizon_s"]), candidates=cfg["candidates"],
                     options=SelectionOptions(**sel), refit=None if refit is None else bool(refit), env=env_spec)  # fmt: skip
    except EnvError as e:
        raise CommandError(str(e)) from None
    except ValueError as e:
        raise CommandError(str(e)) from None
    d.extra["data"] = {"root": None if root is None else str(root), "demo_effects": truth,
                       "frames": int(torch.as_tensor(lengths).sum())}
    report = write_report(d, out, figures=bool(cfg["figures"]))
    print("\n".join(summary_lines(report)))
    if truth is not None:
        found = [f["effect"] for f in report["findings"]]
        print(f"demo truth: {truth or 'no effect'}; found: {found or 'nothing'}")
    if env_spec is not None:
        from heli_torch.discrepancy.augmented_env import register_augmented_env, write_augmented_env

        p = write_augmented_env(out / "augmented_env.json", env_spec, d.augmented)
        aug_id = str(cfg["augmented_env_id"] or f"{env_spec['id'].rsplit('-v', 1)[0]}-Augmented-v0")
        register_augmented_env(aug_id)
        report["augmented_env"] = {"path": str(p), "id": aug_id}
        if d.extra.get("env_deterministic") is False:
            print(f"note: env {env_spec['id']} is not deterministic (the same start replayed twice differs): its own noise adds to the residual")
        print(f"augmented simulation: {p}; fly it with  eval.py env.id={aug_id} "
              f"env.entry_point=heli_torch.discrepancy.augmented_env:AugmentedEnv +env.kwargs.spec={p}")
    print(f"report: {out / 'report.json'}, {out / 'report.md'}; augmented model: {out / 'augmented_model.json'}")
    return report


@hydra.main(config_path="conf", config_name="diagnose", version_base=None)
def main(cfg: DictConfig) -> None:
    from heli_torch.workflows.common import hydra_command

    hydra_command(cfg, run_diagnose, run_subdir="report")


if __name__ == "__main__":
    import sys

    from heli_torch.workflows.common import preflight

    if preflight(HERE / "conf", "diagnose", sys.argv[1:]):
        sys.exit(2)
    main()
