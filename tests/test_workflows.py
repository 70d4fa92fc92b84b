"""train.py's workflow end to end on a small synthetic dataset: outputs, overwrite
protection, resume."""

import json

import pytest
import torch

from heli_torch.data import load_demos, write_dataset
from heli_torch.workflows.common import CommandError
from heli_torch.workflows.train import run_train

from synthetic import make_synthetic


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    s = make_synthetic(duration=2.0, n_demos=3, seed=2)
    root = tmp_path_factory.mktemp("ds") / "demos"
    eps = [
        dict(state=s.state[k, : s.lengths[k]].float().numpy(), action=s.action[k, : s.lengths[k]].float().numpy(), task="synthetic")
        for k in range(3)
    ]
    write_dataset(root, eps, fps=50)
    return root, s


def _cfg(root, out, **kw):
    cfg = {
        "dataset": {"root": str(root)},
        "out_dir": str(out),
        "model": {"params": None},
        "priors": "auto",
        "priors_library": {},
        "learning": {"max_iters": 3},
        "local_models": {"sigma_s": 0.5, "ridge": 20.0},
        "tensorboard": True,
        "progress": False,
    }
    cfg.update(kw)
    return cfg


def test_train_writes_its_outputs(dataset, tmp_path):
    root, s = dataset
    out = tmp_path / "out"
    summary = run_train(_cfg(root, out))
    for name in ("trajectory/meta/info.json", "alignment.json", "noise.json", "summary.json", "checkpoint.pt", "local_models.json", "local_models.safetensors"):
        assert (out / name).exists(), name
    assert any((out / "tb").iterdir())
    traj = load_demos(out / "trajectory", extra=True)
    T = summary["hidden_steps"]
    assert traj.state.shape[1] == T and traj.fps == 100
    assert "observation.bias" in traj.extra and traj.extra["observation.bias"].shape[-1] == 6
    al = json.loads((out / "alignment.json").read_text())
    assert [len(d["tau"]) for d in al["demos"]] == s.lengths.tolist()
    for d in al["demos"]:
        tau = torch.tensor(d["tau"])
        steps = tau[1:] - tau[:-1]
        assert tau[0] == 0 and tau[-1] == T - 1 and (steps >= 1).all() and (steps <= 3).all()
    assert len(json.loads((out / "summary.json").read_text())["objective"]) == 3


def test_train_refuses_to_overwrite_and_resumes(dataset, tmp_path):
    root, _ = dataset
    out = tmp_path / "out"
    run_train(_cfg(root, out, learning={"max_iters": 2}))
    with pytest.raises(CommandError, match="already exists"):
        run_train(_cfg(root, out))
    summary = run_train(_cfg(root, out, resume=True, learning={"max_iters": 4}))
    assert summary["iterations"] == 4  # 2 from the first run, 2 more


def test_bad_learning_option_is_named(dataset, tmp_path):
    root, _ = dataset
    with pytest.raises(CommandError, match="unknown option"):
        run_train(_cfg(root, tmp_path / "o", learning={"max_iter": 3}))
    assert not (tmp_path / "o").exists()  # nothing created


def test_train_accepts_an_augmented_model_from_diagnose(dataset, tmp_path):
    from heli_torch.discrepancy.augmented import AugmentedModel
    from heli_torch.dynamics import DEFAULT_PARAMS

    root, _ = dataset
    consts = {k: DEFAULT_PARAMS[k] for k in ("C_4", "D_4", "A_x", "A_y", "A_z")}
    path = AugmentedModel(dict(DEFAULT_PARAMS), [], consts).save(tmp_path / "augmented_model.json")
    summary = run_train(_cfg(root, tmp_path / "out", model={"params": str(path)}))
    assert summary["model"]["kind"] == "AugmentedModel"
    assert (tmp_path / "out" / "trajectory" / "meta" / "info.json").exists()
