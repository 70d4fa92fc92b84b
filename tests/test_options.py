"""Every option value that conf/train.yaml documents either runs or is refused with a
one-line reason (issue 12 item 6), swept at small size.

Each run learns a 1.5 s synthetic maneuver from 3 demos and is scored against the
trajectory the demos were made from, so an option that "runs" but learns garbage fails
too. The bound is loose (the default learns it to about 0.1 m; the demos are 0.05 m
noisy and drift by 0.01 m a frame).
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from heli_torch.data import load_demos, write_dataset
from heli_torch.workflows.common import CommandError
from heli_torch.workflows.config import TrainConfig, typed
from heli_torch.workflows.train import run_train

from synthetic import make_synthetic

POS_BOUND_M = 0.5


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    s = make_synthetic(duration=1.5, n_demos=3, seed=2)
    root = tmp_path_factory.mktemp("opts") / "demos"
    eps = [dict(state=s.state[k, : s.lengths[k]].float().numpy(), action=s.action[k, : s.lengths[k]].float().numpy(), task="flip") for k in range(3)]
    write_dataset(root, eps, fps=50)
    return root, s


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _cfg(root, out, over):
    from heli_torch.workflows.train import load_prior_sets
    from pathlib import Path

    base = {
        "dataset": {"root": str(root)},
        "out_dir": str(out),
        "model": {"params": None},
        "priors_library": load_prior_sets(Path(__file__).resolve().parents[1] / "conf" / "prior_sets"),
        "learning": {"max_iters": 2, "min_iters": 1},
        "local_models": {"sigma_s": 0.5, "ridge": 20.0},
        "tensorboard": False,
        "progress": False,
    }
    return _merge(base, over)


def _pos_error(out, s) -> float:
    """RMS position error of the learned trajectory against the truth, both on a
    normalised time axis (the learned trajectory spans the whole maneuver)."""
    x = load_demos(out / "trajectory").state[0, :, 0:3].double().numpy()
    g = s.truth_state[:, 0:3].double().numpy()
    u = np.linspace(0, 1, 200)
    xi = np.stack([np.interp(u, np.linspace(0, 1, len(x)), x[:, i]) for i in range(3)], 1)
    gi = np.stack([np.interp(u, np.linspace(0, 1, len(g)), g[:, i]) for i in range(3)], 1)
    return float(np.sqrt(((xi - gi) ** 2).sum(1).mean()))


def _auto_model_recorded(m: dict, out) -> bool:
    """model.params=auto says which models and why, and the files eval.py and a rerun
    read exist (out/model.json for the identified one, the default's own file else)."""
    paths = [out / "model.json" if k == "identified" else m["used"] for k in (m["chosen"], m["control"]["chosen"])]
    return m["chosen"] in ("identified", "default") and "predicts the demos" in m["control"]["rule"] and all(Path(p).exists() for p in paths)


# (overrides, check on (summary, out_dir)): every documented value of an enumerated option, every
# switch flipped, the documented forms of model / priors / local_models / dataset (tensorboard=true,
# overwrite and resume: tests/test_workflows.py)
RUNS = {
    "default": ({}, None),
    "alignment=soft": ({"learning": {"alignment": "soft", "gamma": 0.5}}, None),
    "alignment_drift=centered": ({"learning": {"alignment_drift": "centered"}}, None),
    "alignment_drift=estimate": ({"learning": {"alignment_drift": "estimate"}}, None),
    "alignment_drift=none": ({"learning": {"alignment_drift": "none"}}, None),
    "demo_noise=per_demo": ({"learning": {"demo_noise": "per_demo"}}, None),
    "covariance=diag": ({"learning": {"covariance": "diag"}}, None),
    "smoother=information": ({"learning": {"smoother": "information"}}, None),
    "smoother=parallel": ({"learning": {"smoother": "parallel"}}, None),
    "bias=false": ({"learning": {"bias": False}}, None),
    "drift=false": ({"learning": {"drift": False}}, None),
    "learn_noise=false": ({"learning": {"learn_noise": False}}, None),
    "learn_drift_noise=true": ({"learning": {"learn_drift_noise": True}}, None),
    "band=null": ({"learning": {"band": None}}, None),
    "band_adapt=false": ({"learning": {"band_adapt": False}}, None),
    "drift_rate=null": ({"learning": {"drift_rate": None, "sigma_drift": 0.01}}, None),
    "drift_tau=30": ({"learning": {"drift_tau": 30.0}}, None),
    "init_step_probs": ({"learning": {"init_step_probs": [0.25, 0.5, 0.25]}}, None),
    "dtype=float32": ({"dtype": "float32"}, lambda sm, out: sm["dtype"] == "torch.float32"),
    "model.params=auto": ({"model": {"params": "auto"}}, lambda sm, out: _auto_model_recorded(sm["model"], out)),
    "model.params=file": ({"model": {"params": "conf/identified/sim_crude.json"}}, None),
    "model.learn=true": ({"model": {"learn": True}, "learning": {"model_em_iters": 2, "model_iters": 3}},
                         lambda sm, out: (out / "model.json").exists() and sm["model"]["learned"]["objective"]["iterations"] == 2
                         and sm["model"]["used"] == "model.json" and sm["model"]["control"]["chosen"] == "learned"
                         and len(sm["model"]["learned"]["objective"]["sensor_colour"]["time_s"]) == 12),
    "model_select=likelihood": ({"model": {"learn": True}, "learning": {"model_em_iters": 2, "model_iters": 3, "model_select": "likelihood"}},
                                lambda sm, out: sm["model"]["learned"]["objective"]["select"] == "likelihood"
                                and "kept_iteration" not in sm["model"]["learned"]["objective"]),
    "model_sensor_colour=false": ({"model": {"learn": True}, "learning": {"model_em_iters": 1, "model_iters": 2, "model_sensor_colour": False}},
                                  lambda sm, out: "sensor_colour" not in sm["model"]["learned"]["objective"]),
    "model.residual=4": ({"model": {"learn": True, "residual": 4}, "learning": {"model_em_iters": 1, "model_iters": 2}},
                         lambda sm, out: json.loads((out / "model.json").read_text())["kind"] == "heli_torch.residual_model"
                         and sm["model"]["learned"]["residual_hidden_units"] == 4),
    "priors=none": ({"priors": "none"}, lambda sm, out: sm["priors"] == []),
    "priors=flip_in_place": ({"priors": "flip_in_place"}, lambda sm, out: len(sm["priors"]) > 0),
    "priors=list": ({"priors": [{"kind": "altitude", "sigma": 0.5}]}, lambda sm, out: len(sm["priors"]) == 1),
    "local_models=null": ({"local_models": None}, lambda sm, out: not (out / "local_models.json").exists()),
    "local_models.ridge=cv": ({"local_models": {"ridge": "cv"}}, lambda sm, out: (out / "local_models.json").exists()),
    "dataset.keep_best=2": ({"dataset": {"keep_best": 2}}, lambda sm, out: len(sm["left_out"]) == 1 and sm["n_demos"] == 2),
    "dataset.episodes": ({"dataset": {"episodes": [0, 2]}}, lambda sm, out: sm["episodes"] == [0, 2]),
}


@pytest.fixture(scope="module")
def default_run(demos, tmp_path_factory):
    """The default run ``(out_dir, summary)``: checked as the option ``default`` and the
    learned directory the eval.py options fly (trained once per module and worker)."""
    root, _ = demos
    out = tmp_path_factory.mktemp("optdef") / "learned"
    return out, run_train(_cfg(root, out, {}))


@pytest.mark.parametrize("name", list(RUNS))
def test_documented_train_option_runs(name, demos, tmp_path, monkeypatch, request):
    from pathlib import Path

    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # model.params paths are relative to the project, as in the README
    root, s = demos
    over, check = RUNS[name]
    typed(TrainConfig, over)  # the schema accepts it
    if name == "default":
        assert over == {}
        out, summary = request.getfixturevalue("default_run")
    else:
        out = tmp_path / "o"
        summary = run_train(_cfg(root, out, over))
    assert np.isfinite(summary["objective"]).all()
    assert json.loads((out / "summary.json").read_text())["hidden_steps"] == summary["hidden_steps"]
    err = _pos_error(out, s)
    assert err < POS_BOUND_M, f"{name}: learned trajectory {err:.3f} m from the truth"
    if check is not None:
        assert check(summary, out), name


REFUSED = {
    "learning.alignment=fuzzy": ({"learning": {"alignment": "fuzzy"}}, "alignment"),
    "learning.alignment_drift=maybe": ({"learning": {"alignment_drift": "maybe"}}, "alignment_drift"),
    "learning.smoother=kalman": ({"learning": {"smoother": "kalman"}}, "smoother"),
    "learning.covariance=dense": ({"learning": {"covariance": "dense"}}, "covariance"),
    "learning.demo_noise=each": ({"learning": {"demo_noise": "each"}}, "demo_noise"),
    "learning.max_step=0": ({"learning": {"max_step": 0}}, "max_step"),
    "learning.factor=0": ({"learning": {"factor": 0}}, "factor"),
    "learning.drift_tau=0": ({"learning": {"drift_tau": 0.0}}, "drift_tau"),
    "learning.init_step_probs": ({"learning": {"init_step_probs": [1.0, 0.0]}}, "init_step_probs"),
    "dtype=float16": ({"dtype": "float16"}, "dtype"),
    "model.rotor=true": ({"model": {"rotor": True}}, "13-state crude model"),  # refused before the data is read, rotor speed or not
    "model.params=missing": ({"model": {"params": "no/such/model.json"}}, "model.json"),
    "model.residual without model.learn": ({"model": {"residual": 8}}, "model.learn=true"),
    "priors=unknown set": ({"priors": "no_such_set"}, "no_such_set"),
    "priors=bad kind": ({"priors": [{"kind": "hover_here", "sigma": 1.0}]}, "hover_here"),
    "local_models.ridge=-1": ({"local_models": {"ridge": -1.0}}, "ridge"),
    "local_models.ridge=auto": ({"local_models": {"ridge": "auto"}}, "ridge"),
    "dataset.keep_best=5 of 3": ({"dataset": {"keep_best": 5}}, "keep_best"),
    "dataset.episodes out of range": ({"dataset": {"episodes": [0, 7]}}, "7"),
}


@pytest.mark.parametrize("name", list(REFUSED))
def test_bad_train_option_is_refused_in_one_line(name, demos, tmp_path):
    root, _ = demos
    over, word = REFUSED[name]
    out = tmp_path / "o"
    with pytest.raises((CommandError, ValueError, FileNotFoundError)) as e:
        run_train(_cfg(root, out, over))
    msg = str(e.value)
    assert word in msg and "\n" not in msg.strip(), f"{name}: {msg!r}"
    assert not (out / "summary.json").exists()


def test_float32_learns_what_float64_learns(demos, tmp_path):
    """The float32 path (a GPU's) is not just finite: it learns the same trajectory."""
    root, _ = demos
    runs = {}
    for dt in ("float64", "float32"):
        run_train(_cfg(root, tmp_path / dt, {"dtype": dt, "local_models": None}))
        runs[dt] = load_demos(tmp_path / dt / "trajectory").state[0].double()
    assert runs["float32"].shape == runs["float64"].shape
    assert torch.allclose(runs["float32"][:, 0:3], runs["float64"][:, 0:3], atol=0.02)


# ----------------------------------------------------------------------------- eval.py


@pytest.fixture(scope="module")
def learned_dir(default_run):
    return default_run[0]


def _eval_cfg(learned, out, over):
    base = {"learned": str(learned), "out_dir": str(out), "compare": ["crude"], "control": {"horizon": 20}}
    return _merge(base, over)


EVAL_RUNS = {
    "compare as a string": ({"compare": "crude,local"}, lambda m: list(m["rows"]) == ["crude", "local"]),
    "refits=0": ({"compare": ["local", "refit"], "refits": 0}, lambda m: list(m["rows"]) == ["local"]),
    "refits=1": ({"compare": ["local", "refit"], "refits": 1}, lambda m: list(m["rows"]) == ["local", "refit1"]),
    "control.horizon=10, iters_per_step=2": ({"control": {"horizon": 10, "iters_per_step": 2}}, None),
    "control.weights (partial)": ({"control": {"weights": {"pos": 2.0}}}, None),
    "env.kwargs.dt": ({"env": {"kwargs": {"dt": 0.01}}}, lambda m: m["env_dt_s"] == 0.01),
    "model.params": ({"model": {"params": "conf/identified/sim_crude.json"}}, None),
}


@pytest.mark.parametrize("name", list(EVAL_RUNS))
def test_documented_eval_option_runs(name, learned_dir, tmp_path, monkeypatch):
    from pathlib import Path

    from heli_torch.workflows.evaluate import run_eval

    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    over, check = EVAL_RUNS[name]
    m = run_eval(_eval_cfg(learned_dir, tmp_path / "ev", over))
    assert m["rows"], name
    for row, r in m["rows"].items():
        assert not r["crashed"] and r["vs_target"]["rms_pos_m"] < 1.0, (name, row, r["vs_target"])
    if check is not None:
        assert check(m), (name, list(m["rows"]))


EVAL_REFUSED = {
    "compare=[bogus]": ({"compare": ["bogus"]}, "bogus"),
    "control.weights.poss": ({"control": {"weights": {"poss": 1.0}}}, "poss"),
    "control.dt=0": ({"control": {"dt": 0.0}}, "dt"),
    "control.horizn": ({"control": {"horizn": 10}}, "horizn"),
    "an unknown key": ({"seeed": 1}, "seeed"),
    "learned=missing": ({"learned": "no/such/dir"}, "no/such/dir"),
    "env.id unknown": ({"env": {"id": "NoSuchHeli-v0"}}, "NoSuchHeli-v0"),
    "model.params missing": ({"model": {"params": "no/such/model.json"}}, "model.json"),
}


@pytest.mark.parametrize("name", list(EVAL_REFUSED))
def test_bad_eval_option_is_refused_in_one_line(name, learned_dir, tmp_path):
    from heli_torch.workflows.evaluate import run_eval

    over, word = EVAL_REFUSED[name]
    with pytest.raises((CommandError, ValueError, FileNotFoundError)) as e:
        run_eval(_eval_cfg(learned_dir, tmp_path / "ev", over))
    msg = str(e.value)
    assert word in msg and "\n" not in msg.strip(), f"{name}: {msg!r}"
    assert not (tmp_path / "ev" / "metrics.json").exists()


# ----------------------------------------------------------------------------- diagnose.py (refusals; the runs: tests/test_discrepancy*.py)

DIAGNOSE_REFUSED = {
    "model.source=simulator": ({"model": {"source": "simulator"}}, "model.source"),
    "model.source=file without params": ({"model": {"source": "file"}}, "model.params"),
    "model.source=env without env.id": ({"model": {"source": "env"}}, "env.id"),
    "holdout=1.5": ({"holdout": 1.5}, "holdout"),
    "horizon_s=0": ({"horizon_s": 0.0}, "horizon_s"),
    "selection.min_gian": ({"selection": {"min_gian": 0.1}}, "min_gian"),
    "an unknown key": ({"dta": {"root": "x"}}, "dta"),
    "demo.episodes=six": ({"demo": {"episodes": "six"}}, "episodes"),
}


@pytest.mark.parametrize("name", list(DIAGNOSE_REFUSED))
def test_bad_diagnose_option_is_refused_in_one_line(name, tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from diagnose import run_diagnose

    over, word = DIAGNOSE_REFUSED[name]
    with pytest.raises((CommandError, ValueError)) as e:
        run_diagnose(_merge({"out_dir": str(tmp_path / "dg")}, over))
    msg = str(e.value)
    assert word in msg and "\n" not in msg.strip(), f"{name}: {msg!r}"
    assert not (tmp_path / "dg").exists()
