"""Maneuvers, the pilots' control law and the flying loop, against ground truth.

Ground truth used: tables are checked against their own derivatives (integration,
quaternion kinematics), interpolation against exact special cases, the control law
against the crude model it inverts, a recorded flight against an open-loop replay of
its actions in a fresh simulator, and the RMS metric against constructed offsets.
Full 5-demo quality checks on flip/loop/tic-toc/airshow live in benchmarks/bench_demos.py.
"""

import json
import math

import pytest
import torch

from heli_torch.dynamics import CrudeModel
from heli_torch.dynamics.crude import DEFAULT_PARAMS
from heli_torch.geometry import quat_exp, quat_mul, quat_angle_between, quat_rotate
from heli_torch.sim import HeliSim, SimConfig
from heli_torch.sim.fly import FlightResult, fly, intended_trajectory, position_rms, quiet_config
from heli_torch.sim.maneuvers import MANEUVERS, get_maneuver
from heli_torch.sim.reference import K_INV, K_UP
from heli_torch.sim.pilot import HumanPilot, LawState, PerfectPilot, PilotGains, pilot_action
from heli_torch.state import GRAVITY

D = torch.float64


# --------------------------------------------------------------------------- maneuvers


@pytest.mark.parametrize("name", sorted(MANEUVERS))
def test_tables_are_self_consistent(name):
    m = get_maneuver(name)
    dt = m.dt
    # position is the integral of velocity (trapezoid), acceleration its derivative
    dp = m.pos[1:] - m.pos[:-1]
    assert torch.allclose(dp, 0.5 * (m.vel[1:] + m.vel[:-1]) * dt, atol=1e-9)
    dv = (m.vel[2:] - m.vel[:-2]) / (2 * dt)
    assert torch.allclose(m.acc[1:-1], dv, atol=1e-6)
    # unit, sign-continuous quaternions; body rates reproduce the attitude: q_{k+1} = q_k exp(w dt)
    assert torch.allclose(m.quat.norm(dim=-1), torch.ones(m.quat.shape[0], dtype=D), atol=1e-9)
    assert bool(((m.quat[1:] * m.quat[:-1]).sum(-1) > 0).all())
    wh = 0.5 * (m.rate[1:] + m.rate[:-1])
    q_next = quat_mul(m.quat[:-1], quat_exp(wh * dt))
    err = quat_angle_between(q_next, m.quat[1:])
    assert float(err.max()) < 6e-3 and float(err.mean()) < 1e-4  # rad per 0.01 s step
    # the maneuver starts level and motionless-in-rotation, at a safe altitude
    assert float(m.rate[0].abs().max()) < 1e-6
    assert -float(m.pos[0, 2]) >= 20.0
    json.dumps(m.metadata())
    assert 5.0 <= m.duration <= 130.0


def test_get_maneuver_unknown_name_lists_valid_ones():
    with pytest.raises(ValueError, match="flip") as e:
        get_maneuver("barrel_roll")
    assert "airshow" in str(e.value)


def test_durations_are_typical():
    assert 8.0 <= get_maneuver("flip").duration <= 12.0
    assert 8.0 <= get_maneuver("roll").duration <= 12.0
    assert 8.0 <= get_maneuver("tictoc").duration <= 12.0
    assert 10.0 <= get_maneuver("loop").duration <= 20.0
    assert 15.0 <= get_maneuver("autorotation").duration <= 35.0
    assert 100.0 <= get_maneuver("airshow").duration <= 130.0


@pytest.mark.parametrize("batch", [1, 5])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_at_interpolates_exactly(batch, dtype):
    m = get_maneuver("loop")
    k = torch.randint(0, m.pos.shape[0] - 1, (batch,), generator=torch.Generator().manual_seed(0))
    r0 = m.at((k * m.dt).to(dtype))
    assert r0.pos.shape == (batch, 3) and r0.quat.shape == (batch, 4) and r0.thrust.shape == (batch,)
    assert r0.pos.dtype == dtype
    tol = 1e-9 if dtype == torch.float64 else 1e-3
    assert torch.allclose(r0.pos, m.pos[k].to(dtype), atol=tol * 100)
    mid = m.at(((k + 0.5) * m.dt).to(dtype))
    assert torch.allclose(mid.vel, (0.5 * (m.vel[k] + m.vel[k + 1])).to(dtype), atol=tol * 100)
    # clamped outside [0, duration]
    end = m.at(torch.tensor([1e3], dtype=dtype))
    assert torch.allclose(end.pos[0], m.pos[-1].to(dtype), atol=tol * 100)


def test_flip_rotates_n_times_in_place_with_balanced_thrust():
    n = 3
    m = get_maneuver("flip", n=n)
    total = float(m.rate[:, 1].sum() * m.dt)
    assert total == pytest.approx(2 * math.pi * n, rel=1e-3)
    assert float(quat_angle_between(m.quat[-1], m.quat[0])) < 1e-6
    assert m.stay_in_place == ((0.0, pytest.approx(m.duration)),)
    assert float((m.pos - m.pos[0]).abs().max()) < 1e-9
    # designed thrust: upright boost / inverted boost, mean vertical force ~ g over the flips
    seg = [(a, b) for name, a, b in m.segments if name.startswith("flip")][0]
    i0, i1 = int(round(seg[0] / m.dt)), int(round(seg[1] / m.dt))
    up = quat_rotate(m.quat[i0:i1], torch.tensor([0.0, 0, -1], dtype=D).expand(i1 - i0, 3))
    c = -up[:, 2]
    vertical = (m.thrust[i0:i1] * c).mean()
    assert float(vertical) == pytest.approx(GRAVITY, rel=0.15)
    assert K_UP + K_INV == pytest.approx(4.0)
    assert float(m.thrust[i0:i1].min()) < 0  # inverted: negative collective


def test_tictoc_thrust_balances_on_average():
    m = get_maneuver("tictoc")
    seg = [(a, b) for name, a, b in m.segments if name == "tictoc"][0]
    i0, i1 = int(round(seg[0] / m.dt)), int(round(seg[1] / m.dt))
    n_up = quat_rotate(m.quat[i0:i1], torch.tensor([0.0, 0, -1], dtype=D).expand(i1 - i0, 3))
    force = m.thrust[i0:i1, None] * n_up  # rotor force per unit mass, NED
    mean = force.mean(0)
    assert float(-mean[2]) == pytest.approx(GRAVITY, rel=0.2)  # holds altitude
    assert abs(float(mean[0])) < 0.2 * GRAVITY  # and (nearly) its place
    pitch = torch.atan2(-n_up[:, 0], -n_up[:, 2])  # rotor tilt back from vertical
    assert float(pitch.max()) > math.radians(100)  # past vertical: tail down


def test_loop_lies_in_its_plane():
    m = get_maneuver("loop")
    assert len(m.planes) == 1
    p = m.planes[0]
    i0, i1 = int(round(p.s0 / m.dt)), int(round(p.s1 / m.dt))
    normal = torch.tensor(p.normal, dtype=D)
    assert torch.allclose(m.pos[i0:i1] @ normal, torch.full((i1 - i0,), p.offset, dtype=D), atol=1e-9)
    climb = -(m.pos[i0:i1, 2] - m.pos[i0, 2])
    assert float(climb.max()) > 10.0  # a vertical loop
    assert float(m.thrust[i0:i1].max()) < 35.0


def test_autorotation_program_flags():
    m = get_maneuver("autorotation")
    off = ~m.engine_on
    assert bool(off.any()) and bool(m.engine_on[0])
    first_off = int(torch.nonzero(off)[0])
    assert bool(off[first_off:].all())  # the engine stays off
    assert bool(m.autorotation[first_off]) and bool(m.landing[-1]) and not bool(m.autorotation[-1])
    assert -float(m.pos[0, 2]) >= 50.0


# --------------------------------------------------------------------------- the law


def _state_from_ref(ref):
    return torch.cat((ref.pos, ref.vel, ref.quat, ref.rate), -1)


@pytest.mark.parametrize("batch", [1, 4])
def test_law_inverts_the_crude_model_on_the_reference(batch):
    """At the reference state, with no errors, the controls make the crude model
    produce the reference's angular accelerations (exactly, authority feel off)."""
    m = get_maneuver("flip")
    s = torch.linspace(2.0, 8.0, batch, dtype=D)
    ref = m.at(s)
    x = _state_from_ref(ref)
    gains = PilotGains(authority=1e12, pos=0.0, vel=0.0, integral=0.0).as_tensor()[None].expand(batch, -1)
    ones = torch.ones(batch, dtype=D)
    model = {**DEFAULT_PARAMS, "D_0": 0.0}  # no side force to lean into: f = f_ref, q_des = q_ref
    u, st = pilot_action(
        ref, ones, 0 * ones, x, ones * 167.55160819145564, gains, LawState.zeros(batch), 0 * x[:, :3], 0.02, model=model
    )
    crude = CrudeModel(model)
    acc = crude.accel(x, u)
    assert torch.allclose(acc[:, 3:6], ref.ang_acc, atol=1e-6)
    # and the signed thrust: u4 gives the reference's thrust along the body up axis
    T_from_u = -(model["C_4"] * u[:, 3] + model["D_4"])
    assert torch.allclose(T_from_u, ref.thrust.clamp(-16.0, 35.0), atol=1e-6)


def test_thrust_is_signed_upright_and_inverted():
    m = get_maneuver("airshow")
    inv = [(a, b) for n, a, b in m.segments if n == "inverted_hover"][0]
    s = torch.tensor([1.0, 0.5 * (inv[0] + inv[1])], dtype=D)
    ref = m.at(s)
    x = _state_from_ref(ref)
    g = PilotGains().as_tensor()[None].expand(2, -1)
    u, _ = pilot_action(ref, torch.ones(2, dtype=D), torch.zeros(2, dtype=D), x, torch.full((2,), 167.55, dtype=D), g, LawState.zeros(2), torch.zeros(2, 3, dtype=D), 0.02)
    assert float(u[0, 3]) > 0.15 and float(u[1, 3]) < -0.15


def test_law_is_per_element_and_float32():
    m = get_maneuver("roll")
    s = torch.tensor([1.0, 3.0, 4.5], dtype=D)
    ref = m.at(s)
    gen = torch.Generator().manual_seed(1)
    x = _state_from_ref(ref) + 0.05 * torch.randn(3, 13, generator=gen, dtype=D)
    x[:, 6:10] = x[:, 6:10] / x[:, 6:10].norm(dim=-1, keepdim=True)
    g = PilotGains().as_tensor()[None].expand(3, -1)
    om = torch.full((3,), 160.0, dtype=D)
    args = (torch.ones(3, dtype=D), torch.zeros(3, dtype=D))
    u, _ = pilot_action(ref, *args, x, om, g, LawState.zeros(3), torch.zeros(3, 3, dtype=D), 0.02)
    for b in range(3):
        rb = m.at(s[b : b + 1])
        ub, _ = pilot_action(rb, args[0][:1], args[1][:1], x[b : b + 1], om[:1], g[:1], LawState.zeros(1), torch.zeros(1, 3, dtype=D), 0.02)
        assert torch.allclose(ub[0], u[b], atol=1e-12)
    f = torch.float32
    u32, _ = pilot_action(m.at(s.to(f)), args[0].to(f), args[1].to(f), x.to(f), om.to(f), g.to(f), LawState.zeros(3, f), torch.zeros(3, 3, dtype=f), 0.02)
    assert u32.dtype == f and torch.allclose(u32.double(), u, atol=1e-3)


# --------------------------------------------------------------------------- pilots


def test_human_plans_are_seeded_and_differ():
    m = get_maneuver("flip")
    a, b = HumanPilot(seed=3).plan(m, 50), HumanPilot(seed=3).plan(m, 50)
    assert torch.equal(a.s, b.s) and torch.equal(a.noise, b.noise) and a.delay == b.delay
    lengths = {HumanPilot(seed=k).plan(m, 50).length for k in range(5)}
    assert len(lengths) >= 4  # different durations
    nominal = m.duration * 50
    for k in range(8):
        p = HumanPilot(seed=k).plan(m, 50)
        assert 0.75 * nominal <= p.length <= 1.3 * nominal
        assert 5 <= p.delay <= 10  # 0.1-0.2 s at 50 fps
        assert float(p.s[0]) == 0.0 and float(p.s[p.length - 1]) == pytest.approx(m.duration)
        assert bool((p.s[1:] >= p.s[:-1]).all())  # monotone warp
        # s_dot is the derivative of s (trapezoid) while the maneuver runs
        ds = (p.s[1 : p.length - 1] - p.s[: p.length - 2]) * 50
        assert torch.allclose(ds, 0.5 * (p.s_dot[1 : p.length - 1] + p.s_dot[: p.length - 2]), atol=1e-9)
        rate = p.s_dot[: p.length - 1]
        assert float(rate.max() / rate.min()) > 1.05  # the local tempo varies
        # drift wanders ~1-3 m, starts at 0
        assert float(p.drift[0].abs().max()) == 0.0
        assert 0.1 < float(p.drift[: p.length, :2].norm(dim=-1).max()) < 6.0


def test_stick_noise_statistics():
    m = get_maneuver("airshow")
    p = HumanPilot(seed=0, stick_noise=(0.05, 0.05, 0.05, 0.02), noise_tau=0.3).plan(m, 50)
    std = p.noise.std(0)
    assert torch.allclose(std, torch.tensor([0.05, 0.05, 0.05, 0.02], dtype=D), rtol=0.25)
    x = p.noise[:, 0]
    lag1 = float((x[1:] * x[:-1]).mean() / (x * x).mean())
    assert lag1 == pytest.approx(math.exp(-0.02 / 0.3), abs=0.05)  # colored, AR(1)


def test_perfect_plan_is_nominal():
    m = get_maneuver("roll")
    p = PerfectPilot().plan(m, 50)
    assert torch.allclose(p.s[: p.length], torch.arange(p.length, dtype=D) / 50)
    assert p.delay == 0 and float(p.noise.abs().max()) == 0.0 and float(p.drift.abs().max()) == 0.0


def test_human_pilot_rejects_bad_delay():
    with pytest.raises(ValueError, match="delay"):
        HumanPilot(seed=0, delay=(0.3, 0.1))


# --------------------------------------------------------------------------- flying


def test_hover_in_the_crude_world_holds():
    """In the world the pilot's model describes (all effects off = the crude model), a
    hover holds: only the tail rotor's side force, which the level reference leaves
    out, costs a few centimetres while the pilot leans into it."""
    m = get_maneuver("hover", duration=3.0)
    r = fly(m, PerfectPilot(), SimConfig.all_off(), fps=50)
    err = (r.true_states[0, :, :3] - m.pos[0]).norm(dim=-1)
    assert float(err.max()) < 0.1 and float(err[-50:].max()) < 0.05
    assert not bool(r.crashed[0])


@pytest.mark.parametrize("n", [1, 3])
def test_flight_records_and_replays(n):
    """Recorded actions, replayed open loop in a fresh simulator with the same seed,
    reproduce the true states: action[t] is what was held from frame t to t+1."""
    m = get_maneuver("hover", duration=1.5)
    pilots = [HumanPilot(seed=k) for k in range(n)]
    r = fly(m, pilots, SimConfig(), fps=50, seed=7)
    N = r.states.shape[1]
    assert r.states.shape == (n, N, 13) and r.actions.shape == (n, N, 4) and r.rotor_speed.shape == (n, N)
    assert r.time_warp.shape == (n, N) and r.lengths.shape == (n,)
    assert float(r.actions.abs().max()) <= 1.0
    sim = HeliSim(SimConfig(), batch_size=n, seed=7)
    sim.reset(m.initial_state().expand(n, 13))
    for j in range(N):
        sim.measure()
        assert torch.allclose(sim.state, r.true_states[:, j], atol=1e-9)
        sim.step(r.actions[:, j], 1 / 50)
    # measured != true (sensor noise) but close
    dp = (r.states[..., :3] - r.true_states[..., :3]).abs()
    assert 0 < float(dp.max()) < 0.5


def test_position_rms_ground_truth():
    m = get_maneuver("hover", duration=1.0)
    it = intended_trajectory(m, SimConfig(), fps=50)
    r = fly(m, PerfectPilot(), quiet_config(SimConfig()), fps=50)
    assert float(position_rms(r, it, true=True)[0]) < 1e-9  # the intended trajectory is this flight
    shifted = FlightResult(**{**r.__dict__, "true_states": r.true_states + torch.tensor([3.0, 4.0, 0] + [0] * 10, dtype=D)})
    assert float(position_rms(shifted, it, true=True)[0]) == pytest.approx(5.0, abs=1e-9)


def test_short_flip_demos_are_realistic():
    """One fast quality check (the 5-demo tables are benchmarks/bench_demos.py): a
    one-flip maneuver, the perfect pilot in wind and two human-like demos."""
    m = get_maneuver("flip", n=1, pause=0.6)
    it = intended_trajectory(m, SimConfig(), fps=50)
    assert not it.crashed
    r = fly(m, [PerfectPilot(), HumanPilot(seed=11), HumanPilot(seed=12)], SimConfig(), fps=50, seed=1)
    assert not bool(r.crashed.any())
    rms = position_rms(r, it)
    rp, rh = float(rms[0]), rms[1:]
    assert rp < 1.0
    assert bool((rh > rp).all()) and bool((rh > 0.3).all()) and bool((rh < 5.0).all())
    assert len(set(r.lengths.tolist())) == 3  # different durations


# --------------------------------------------------------------------------- make_demos (the glue)


def test_make_demos_writes_demos_and_truth(monkeypatch, tmp_path):
    import heli_torch.data.io as io
    import heli_torch.sim.maneuvers as mans
    from heli_torch.workflows.make_demos import make_demos

    got = {}
    monkeypatch.setattr(io, "write_dataset", lambda root, episodes, fps=50, overwrite=False: got.update(root=root, episodes=episodes, fps=fps))
    monkeypatch.setattr(io, "write_ground_truth", lambda root, tensors, meta, overwrite=False: got.update(tensors=tensors, meta=meta))
    short = get_maneuver("hover", duration=1.0)
    monkeypatch.setattr(mans, "get_maneuver", lambda name: short)
    summary = make_demos("hover", 2, tmp_path / "ds", seed=3, sim={"wind": {"enabled": False}})
    eps = got["episodes"]
    assert len(eps) == 2 and got["fps"] == 50
    for ep, L in zip(eps, summary["lengths"]):
        assert ep["state"].shape == (L, 13) and ep["action"].shape == (L, 4) and ep["rotor_speed"].shape == (L,)
        assert str(ep["state"].dtype) == "float32" and ep["task"] == "hover"
    t, meta = got["tensors"], got["meta"]
    assert t["intended_state"].shape[1] == 13 and t["time_warp"].shape[0] == 2
    assert "wind" not in meta["effects_on"] and "flapping" in meta["effects_on"]
    assert [p["seed"] for p in meta["pilots"]] == [3000, 3001]
    json.dumps(meta)


def test_make_demos_command_errors_are_one_line(capsys, tmp_path):
    from heli_torch.workflows.make_demos import main

    for argv in (["maneuver=barrel_roll", f"root={tmp_path / 'a'}"], ["n_demos"], ["maneuver=flip"], [f"root={tmp_path}"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("make_demos: error:") and "Traceback" not in err[0]
