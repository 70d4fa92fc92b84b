"""``train.py``: learn the intended trajectory from a demo dataset (paper sections 2-3).

Outputs in ``out_dir``::

    trajectory/      LeRobot dataset, one episode: observation.state, action (the learned
                     z_t), observation.bias (beta_t, acc_u..acc_r), observation.state_std
                     (posterior std of the 12-D state tangent); fps = demo fps x factor
    alignment.json   per demo: episode index, tau (hidden step of every frame), d
    noise.json       the learned noise standard deviations per block, and d
    summary.json     objective per iteration, timings, sizes, inputs
    local_models.*   the local models of section 4 (theta per hidden step, safetensors + JSON)
    checkpoint.pt    EM state after the last iteration (``resume=true`` continues from it)
    tb/              TensorBoard: objective, noise, alignment/path/bias figures
"""

from __future__ import annotations

import time
from dataclasses import fields
from pathlib import Path

import torch

from ..inference.priors import prior_from_dict
from ..inference.trajectory import TrajectoryLearningConfig
from .common import CommandError, prepare_out_dir, write_json

__all__ = ["run_train", "load_dynamics", "learning_config", "load_prior_sets", "resolve_priors"]

CHECKPOINT = "checkpoint.pt"


def learning_config(d: dict | None, priors: list | None, dtype: torch.dtype) -> TrajectoryLearningConfig:
    """:class:`TrajectoryLearningConfig` from a mapping; unknown keys raise, naming them."""
    d = dict(d or {})
    names = {f.name for f in fields(TrajectoryLearningConfig)} - {"priors", "dtype"}
    unknown = set(d) - names
    if unknown:
        raise CommandError(f"learning: unknown option(s) {sorted(unknown)}; valid: {sorted(names)}")
    for k, v in list(d.items()):
        if isinstance(v, list):
            d[k] = tuple(v)
    return TrajectoryLearningConfig(**d, priors=[prior_from_dict(p) for p in (priors or [])], dtype=dtype)


def load_dynamics(spec: dict, dtype: torch.dtype):
    """The learner's dynamics model f: ``{"params": path-or-null, "rotor": bool}``.
    ``params`` is a JSON file written by ``python -m heli_torch.identify`` (flat by
    name or under ``"params"``), or the ``augmented_model.json`` of ``diagnose.py``
    (crude model plus the discovered terms, when they need no hidden state); null
    uses the XCell defaults."""
    import json

    from ..dynamics import CrudeModel

    path = spec.get("params")
    if not path:
        return CrudeModel(None, rotor=bool(spec.get("rotor", False)), dtype=dtype)
    p = Path(path).expanduser()
    if not p.exists():
        raise CommandError(f"model.params: {p} does not exist (expected a JSON of crude-model parameters)")
    try:
        kind = json.loads(p.read_text()).get("kind")
    except (json.JSONDecodeError, AttributeError) as e:
        raise CommandError(f"model.params: {p} is not a JSON object ({e})") from None
    if kind == "heli_torch.augmented_model":
        from ..discrepancy.augmented import load_augmented

        model = load_augmented(p, dtype)
        if model.state_dim != 13:
            raise CommandError(
                f"model.params: {p} adds hidden states (state size {model.state_dim}); trajectory learning "
                "needs a 13-D model: rerun diagnose.py restricted to terms without hidden states"
            )
        return model
    from ..dynamics.identify import load_params

    return CrudeModel(load_params(p), rotor=bool(spec.get("rotor", False)), dtype=dtype)


def load_prior_sets(directory: str | Path) -> dict:
    """The named prior sets of ``conf/prior_sets/*.yaml``: ``{name: [prior dicts]}``."""
    import yaml

    return {p.stem: (yaml.safe_load(p.read_text()) or []) for p in sorted(Path(directory).glob("*.yaml"))}


def resolve_priors(spec, tasks: list[str], library: dict) -> list:
    """``"auto"``: the library entry named after the dataset's task (one task only),
    else none; a list: used as given; a string: that library entry."""
    if spec is None or spec == "none":
        return []
    if spec == "auto":
        return list(library.get(tasks[0], [])) if len(tasks) == 1 else []
    if isinstance(spec, str):
        if spec not in library:
            raise CommandError(f"priors: no prior set named {spec!r}; available: {sorted(library)} (conf/prior_sets/)")
        return list(library[spec])
    return list(spec)


def _make_default_demos(root: Path, ds: dict) -> None:
    from ..data.make_demos import make_demos

    print(f"train: no dataset.root given: flying {ds.get('n_demos', 5)} '{ds.get('maneuver', 'flip')}' demos into {root}")
    make_demos(
        maneuver=ds.get("maneuver", "flip"),
        n_demos=int(ds.get("n_demos", 5)),
        root=root,
        seed=int(ds.get("seed", 0)),
    )


def run_train(cfg: dict) -> dict:
    """Run trajectory learning as configured (see ``conf/train.yaml``); returns the summary."""
    from tqdm import tqdm

    from ..data import load_demos, write_trajectory
    from ..diagnostics.tensorboard import TrainingLogger
    from ..inference.em import learn_trajectory
    from ..inference.trajectory import initial_alignment
    from ..state import ACCEL_NAMES, TANGENT_NAMES

    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.get("dtype", "float64")]
    device = torch.device(cfg.get("device", "cpu"))
    if cfg.get("out_dir") is None:
        raise CommandError("out_dir: required")
    resume = bool(cfg.get("resume", False))
    learning_config(cfg.get("learning"), None, dtype)  # reject bad options before creating anything
    out = prepare_out_dir(cfg["out_dir"], bool(cfg.get("overwrite", False)), resume, CHECKPOINT)
    ds = dict(cfg.get("dataset") or {})
    root = ds.get("root")
    if root is None:
        root = out / "demos"
        if not (root / "meta" / "info.json").exists():
            _make_default_demos(root, ds)
    root = Path(root).expanduser().resolve()
    t0 = time.perf_counter()
    episodes = ds.get("episodes")
    demos = load_demos(root, repo_id=ds.get("repo_id"), episodes=None if episodes is None else [int(e) for e in episodes],
                       dtype=dtype, device=device)  # fmt: skip
    t_load = time.perf_counter() - t0
    tasks = sorted(set(demos.tasks))
    model = load_dynamics(dict(cfg.get("model") or {}), dtype).to(device)
    priors = resolve_priors(cfg.get("priors"), tasks, cfg.get("priors_library") or {})
    lcfg = learning_config(cfg.get("learning"), priors, dtype)

    ckpt_path = out / CHECKPOINT
    resume_state = None
    if resume and ckpt_path.exists():
        resume_state = torch.load(ckpt_path, map_location=device, weights_only=False)
        print(f"train: resuming from {ckpt_path} (iteration {resume_state['iteration'] + 1})")
    logger = TrainingLogger(out / "tb") if cfg.get("tensorboard", True) else None
    bar = tqdm(total=lcfg.max_iters, desc="EM", unit="it", disable=not cfg.get("progress", True))
    if resume_state is not None:
        bar.update(int(resume_state["iteration"]) + 1)

    def callback(it: int, rec: dict) -> None:
        bar.update(1)
        bar.set_postfix(objective=f"{rec['objective']:.1f}", tau_changed=rec["tau_changed"])
        if logger is not None:
            logger.log_iteration(it, rec)
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save(rec["checkpoint"], tmp)
        tmp.replace(ckpt_path)

    K = len(demos)
    t0 = time.perf_counter()
    learned = learn_trajectory(
        demos.state, demos.action, demos.lengths, demos.dt, model, lcfg, callback=callback, resume=resume_state
    )
    t_learn = time.perf_counter() - t0
    bar.close()

    fps = demos.fps * lcfg.factor
    if abs(fps - round(fps)) > 1e-6:
        raise CommandError(f"learned trajectory fps {fps} is not a whole number (demo fps {demos.fps} x factor {lcfg.factor})")
    write_trajectory(
        out / "trajectory",
        learned.state.detach().cpu(),
        learned.action.detach().cpu(),
        int(round(fps)),
        extra={
            "observation.bias": (learned.bias.detach().cpu(), list(ACCEL_NAMES)),
            "observation.state_std": (learned.state_std.detach().cpu(), [f"std_{n}" for n in TANGENT_NAMES]),
        },
        task=tasks[0] if len(tasks) == 1 else "learned",
        overwrite=True,
    )
    local = None
    lm_cfg = cfg.get("local_models")
    from ..dynamics import CrudeModel

    if lm_cfg and not isinstance(model, CrudeModel):
        print(f"train: local models are fitted in the crude model's form; skipped for {type(model).__name__}")
        lm_cfg = None
    if lm_cfg is not None and lm_cfg is not False:
        from ..models.local import LocalModelConfig, fit_local_models, save_local_models

        t0 = time.perf_counter()
        local = fit_local_models(
            demos.state, demos.action, demos.lengths, learned.tau.clamp(min=0), demos.dt, learned.dt,
            learned.state.shape[0], model, LocalModelConfig(**dict(lm_cfg)),
        )  # fmt: skip
        save_local_models(out / "local_models", local)
        t_local = time.perf_counter() - t0
    d = learned.log_d.exp()
    write_json(
        out / "alignment.json",
        {
            "hidden_fps": fps,
            "demos": [
                {
                    "episode_index": demos.episode_index[k],
                    "task": demos.tasks[k],
                    "length": int(demos.lengths[k]),
                    "tau": learned.tau[k, : int(demos.lengths[k])],
                    "d": d[k],
                }
                for k in range(K)
            ],
        },
    )
    write_json(out / "noise.json", {"std": learned.noise, "d": d, "step_sizes": list(range(1, lcfg.max_step + 1))})
    summary = {
        "dataset": str(root),
        "episodes": demos.episode_index,
        "tasks": tasks,
        "n_demos": K,
        "demo_lengths": demos.lengths,
        "demo_fps": demos.fps,
        "hidden_steps": int(learned.state.shape[0]),
        "hidden_fps": fps,
        "iterations": len(learned.objective),
        "objective": learned.objective,
        "history": learned.history,
        "timings_s": {"load": t_load, "learn": t_learn, **learned.timings, **({"local_models": t_local} if local is not None else {})},
        "local_models": None if local is None else {"sigma_s": local.sigma_s, "ridge": local.ridge, "steps": int(local.theta.shape[0])},
        "model": {"params": (cfg.get("model") or {}).get("params"), "kind": type(model).__name__,
                  "names": list(getattr(model, "param_names", ()))},
        "priors": priors,
        "device": str(device),
        "dtype": str(dtype),
    }
    write_json(out / "summary.json", summary)
    if logger is not None:
        tau0 = initial_alignment(demos.lengths, learned.state.shape[0], demos.state.shape[1])
        logger.log_final(demos, learned, tau0)
        logger.close()
    print(f"train: learned {learned.state.shape[0]} hidden steps from {K} demos in {t_learn:.1f} s ({len(learned.objective)} EM iterations)")
    print(f"train: outputs in {out} (trajectory/, alignment.json, noise.json, summary.json)")
    if logger is not None:
        print(f"train: TensorBoard logs: tensorboard --logdir {out / 'tb'}")
    return summary
