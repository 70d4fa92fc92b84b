"""train.py's workflow end to end on a small synthetic dataset: outputs, overwrite
protection, resume."""

import json
import math
from pathlib import Path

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
        "tensorboard": False,  # its figures cost more than these short runs: test_train_writes_its_outputs turns it on
        "progress": False,
    }
    cfg.update(kw)
    return cfg


def test_train_writes_its_outputs(dataset, tmp_path):
    root, s = dataset
    out = tmp_path / "out"
    summary = run_train(_cfg(root, out, tensorboard=True))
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
    sm = json.loads((out / "summary.json").read_text())
    assert len(sm["objective"]) == 3
    from heli_torch import native

    nat = sm["native"]  # how the native layer ran: tests/conftest.py sets one thread
    assert nat["target"] == native.target() and nat["threads"] == 1 and nat["threads_fixed"] is True
    assert isinstance(nat["smoother_threads"], list)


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


def _demos(dataset):
    root, _ = dataset
    return load_demos(root)


def _write_params(path, scale):
    from heli_torch.dynamics import DEFAULT_PARAMS

    p = {k: v * scale.get(k, 1.0) for k, v in DEFAULT_PARAMS.items()}
    path.write_text(json.dumps({"params": p}))
    return path


WRONG = {"C_1": 3.0, "C_2": 3.0, "C_3": 0.3, "B_x": 0.3, "B_y": 0.3, "A_z": 3.0}


def _physical_demos(n: int = 4, duration: float = 3.0, fps: float = 50.0, seed: int = 0):
    """Flights of the crude model itself (XCell defaults) under smooth random controls about
    hover, recorded with white noise: data that model explains exactly (no warp, no drift)."""
    import math

    from heli_torch.data.reader import Demos
    from heli_torch.dynamics import CrudeModel
    from heli_torch.state import hover_state

    m = CrudeModel()
    g = torch.Generator().manual_seed(seed)
    N = int(duration * fps)
    t = torch.arange(N, dtype=torch.float64)[:, None] / fps
    X, U = [], []
    for _ in range(n):
        ph = 2 * math.pi * torch.rand(3, 4, generator=g, dtype=torch.float64)
        per = torch.tensor([1.3, 2.1, 3.4], dtype=torch.float64)[:, None, None]
        u = (0.06 * torch.sin(2 * math.pi * t[None] / per + ph[:, None])).sum(0)
        u[:, 3] += m.hover_collective()
        x = m.rollout(hover_state((), 20.0), u[:-1], 1 / fps)
        x = x + torch.cat((0.02 * torch.randn(N, 6, generator=g, dtype=torch.float64), torch.zeros(N, 4, dtype=torch.float64),
                           0.01 * torch.randn(N, 3, generator=g, dtype=torch.float64)), -1)  # fmt: skip
        X.append(x)
        U.append(u)
    S, A = torch.stack(X), torch.stack(U)
    L = torch.full((n,), N)
    return Demos(S, A, None, L, torch.ones(n, N, dtype=torch.bool), t.T.expand(n, N).clone(), fps, ["sim"] * n, list(range(n)))


def test_auto_model_prefers_the_exact_model_and_rejects_a_wrong_one(tmp_path):
    """On flights of the crude model itself the exact model, given as the project's
    default, out-predicts one identified on them (it has no estimation error), while a
    wrong default loses to the identified one."""
    from heli_torch.workflows.train import select_model

    demos = _physical_demos()
    exact = _write_params(tmp_path / "exact.json", {})
    model, rep = select_model({"params": "auto"}, demos, torch.float64, exact)
    assert rep["chosen"] == "default", rep["candidates"]
    wrong = _write_params(tmp_path / "wrong.json", WRONG)
    model, rep = select_model({"params": "auto"}, demos, torch.float64, wrong)
    assert rep["chosen"] == "identified"
    c = rep["candidates"]
    assert c["identified"]["prediction_1s"]["pos_m"] < c["default"]["prediction_1s"]["pos_m"]


def test_auto_flies_a_default_that_closed_loop_demos_only_mildly_beat(dataset, tmp_path):
    """Identified on the demos: trajectory learning takes the better predictor, while the
    controller keeps the default model as long as it predicts the demos less than 3x
    worse than the identified one (least squares on closed-loop demos biases the control
    gains, and their 1 s prediction cannot show it); 3x worse, it is another helicopter's
    and the controller takes the identified one too. Identified on identification
    flights, the better predictor serves both."""
    from heli_torch.workflows.train import _ratio, control_model, select_model

    root, _ = dataset
    demos = _demos(dataset)
    off = _write_params(tmp_path / "off.json", {"C_1": 1.5, "C_2": 1.5, "B_x": 1.5, "B_y": 1.5})
    model, rep = select_model({"params": "auto"}, demos, torch.float64, off)
    c = rep["candidates"]
    r = _ratio(c["default"]["prediction_1s"], c["identified"]["prediction_1s"])
    assert 1.0 < r < 3.0, r  # the identified model predicts better, but not 3x
    assert rep["chosen"] == "identified" and rep["control"]["chosen"] == "default" and "closed-loop" in rep["control"]["rule"]
    ctl = control_model(rep, model, torch.float64)
    assert ctl is not model and float(ctl.params["C_1"]) == pytest.approx(json.loads(off.read_text())["params"]["C_1"])
    wrong = _write_params(tmp_path / "wrong.json", WRONG)
    model, rep = select_model({"params": "auto"}, demos, torch.float64, wrong)
    assert rep["chosen"] == rep["control"]["chosen"] == "identified" and "another helicopter" in rep["control"]["rule"]
    assert control_model(rep, model, torch.float64) is model
    _, rep = select_model({"params": "auto", "ident_root": str(root)}, demos, torch.float64, off)
    assert rep["chosen"] == rep["control"]["chosen"] == "identified" and rep["control"]["rule"] is None


def test_a_given_model_that_predicts_badly_is_named(dataset, tmp_path):
    from heli_torch.workflows.train import select_model

    demos = _demos(dataset)
    wrong = _write_params(tmp_path / "wrong.json", WRONG)
    _, rep = select_model({"params": str(wrong)}, demos, torch.float64)
    assert rep["chosen"] == "given" and rep["ratio_to_identified"] >= 3.0
    assert "model.params=auto" in rep["warning"] and str(wrong) in rep["warning"]
    _, rep = select_model({"params": None}, demos, torch.float64)  # the exact (XCell) model: no warning
    assert rep["warning"] is None and rep["ratio_to_identified"] < 3.0


def test_model_options_are_refused_with_a_reason(dataset, tmp_path):
    from heli_torch.workflows.train import select_model

    demos = _demos(dataset)
    with pytest.raises(CommandError, match="rotor_speed"):
        select_model({"params": "auto", "rotor": True}, demos, torch.float64)
    with pytest.raises(CommandError, match="ident_root"):
        select_model({"params": None, "ident_root": str(tmp_path)}, demos, torch.float64)


def test_train_auto_model_writes_model_json_and_reports_the_demos(dataset, tmp_path):
    root, _ = dataset
    wrong = _write_params(tmp_path / "wrong.json", WRONG)
    import heli_torch.workflows.train as tr

    orig = tr.DEFAULT_PARAMS
    tr.DEFAULT_PARAMS = wrong
    try:
        summary = run_train(_cfg(root, tmp_path / "out", model={"params": "auto"}))
    finally:
        tr.DEFAULT_PARAMS = orig
    assert summary["model"]["chosen"] == "identified" and summary["model"]["used"] == "model.json"
    saved = json.loads((tmp_path / "out" / "model.json").read_text())
    assert saved["params"] == summary["model"]["identified_params"]
    assert [d["episode_index"] for d in summary["demos"]] == [0, 1, 2]
    assert all(d["fit_ratio"] > 0 and not d["poor"] for d in summary["demos"])


def test_train_records_a_given_model_file_so_that_eval_finds_it(dataset, tmp_path, monkeypatch):
    """model.params given relative to the working directory: summary.json's ``used`` is
    its absolute path (eval.py resolves a relative one against the learned directory,
    where conf/... is not), and eval.py's crude model is that file's."""
    from heli_torch.workflows.evaluate import load_learned

    root, _ = dataset
    (tmp_path / "models").mkdir()
    _write_params(tmp_path / "models" / "mine.json", WRONG)
    monkeypatch.chdir(tmp_path)
    summary = run_train(_cfg(root, tmp_path / "out", model={"params": "models/mine.json"}))
    used = Path(summary["model"]["used"])
    assert summary["model"]["chosen"] == "given" and used.is_absolute() and used == tmp_path / "models" / "mine.json"
    monkeypatch.chdir(Path(__file__).parent)  # eval.py run from elsewhere
    crude = load_learned(tmp_path / "out", 0.05).crude_model(torch.float64)
    from heli_torch.dynamics import DEFAULT_PARAMS

    assert float(crude.params["A_z"]) == pytest.approx(WRONG["A_z"] * DEFAULT_PARAMS["A_z"])


def _noisy_demo_set(seed=4, factor=3.0):
    """4 synthetic demos; demo 3 recorded with ``factor`` x the others' white noise on every
    state and control channel (a badly flown or badly recorded demo)."""
    s = make_synthetic(duration=2.0, n_demos=4, seed=seed)
    g = torch.Generator().manual_seed(seed + 7)
    n = int(s.lengths[3])
    extra = (factor**2 - 1) ** 0.5
    base = torch.tensor([0.05] * 3 + [0.05] * 3 + [0.0] * 4 + [0.02] * 3, dtype=torch.float64)
    s.state[3, :n] += extra * base * torch.randn(n, 13, generator=g, dtype=torch.float64)
    q = s.state[3, :n, 6:10]
    s.state[3, :n, 6:10] = q / q.norm(dim=-1, keepdim=True)
    s.action[3, :n] += extra * 0.01 * torch.randn(n, 4, generator=g, dtype=torch.float64)
    return s


def test_per_demo_noise_finds_the_noisy_demo():
    """Ground truth: demo 3's noise variance is 9x the others'; its learned scale s_3 is
    several times the others' (model error and drift dilute the ratio), and trusting it
    less brings the learned trajectory closer to the truth than the shared noise does."""
    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference.em import learn_trajectory
    from heli_torch.inference.trajectory import TrajectoryLearningConfig
    from heli_torch.metrics import aligned_error

    s = _noisy_demo_set()
    err, scales = {}, None
    for mode in ("shared", "per_demo"):
        res = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(demo_noise=mode))
        err[mode] = aligned_error(res.state, s.truth_state)["rms_pos"]
        if mode == "per_demo":
            scales = res.demo_scale
    others = scales[:3]
    assert scales[3] > 3 * others.max() and scales[3] < 12 * others.min(), scales
    assert abs(float(scales.log().mean())) < 1e-9  # geometric mean 1: Sigma^(y) holds the common scale
    assert err["per_demo"] < err["shared"], err


def test_keep_best_leaves_the_worst_demo_out(tmp_path):
    s = _noisy_demo_set(factor=6.0)
    root = tmp_path / "demos"
    write_dataset(root, [dict(state=s.state[k, : s.lengths[k]].float().numpy(), action=s.action[k, : s.lengths[k]].float().numpy(),
                              task="synthetic") for k in range(4)], fps=50)  # fmt: skip
    summary = run_train(_cfg(root, tmp_path / "out", dataset={"root": str(root), "keep_best": 3}))
    assert [d["episode_index"] for d in summary["left_out"]] == [3]
    assert summary["left_out"][0]["poor"] and summary["n_demos"] == 3
    assert [d["episode_index"] for d in summary["demos"]] == [0, 1, 2]
    al = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert [d["episode_index"] for d in al["demos"]] == [0, 1, 2]
    with pytest.raises(CommandError, match="keep_best"):
        run_train(_cfg(root, tmp_path / "o2", dataset={"root": str(root), "keep_best": 0}))


def test_a_demo_flown_wide_is_reported_and_left_out(tmp_path):
    """Ground truth: demo 3 flies the maneuver 2.5 m wide in its middle (a smooth excursion of
    position over 2 s, its velocity consistent: up to 3.9 m/s off), its attitude and rates as
    the others'. It is bad in one
    respect only, and the report names it (fit_ratio is the worst respect, not an average:
    see train._demo_report), and keep_best=3 leaves it out."""
    import math

    s = make_synthetic(duration=2.0, n_demos=4, seed=4)
    n = int(s.lengths[3])
    t = torch.arange(n, dtype=torch.float64) / s.fps
    T = float(t[-1])
    bump = 2.5 * torch.sin(math.pi * t / T) ** 2  # 0 at both ends
    dbump = 2.5 * 2 * torch.sin(math.pi * t / T) * torch.cos(math.pi * t / T) * math.pi / T
    s.state[3, :n, 1] += bump
    s.state[3, :n, 4] += dbump
    root = tmp_path / "demos"
    write_dataset(root, [dict(state=s.state[k, : s.lengths[k]].float().numpy(), action=s.action[k, : s.lengths[k]].float().numpy(),
                              task="synthetic") for k in range(4)], fps=50)  # fmt: skip
    summary = run_train(_cfg(root, tmp_path / "out", dataset={"root": str(root), "keep_best": 3}, local_models=None, tensorboard=False))
    out = summary["left_out"]
    assert [d["episode_index"] for d in out] == [3], [d["fit_ratio"] for d in summary["demos"]]
    assert out[0]["poor"] and out[0]["worst_fit"] in ("pos_without_drift_m", "vel_m_s"), out[0]  # not its attitude or rates
    assert all(not d["poor"] for d in summary["demos"])


def test_model_learn_writes_the_learned_model(dataset, tmp_path):
    """model.learn=true: the crude model's parameters are learned from the demos (from
    least squares on them, whatever model.params selected); model.json (identify's
    format, loadable as model.params) holds them, summary.json the demos' likelihood
    with the initial and the learned parameters at the learned noise, and its history
    over the iterations (which EM cannot lower), with every step's before/after."""
    from heli_torch.dynamics.crude import DEFAULT_PARAMS
    from heli_torch.workflows.train import load_dynamics

    root, _ = dataset
    start = tmp_path / "start.json"
    start.write_text(json.dumps({"params": {k: v * 1.2 for k, v in DEFAULT_PARAMS.items()}}))
    out = tmp_path / "out"
    summary = run_train(_cfg(root, out, model={"params": str(start), "learn": True},
                             learning={"max_iters": 2, "model_iters": 2, "model_em_iters": 2},
                             local_models=None, tensorboard=False))
    learned = summary["model"]["learned"]
    obj = learned["objective"]
    assert math.isfinite(obj["learned"]) and math.isfinite(obj["initial"])
    assert obj["iterations"] == 2 and len(obj["log_likelihood"]) == 2 and obj["log_likelihood"][1] >= obj["log_likelihood"][0]
    for rec in obj["steps"]:
        assert rec["after"] >= rec["before"]
    assert learned["started_from"] == "least squares on the demos"
    # model_select=prediction (the default): the 1 s prediction score of the start and of
    # every iterate, and the kept one: the last within 5 % of the start, else the start
    sc, kept = obj["prediction_score"], obj["kept_iteration"]
    assert len(sc) == obj["iterations"] + 1 and all(math.isfinite(v) for v in sc)
    assert kept == max(i for i, v in enumerate(sc) if v <= sc[0] + 0.05) and "kept" in learned
    saved = json.loads((out / "model.json").read_text())
    assert saved["params"] == learned["params"] and set(saved) >= {"params", "fit", "dataset"}
    assert saved["params"] != {k: v * 1.2 for k, v in DEFAULT_PARAMS.items()}
    assert summary["model"]["used"] == "model.json"
    assert load_dynamics({"params": str(out / "model.json")}, torch.float64).params == pytest.approx(saved["params"])
    with pytest.raises(CommandError, match="learn"):
        run_train(_cfg(root, tmp_path / "o2", model={"params": None, "learn": "maybe"}))
