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

__all__ = ["TrainConfig", "DatasetOptions", "ModelOptions", "typed", "register", "SCHEMAS"]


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
    rotor: bool = False  # the rotor-speed extension (needs observation.rotor_speed)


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
    tensorboard: bool = True
    progress: bool = True


SCHEMAS = {"train": TrainConfig}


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
