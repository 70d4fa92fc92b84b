"""eval.py's env handling: the project's env gets its kwargs defaults, a foreign env only
what the user gives; eval.py flies an env that knows nothing of ``dt`` or
``max_episode_steps`` with no extra flags; a constructor that rejects the kwargs given is
named in one line."""

import json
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



def test_eval_flies_an_augmented_model_with_hidden_states(tmp_path):
    """A discovered servo lag adds hidden states (the servo positions). The controller
    observes them (``HiddenStateObserver``: carried by the model from the controls
    applied; for a lag, exact up to the RK4 step). In a world with that lag (50 ms), on a
    target the lagged helicopter can fly, the augmented model tracks the attitude better
    than the crude model alone (measured 0.86 against 1.82 deg over 1.5 s, 0.3 stick),
    position alike. ``eval.py model.params=augmented_model.json`` takes it
    (``benchmarks/bench_discrepancy_flight.py`` flies it there)."""
    import math

    import torch

    from heli_torch.control.feedforward import inverse_controls
    from heli_torch.discrepancy import AugmentedModel, TermConsts
    from heli_torch.dynamics import CrudeModel
    from heli_torch.sim import SimConfig
    from heli_torch.state import hover_state
    from heli_torch.workflows.evaluate import HiddenStateObserver, _weights, fly, make_controller, score_flight, with_hidden_states

    base = dict(SimConfig.all_off().base)
    crude = CrudeModel(base)
    lag = AugmentedModel(base, [{"effect": "actuator_lag", "eta": 0.05, "coefs": [1.0]}], TermConsts.from_params(base), composed=True)
    assert lag.state_dim == 17
    # the target: the lagged model's own flight under sinusoidal sticks from hover (feasible in that world)
    T, dt = 30, 0.05
    t = torch.arange(T, dtype=torch.float64)[:, None] * dt
    x0 = hover_state(altitude=40.0)
    u0 = inverse_controls(crude, x0[None], torch.zeros(1, 6, dtype=torch.float64))[0]
    w = 2 * math.pi * torch.tensor([1.3, 0.9, 0.7, 1.1], dtype=torch.float64)
    ur = u0 + 0.3 * torch.tensor([1.0, 1.0, 0.4, 0.1], dtype=torch.float64) * torch.sin(w * t + torch.tensor([0.0, 1.0, 2.0, 0.5]))
    xs = [lag.extend_state(x0[None], u0[None])]
    for k in range(T - 1):
        xs.append(lag.step(xs[-1], ur[k][None], dt))
    xr = torch.cat(xs)[:, :13]
    cfg = {"control": {"dt": dt, "horizon": 10, "iters_per_step": 1}}
    env = make_env({"id": "HeliScenarioLag-v0", "entry_point": "heli_torch.workflows.scenarios:scenario_env",
                    "kwargs": {"effects": ["actuator_lag"], "gusts": 0.0, "sensors": False}})  # fmt: skip
    err = {}
    for name, m in (("crude", crude), ("lag", lag)):
        obs, wts, xc = None, None, xr
        if m.state_dim > 13:
            xc, wts = with_hidden_states(m, xr, ur, dt, _weights(cfg, xr.dtype))
            obs = HiddenStateObserver(m, xc[0, 13:])
            assert xc.shape == (T, 17) and wts["Q"].shape == (16, 16) and float(wts["Q"][12:, 12:].abs().sum()) == 0.0
        f = fly(env, make_controller(m, xc, ur, cfg, wts), xc[0], (T - 1) * dt, 0, observer=obs)
        assert f.measured.shape[-1] == 13 and not f.crashed
        err[name] = score_flight(f, xr, dt)["vs_target"]
    assert err["lag"]["rms_att_deg"] < 0.6 * err["crude"]["rms_att_deg"], err
    assert err["lag"]["rms_pos_m"] < 1.1 * err["crude"]["rms_pos_m"], err
    # the observer on a control sequence: the servo positions filtered from it
    x = lag.extend_state(x0[None], ur[:1])
    obs, z = HiddenStateObserver(lag, x[0, 13:]), []
    for k in range(T):
        z.append(obs.z.reshape(-1).clone())
        obs.advance(obs.extend(x0[None]), ur[k][None], dt)
    ref = lag.hidden_from_recording(x0[None, None].expand(1, T, 13), ur[None], dt)[0]
    assert torch.allclose(torch.stack(z), ref, atol=2e-3), float((torch.stack(z) - ref).abs().max())
    # eval.py's model.params takes it (trajectory learning does not: one line)
    from heli_torch.workflows.train import load_dynamics

    path = str(lag.save(tmp_path / "augmented_model.json"))
    assert load_dynamics({"params": path}, torch.float64, hidden_states=True).state_dim == 17
    with pytest.raises(CommandError, match="adds hidden states.*eval.py flies it"):
        load_dynamics({"params": path}, torch.float64)
