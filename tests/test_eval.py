"""eval.py's workflow (the paper's comparison rows, refits on own flights) and the
autorotation pieces, against ground truth where there is one."""

import json
import math

import pytest
import torch

from heli_torch.data import load_demos, write_dataset
from heli_torch.dynamics import CrudeModel
from heli_torch.dynamics.crude import ROTOR_PARAM_NAMES
from heli_torch.state import hover_state
from heli_torch.workflows.autorotation import (
    crash_free_episodes,
    engine_cut_frames,
    identify_rotor_model,
    rotor_speed_reference,
    touchdown,
)
from heli_torch.workflows.common import CommandError
from heli_torch.workflows.evaluate import run_eval
from heli_torch.workflows.train import run_train

from synthetic import make_synthetic

D = torch.float64


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    s = make_synthetic(duration=2.0, n_demos=3, seed=2)
    base = tmp_path_factory.mktemp("ev")
    root = base / "demos"
    eps = [dict(state=s.state[k, : s.lengths[k]].float().numpy(), action=s.action[k, : s.lengths[k]].float().numpy(), task="synthetic")
           for k in range(3)]  # fmt: skip
    write_dataset(root, eps, fps=50)
    out = base / "learned"
    run_train({"dataset": {"root": str(root)}, "out_dir": str(out), "model": {"params": None}, "priors": "auto",
               "priors_library": {}, "learning": {"max_iters": 3}, "local_models": {"sigma_s": 0.5, "ridge": 20.0},
               "tensorboard": False, "progress": False})  # fmt: skip
    return out


def _eval_cfg(learned, out, **kw):
    cfg = {"learned": str(learned), "out_dir": str(out), "seed": 0, "threads": 1, "refits": 1,
           "compare": ["demos", "hand", "crude", "local", "refit"],
           "env": {"id": "HeliTorch-v0", "kwargs": {"dt": 0.02, "max_episode_steps": 100000}},
           "control": {"dt": 0.05, "horizon": 20, "iters_per_step": 1}}  # fmt: skip
    cfg.update(kw)
    return cfg


def test_eval_flies_every_row_and_refits_on_its_own_flight(learned, tmp_path, capsys):
    out = tmp_path / "eval"
    m = run_eval(_eval_cfg(learned, out))
    printed = capsys.readouterr().out
    # no sidecar, no maneuver program for the task: those rows are skipped with a reason
    assert "row 'demos' skipped" in printed and "row 'hand' skipped" in printed
    assert list(m["rows"]) == ["crude", "local", "refit1"] and m["final"] == "refit1"
    assert "| synthetic | (d) learned + local models |" in printed
    for name, r in m["rows"].items():
        assert not r["crashed"], name
        assert r["vs_target"]["rms_pos_m"] < 0.5, (name, r["vs_target"])  # a gentle 2 s trajectory, tracked
        assert 0.0 < r["control_effort"]["rms_u"] <= 1.0
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["rows"]["local"]["vs_target"] == pytest.approx(m["rows"]["local"]["vs_target"])
    fl = load_demos(out / "flight")
    assert fl.state.shape[-1] == 13 and fl.action.shape[-1] == 4 and fl.rotor_speed is not None
    assert fl.fps == 50 and int(fl.lengths[0]) == int(round(m["duration_s"] / 0.02))
    old = json.loads((learned / "local_models.json").read_text())
    new = json.loads((out / "local_models_refit1.json").read_text())
    assert new["steps"] == old["steps"] and new["param_names"] == old["param_names"]
    for name in ("crude", "local", "refit1"):
        assert (out / "flights" / name / "meta" / "info.json").exists()


def test_eval_names_a_bad_row_and_keeps_an_existing_out_dir(learned, tmp_path):
    with pytest.raises(CommandError, match=r"compare: unknown row\(s\) \['bogus'\]"):
        run_eval(_eval_cfg(learned, tmp_path / "e1", compare=["bogus"]))
    (tmp_path / "e2").mkdir()
    (tmp_path / "e2" / "mine.txt").write_text("keep")
    with pytest.raises(CommandError, match="already exists"):
        run_eval(_eval_cfg(learned, tmp_path / "e2", compare=["crude"]))
    assert (tmp_path / "e2" / "mine.txt").read_text() == "keep"


# ------------------------------------------------------------------ autorotation pieces


def test_engine_cut_is_found_where_the_governed_rotor_speed_starts_to_fall():
    g = torch.Generator().manual_seed(0)
    fps, N = 50.0, 400
    cuts = [120, 200, 310]
    om = torch.full((3, N), 167.5, dtype=D) + torch.randn(3, N, generator=g, dtype=D)  # 1 rad/s tachometer noise
    for k, c in enumerate(cuts):
        om[k, c:] -= 30.0 * (1 - torch.exp(-torch.arange(N - c, dtype=D) / fps / 0.5))
    found = engine_cut_frames(om, torch.tensor([N, N, N]), fps)
    for f, c in zip(found.tolist(), cuts):
        assert c <= f <= c + 15  # within 0.3 s after the cut
    assert engine_cut_frames(om[:, :100], torch.tensor([100] * 3), fps).tolist() == [-1, -1, -1]


def test_rotor_model_is_recovered_from_engine_off_flights():
    """Truth: 14-D crude-model glides after a cut (rotor speed governed before it)."""
    rotor = {"D_5": -60.0, "C_5": -0.05, "E_5": -15.0, "F_5": 1.0, "G_5": -2.0, "H_5": 4.0}  # an autorotating rotor
    truth = CrudeModel(rotor, rotor=True, dtype=D)
    g = torch.Generator().manual_seed(1)
    K, fps, n_on, n_off = 4, 50.0, 60, 250
    dt = 1.0 / fps
    x = hover_state((K,), 60.0).to(D)
    x = torch.cat((x, torch.full((K, 1), truth.omega0, dtype=D)), -1)
    x[:, 3] = 8.0
    states, actions = [], []
    for j in range(n_on + n_off):
        u = torch.zeros(K, 4, dtype=D)
        u[:, 3] = 0.05 + 0.15 * torch.sin(torch.tensor(j * dt * 2.1)) + 0.05 * torch.randn(K, generator=g, dtype=D)
        u[:, :3] = 0.08 * torch.randn(K, 3, generator=g, dtype=D)
        states.append(x.clone())
        actions.append(u)
        if j < n_on:  # engine on: the governor holds Omega_0
            x = truth.step(x, u, dt)
            x[:, 13] = truth.omega0
        else:
            x = truth.step(x, u, dt)
    X = torch.stack(states, 1)
    U = torch.stack(actions, 1)
    crude = CrudeModel({"A_z": -0.3, "C_4": -20.0}, dtype=D)  # engine-on heave row unlike the truth's
    model, res, cut = identify_rotor_model(X[..., :13], U, X[..., 13] + 0.0, torch.full((K,), n_on + n_off), fps, crude,
                                           ground_m=-1e9, fit_rows="rotor")  # fmt: skip
    assert ((cut >= n_on) & (cut <= n_on + 25)).all()
    want = dict(zip(truth.param_names, truth.theta.tolist()))
    got = dict(zip(model.param_names, model.theta.tolist()))
    assert X[:, -1, 13].min() > 0.5 * truth.omega0  # still flying on rotor energy
    for n in ROTOR_PARAM_NAMES:
        assert got[n] == pytest.approx(want[n], rel=0.05, abs=0.05), n
    for n in crude.param_names:  # the rest from the crude model
        assert got[n] == pytest.approx(float(crude.theta[crude.param_names.index(n)])), n
    assert set(ROTOR_PARAM_NAMES) <= set(model.param_names) and model.rotor
    # the default also takes the heave row from the engine-off fit
    model2, _, _ = identify_rotor_model(X[..., :13], U, X[..., 13] + 0.0, torch.full((K,), n_on + n_off), fps, crude, ground_m=-1e9)
    got2 = dict(zip(model2.param_names, model2.theta.tolist()))
    for n in ("A_z", "C_4", "D_4"):
        assert got2[n] == pytest.approx(want[n], rel=0.05, abs=0.05), n
    assert got2["B_x"] == pytest.approx(float(crude.theta[crude.param_names.index("B_x")]))
    with pytest.raises(ValueError, match="fit_rows"):
        identify_rotor_model(X[..., :13], U, X[..., 13] + 0.0, torch.full((K,), n_on + n_off), fps, crude, fit_rows="all")


def test_rotor_speed_reference_is_the_mean_of_the_aligned_frames():
    om = torch.tensor([[100.0, 110.0, 120.0, 0.0], [102.0, 112.0, 122.0, 124.0]], dtype=D)
    tau = torch.tensor([[0, 2, 4, 4], [0, 2, 4, 6]])
    ref = rotor_speed_reference(om, torch.tensor([3, 4]), tau, 8)
    assert ref.tolist() == pytest.approx([101.0, 106.0, 111.0, 116.0, 121.0, 122.5, 124.0, 124.0])


def test_touchdown_and_crash_detection_from_recordings():
    x = hover_state((1,), 5.0).to(D).repeat(50, 1)
    x[:, 2] = -torch.linspace(5.0, 0.0, 50, dtype=D)
    x[:, 5] = torch.linspace(3.0, 0.5, 50, dtype=D)
    om = torch.linspace(150.0, 100.0, 50, dtype=D)
    td = touchdown(x, om, touch_m=0.3)
    i = int((-x[:, 2] < 0.3).nonzero()[0, 0])
    assert td["time_index"] == i and td["vertical_speed_m_s"] == pytest.approx(float(x[i, 5]))
    hard = x.clone()
    hard[-1, 5] = 3.0
    tilted = x.clone()
    tilted[-1, 6:10] = torch.tensor([math.cos(0.3), math.sin(0.3), 0.0, 0.0])  # 34 deg roll
    S = torch.stack((x, hard, tilted))
    assert crash_free_episodes(S, torch.tensor([50, 50, 50])) == [0]


def test_smoothed_rotor_speed_reference_keeps_a_ramp_and_removes_jumps():
    T = 200
    tau = torch.arange(T)[None].repeat(2, 1)
    ramp = torch.linspace(160.0, 100.0, T, dtype=D)
    jumps = torch.where(torch.arange(T) % 2 == 0, 5.0, -5.0).to(D)
    om = torch.stack((ramp + jumps, ramp + jumps))
    ref = rotor_speed_reference(om, torch.tensor([T, T]), tau, T, smooth_steps=10.0)
    inner = slice(40, 160)  # away from the replicated ends
    assert (ref[inner] - ramp[inner]).abs().max() < 0.05


def test_autorotation_names_an_unknown_row_or_option_before_touching_anything(tmp_path):
    from heli_torch.workflows.autorotation import run_autorotation
    from heli_torch.workflows.common import CommandError

    out = tmp_path / "out"
    with pytest.raises(CommandError, match=r"rows: unknown \['bogus'\]"):
        run_autorotation({"learned": str(tmp_path / "none"), "out_dir": str(out), "rows": ["rotor_local", "bogus"]})
    with pytest.raises(CommandError, match=r"local_models: unknown \['sigma'\]"):
        run_autorotation({"learned": str(tmp_path / "none"), "out_dir": str(out), "local_models": {"sigma": 1.0}})
    with pytest.raises(CommandError, match=r"autorotation: .*rotor_wieght"):  # a misspelled option: the schema refuses it
        run_autorotation({"learned": str(tmp_path / "none"), "out_dir": str(out), "rotor_wieght": 0.1})
    with pytest.raises(CommandError, match=r"learned=DIR is required"):
        run_autorotation({"out_dir": str(out)})
    assert not out.exists()
