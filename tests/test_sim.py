"""Tests of heli_torch.sim: the simulator reduces to the crude model with every effect
off, and each effect, switched on alone, changes the accelerations where it should
and nowhere else."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from heli_torch.sim import HeliSim, SimConfig
from heli_torch.sim.physics import axial_induced_velocity, steady_induced_inflow
from heli_torch.state import hover_state

F64 = torch.float64


def only(*names: str, **sizes) -> SimConfig:
    """All effects off except ``names``."""
    cfg = SimConfig.all_off()
    for n in names:
        getattr(cfg, n).enabled = True
    return cfg


def state(B: int = 1, alt: float = 50.0, vel=(0.0, 0.0, 0.0)) -> torch.Tensor:
    x = hover_state((B,), altitude=alt)
    x[:, 3:6] = torch.as_tensor(vel, dtype=F64)
    return x


def act(*u: float, B: int = 1) -> torch.Tensor:
    return torch.tensor(u, dtype=F64).expand(B, 4).clone()


def accel_at(cfg: SimConfig, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    sim = HeliSim(cfg, batch_size=x.shape[0])
    sim.reset(x, action=u)
    return sim.true_accel()


CRUDE_HOVER_U4 = 9.80665 / 42.15


# ---- the crude-model special case --------------------------------------------------
@pytest.mark.parametrize("B", [1, 3])
def test_all_off_equals_crude_model(B):
    from heli_torch.dynamics import CrudeModel

    g = torch.Generator().manual_seed(B)
    cfg = SimConfig.all_off()
    sim = HeliSim(cfg, batch_size=B)
    x0 = state(B, alt=60.0)
    x0[:, 3:6] = torch.randn(B, 3, generator=g, dtype=F64)
    x0[:, 10:13] = 0.3 * torch.randn(B, 3, generator=g, dtype=F64)
    sim.reset(x0)
    model = CrudeModel(params=cfg.base)
    dt, T = 0.02, 100  # 2 s, 4 RK4 substeps per frame at 200 Hz
    t = torch.arange(T, dtype=F64) * dt
    phase = 6.0 * torch.rand(B, 4, generator=g, dtype=F64)
    U = 0.3 * torch.sin(2.0 * t[None, :, None] + phase[:, None, :]) + torch.tensor([0, 0, 0, 0.23], dtype=F64)
    x = x0.clone()
    for k in range(T):
        sim.step(U[:, k], dt)
        x = model.step(x, U[:, k], dt, substeps=4)
    assert (x[:, :3] - x0[:, :3]).abs().max() > 1.0  # it really moved
    assert torch.allclose(sim.state, x, rtol=1e-9, atol=1e-9)
    assert torch.allclose(sim.true_accel(), model.accel(sim.state, U[:, -1]), rtol=1e-9, atol=1e-9)


def test_quaternion_stays_unit_and_float32_works():
    for dtype in (F64, torch.float32):
        sim = HeliSim(SimConfig(), batch_size=2, dtype=dtype)
        tr = sim.trim()
        assert tr.converged.all()
        u = tr.action
        for k in range(50):
            sim.step(u + 0.2 * math.sin(0.3 * k), 0.02)
        q = sim.state[:, 6:10]
        assert q.dtype == dtype
        tol = 1e-12 if dtype == F64 else 1e-6
        assert (q.norm(dim=-1) - 1).abs().max() < tol
        assert torch.isfinite(sim.state).all() and not sim.crashed.any()


@pytest.mark.parametrize("B", [1, 4])
def test_hover_trim_holds(B):
    cfg = SimConfig()
    cfg.wind.turbulence_std = (0.0, 0.0, 0.0)
    sim = HeliSim(cfg, batch_size=B)
    x = state(B, alt=20.0)
    yaw = torch.linspace(0.0, 2.0, B, dtype=F64)
    x[:, 6], x[:, 9] = torch.cos(yaw / 2), torch.sin(yaw / 2)
    tr = sim.trim(x)
    assert tr.converged.all() and tr.residual.abs().max() < 1e-8
    # the model-form equivalent agrees with the crude hover collective
    assert (tr.action[:, 3] - CRUDE_HOVER_U4).abs().max() < 0.1
    sim.reset(tr.state, action=tr.action)
    for _ in range(50):
        sim.step(tr.action, 0.02)
    assert (sim.state[:, :3] - tr.state[:, :3]).abs().max() < 1e-4
    assert sim.state[:, 10:13].abs().max() < 1e-5
    assert (sim.rotor_speed - sim.nominal_rotor_speed).abs().max() < 1e-6


# ---- one test per effect ------------------------------------------------------------
def test_inflow_model_limits():
    x = torch.tensor([1.0, 0.0, -1.0, -2.0, -3.0], dtype=F64)
    y = axial_induced_velocity(x)
    assert torch.allclose(y[:2], -x[:2] / 2 + torch.sqrt(x[:2] ** 2 / 4 + 1))  # momentum climb
    assert torch.allclose(y[4], -x[4] / 2 - torch.sqrt(x[4] ** 2 / 4 - 1))  # windmill
    assert torch.allclose(axial_induced_velocity(torch.tensor([-2.0 + 1e-9, -2.0 - 1e-9], dtype=F64)), torch.ones(2, dtype=F64), atol=1e-4)
    ct = torch.full((3,), 0.002, dtype=F64)
    lam = steady_induced_inflow(ct, torch.tensor([0.0, 0.2, 0.4], dtype=F64), torch.zeros(3, dtype=F64))
    assert torch.allclose(lam[0], torch.sqrt(ct[0] / 2), rtol=1e-4)  # hover
    glauert = ct[1:] / (2 * torch.tensor([0.2, 0.4], dtype=F64))  # high-speed limit
    assert torch.allclose(lam[1:], glauert, rtol=0.02)


def test_translational_lift():
    u = act(0, 0, 0, 0.28)
    V = [0.0, 5.0, 10.0, 15.0, 20.0]
    on = torch.cat([accel_at(only("translational_lift"), state(vel=(v, 0, 0)), u) for v in V])
    off = torch.cat([accel_at(SimConfig.all_off(), state(vel=(v, 0, 0)), u) for v in V])
    thrust = -on[:, 2]
    gains = thrust.diff()
    assert (gains > 0).all()  # thrust rises with airspeed at fixed collective ...
    assert (gains.diff() < 0).all()  # ... with diminishing returns
    assert thrust[2] > 1.3 * thrust[0]
    assert torch.allclose(on[:, [0, 1, 3, 4, 5]], off[:, [0, 1, 3, 4, 5]])  # nowhere else
    climb = accel_at(only("translational_lift"), state(vel=(0, 0, -2.0)), u)  # climbing: less thrust
    assert -climb[0, 2] - 0.49 * 2.0 < thrust[0]


def test_ground_effect():
    cfg = only("ground_effect")
    D = 2 * cfg.rotor.radius
    hub = cfg.rotor.hub_height
    u = act(0, 0, 0, 0.23)
    heights = [0.2 * D - hub, 0.5 * D - hub, 1.5 * D - hub, 2.0 * D - hub + 0.01, 4 * D]
    a = torch.cat([accel_at(cfg, state(alt=h), u) for h in heights])
    oge = accel_at(SimConfig.all_off(), state(), u)
    ratio = a[:, 2] / oge[0, 2]
    R = cfg.rotor.radius
    assert ratio[0] == pytest.approx(1 / (1 - (R / (4 * max(0.2 * D, 0.5 * R))) ** 2))  # Cheeseman-Bennett
    assert ratio[1] == pytest.approx(1 / (1 - (R / (4 * 0.5 * D)) ** 2))
    assert ratio[0] > ratio[1] > ratio[2] > 1.0
    assert ratio[2] < 1.02
    assert (ratio[3:] == 1.0).all()  # none above two diameters
    assert torch.equal(a[:, [0, 1, 3, 4, 5]], oge.expand(5, 6)[:, [0, 1, 3, 4, 5]])


def test_rotor_droop_with_collective():
    def speed(u4, power, T=50):  # rotor speed ratio after T frames, and its minimum
        cfg = only("translational_lift", "rotor_speed")
        cfg.rotor_speed.max_power = power
        sim = HeliSim(cfg)
        sim.reset(state(alt=200.0))
        om = []
        for _ in range(T):
            sim.step(act(0, 0, 0, u4), 0.02)
            om.append(sim.rotor_speed / sim.nominal_rotor_speed)
        return float(om[-1]), float(torch.cat(om).min())

    trim, trim_min = speed(0.28, 1500.0)
    heavy, heavy_min = speed(1.0, 1500.0)
    unlimited, unlimited_min = speed(1.0, 1e6)
    assert trim_min > 0.998  # the governor holds the head speed in hover
    assert heavy_min < unlimited_min < 0.97  # a collective step droops the rotor ...
    assert heavy < 0.975 and unlimited > 0.99  # ... and beyond the engine's power it stays drooped


def test_autorotation():
    cfg = only("translational_lift", "rotor_speed")
    sim = HeliSim(cfg, batch_size=2)
    x = state(2, alt=200.0)
    x[1, 5] = 8.0  # a steady autorotative descent at 8 m/s
    u = torch.tensor([[0, 0, 0, 0.28], [0, 0, 0, -0.3]], dtype=F64)
    sim.reset(x, action=u)
    sim.engine_on = False
    for _ in range(50):
        sim.step(u, 0.02)
    ratio = sim.rotor_speed / sim.nominal_rotor_speed
    omdot = sim.true_accel(with_rotor=True)[:, 6]
    assert omdot[0] < -5.0 and omdot[1] > omdot[0] + 5.0
    assert ratio[0] < 0.92  # level, engine off: the rotor decays
    assert ratio[1] > 0.97  # descending: upflow through the disc keeps it spinning
    assert 6.0 < sim.state[1, 5] < 10.0  # and the descent stays steady-ish
    assert sim.internal["inflow"][1] + (-sim.state[1, 5]) / (sim.rotor_speed[1] * cfg.rotor.radius) < 0  # upflow
    sim.engine_on = True  # engine back on: the governor restores the head speed
    sim.reset(x, action=u)
    for _ in range(25):
        sim.step(u, 0.02)
    assert (sim.rotor_speed[0] / sim.nominal_rotor_speed) > 0.995


def test_flapping_lag():
    cfg = only("flapping")
    tau = cfg.flapping.time_constant
    sim = HeliSim(cfg)
    u0 = act(0, 0, 0, CRUDE_HOVER_U4)
    sim.reset(state(), action=u0)
    h, n = 0.005, int(4 * cfg.flapping.time_constant / 0.005)
    u = act(0.2, 0, 0, CRUDE_HOVER_U4)
    pdot = []
    for _ in range(n):
        sim.step(u, h)
        pdot.append(sim.true_accel()[0, 3])
    pdot = torch.stack(pdot)
    # Reference: the linear tip-path-plane model in hover, exactly (matrix exponential):
    # tau bdot = -b - tau p + G u_1,  pdot = k b,  k = (K_beta + m g h) / I_xx, G k = C_1.
    k = (cfg.flapping.hub_stiffness + cfg.mass * cfg.gravity * cfg.rotor.hub_height) / cfg.inertia[0]
    G = cfg.base["C_1"] / k
    A = torch.tensor([[-1 / tau, -1.0, G * 0.2 / tau], [k, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=F64)
    t = h * torch.arange(1, n + 1, dtype=F64)
    z = torch.linalg.matrix_exp(A * t[:, None, None])[:, :, 2]  # from (b, p, 1) = (0, 0, 1)
    assert torch.allclose(pdot, k * z[:, 0], rtol=1e-5, atol=1e-6)
    target = cfg.base["C_1"] * 0.2  # the crude model's immediate response
    assert accel_at(SimConfig.all_off(), state(), u)[0, 3] == pytest.approx(target)
    assert pdot[0] < 0.15 * target  # delayed ...
    assert 0.5 < pdot[int(round(tau / h)) - 1] / target < 0.7  # ... by about tau (1 - 1/e at t = tau)
    assert sim.true_accel()[0, 5] == pytest.approx(0.0, abs=1e-12)  # and no yaw


def test_torque_reaction_and_collective_yaw_coupling():
    cfg = only("torque")
    base = act(0, 0, 0, CRUDE_HOVER_U4)
    assert accel_at(cfg, state(), base)[0, 5] == pytest.approx(0.0, abs=1e-9)  # tail trimmed in hover
    up = act(0, 0, 0, 0.6)
    r0 = accel_at(cfg, state(), up)[0, 5]
    assert r0 < -1.0  # more collective, more torque: the nose swings left
    assert accel_at(SimConfig.all_off(), state(), up)[0, 5] == 0.0  # the crude model has no coupling
    r1 = accel_at(cfg, state(), act(0, 0, 1.0, 0.6))[0, 5]
    u3 = -r0 / (r1 - r0)  # rdot is linear in u_3
    comp = act(0, 0, float(u3), 0.6)
    assert accel_at(cfg, state(), comp)[0, 5] == pytest.approx(0.0, abs=1e-9)
    sims = {}
    for name, u in (("open", up), ("comp", comp)):
        sim = HeliSim(cfg)
        sim.reset(state(), action=base)
        for _ in range(5):
            sim.step(u, 0.02)
        sims[name] = sim.state[0, 12]
    assert sims["open"] < -0.2 and abs(sims["comp"]) < 0.15 * abs(sims["open"])  # (climbing adds torque)
    a = accel_at(cfg, state(), up)[0]
    assert a[1] < 0 and a[3] != 0  # tail thrust: side force and a rolling moment


@pytest.mark.parametrize("replace_linear", [True, False])
def test_quadratic_drag(replace_linear):
    cfg = only("quadratic_drag")
    cfg.quadratic_drag.replace_linear = replace_linear
    V = [5.0, 10.0, -10.0]
    u = act(0, 0, 0, CRUDE_HOVER_U4)
    on, off = [], []
    for v in V:
        x = state(vel=(v, v / 2, v / 4))
        on.append(accel_at(cfg, x, u))
        off.append(accel_at(SimConfig.all_off(), x, u))
    on, off = torch.cat(on), torch.cat(off)
    lin = torch.tensor([cfg.base["A_x"], cfg.base["A_y"], cfg.base["A_z"]], dtype=F64) * torch.tensor(V, dtype=F64)[:, None] * torch.tensor([1, 0.5, 0.25], dtype=F64)
    d = on[:, :3] - off[:, :3] + (lin if replace_linear else 0.0)  # the quadratic part alone
    assert torch.allclose(d[1, :3] / d[0, :3], torch.full((3,), 4.0, dtype=F64))  # ~ v^2
    assert torch.allclose(d[2, :3], -d[1, :3])  # opposes the motion
    expect = -0.5 * cfg.rotor.air_density * torch.tensor(cfg.quadratic_drag.drag_area, dtype=F64) / cfg.mass
    assert torch.allclose(d[1, :3], expect * torch.tensor([100.0, 25.0, 6.25], dtype=F64))
    assert torch.equal(on[:, 3:], off[:, 3:])


def test_steady_wind_is_air_relative():
    cfg = only("wind")
    cfg.wind.steady = (5.0, -2.0, 0.0)
    cfg.wind.turbulence_std = (0.0, 0.0, 0.0)
    u = act(0, 0, 0, CRUDE_HOVER_U4)
    still = accel_at(cfg, state(), u)  # ground speed zero in a 5 m/s wind ...
    moving = accel_at(SimConfig.all_off(), state(vel=(-5.0, 2.0, 0.0)), u)  # ... = flying into still air
    assert torch.allclose(still, moving)
    assert still[0, 0] > 0  # pushed downwind


def test_turbulence_statistics():
    cfg = only("wind")
    cfg.wind.turbulence_std = (0.5, 0.3, 0.2)
    cfg.wind.turbulence_time_constant = 0.05
    sim = HeliSim(cfg, batch_size=400, seed=3)
    for _ in range(10):
        sim.step(act(0, 0, 0, CRUDE_HOVER_U4, B=400), 0.05)
    std = sim.internal["wind"].std(0)
    assert torch.allclose(std, torch.tensor([0.5, 0.3, 0.2], dtype=F64), rtol=0.15)


@pytest.mark.parametrize("names", [(), ("payload",)])
def test_mass_change(names):
    cfg = only(*names)
    sim = HeliSim(cfg, batch_size=2)
    sim.set_mass(torch.tensor([5.0, 6.0], dtype=F64))
    u4 = sim.trim(state(2), attitude=False).action[:, 3]
    assert u4[1] > u4[0]
    assert u4[1] / u4[0] == pytest.approx(6.0 / 5.0)  # crude thrust: u_4 ~ m g / (m_0 C_4)
    cfg = only("payload")
    cfg.payload.mass_rate = -0.1
    sim = HeliSim(cfg)
    sim.step(act(0, 0, 0, CRUDE_HOVER_U4), 1.0)
    assert sim.mass[0] == pytest.approx(4.9)
    with pytest.raises(ValueError, match="mass"):
        sim.set_mass(-1.0)


def test_cg_offset_moment_proportional_to_thrust():
    cfg = only("cg_offset")
    cfg.cg_offset.offset = (0.02, -0.01, 0.0)
    a = torch.cat([accel_at(cfg, state(), act(0, 0, 0, u4)) - accel_at(SimConfig.all_off(), state(), act(0, 0, 0, u4))
                   for u4 in (0.2, 0.4)])  # fmt: skip
    thrust = -cfg.base["C_4"] * torch.tensor([0.2, 0.4], dtype=F64) * cfg.mass  # N
    Ixx, Iyy, _ = cfg.inertia
    assert torch.allclose(a[:, 4], -thrust * 0.02 / Iyy)  # c.g. forward: nose-down moment
    assert torch.allclose(a[:, 3], -thrust * 0.01 / Ixx)  # c.g. left: roll left
    assert (a[:, [0, 1, 2, 5]] == 0).all()


def test_cyclic_cross_coupling():
    cfg = only("cyclic_cross_coupling")
    psi = math.radians(cfg.cyclic_cross_coupling.phase_deg)
    u = act(0, 0.3, 0, CRUDE_HOVER_U4)
    on = accel_at(cfg, state(), u)[0]
    off = accel_at(SimConfig.all_off(), state(), u)[0]
    assert off[3] == 0 and on[3] != 0  # longitudinal cyclic also rolls
    Ixx, Iyy, _ = cfg.inertia
    assert (on[3] * Ixx) / (on[4] * Iyy) == pytest.approx(-math.tan(psi))  # moment rotated by psi
    assert (on[3] * Ixx) ** 2 + (on[4] * Iyy) ** 2 == pytest.approx((off[4] * Iyy) ** 2)  # same magnitude
    assert torch.equal(on[[0, 1, 2, 5]], off[[0, 1, 2, 5]])


def test_actuator_lag():
    cfg = only("actuator_lag")
    tau = cfg.actuator_lag.time_constant
    sim = HeliSim(cfg)
    sim.reset(state(), action=act(0, 0, 0, CRUDE_HOVER_U4))
    step = act(0.5, -0.4, 0.3, 0.6)
    sim.step(step, tau)
    expect = act(0, 0, 0, CRUDE_HOVER_U4) + (step - act(0, 0, 0, CRUDE_HOVER_U4)) * (1 - math.exp(-1))
    assert torch.allclose(sim.internal["actuator"], expect, atol=1e-6)  # first order, time constant tau
    from heli_torch.dynamics import CrudeModel

    crude = CrudeModel(params=cfg.base)  # forces follow the servo positions, not the command
    assert torch.allclose(sim.true_accel(), crude.accel(sim.state, sim.internal["actuator"]), atol=1e-12)
    assert not torch.allclose(sim.true_accel(), crude.accel(sim.state, step))


def test_sensor_noise_statistics():
    cfg = SimConfig.all_off()
    cfg.sensors.enabled = True
    B = 1500
    sim = HeliSim(cfg, batch_size=B, seed=7)
    for _ in range(3):
        sim.step(act(0, 0, 0, CRUDE_HOVER_U4, B=B), 0.02)
    m = sim.measure()
    x = sim.state
    assert ((m["state"][:, 6:10].norm(dim=-1) - 1).abs() < 1e-12).all()
    s = cfg.sensors
    err_att = 2 * (m["state"][:, 7:10] * m["state"][:, 6:7] - x[:, 7:10] * x[:, 6:7])  # ~ body rotation vector at level
    checks = [
        ((m["state"][:, 0:3] - x[:, 0:3]).std(0), s.pos_std),
        ((m["state"][:, 3:6] - x[:, 3:6]).std(0), s.vel_std),
        (err_att.std(0), math.radians(s.att_std_deg)),
        ((m["state"][:, 10:13] - x[:, 10:13]).std(0), s.rate_std),
        ((m["rotor_speed"] - sim.rotor_speed).std(0, keepdim=True), s.rotor_speed_std),
    ]
    for got, want in checks:
        assert torch.allclose(got, torch.full_like(got, want), rtol=0.1)
    assert torch.equal(sim.measure()["state"], m["state"])  # one draw per step
    quiet = HeliSim(SimConfig.all_off())
    assert torch.equal(quiet.measure()["state"], quiet.state)


# ---- ground, crashes, inputs --------------------------------------------------------
def test_ground_contact_landing_and_crash():
    cfg = SimConfig.all_off()
    sim = HeliSim(cfg, batch_size=3)
    x = state(3, alt=0.0)
    x[1, 2], x[1, 5] = -0.05, 1.0  # gentle touchdown
    x[2, 2], x[2, 5] = -0.5, 5.0  # too fast
    sim.reset(x, action=act(0, 0, 0, 0.0, B=3))
    for _ in range(25):
        sim.step(act(0, 0, 0, 0.1, B=3), 0.02)
    assert sim.crashed.tolist() == [False, False, True]
    assert sim.landed[:2].all()
    assert (sim.state[:2, 2] == 0).all() and (sim.state[:2, 5] == 0).all()
    frozen = sim.state[2].clone()
    sim.step(act(0, 0, 0, 1.0, B=3), 0.1)
    assert torch.equal(sim.state[2], frozen)  # a crashed helicopter stays put
    assert sim.state[0, 2] < 0 and not sim.landed[0]  # full collective lifts off
    from heli_torch.geometry import quat_from_euler, quat_to_euler

    tilted = state(1, alt=0.0)
    tilted[0, 6:10] = quat_from_euler(*torch.tensor([0.2, -0.3, 1.0], dtype=F64))
    sim = HeliSim(cfg)
    sim.reset(tilted, action=act(0, 0, 0, 0.0))
    sim.step(act(0, 0, 0, 0.0), 0.5)
    eul = quat_to_euler(sim.state[0, 6:10])
    assert eul[:2].abs().max() < 1e-3 and eul[2] == pytest.approx(1.0, abs=0.05)  # settles level on the skids
    assert sim.landed[0] and not sim.crashed[0]


def test_bad_inputs_raise():
    sim = HeliSim(SimConfig.all_off(), batch_size=2)
    with pytest.raises(ValueError, match="action"):
        sim.step(torch.zeros(3, 4, dtype=F64), 0.02)
    with pytest.raises(ValueError, match="state"):
        sim.reset(torch.zeros(2, 12, dtype=F64))
    with pytest.raises(ValueError, match="action"):
        sim.step(torch.full((2, 4), float("nan"), dtype=F64), 0.02)
    with pytest.raises(ValueError, match="dt"):
        sim.step(torch.zeros(2, 4, dtype=F64), 0.0)


def test_config_round_trip_and_yaml():
    import yaml

    cfg = SimConfig()
    cfg.wind.steady = (1.0, 2.0, 0.0)
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="flapping.tau"):
        SimConfig.from_dict({"flapping": {"tau": 0.1}})
    with pytest.raises(ValueError, match="bogus"):
        SimConfig.from_dict({"bogus": 1})
    assert set(SimConfig.all_off().enabled_effects()) == set()
    from heli_torch.dynamics import DEFAULT_PARAMS

    assert SimConfig().base == pytest.approx(DEFAULT_PARAMS)  # copied numbers, not an import
    path = Path(__file__).resolve().parents[1] / "conf" / "sim" / "default.yaml"
    assert SimConfig.from_dict(yaml.safe_load(path.read_text())) == SimConfig()


def test_reproducible_with_seed():
    runs = []
    for _ in range(2):
        sim = HeliSim(SimConfig(), batch_size=2, seed=11)
        for _ in range(10):
            sim.step(sim.trim(attitude=False).action, 0.02)
        runs.append(sim.measure()["state"])
    assert torch.equal(runs[0], runs[1])


def test_batch_independence():
    """A helicopter flies the same, bit for bit, alone or in a batch."""
    cfg = SimConfig()
    cfg.sensors.enabled = False
    cfg.wind.turbulence_std = (0.0, 0.0, 0.0)
    x = state(3, alt=30.0)
    x[:, 3] = torch.tensor([0.0, 3.0, -2.0], dtype=F64)
    u = torch.tensor([[0.1, -0.1, 0.05, 0.3], [0.0, 0.1, 0.0, 0.25], [-0.1, 0.0, 0.1, 0.35]], dtype=F64)
    many = HeliSim(cfg, batch_size=3)
    many.reset(x, action=u)
    one = HeliSim(cfg, batch_size=1)
    one.reset(x[1:2], action=u[1:2])
    for _ in range(10):
        many.step(u, 0.02)
        one.step(u[1:2], 0.02)
    assert torch.equal(many.state[1:2], one.state)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cfg = SimConfig()
    cfg.sensors.enabled = False
    cfg.wind.turbulence_std = (0.0, 0.0, 0.0)
    out = []
    for device in ("cpu", "cuda"):
        sim = HeliSim(cfg, batch_size=3, device=device)
        u = sim.trim().action + 0.05
        for _ in range(20):
            sim.step(u, 0.02)
        out.append(sim.state.cpu())
    assert torch.allclose(out[0], out[1], atol=1e-8)


# ---- gymnasium -----------------------------------------------------------------------
def test_gymnasium_env():
    import gymnasium as gym
    import numpy as np
    from gymnasium.utils.env_checker import check_env

    import heli_torch.sim  # noqa: F401  (registers)
    from heli_torch.sim import _register

    _register()  # idempotent
    env = gym.make("HeliTorch-v0")
    assert env.unwrapped.dt == 0.02
    check_env(env.unwrapped)
    x0 = state(alt=3.0)[0].numpy()
    obs, info = env.reset(seed=0, options={"state": x0, "rotor_speed": 160.0})
    assert obs.shape == (13,) and obs.dtype == np.float32
    assert abs(info["rotor_speed"] - 160.0) < 5 and info["time"] == 0.0
    assert np.allclose(info["true_state"], x0)
    terminated = False
    for _ in range(200):  # collective down: falls 3 m and crashes
        obs, reward, terminated, truncated, info = env.step(np.array([0, 0, 0, -1.0], dtype=np.float32))
        if terminated:
            break
    assert terminated and info["crashed"]
    with pytest.raises(ValueError, match="option"):
        env.reset(options={"altitude": 3})
