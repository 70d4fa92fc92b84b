"""Discovery against a simulator (``model.source=env``): the project's own
``HeliTorch-v0`` with every effect off is the simulation, a world with a steady wind the
"real helicopter". The wind is named and measured, the augmented simulation (env +
terms) steps like the world, and an env that breaks the conventions is named in one
line."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from heli_torch.discrepancy import discover
from heli_torch.discrepancy.replay import EnvError, EnvReplay
from heli_torch.sim import HeliSim, SimConfig
from heli_torch.workflows.scenarios import scenario_config

ROOT = Path(__file__).resolve().parents[1]
WIND = (3.0, -2.0, 0.0)
SIM_ENV = {"id": "HeliTorch-v0", "kwargs": {"config": SimConfig.all_off(physics_hz=100.0).to_dict(), "dt": 0.02}}


@pytest.fixture(scope="module")
def windy():
    """Identification flights in the crude world plus a steady wind (no gusts, no noise)."""
    from heli_torch.dynamics.excitation import SimulatorPlant, excitation_flights

    cfg = scenario_config(["wind"], gusts=0.0, sensors=False)
    sim = HeliSim(cfg, batch_size=3, seed=0)
    fl = excitation_flights(SimulatorPlant(sim, altitude=30.0), 3, 8.0, 0.02, seed=0)
    return fl, cfg


def test_env_mode_names_the_wind_the_simulator_leaves_out(windy, tmp_path):
    fl, cfg = windy
    d = discover(fl.states, fl.actions, fl.dt, env=SIM_ENV, holdout=0.34)
    found = [f["effect"] for f in d.findings]
    assert found == ["wind"], found
    c = d.findings[0]["coefficients"]
    assert c["wind_n_m_s"]["value"] == pytest.approx(WIND[0], rel=0.03)
    assert c["wind_e_m_s"]["value"] == pytest.approx(WIND[1], rel=0.03)
    assert d.extra["source"] == "env:HeliTorch-v0" and not d.design.refit and d.extra["env_deterministic"]
    # the crude part of the augmented model is the crude model fitted to the simulator: its own base
    base = cfg.base
    for k in ("A_x", "A_y", "A_z", "C_1", "C_4", "B_x"):
        assert d.augmented.params[k] == pytest.approx(base[k], rel=1e-2, abs=1e-4), k  # (trapezoid vs its RK4)
    b, a = d.fit["baseline"]["multi_step_rmse"], d.fit["augmented"]["multi_step_rmse"]
    assert a["u"] < 0.1 * b["u"] and a["v"] < 0.1 * b["v"], (b, a)


def test_augmented_env_steps_like_the_world(windy, tmp_path):
    """The simulator (effects off) plus the wind term, as a gymnasium env, against the
    windy world itself: the same next states from the same state and actions (to the
    Heun correction's error with the true wind; to the estimate's with the discovered)."""
    import gymnasium as gym

    from heli_torch.discrepancy import AugmentedModel, TermConsts
    from heli_torch.discrepancy.augmented_env import register_augmented_env, write_augmented_env

    fl, cfg = windy
    d = discover(fl.states, fl.actions, fl.dt, env=SIM_ENV, holdout=0.0, evaluate=False)
    exact = AugmentedModel(cfg.base, [{"effect": "wind", "coefs": list(WIND[:2])}], TermConsts.from_params(cfg.base))
    register_augmented_env("HeliTorchTest-Augmented-v0")
    x = fl.states[0, 100].double()
    u = fl.actions[0, 100:110].double()
    for model, tol in ((exact, 2e-5), (d.augmented, 3e-3)):
        path = write_augmented_env(tmp_path / "augmented_env.json", SIM_ENV, model)
        spec = json.loads(path.read_text())
        assert spec["kind"] == "heli_torch.augmented_env" and spec["env"]["entry_point"] == "heli_torch.sim.env:HeliEnv"
        env = gym.make("HeliTorchTest-Augmented-v0", spec=str(path)).unwrapped
        world = HeliSim(cfg, batch_size=1)
        env.reset(seed=0, options={"state": x.numpy()})
        world.reset(x[None], action=u[:1])
        for k in range(10):
            obs, _, term, trunc, info = env.step(u[k].numpy().astype(np.float32))
            world.step(u[k : k + 1], 0.02)
            xw = world.state[0].numpy()
            assert not term and np.allclose(info["true_state"], obs, atol=1e-6)
            assert np.allclose(obs[0:6], xw[0:6], atol=tol) and np.allclose(obs[10:13], xw[10:13], atol=tol), (k, obs - xw)
        plain = HeliSim(SimConfig.all_off(physics_hz=100.0), batch_size=1)  # and the simulator alone does not
        plain.reset(x[None], action=u[:1])
        for k in range(10):
            plain.step(u[k : k + 1], 0.02)
        assert np.abs(plain.state[0].numpy()[3:6] - xw[3:6]).max() > 0.05  # 0.2 s of a 3.6 m/s wind


import gymnasium as gym  # noqa: E402


class NoDt(gym.Env):
    """Follows the conventions except for a ``dt``."""

    observation_space = gym.spaces.Box(-1e5, 1e5, (13,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        x = np.zeros(13)
        x[6] = 1.0
        if options and "state" in options:
            x = np.asarray(options["state"], dtype=np.float64)
        return x.astype(np.float32), {}

    def step(self, action):
        raise NotImplementedError


class NoOptions(NoDt):
    dt = 0.02

    def reset(self, seed=None):
        x = np.zeros(13)
        x[6] = 1.0
        return x.astype(np.float32), {}


def test_an_env_without_dt_or_reset_options_is_named():
    with pytest.raises(EnvError, match=r"has no attribute dt"):
        EnvReplay(NoDt())
    with pytest.raises(EnvError, match=r"reset\(\) takes no options"):
        EnvReplay(NoOptions())


def test_diagnose_names_a_bad_env_in_one_line(tmp_path, capsys):
    """The command (diagnose.py's body under the one-line error handler): an env lacking
    ``dt`` (or reset options) gives one line naming it, exit code 2, and no output dir."""
    from heli_torch.data import write_dataset
    from heli_torch.dynamics.crude import CrudeModel
    from heli_torch.dynamics.excitation import excitation_flights
    from heli_torch.workflows.common import run_cli

    sys.path.insert(0, str(ROOT))
    from diagnose import run_diagnose

    fl = excitation_flights(CrudeModel(), 1, 3.0, 0.02, seed=0)
    root = tmp_path / "rec"
    write_dataset(root, [dict(state=fl.states[0].float().numpy(), action=fl.actions[0].float().numpy(), task="id")], fps=50)
    base = {"data": {"root": str(root)}, "model": {"source": "env"}, "holdout": 0.25, "horizon_s": 1.0, "figures": False}
    for cls, what in (("NoDt", "has no attribute dt"), ("NoOptions", "reset() takes no options")):
        cfg = {**base, "out_dir": str(tmp_path / cls), "env": {"id": f"Bad{cls}-v0", "entry_point": f"{__name__}:{cls}"}}
        capsys.readouterr()
        assert run_cli(lambda: run_diagnose(cfg)) == 2
        lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and what in lines[0] and lines[0].startswith("error: env"), lines
    cfg = {**base, "out_dir": str(tmp_path / "x"), "env": {}}
    assert run_cli(lambda: run_diagnose(cfg)) == 2 and "needs env.id" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
