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

__all__ = ["run_train", "load_dynamics", "select_model", "control_model", "learning_config", "load_prior_sets", "resolve_priors"]

CHECKPOINT = "checkpoint.pt"
# the project's default crude model: identified on 20 x 60 s excitation flights of its simulator
DEFAULT_PARAMS = Path(__file__).resolve().parents[2] / "conf" / "identified" / "sim_crude.json"


def _print_model(rep: dict) -> None:
    p = rep["prediction_1s"]
    alt = ", ".join(f"{k} {c['prediction_1s']['pos_m']:.2f} m / {c['prediction_1s']['vel_m_s']:.2f} m/s"
                    for k, c in rep["candidates"].items() if k != rep["chosen"])  # fmt: skip
    print(f"train: model for learning: {rep['chosen']} ({rep['source']}): held-out 1 s prediction on {rep['held_out']}: pos {p['pos_m']:.2f} m, "
          f"vel {p['vel_m_s']:.2f} m/s, att {p['att_deg']:.1f} deg, rates {p['rate_rad_s']:.2f} rad/s" + (f" (other: {alt})" if alt else ""))
    rule = (rep.get("control") or {}).get("rule")
    if rule:
        print(f"train: model.params=auto: {rule}")
    if rep.get("warning"):
        print(f"train: warning: {rep['warning']}")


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


def load_dynamics(spec: dict, dtype: torch.dtype, hidden_states: bool = False):
    """The learner's dynamics model f: ``{"params": path-or-null, "rotor": bool}``.
    ``params`` is a JSON file written by ``python -m heli_torch.workflows.identify`` (flat by
    name or under ``"params"``), or the ``augmented_model.json`` of ``diagnose.py``
    (crude model plus the discovered terms; for trajectory learning only those with no
    hidden state, ``hidden_states=True``: any, for the controller, which observes them);
    null uses the XCell defaults."""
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
    if kind == "heli_torch.residual_model":
        from ..dynamics.residual import load_residual

        try:
            return load_residual(p, dtype)
        except ValueError as e:
            raise CommandError(f"model.params: {e}") from None
    if kind == "heli_torch.augmented_model":
        from ..discrepancy.augmented import load_augmented

        model = load_augmented(p, dtype)
        if model.state_dim != 13 and not hidden_states:
            raise CommandError(
                f"model.params: {p} adds hidden states (state size {model.state_dim}); trajectory learning "
                "needs a 13-D model: rerun diagnose.py restricted to terms without hidden states (eval.py flies it)"
            )
        return model
    from ..dynamics.identify import load_params

    return CrudeModel(load_params(p), rotor=bool(spec.get("rotor", False)), dtype=dtype)


def _prediction(model, states, actions, dt: float, lengths) -> dict:
    """Open-loop 1 s prediction error (RMS at the horizon) of ``model`` on recorded flights."""
    from ..dynamics.prediction import multistep_prediction_error

    p = multistep_prediction_error(model, states, actions, dt, 1.0, lengths)
    return {k: p[k] for k in ("pos_m", "vel_m_s", "att_deg", "rate_rad_s", "n_rollouts")}


def _ratio(a: dict, b: dict) -> float:
    """Geometric mean over position, velocity, attitude and rates of ``a / b`` (1 s errors)."""
    import math

    from ..dynamics.prediction import log_mean_error

    return math.exp(log_mean_error(a) - log_mean_error(b))


def select_model(spec: dict, demos, dtype: torch.dtype, default_params: str | Path | None = None, warn_ratio: float = 3.0):
    """The dynamics model f that trajectory learning uses, and a report of how well it
    predicts the demos: ``(model, report)``.

    ``spec["params"]``:

    * ``"auto"``: the crude model identified by least squares
      (:func:`heli_torch.dynamics.identify.fit_and_score`) on the demos themselves, or on
      identification flights ``spec["ident_root"]`` when given, is compared with the
      project's default model (``default_params``, identified on this project's
      simulator's excitation flights) by their held-out open-loop 1 s prediction error on
      the demos (the last ``round(0.2 K)`` demos, or the last 20 % of a single one, held
      out of the fit).

      The one that predicts better is the model trajectory learning uses (it asks of f only
      how the demos moved under their own controls). The controller's model
      (``report["control"]``: the local models' prior and eval.py's crude rows) is chosen
      apart when the model was identified on the demos: the default is kept unless it
      predicts the demos ``warn_ratio`` times worse than the identified one (the point at
      which a given model is reported as predicting badly). Demos are closed-loop
      flights: the pilot's controls answer the disturbances, so least squares on them
      mixes the control gains with the damping, and the 1 s prediction under the recorded
      controls cannot tell, as the held-out demos are flown the same way. On our own
      simulator's demos the identified roll and yaw control gains come out 1.9-6.7x low
      and the roll and yaw damping 1.6-13x low (the roll gain 7-19 standard errors off);
      that model predicts those demos 1.3-1.9x better than the default, and the
      controller built on it flies the roll and the tic-toc 2.0x worse with local models
      (3.7x and 2.6x with the crude model alone; README "The model"). A model that
      predicts 3x worse is another helicopter's (../shared/foreign: 11x, 39 % off in rate
      damping and control gains): there the controller uses the demos' own model.
      Identified on identification flights (``ident_root``), the better predictor serves
      both.
    * a path (``python -m heli_torch.workflows.identify`` output, or diagnose.py's
      ``augmented_model.json``), or null (the XCell defaults): that model, used as
      given; it is still compared with one identified on the demos, and when it
      predicts them ``warn_ratio`` times worse (geometric mean of the position,
      velocity, attitude and rate errors) the report says so (``report["warning"]``).

    The report: ``{"params", "chosen", "prediction_1s" (of the chosen), "candidates"
    {name: {"prediction_1s", ...}}, "identified_params", "control" {"chosen", "source",
    "rule"}, "warning"}``; :func:`control_model` loads the controller's model.
    """
    from ..dynamics.identify import fit_and_score

    spec = dict(spec)
    params = spec.get("params")
    rotor = bool(spec.get("rotor", False))
    states = demos.state
    if rotor:
        if demos.rotor_speed is None:
            raise CommandError("model.rotor=true needs the demos' rotor speed (observation.rotor_speed); this dataset has none")
        states = torch.cat((states, demos.rotor_speed[..., None].to(states)), -1)
    ident_root = spec.get("ident_root")
    if ident_root is not None and params != "auto":
        raise CommandError(f"model.ident_root is used by model.params=auto only (model.params is {params!r})")
    # the model identified on the demos (or on the identification flights)
    if ident_root is not None:
        from ..data import load_demos

        ident = load_demos(Path(ident_root).expanduser(), dtype=dtype, device=states.device)
        istates = ident.state
        if rotor:
            if ident.rotor_speed is None:
                raise CommandError(f"model.rotor=true needs observation.rotor_speed in model.ident_root {ident_root}")
            istates = torch.cat((istates, ident.rotor_speed[..., None].to(istates)), -1)
        res, _ = fit_and_score(istates, ident.action, ident.dt, ident.lengths, rotor=rotor)
        test = slice(None)  # independent flights: every demo is held out
        source = f"identified on {ident_root}"
    else:
        res, fit = fit_and_score(states, demos.action, demos.dt, demos.lengths, rotor=rotor)
        test = fit["test_episodes"] if not fit["in_sample"] else slice(None)
        source = "identified on the demos"
    K = states.shape[0]
    if K >= 2:
        sel = torch.arange(K)[test]
        held = (states[sel], demos.action[sel], demos.dt, demos.lengths[sel])
    else:  # one demo: score on its held-out tail (fit_and_score fitted the rest)
        n = int(demos.lengths[0])
        cut = int(round(0.8 * n))
        held = (states[:, cut:n], demos.action[:, cut:n], demos.dt, torch.tensor([n - cut]))
    identified = res.model.to(dtype=dtype, device=states.device)
    cands = {"identified": {"model": identified, "source": source}}
    if params == "auto":
        if default_params is not None and Path(default_params).exists():
            cands["default"] = {"model": load_dynamics({"params": str(default_params), "rotor": rotor}, dtype).to(states.device),
                                "source": str(default_params)}  # fmt: skip
    else:
        cands["given"] = {"model": load_dynamics(spec, dtype).to(states.device), "source": str(params) if params else "XCell defaults"}
    for c in cands.values():
        c["prediction_1s"] = _prediction(c["model"], *held)
    # the learning model: the better predictor of the demos (trajectory learning asks of f
    # only how the demos moved under their own controls)
    chosen = min(cands, key=lambda k: _ratio(cands[k]["prediction_1s"], cands["identified"]["prediction_1s"])) if params == "auto" else "given"
    # the controller's model: how the helicopter answers controls it has not been given
    control, rule = chosen, None
    if params == "auto" and ident_root is None and "default" in cands:  # closed-loop demos: the default unless it is another helicopter's
        r = _ratio(cands["default"]["prediction_1s"], cands["identified"]["prediction_1s"])
        control = "identified" if r >= warn_ratio else "default"
        why = (f"the identified one (>= {warn_ratio:g}x: another helicopter)" if r >= warn_ratio
               else f"the default (< {warn_ratio:g}x: least squares on closed-loop demos biases the control gains)")
        rule = f"the default model predicts the demos {r:.2f}x worse than the one identified on them; the controller flies {why}"
    report = {
        "params": params,
        "chosen": chosen,
        "source": cands[chosen]["source"],
        "prediction_1s": cands[chosen]["prediction_1s"],
        "held_out": "every demo" if ident_root is not None else ("demos " + str(list(torch.arange(K)[test].tolist())) if K >= 2 else "the last 20 % of the demo"),
        "candidates": {k: {"source": c["source"], "prediction_1s": c["prediction_1s"]} for k, c in cands.items()},
        "identified_params": res.params,
        "identified_stderr": res.stderr,
        "control": {"chosen": control, "source": cands[control]["source"], "rule": rule},
        "warning": None,
    }
    if chosen == "given":
        r = _ratio(cands["given"]["prediction_1s"], cands["identified"]["prediction_1s"])
        report["ratio_to_identified"] = r
        if r >= warn_ratio:
            a, b = cands["given"]["prediction_1s"], cands["identified"]["prediction_1s"]
            report["warning"] = (
                f"model.params={params} predicts these demos {r:.1f}x worse over 1 s than a crude model identified on them "
                f"(pos {a['pos_m']:.2f} vs {b['pos_m']:.2f} m, vel {a['vel_m_s']:.2f} vs {b['vel_m_s']:.2f} m/s, "
                f"att {a['att_deg']:.1f} vs {b['att_deg']:.1f} deg): use model.params=auto"
            )
    return cands[chosen]["model"], report


def control_model(report: dict, learning_model, dtype: torch.dtype):
    """The controller's crude model that :func:`select_model`'s report names
    (``report["control"]``): the learning model itself, or else the default model. They
    differ in one case only: the learning model identified on closed-loop demos that
    the default predicts less than 3x worse (a controller choosing the identified model
    needs the default 3x worse, and then learning has chosen the identified one too)."""
    ctl = report.get("control") or {}
    if ctl.get("chosen", report["chosen"]) == report["chosen"]:
        return learning_model
    return load_dynamics({"params": ctl["source"]}, dtype).to(learning_model.theta.device)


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


POOR_FIT = 2.0  # a demo whose residuals are this many times the median demo's is reported as poorly flown


def _demo_report(demos, learned) -> list[dict]:
    """Per demo: its fit to the learned trajectory (:func:`heli_torch.inference.trajectory.demo_fit`),
    ``fit_ratio``: the worst, over position, velocity, attitude and rates, of its RMS
    residual over the median demo's (``worst_fit`` names which; position without its
    drift, so that a demo that wandered off is not excused by its drift), its learned
    noise scale, and ``poor`` when the ratio is at least :data:`POOR_FIT`; poorly fitting
    demos are printed.

    The worst ratio, not an average: a badly flown demo is usually bad in one respect. On
    the hard-family loop (benchmarks/bench_trajectory.py data) one demo flew the loop 11.6 m
    RMS wide: 2.3x the median position residual, but gentler (0.6x the median rates), so a
    geometric mean over the four rated it 1.12, a normal demo; learning without it
    (dataset.keep_best=4) took the learned loop from 3.16 to 1.80 m of the intended one."""
    import statistics

    keys = ("pos_without_drift_m", "vel_m_s", "att_deg", "rate_rad_s")
    fits = [dict(f) for f in learned.demo_fit]
    med = {k: statistics.median(f[k] for f in fits) for k in keys}
    for k, f in enumerate(fits):
        f["episode_index"] = demos.episode_index[k]
        ratios = {q: max(f[q], 1e-12) / max(med[q], 1e-12) for q in keys}
        f["worst_fit"] = max(ratios, key=ratios.get)
        f["fit_ratio"] = ratios[f["worst_fit"]]
        f["noise_scale"] = float(learned.demo_scale[k]) if learned.demo_scale is not None else 1.0
        f["poor"] = f["fit_ratio"] >= POOR_FIT
        if f["poor"]:
            print(f"train: episode {f['episode_index']} fits {f['fit_ratio']:.1f}x worse than the median demo in {f['worst_fit']} (pos {f['pos_without_drift_m']:.2f} m, "
                  f"vel {f['vel_m_s']:.2f} m/s, att {f['att_deg']:.1f} deg): badly flown, crashed or aborted? "
                  "learning.demo_noise=per_demo trusts it less, dataset.keep_best=N leaves the worst out")  # fmt: skip
    return fits


def _make_default_demos(root: Path, ds) -> None:
    from .make_demos import make_demos

    print(f"train: no dataset.root given: flying {ds.n_demos} '{ds.maneuver}' demos into {root}")
    make_demos(maneuver=ds.maneuver, n_demos=ds.n_demos, root=root, seed=ds.seed)


def _local_model_config(d: dict | None):
    """:class:`~heli_torch.models.local.LocalModelConfig` from ``local_models`` (null: no
    local models); unknown keys raise, naming them."""
    if d is None:
        return None
    from dataclasses import fields

    from ..models.local import LocalModelConfig

    names = {f.name for f in fields(LocalModelConfig)}
    unknown = set(d) - names
    if unknown:
        raise CommandError(f"local_models: unknown option(s) {sorted(unknown)}; valid: {sorted(names)}")
    return LocalModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _native_report() -> dict:
    """The native layer as this run used it: mode, build target, the kernels' thread
    count (``threads_fixed``: set, else up to it) and the smoother's picks of one or two
    threads per problem (timed calls on each, the estimates in us per step)."""
    from .. import native
    from ..inference import _kalman_native

    return {"mode": native.mode(), "target": native.target(), "threads": native.threads(),
            "threads_fixed": native.threads_fixed(), "smoother_threads": _kalman_native.chooser.report()}  # fmt: skip


# --------------------------------------------------------------------------- model.learn=true (issue 13)


def learnable_model(model, lcfg: TrajectoryLearningConfig, demos, residual: int = 0):
    """``model.learn=true``: a trainable crude model started from least squares on the
    demos (heli_torch.dynamics.identify, the fit ``python -m heli_torch.identify`` makes),
    which trajectory learning first fits to the demos by maximum likelihood, each demo a
    flight with its recorded controls (``learn_model``: heli_torch.inference.model_learning),
    and then uses. The selected model is only checked to be a crude model: least squares on
    the same demos is the better start for the likelihood's ascent, whichever model
    ``model.params`` selected (its 1 s prediction stays in the summary's model report).
    ``residual = H > 0``: the crude model plus a neural residual of H hidden units
    (:class:`~heli_torch.dynamics.residual.NeuralResidualModel`, zero at the start,
    standardised on the demos), learned with the crude parameters."""
    from dataclasses import replace

    from ..dynamics import CrudeModel
    from ..dynamics.identify import identify

    if type(model) is not CrudeModel:
        raise CommandError(f"model.learn=true learns the crude model's parameters; the selected model is a {type(model).__name__}")
    if int(demos.lengths.min()) < 3:
        raise CommandError(f"model.learn=true needs demos of at least 3 frames, got lengths {demos.lengths.tolist()}")
    start = identify(demos.state, demos.action, demos.dt, demos.lengths).params
    if residual:
        from ..dynamics.residual import NeuralResidualModel

        dev = model.theta.device
        learnable = NeuralResidualModel(start, hidden=residual, dtype=model.theta.dtype)
        learnable.standardize(demos.state.to(model.theta.dtype).cpu(), demos.action.to(model.theta.dtype).cpu(), demos.dt, demos.lengths.cpu())
        return learnable.to(dev), replace(lcfg, learn_model=True)
    learnable = CrudeModel(start, omega0=model.omega0, learnable=True, dtype=model.theta.dtype)
    return learnable.to(model.theta.device), replace(lcfg, learn_model=True)


def write_learned_model(out: Path, model, model_report: dict, demos, learned, summary: dict, root: Path) -> None:
    """``out/model.json`` in identify's format with the learned parameters (it replaces
    the identified model's), and the model objective before and after learning, with the
    learned model's 1 s prediction on the demos, in ``summary.json["model"]["learned"]``."""
    pred = _prediction(model, demos.state, demos.action, demos.dt, demos.lengths)
    params = {k: float(v) for k, v in model.params.items()}
    summary["model"]["learned"] = {"params": params, "started_from": "least squares on the demos", "objective": learned.model_objective,
                                   "prediction_1s_all_demos": pred}  # fmt: skip
    summary["model"]["used"] = summary["model"]["learning_used"] = "model.json"
    summary["model"]["control"] = {"chosen": "learned", "source": "model.json", "rule": "model.learn=true: the learned model is the controller's too"}
    obj = learned.model_objective or {}
    kept = obj.get("kept_iteration")
    if kept is not None:
        sc = obj["prediction_score"]
        what = (f"the least-squares start: every iterate of the likelihood's ascent predicted the demos more than {obj['score_tol']:.0%} worse over 1 s"
                if kept == 0 else f"iteration {kept} of {obj['iterations']}")  # fmt: skip
        summary["model"]["learned"]["kept"] = what
        print(f"train: model.learn kept {what} (1 s prediction score {sc[kept]:.3f}, start {sc[0]:.3f}, last {sc[-1]:.3f}; "
              f"log geometric-mean error, lower is better; learning.model_select=likelihood keeps the last)")  # fmt: skip
    fit = {"prediction": pred, "held_out": "none (in-sample: every demo)", "objective": learned.model_objective}
    source = "learned from the demos as flights (model.learn=true, maximum likelihood), from least squares on the demos"
    from ..dynamics.residual import NeuralResidualModel

    if isinstance(model, NeuralResidualModel):  # model.residual=H: its own kind, with the weights
        summary["model"]["learned"]["residual_hidden_units"] = model.hidden
        write_json(out / "summary.json", summary)
        model.save(out / "model.json", {"fit": fit, "dataset": {"root": str(root), "source": source + ", with a neural residual"}})
        return
    write_json(out / "summary.json", summary)
    write_json(out / "model.json", {"params": params, "fit": fit, "dataset": {"root": str(root), "source": source}})


def run_train(cfg: dict) -> dict:
    """Run trajectory learning as configured (see ``conf/train.yaml``); returns the summary."""
    from tqdm import tqdm

    from ..data import load_demos, write_trajectory
    from ..diagnostics.tensorboard import TrainingLogger
    from ..inference.em import learn_trajectory
    from ..inference.trajectory import initial_alignment
    from ..state import ACCEL_NAMES, TANGENT_NAMES

    from dataclasses import asdict

    from .config import TrainConfig, typed

    c = typed(TrainConfig, cfg, "train")
    dtypes = {"float64": torch.float64, "float32": torch.float32}
    if c.dtype not in dtypes:
        raise CommandError(f"dtype must be float64 or float32, got {c.dtype!r}")
    dtype = dtypes[c.dtype]
    try:
        device = torch.device(c.device)
    except RuntimeError as e:
        raise CommandError(f"device: {e}") from None
    if c.out_dir is None:
        raise CommandError("out_dir: required")
    ds = c.dataset
    if ds.keep_best is not None and ds.keep_best < 1:
        raise CommandError(f"dataset.keep_best must be null or a positive number of demos, got {ds.keep_best!r}")
    if ds.keep_best is not None and c.resume:
        raise CommandError("dataset.keep_best and resume=true do not go together (the checkpoint holds the second run's demos)")
    if c.model.rotor:
        # (it used to go on, and with rotor-speed demos end in an IndexError in the first
        # bias prediction: the 14-state model was handed 13-state hidden states)
        raise CommandError("model.rotor=true: trajectory learning's hidden state is the 13-state crude model's and carries no "
                           "rotor speed; the 14-state rotor-speed model is identified and flown from a learned trajectory by "
                           "heli_torch.workflows.autorotation (benchmarks/bench_autorotation.py). Leave model.rotor=false")
    learning_config(c.learning, None, dtype)  # reject bad options before creating anything
    lm_cfg = _local_model_config(c.local_models)
    out = prepare_out_dir(c.out_dir, c.overwrite, c.resume, CHECKPOINT)
    root = ds.root
    if root is None:
        root = out / "demos"
        if not (root / "meta" / "info.json").exists():
            _make_default_demos(root, ds)
    root = Path(root).expanduser().resolve()
    t0 = time.perf_counter()
    demos = load_demos(root, repo_id=ds.repo_id, episodes=ds.episodes, dtype=dtype, device=device)
    t_load = time.perf_counter() - t0
    tasks = sorted(set(demos.tasks))
    if ds.keep_best is not None and ds.keep_best >= len(demos):
        raise CommandError(f"dataset.keep_best={ds.keep_best} leaves nothing out of {len(demos)} demos; "
                           f"give fewer than {len(demos)} or null")  # fmt: skip
    t0 = time.perf_counter()
    model_spec = asdict(c.model)
    learn_model = model_spec.pop("learn")  # model.learn (issue 13), see learnable_model
    residual = int(model_spec.pop("residual"))
    if residual < 0 or (residual and not learn_model):
        raise CommandError(f"model.residual={residual}: a neural residual of H > 0 units is learned with model.learn=true; "
                           "give model.learn=true model.residual=H, or model.residual=0")  # fmt: skip
    model, model_report = select_model(model_spec, demos, dtype, DEFAULT_PARAMS)
    model = model.to(device)
    ctl_model = control_model(model_report, model, dtype)  # the local models' prior and eval.py's crude rows
    t_model = time.perf_counter() - t0
    _print_model(model_report)
    priors = resolve_priors(c.priors, tasks, c.priors_library)
    lcfg = learning_config(c.learning, priors, dtype)
    resume = c.resume
    if learn_model:
        model, lcfg = learnable_model(model, lcfg, demos, residual)

    ckpt_path = out / CHECKPOINT
    resume_state = None
    if resume and ckpt_path.exists():
        resume_state = torch.load(ckpt_path, map_location=device, weights_only=False)
        print(f"train: resuming from {ckpt_path} (iteration {resume_state['iteration'] + 1})")
    logger = TrainingLogger(out / "tb") if c.tensorboard else None
    bar = tqdm(total=lcfg.max_iters, desc="EM", unit="it", disable=not c.progress)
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

    keep_best = ds.keep_best
    t0 = time.perf_counter()
    learned = learn_trajectory(
        demos.state, demos.action, demos.lengths, demos.dt, model, lcfg, callback=callback, resume=resume_state
    )
    fits = _demo_report(demos, learned)
    dropped = []
    if keep_best is not None:  # fewer than the demos (refused above otherwise)
        # the paper learned from the pilot's best 5 of 10: rank by fit, learn again from the best
        order = sorted(range(len(demos)), key=lambda k: fits[k]["fit_ratio"])
        keep = sorted(order[:keep_best])
        dropped = [fits[k] for k in order[keep_best:]]
        print(f"train: keeping the {keep_best} best-fitting demos; leaving out episodes {[f['episode_index'] for f in dropped]}")
        demos = demos.select(keep)
        bar.reset()
        learned = learn_trajectory(demos.state, demos.action, demos.lengths, demos.dt, model, lcfg, callback=callback)
        fits = _demo_report(demos, learned)
    t_learn = time.perf_counter() - t0
    bar.close()
    redone = [h["iteration"] for h in learned.history if "smoother_fallback" in h]
    if redone:
        print(f"train: the parallel smoother lost positive definiteness in EM iterations {redone} ({lcfg.dtype}); "
              "those E-steps were redone by the information smoother (summary.json history: smoother_fallback)")
    K = len(demos)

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
    from ..dynamics import CrudeModel

    lm_model = model if learn_model else ctl_model  # model.learn=true: the learned model is the controller's too
    if lm_cfg is not None and not isinstance(lm_model, CrudeModel):
        print(f"train: local models are fitted in the crude model's form; skipped for {type(lm_model).__name__}")
        lm_cfg = None
    if lm_cfg is not None:
        from ..models.local import fit_local_models, save_local_models

        t0 = time.perf_counter()
        local = fit_local_models(
            demos.state, demos.action, demos.lengths, learned.tau.clamp(min=0), demos.dt, learned.dt,
            learned.state.shape[0], lm_model, lm_cfg,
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
    files = {"identified": "model.json", "default": str(DEFAULT_PARAMS),
             "given": str(Path(c.model.params).expanduser().resolve()) if c.model.params else None}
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
        "demos": fits,
        "left_out": dropped,
        "objective": learned.objective,
        "history": learned.history,
        "timings_s": {"load": t_load, "model_selection": t_model, "learn": t_learn, **learned.timings, **({"local_models": t_local} if local is not None else {})},
        "local_models": None if local is None else {"sigma_s": local.sigma_s, "ridge": local.ridge, "steps": int(local.theta.shape[0])},
        "model": {**model_report, "kind": type(model).__name__, "names": list(getattr(model, "param_names", ())),
                  # the parameter files of the models used: "used" the controller's (eval.py flies the crude
                  # rows with it, the local models' prior), "learning_used" trajectory learning's; model.json is
                  # in out_dir; a given file by its absolute path (eval.py resolves a relative one against out_dir)
                  "used": files.get(model_report["control"]["chosen"]), "learning_used": files.get(model_report["chosen"])},
        "priors": priors,
        "device": str(device),
        "dtype": str(dtype),
        "native": _native_report(),
    }
    write_json(out / "summary.json", summary)
    if model_report["chosen"] == "identified":  # (and whenever the controller's is: control_model)
        # the identified model, in identify's format (train.py model.params=OUT/model.json)
        write_json(out / "model.json", {"params": model_report["identified_params"], "stderr": model_report["identified_stderr"],
                                        "fit": {"prediction": model_report["prediction_1s"], "held_out": model_report["held_out"]},
                                        "dataset": {"root": str(root), "source": model_report["source"]}})  # fmt: skip
    if learn_model:
        write_learned_model(out, model, model_report, demos, learned, summary, root)
    if logger is not None:
        t0 = time.perf_counter()
        tau0 = initial_alignment(demos.lengths, learned.state.shape[0], demos.state.shape[1])
        logger.log_final(demos, learned, tau0)
        logger.close()
        print(f"train: TensorBoard figures in {time.perf_counter() - t0:.1f} s")
    print(f"train: learned {learned.state.shape[0]} hidden steps from {K} demos in {t_learn:.1f} s ({len(learned.objective)} EM iterations)")
    print(f"train: outputs in {out} (trajectory/, alignment.json, noise.json, summary.json)")
    if logger is not None:
        print(f"train: TensorBoard logs: tensorboard --logdir {out / 'tb'}")
    return summary
