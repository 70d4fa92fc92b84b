"""The commands' typed configurations: conf/*.yaml and the schemas agree, and bad keys or
values are refused in one line before anything runs."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from heli_torch.workflows.common import CommandError
from heli_torch.workflows.config import SCHEMAS, TrainConfig, typed

ROOT = Path(__file__).resolve().parents[1]


def _yaml(name):
    d = yaml.safe_load((ROOT / "conf" / f"{name}.yaml").read_text())
    d.pop("defaults", None)
    d.pop("hydra", None)
    return d


def _defaults(schema) -> dict:
    return dataclasses.asdict(schema())


def _same(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a:
            assert k in b, f"conf key {path}{k} is not in the schema"
            _same(a[k], b[k], f"{path}{k}.")
        return
    if isinstance(b, tuple):
        b = list(b)
    assert a == b, f"{path[:-1]}: conf/*.yaml says {a!r}, the schema's default is {b!r}"


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_yaml_values_are_the_schema_defaults(name):
    conf, schema = _yaml(name), _defaults(SCHEMAS[name])
    assert not set(schema) - set(conf) - {"priors_library"}, f"schema keys missing from conf/{name}.yaml"
    assert not set(conf) - set(schema), f"conf/{name}.yaml keys the schema does not know"
    for key, default in schema.items():
        if key in ("priors_library", "learning", "train"):  # filled in by the command; the library's defaults (below); eval's train.py options
            continue
        _same(conf[key], default, key + ".")


def test_train_learning_and_local_model_sections_are_the_library_defaults():
    from heli_torch.inference.trajectory import TrajectoryLearningConfig
    from heli_torch.models.local import LocalModelConfig

    conf = _yaml("train")
    lib = {f.name: getattr(TrajectoryLearningConfig(), f.name) for f in dataclasses.fields(TrajectoryLearningConfig)}
    _same(conf["learning"], lib, "learning.")
    assert set(lib) - set(conf["learning"]) == {"priors", "dtype", "learn_model"}  # every option is documented (learn_model: model.learn)
    _same(conf["local_models"], dataclasses.asdict(LocalModelConfig()), "local_models.")


def test_controller_defaults_for_untyped_callers_are_the_schema_defaults():
    """evaluate.make_controller fills what an untyped dict (autorotation, benchmarks)
    leaves out from ControlOptions, the schema eval.py loads."""
    from heli_torch.workflows.config import ControlOptions
    from heli_torch.workflows.evaluate import _weights

    d = ControlOptions()
    w = _weights({}, torch.float64)
    q = torch.diagonal(w["Q"]).tolist()
    assert q == [d.weights["pos"]] * 3 + [d.weights["vel"]] * 3 + [d.weights["att"]] * 3 + [d.weights["rate"]] * 3
    assert (w["R"], w["S"]) == (d.weights["control"], d.weights["control_rate"])
    w2 = _weights({"control": {"weights": {"att": 9.0}}}, torch.float64)  # a partial dict keeps the other defaults
    assert torch.diagonal(w2["Q"]).tolist()[6:9] == [9.0] * 3 and w2["R"] == d.weights["control"]


def test_typed_refuses_unknown_keys_and_bad_types():
    c = typed(TrainConfig, {"dataset": {"keep_best": 3}, "out_dir": "x"})
    assert c.dataset.keep_best == 3 and c.model.params == "auto"
    with pytest.raises(CommandError, match="keep_bset"):
        typed(TrainConfig, {"dataset": {"keep_bset": 3}})
    with pytest.raises(CommandError, match="n_demos"):
        typed(TrainConfig, {"dataset": {"n_demos": "five"}})


@pytest.mark.parametrize("arg,word", [("foo=1", "foo"), ("dataset.keep_best=abc", "abc"), ("learning.max_iter=3", "max_iter")])
def test_train_command_line_errors_are_one_line(arg, word, tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), arg, f"out_dir={tmp_path / 'o'}"], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and word in lines[0] and lines[0].startswith("error:"), r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command,arg,word", [("eval.py", "contrl.dt=0.1", "contrl"), ("diagnose.py", "model.source=simulator", "model.source")])
def test_eval_and_diagnose_command_line_errors_are_one_line(command, arg, word, tmp_path):
    """An unknown key (refused when the command line is composed) and a bad value (refused by
    the schema before anything runs) are one line on stderr, exit status 2, nothing written."""
    r = subprocess.run([sys.executable, str(ROOT / command), arg, f"out_dir={tmp_path / 'o'}"], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and word in lines[0] and lines[0].startswith("error:"), r.stderr
    assert not (tmp_path / "o").exists()
