"""The simulator's mismatch effects (what discrepancy discovery must name) against their
closed forms, and the vector env against the single env."""

import math

import numpy as np
import pytest
import torch

from heli_torch.dynamics import CrudeModel
from heli_torch.sim import HeliSim, SimConfig
from heli_torch.state import hover_state

D = torch.float64


def _state(vel=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
    x = hover_state((1,), 20.0).clone()
    x[0, 3:6] = torch.tensor(vel, dtype=D)
    x[0, 10:13] = torch.tensor(rates, dtype=D)
    return x


def _accel(cfg, x, u):
    sim = HeliSim(cfg, batch_size=1)
    sim.reset(x, action=u)
    sim.step(u, 1e-4)  # the mapped action is what the step holds
    sim.reset(x, action=sim.last_action)
    return sim.true_accel()


def test_controls_scale_then_clip_the_servos():
    """``controls``: the servos hold clip(scale u, -limit, limit); accelerations are the
    crude model's at that servo position."""
    cfg = SimConfig.all_off()
    cfg.controls.enabled = True
    cfg.controls.scale = (0.8, 1.2, 1.0, 0.9)
    cfg.controls.limit = (0.5, 0.5, 1.0, 1.0)
    u = torch.tensor([[0.3, 0.6, -0.2, 0.25]], dtype=D)
    sim = HeliSim(cfg, batch_size=1)
    sim.reset(_state())
    sim.step(u, 0.01)
    applied = torch.tensor([[0.24, 0.5, -0.2, 0.225]], dtype=D)
    assert torch.allclose(sim.last_action, applied, atol=1e-12)
    assert torch.allclose(sim.true_accel(), CrudeModel(params=cfg.base).accel(sim.state, applied), atol=1e-12)


def test_inertia_error_divides_every_angular_acceleration():
    cfg = SimConfig.all_off()
    off = SimConfig.all_off()
    cfg.inertia_error.enabled = True
    cfg.inertia_error.scale = (2.0, 1.25, 0.5)
    x, u = _state(rates=(0.3, -0.2, 0.4)), torch.tensor([[0.1, -0.2, 0.05, 0.25]], dtype=D)
    a, a0 = _accel(cfg, x, u), _accel(off, x, u)
    assert torch.allclose(a[:, :3], a0[:, :3], atol=1e-12)
    assert torch.allclose(a[:, 3:], a0[:, 3:] / torch.tensor([2.0, 1.25, 0.5], dtype=D), atol=1e-12)


def test_payload_starts_at_its_initial_mass_and_stops_at_its_maximum():
    cfg = SimConfig.all_off()
    cfg.payload.enabled = True
    cfg.payload.initial_mass = 5.5
    cfg.payload.mass_rate = 1.0
    cfg.payload.max_mass = 6.0
    sim = HeliSim(cfg, batch_size=1)
    assert float(sim.mass[0]) == 5.5
    u = sim.trim(_state()).action
    for _ in range(3):
        sim.step(u, 0.2)
    assert float(sim.mass[0]) == pytest.approx(6.0)
    # translational accelerations scale with m_0 / m (nominal 5 kg)
    a = sim.true_accel()
    sim2 = HeliSim(SimConfig.all_off(), batch_size=1)
    sim2.reset(sim.state, action=sim.last_action)
    assert torch.allclose(a[:, :3], sim2.true_accel()[:, :3] * 5.0 / 6.0, atol=1e-12)


def test_sensor_bias_and_attitude_offset_are_constant_errors():
    from heli_torch.geometry import quat_exp, quat_mul

    cfg = SimConfig.all_off()
    cfg.sensors.enabled = True
    for k in ("pos_std", "vel_std", "att_std_deg", "rate_std", "rotor_speed_std"):
        setattr(cfg.sensors, k, 0.0)
    cfg.sensors.rate_bias = (0.02, -0.01, 0.005)
    cfg.sensors.att_offset_deg = (1.0, -2.0, 0.0)
    sim = HeliSim(cfg, batch_size=1)
    x = _state(rates=(0.1, 0.2, -0.1))
    sim.reset(x)
    m = sim.measure()["state"]
    assert torch.allclose(m[:, 10:13], x[:, 10:13] + torch.tensor([0.02, -0.01, 0.005], dtype=D), atol=1e-12)
    off = torch.deg2rad(torch.tensor([[1.0, -2.0, 0.0]], dtype=D))
    assert torch.allclose(m[:, 6:10], quat_mul(x[:, 6:10], quat_exp(off)), atol=1e-12)
    assert torch.allclose(m[:, 0:6], x[:, 0:6], atol=1e-12)


def test_pitch_profile_loads_slow_the_rotor():
    """``cyclic_torque`` / ``collective_torque`` add k_c (u_1^2 + u_2^2) + k_0 u_4^2 to the
    rotor's load: Omegadot drops by exactly that over I_r."""
    base = SimConfig.all_off()
    base.rotor_speed.enabled = True
    cfg = SimConfig.from_dict(base.to_dict())
    cfg.rotor_speed.cyclic_torque, cfg.rotor_speed.collective_torque = 3.0, 20.0
    from heli_torch.sim.physics import HeliPhysics

    x, u = _state(), torch.tensor([[0.3, -0.4, 0.0, 0.25]], dtype=D)
    sim = HeliSim(base, batch_size=1)
    sim.reset(x, action=u)  # the governor in equilibrium with the base load
    dw = [HeliPhysics(c).accel_and_rates(sim._Z, sim._env(u))[1][0, 0] for c in (base, cfg)]
    load = 3.0 * (0.09 + 0.16) + 20.0 * 0.0625
    assert float(dw[0] - dw[1]) == pytest.approx(load / cfg.rotor_speed.rotor_inertia, rel=1e-9)


def test_vector_env_flies_like_the_single_env():
    """``HeliTorch-v0``'s vector entry point: B helicopters reset at their own states fly
    exactly like B single envs (no noise, no wind)."""
    import gymnasium as gym

    import heli_torch.sim  # noqa: F401

    cfg = SimConfig.all_off().to_dict()
    cfg["translational_lift"] = {"enabled": True}
    B = 3
    venv = gym.make_vec("HeliTorch-v0", num_envs=B, vectorization_mode="vector_entry_point", config=cfg, dt=0.02)
    rng = np.random.default_rng(0)
    x0 = np.tile(hover_state((), 15.0).numpy(), (B, 1))
    x0[:, 3:6] = rng.normal(size=(B, 3))
    us = rng.uniform(-0.2, 0.2, size=(5, B, 4)) + np.array([0, 0, 0, 0.25])
    obs, _ = venv.reset(seed=0, options={"state": x0})
    vec = [obs]
    for k in range(5):
        vec.append(venv.step(us[k].astype(np.float32))[0])
    env = gym.make("HeliTorch-v0", config=cfg, dt=0.02).unwrapped
    for b in range(B):
        o, _ = env.reset(seed=0, options={"state": x0[b]})
        single = [o]
        for k in range(5):
            single.append(env.step(us[k, b].astype(np.float32))[0])
        assert np.allclose(np.stack(single), np.stack(vec)[:, b], atol=1e-6), b
    assert math.isfinite(float(np.stack(vec).sum()))
