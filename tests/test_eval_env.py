"""eval.py's env handling: the project's env gets its kwargs defaults, a foreign env only
what the user gives; eval.py flies an env that knows nothing of ``dt`` or
``max_episode_steps`` with no extra flags; a constructor that rejects the kwargs given is
named in one line."""

import json
import os
from pathlib import Path

import pytest

from heli_torch.data import write_dataset
from heli_torch.workflows.common import CommandError
from heli_torch.workflows.evaluate import PROJECT_ENV_DEFAULTS, make_env
from heli_torch.workflows.train import run_train

from synthetic import make_synthetic

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    s = make_synthetic(duration=2.0, n_demos=3, seed=2)
    base = tmp_path_factory.mktemp("evenv")
    eps = [dict(state=s.state[k, : s.lengths[k]].float().numpy(), action=s.action[k, : s.lengths[k]].float().numpy(), task="synthetic")
           for k in range(3)]  # fmt: skip
    write_dataset(base / "demos", eps, fps=50)
    run_train({"dataset": {"root": str(base / "demos")}, "out_dir": str(base / "learned"), "model": {"params": None},
               "priors": "auto", "priors_library": {}, "learning": {"max_iters": 2}, "local_models": {"sigma_s": 0.5, "ridge": 20.0},
               "tensorboard": False, "progress": False})  # fmt: skip
    return base / "learned"


def test_project_env_gets_its_defaults_a_foreign_env_only_what_is_given():
    env = make_env({"id": "HeliTorch-v0"})
    assert env.dt == PROJECT_ENV_DEFAULTS["HeliTorch-v0"]["dt"] == 0.02
    assert make_env({"id": "HeliTorch-v0", "kwargs": {"dt": 0.01}}).dt == 0.01
    f = make_env({"id": "ForeignHeliTest-v0", "entry_point": "foreign_env:ForeignHeli"})
    assert not hasattr(f, "dt")
    with pytest.raises(CommandError, match=r"ForeignHeliTest-v0.*cannot be made with env.kwargs \['dt'\]"):
        make_env({"id": "ForeignHeliTest-v0", "kwargs": {"dt": 0.02}})


def _eval_config(overrides: list[str]) -> dict:
    """conf/eval.yaml composed with command-line ``overrides``, as eval.py resolves it."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf, open_dict

    from heli_torch.workflows.config import register

    register()  # conf/eval.yaml names its schema (eval.py registers it at import)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose(config_name="eval", overrides=overrides, return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)
        with open_dict(cfg):
            del cfg["hydra"]
        return OmegaConf.to_container(cfg, resolve=True)


def test_eval_flies_a_foreign_env_with_no_extra_flags(learned, tmp_path, capsys):
    """``eval.py env.id=... env.entry_point=...`` (the command's config, no env flags)
    flies an env whose constructor takes nothing; a kwarg it does not take is one line."""
    from heli_torch.workflows.common import run_cli
    from heli_torch.workflows.evaluate import run_eval

    over = [f"learned={learned}", f"out_dir={tmp_path / 'ev'}", "compare=[crude]", "env.id=ForeignHeli-v0",
            "env.entry_point=foreign_env:ForeignHeli", "control.horizon=20"]  # fmt: skip
    cfg = _eval_config(over)
    assert cfg["env"]["kwargs"] == {}
    assert run_cli(lambda: run_eval(cfg)) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert m["env"]["id"] == "ForeignHeli-v0" and m["env_dt_s"] == 0.02
    assert not m["rows"]["crude"]["crashed"] and m["rows"]["crude"]["vs_target"]["rms_pos_m"] < 0.5
    capsys.readouterr()
    cfg = _eval_config([f"out_dir={tmp_path / 'ev2'}"] + [o for o in over if not o.startswith("out_dir=")] + ["+env.kwargs.dt=0.02"])
    assert run_cli(lambda: run_eval(cfg)) == 2
    lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "cannot be made with env.kwargs ['dt']" in lines[0], lines
