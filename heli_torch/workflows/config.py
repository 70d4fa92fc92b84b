"""Typed configurations of the commands: the one place their options and defaults live.

Each command's options are a dataclass here (its schema); ``conf/<command>.yaml`` lists
the same keys with comments for the user, and ``tests/test_config.py`` checks that the
two agree, so a default cannot drift between the YAML and the code. Hydra validates a
command line against the schema before the command runs (conf/<command>.yaml starts
with ``defaults: [<command>_schema, _self_]``; the schemas are registered by
:func:`register`), and :func:`typed` does the same for a plain dict (tests, other
commands): an unknown or misspelled key, or a value of the wrong type, is a one-line
:class:`~heli_torch.workflows.common.CommandError` naming it.

Values that a library dataclass validates itself (``learning``: the fields of
:class:`heli_torch.inference.trajectory.TrajectoryLearningConfig`; ``local_models``:
:class:`heli_torch.models.local.LocalModelConfig`) stay mappings here and are checked
by those classes at load, before anything is written.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from .common import CommandError

__all__ = ["TrainConfig", "DatasetOptions", "ModelOptions", "EvalConfig", "AutorotationConfig", "DiagnoseConfig", "typed", "register", "SCHEMAS"]


@dataclass
class DatasetOptions:
    """``dataset.*`` of train.py."""

    root: Optional[str] = None  # a LeRobot demo dataset in the heli_torch schema; null = fly demos first
    repo_id: Optional[str] = None  # default: the name of the root folder
    episodes: Optional[List[int]] = None  # episode indices to learn from; null = all
    keep_best: Optional[int] = None  # learn, rank the demos by fit, learn again from the best N
    maneuver: str = "flip"  # for the built-in default dataset (root: null)
    n_demos: int = 5
    seed: int = 0


@dataclass
class ModelOptions:
    """``model.*`` of train.py (see :func:`heli_torch.workflows.train.select_model`)."""

    params: Optional[str] = "auto"  # auto | a parameter JSON | null (XCell defaults)
    ident_root: Optional[str] = None  # identification flights for params=auto
    rotor: bool = False  # true is refused (trajectory learning is 13-state); the rotor-speed model: heli_torch.workflows.autorotation
    learn: bool = False  # learn the crude model's parameters from the demos as flights, then the trajectory (README "Model learning")
    residual: int = 0  # with learn: H > 0 adds a neural residual (13 -> H -> 6) learned with them (heli_torch.dynamics.residual)


@dataclass
class TrainConfig:
    """The options of ``train.py`` (conf/train.yaml)."""

    dataset: DatasetOptions = field(default_factory=DatasetOptions)
    out_dir: Optional[str] = None  # null = the Hydra run dir
    overwrite: bool = False
    resume: bool = False
    model: ModelOptions = field(default_factory=ModelOptions)
    priors: Any = "auto"  # auto | a prior set's name | a list of prior dicts
    priors_library: Dict[str, Any] = field(default_factory=dict)  # filled in by train.py from conf/prior_sets
    learning: Dict[str, Any] = field(default_factory=dict)  # TrajectoryLearningConfig fields
    local_models: Optional[Dict[str, Any]] = field(default_factory=lambda: {"sigma_s": 1.0, "ridge": 300.0})
    dtype: str = "float64"  # float64 | float32
    device: str = "cpu"
    threads: Optional[int] = 1
    native_threads: Optional[int] = None  # the native kernels' threads; null = up to the CPUs this process may use (picked per call)
    tensorboard: bool = True
    progress: bool = True


@dataclass
class EnvOptions:
    """``env.*``: a gymnasium env of the project's conventions (eval.py flies it,
    diagnose.py model.source=env replays recordings in it)."""

    id: Optional[str] = "HeliTorch-v0"
    entry_point: Optional[str] = None  # MODULE:CLASS to register id on the fly
    kwargs: Dict[str, Any] = field(default_factory=dict)  # for gymnasium.make: only what is given (HeliTorch-v0 gets its dt default)


CONTROL_WEIGHTS = {"pos": 1.0, "vel": 0.3, "att": 5.0, "rate": 0.3, "control": 0.5, "control_rate": 2.0}


@dataclass
class ControlOptions:
    """``control.*`` of eval.py: the receding-horizon DDP controller (paper section 5.3).
    The one source of these defaults: :func:`heli_torch.workflows.evaluate.make_controller`
    fills what a caller's (untyped) dict leaves out from here."""

    dt: float = 0.05  # re-solve period (s): 20 Hz
    horizon: int = 40  # steps of dt: 2 s
    iters_per_step: int = 1
    weights: Dict[str, float] = field(default_factory=lambda: dict(CONTROL_WEIGHTS))

    def __post_init__(self):
        known = {"pos", "vel", "att", "rate", "control", "control_rate"}
        bad = set(self.weights) - known
        if bad:
            raise CommandError(f"control.weights: unknown weight(s) {sorted(bad)}; valid: {sorted(known)}")
        if not self.dt > 0 or self.horizon < 1 or self.iters_per_step < 1:
            raise CommandError(f"control: dt > 0, horizon >= 1 and iters_per_step >= 1 expected, got dt={self.dt}, "
                               f"horizon={self.horizon}, iters_per_step={self.iters_per_step}")  # fmt: skip


@dataclass
class EvalModelOptions:
    """``model.*`` of eval.py."""

    params: Optional[str] = None  # rows hand/crude fly this model instead of the learned dir's (crude JSON or augmented_model.json)


@dataclass
class EvalConfig:
    """The options of ``eval.py`` (conf/eval.yaml)."""

    learned: Optional[str] = None  # a train.py output dir; null = learn a flip first
    out_dir: Optional[str] = None
    overwrite: bool = False
    compare: Any = field(default_factory=lambda: ["demos", "hand", "crude", "local", "refit"])  # list or "a,b"
    refits: int = 1
    seed: int = 0
    threads: Optional[int] = 1
    env: EnvOptions = field(default_factory=EnvOptions)
    model: EvalModelOptions = field(default_factory=EvalModelOptions)
    control: ControlOptions = field(default_factory=ControlOptions)
    train: Optional[Dict[str, Any]] = None  # train.py options when learned is null (checked by TrainConfig then)


@dataclass
class AutorotationConfig:
    """The options of :func:`heli_torch.workflows.autorotation.run_autorotation` (called by
    ``benchmarks/bench_autorotation.py``; see its docstring)."""

    learned: Optional[str] = None  # a train.py output dir learned from autorotation demos (required)
    out_dir: Optional[str] = None  # required
    overwrite: bool = False
    seed: int = 0
    threads: Optional[int] = 1
    control: ControlOptions = field(default_factory=ControlOptions)
    rows: Optional[List[str]] = None  # null = every row of autorotation.ROWS
    rotor_weight: float = 0.0  # cost per (rad/s)^2 of rotor-speed error
    rotor_scale: str = "all"  # all | thrust
    rotor_fit_rows: str = "rotor+thrust"
    rotor_reference_smooth_s: float = 0.5
    local_models: Dict[str, Any] = field(default_factory=dict)  # LocalModelConfig fields
    env: EnvOptions = field(default_factory=EnvOptions)
    identification: Optional[str] = None  # recordings with rotor speed for the rotor model; null = the demos


@dataclass
class DiagnoseData:
    root: Optional[str] = None  # recordings (LeRobot, heli_torch schema); null = the built-in demonstration


@dataclass
class DiagnoseDemo:
    """``demo.*``: the built-in demonstration (data.root null)."""

    effects: List[str] = field(default_factory=lambda: ["translational_lift"])  # "name" or "name@variant"
    seed: int = 0
    flights: str = "excitation"  # excitation | missions
    episodes: int = 6
    low_hover: int = 2
    duration_s: float = 30.0


@dataclass
class DiagnoseModel:
    """``model.*`` of diagnose.py: the simulation the recordings are compared with."""

    source: str = "identify"  # identify | file | sim | env
    params: Optional[str] = None  # source=file: a crude-parameter JSON
    sim: Dict[str, Any] = field(default_factory=dict)  # source=sim: SimConfig overrides
    refit: Optional[bool] = None  # refit the crude parameters with every term (null: only when identified here)

    def __post_init__(self):
        if self.source not in ("identify", "file", "sim", "env"):
            raise CommandError(f"model.source must be identify, file, sim or env; got {self.source!r}")


@dataclass
class DiagnoseEnv:
    """``env.*`` of diagnose.py (model.source=env)."""

    id: Optional[str] = None
    entry_point: Optional[str] = None
    vector_entry_point: Optional[str] = None
    kwargs: Dict[str, Any] = field(default_factory=dict)


@dataclass
class DiagnoseConfig:
    """The options of ``diagnose.py`` (conf/diagnose.yaml)."""

    data: DiagnoseData = field(default_factory=DiagnoseData)
    demo: DiagnoseDemo = field(default_factory=DiagnoseDemo)
    out_dir: Optional[str] = None
    overwrite: bool = False
    model: DiagnoseModel = field(default_factory=DiagnoseModel)
    env: DiagnoseEnv = field(default_factory=DiagnoseEnv)
    augmented_env_id: Optional[str] = None
    holdout: float = 0.25
    horizon_s: float = 1.0
    candidates: Optional[List[str]] = None
    selection: Dict[str, Any] = field(default_factory=lambda: {"min_gain": 0.04, "alpha": 1.0e-06, "max_terms": 4,
                                                               "unexplained_ratio": 4.0, "relinearise": 4})
    figures: bool = True
    threads: Optional[int] = None

    def __post_init__(self):
        if not 0.0 < self.holdout < 1.0:
            raise CommandError(f"holdout must be a fraction of the episodes in (0, 1), got {self.holdout}")
        if not self.horizon_s > 0:
            raise CommandError(f"horizon_s must be > 0 (s), got {self.horizon_s}")


SCHEMAS = {"train": TrainConfig, "eval": EvalConfig, "diagnose": DiagnoseConfig}


def typed(schema, cfg, what: str = "config"):
    """``cfg`` (a mapping, a DictConfig or already a ``schema`` instance) as a ``schema``
    instance, its missing keys at their defaults; unknown keys and wrong types raise
    :class:`CommandError` naming them."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    if isinstance(cfg, schema):
        return cfg
    try:
        merged = OmegaConf.merge(OmegaConf.structured(schema), cfg if cfg is not None else {})
        return OmegaConf.to_object(merged)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None)
        msg = str(e).strip().splitlines()[0]
        raise CommandError(f"{what}: {msg}" + (f" (key {key})" if key and key not in msg else "")) from None


def register() -> None:
    """Register every schema with Hydra's ConfigStore as ``<command>_schema`` (what
    conf/<command>.yaml lists first in its defaults)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, schema in SCHEMAS.items():
        cs.store(name=f"{name}_schema", node=schema)
