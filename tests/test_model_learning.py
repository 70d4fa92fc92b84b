"""model.learn=true (issue 13 item 2): maximum likelihood of the demos as flights
(heli_torch.inference.model_learning) against the truth of the project's simulator.

Ground truth: the simulator with every extra effect off is the crude model with its
``base`` parameters (heli_torch.sim.config, ``SimConfig.all_off``), flown here with its
sensors on (coloured measurement errors, as the demos) in three 4 s closed-loop
excitation flights (heli_torch.dynamics.excitation). The learned model is compared with
the project's default model (conf/identified/sim_crude.json, identified on the full
simulator) and with least squares on the same flights (heli_torch.dynamics.identify),
which is where learning starts (as train.py model.learn=true does).
"""

import math

import pytest
import torch

from heli_torch.dynamics import CrudeModel
from heli_torch.dynamics.crude import PARAM_NAMES
from heli_torch.dynamics.excitation import SimulatorPlant, excitation_flights
from heli_torch.dynamics.identify import identify
from heli_torch.inference.model_learning import demo_log_likelihood, fit_model_to_demos
from heli_torch.sim import HeliSim, SimConfig
from heli_torch.workflows.train import DEFAULT_PARAMS, load_dynamics

EFFECTS = ("translational_lift", "rotor_speed", "flapping", "torque", "quadratic_drag", "wind", "ground_effect",
           "cg_offset", "cyclic_cross_coupling", "actuator_lag")  # fmt: skip



@pytest.fixture(scope="module")
def quiet_flights():
    cfg = SimConfig.from_dict({e: {"enabled": False} for e in EFFECTS})
    assert cfg.sensors.enabled and not any(getattr(cfg, e).enabled for e in EFFECTS)
    fl = excitation_flights(SimulatorPlant(HeliSim(cfg, batch_size=3, seed=0)), 3, 4.0, 0.02, seed=0)
    return fl, dict(cfg.base)


def _param_error(p: dict, truth: dict) -> float:
    """RMS over the 18 parameters of ``(th - th*) / max(|th*|, 1)`` (the README's measure)."""
    return math.sqrt(sum(((p[k] - truth[k]) / max(abs(truth[k]), 1.0)) ** 2 for k in PARAM_NAMES) / len(PARAM_NAMES))


def test_learned_model_recovers_the_simulator_better_than_the_default_and_least_squares(quiet_flights):
    """Margin against least squares, 10 %: two consistent estimators on 600 frames differ
    by their sampling error, and the likelihood is flat along some directions here. With
    these flights the learned error is 0.0166, 0.0133, 0.0126 after EM iterations 1-3
    while L rises every iteration (least squares: 0.0163; measured once, with the
    preconditioned parameter step). Against the default model the gap is 50x."""
    fl, truth = quiet_flights
    lsq = identify(fl.states, fl.actions, fl.dt, fl.lengths).params
    default = load_dynamics({"params": str(DEFAULT_PARAMS)}, torch.float64).params
    model = CrudeModel(lsq, learnable=True)
    to_truth = lambda m: _param_error({k: float(v) for k, v in m.params.items()}, truth)  # noqa: E731
    fit = fit_model_to_demos(model, fl.states, fl.actions, fl.lengths, fl.dt, iterations=3, model_iters=10, score=to_truth,
                             score_tol=math.inf)  # fmt: skip
    learned = {k: float(v) for k, v in model.params.items()}
    # the guard's bookkeeping (score = the error against the truth; every iterate counts): the last is kept
    assert len(fit.scores) == 4 and fit.kept == 3 and fit.scores[0] == pytest.approx(_param_error(lsq, truth))
    assert fit.scores[-1] == pytest.approx(to_truth(model), rel=1e-12)
    e_learn, e_lsq, e_def = (_param_error(p, truth) for p in (learned, lsq, default))
    assert e_learn < e_def, (e_learn, e_def)
    assert e_learn <= 1.10 * e_lsq, (e_learn, e_lsq)
    # EM (ECME): the likelihood never decreases; every th step at least keeps it
    L = fit.log_likelihood
    assert fit.iterations == 3 and all(b >= a for a, b in zip(L, L[1:])), L
    assert all(s["after"] >= s["before"] for s in fit.model_objective)
    assert fit.params == learned
    # the learned noise: positive, and the sensor std of the rates near the simulator's white 0.015 rad/s
    assert (fit.q_std > 0).all() and (fit.r_std > 0).all()
    assert fit.r_std[9:12].mean().item() == pytest.approx(0.015, rel=0.5)
    # the likelihood at the learned noise ranks the models as the parameter errors do
    lls = [demo_log_likelihood(CrudeModel(p), fl.states, fl.actions, fl.lengths, fl.dt, fit.q_std, fit.r_std, passes=2)
           for p in (learned, default)]  # fmt: skip
    assert lls[0] > lls[1]


def test_the_gauss_newton_scale_whitens_the_process_term_in_the_parameters(quiet_flights):
    """``_gauss_newton_scale``: ``H = sum J^T Q^-1 J / frames`` by forward differences of the
    step in each parameter, against the same H from autograd's Jacobian of
    ``th -> f_th(xbar) [-] f_th0(xbar)`` (the truth of the finite differences), on 40
    frames of one flight; and ``S S^T = H^-1``."""
    from heli_torch.inference.model_learning import _Demos, _gauss_newton_scale
    from heli_torch.state import boxminus

    fl, _ = quiet_flights
    lsq = identify(fl.states, fl.actions, fl.dt, fl.lengths).params
    model = CrudeModel(lsq, learnable=True)
    n = torch.tensor([40])
    d = _Demos(model, fl.states[:1, :40], fl.actions[:1, :40], n, fl.dt)
    q = torch.linspace(1e-6, 1e-4, 12, dtype=torch.float64)
    S = _gauss_newton_scale(d, d.y, q, model.theta, 40)
    theta0 = model.theta.detach().clone()
    assert torch.equal(model.theta.detach(), theta0)  # the parameters are restored
    x = d.y[:, :-1]
    with torch.no_grad():
        f0 = model.step(x, d.u, d.dt)

    def residual_t(th):  # differentiable in th
        m = CrudeModel(lsq)
        m.theta = th
        return boxminus(m.step(x, d.u, d.dt), f0).reshape(-1, 12)

    J = torch.autograd.functional.jacobian(residual_t, theta0)  # (M, 12, P)
    H = torch.einsum("mip,i,miq->pq", J, 1.0 / q, J) / 40
    assert torch.allclose(S @ S.mT @ H, torch.eye(H.shape[0], dtype=H.dtype), atol=1e-4)


def test_the_preconditioned_parameter_step_climbs_the_likelihood_faster(quiet_flights):
    """``precondition=True`` (the default) runs L-BFGS on ``phi``, ``th = th_it + S phi``:
    the same objective, so the likelihood never decreases either way, and in the same
    number of steps it climbs higher (measured on these flights after 2 iterations: 39.05
    against 38.95 nats per frame; on the white-noise flips of the README, parameter errors
    0.014-0.033 against least squares' 0.093-0.155, where without it the fit stayed at
    least squares')."""
    fl, _ = quiet_flights
    lsq = identify(fl.states, fl.actions, fl.dt, fl.lengths).params
    L = {}
    for pre in (True, False):
        fit = fit_model_to_demos(CrudeModel(lsq, learnable=True), fl.states, fl.actions, fl.lengths, fl.dt, iterations=2,
                                 model_iters=10, precondition=pre)  # fmt: skip
        L[pre] = fit.log_likelihood
        assert all(b >= a for a, b in zip(L[pre], L[pre][1:])), L[pre]
    assert L[True][0] == pytest.approx(L[False][0], rel=1e-12)  # the same start
    assert L[True][-1] > L[False][-1] + 0.02, L


def test_coloured_sensor_errors_are_learned_as_the_simulator_makes_them(quiet_flights):
    """``sensor_colour=True``: each channel's sensor error an AR(1) under a white part,
    learned by EM with the model. Ground truth: the simulator's sensors (conf/sim
    ``sensors``): velocity errors of std 0.05 m/s correlated over 0.3 s, attitude 0.4 deg
    over 0.5 s, rates white 0.015 rad/s. On these 600 frames, after 5 iterations
    (measured: velocity 0.036-0.052 m/s over 0.16-0.32 s, attitude 0.0056-0.0065 rad,
    rates white 0.0143-0.015 with a coloured part under 0.001; parameters 0.012 against
    least squares' 0.016). Position's 1 s correlation is longer than what 4 s flights
    resolve, so it is not checked."""
    fl, truth = quiet_flights
    lsq = identify(fl.states, fl.actions, fl.dt, fl.lengths).params
    fit = fit_model_to_demos(CrudeModel(lsq, learnable=True), fl.states, fl.actions, fl.lengths, fl.dt, iterations=5,
                             model_iters=10, sensor_colour=True)  # fmt: skip
    L = fit.log_likelihood
    assert all(b >= a for a, b in zip(L, L[1:])), L
    c = fit.colour
    vel, att, rate = slice(3, 6), slice(6, 9), slice(9, 12)
    assert c.std[vel].mean().item() == pytest.approx(0.05, rel=0.4), c.std
    assert 0.1 < c.time_s[vel].mean().item() < 0.6, c.time_s
    assert c.std[att].mean().item() == pytest.approx(math.radians(0.4), rel=0.4), c.std
    assert fit.r_std[rate].mean().item() == pytest.approx(0.015, rel=0.2), fit.r_std
    assert (c.std[rate] < 0.1 * fit.r_std[rate]).all(), (c.std, fit.r_std)
    assert _param_error(fit.params, truth) <= 1.1 * _param_error(lsq, truth)


def test_the_sensor_colour_m_step_maximises_its_term():
    """``_colour_step``'s closed form (phi = C / A, s = (B - 2 phi C + phi^2 A) / M) is the
    maximum of ``_colour_term`` in (phi, s): its gradient vanishes there, and a step away
    in either lowers it; the properties give the AR(1)'s correlation time and
    stationary std."""
    from heli_torch.inference.model_learning import SensorColour, _colour_step, _colour_term

    g = torch.Generator().manual_seed(0)
    A = 1.0 + torch.rand(12, generator=g, dtype=torch.float64)
    B = A * (1.0 + torch.rand(12, generator=g, dtype=torch.float64))  # B >= A > C^2 / A: s > 0
    C = 0.9 * A * torch.rand(12, generator=g, dtype=torch.float64)  # phi = C / A < 0.9, inside the clamp
    post = [(None,) * 6 + ((A, B, C, 300),)]
    c = _colour_step(post, SensorColour(torch.full((12,), 0.5), torch.ones(12), 0.02), 1e-12)
    assert torch.allclose(c.phi, (C / A).clamp(0, 0.999))
    phi, s = c.phi.clone().requires_grad_(True), c.s.clone().requires_grad_(True)
    val = _colour_term(post, SensorColour(phi, s, 0.02))
    gphi, gs = torch.autograd.grad(val, (phi, s))
    assert gphi.abs().max() < 1e-9 and gs.abs().max() < 1e-9, (gphi, gs)
    for dphi, ds in ((0.01, 0.0), (0.0, 0.01)):
        off = _colour_term(post, SensorColour(c.phi + dphi, c.s * (1 + ds), 0.02))
        assert off < val
    one = SensorColour(torch.tensor([math.exp(-0.02 / 0.3)]), torch.tensor([0.05**2 * (1 - math.exp(-0.04 / 0.3))]), 0.02)
    assert one.time_s.item() == pytest.approx(0.3) and one.std.item() == pytest.approx(0.05)


def test_model_learning_returns_the_start_when_no_iterate_scores_within_tolerance(quiet_flights):
    """``score`` (train.py: the 1 s prediction error, ``learning.model_select=prediction``)
    guards the likelihood's ascent: the last iterate whose score is within ``score_tol`` of
    the start's is returned, else the start, and learning stops after ``patience``
    iterations in a row that do not count. Here the score is the distance from the start,
    which every step makes worse: the start comes back exactly, after one iteration."""
    fl, _ = quiet_flights
    lsq = identify(fl.states, fl.actions, fl.dt, fl.lengths).params
    start = CrudeModel(lsq).theta.detach().clone()
    model = CrudeModel(lsq, learnable=True)
    fit = fit_model_to_demos(model, fl.states, fl.actions, fl.lengths, fl.dt, iterations=5, model_iters=5, patience=1,
                             score=lambda m: float((m.theta.detach() - start).norm()), score_tol=0.0)  # fmt: skip
    assert fit.iterations == 1 and fit.kept == 0 and len(fit.scores) == 2 and fit.scores[1] > 0
    assert torch.equal(model.theta.detach(), start)


def test_model_learning_refuses_bad_input(quiet_flights):
    fl, _ = quiet_flights
    with pytest.raises(ValueError, match="no trainable parameters"):
        fit_model_to_demos(CrudeModel(), fl.states, fl.actions, fl.lengths, fl.dt)
    with pytest.raises(ValueError, match="lengths"):
        fit_model_to_demos(CrudeModel(learnable=True), fl.states, fl.actions, torch.tensor([200, 2, 200]), fl.dt)
    with pytest.raises(ValueError, match="state must be"):
        fit_model_to_demos(CrudeModel(learnable=True), fl.states[..., :12], fl.actions, fl.lengths, fl.dt)
    bad = fl.states.clone()
    bad[1, 5, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        fit_model_to_demos(CrudeModel(learnable=True), bad, fl.actions, fl.lengths, fl.dt)
    with pytest.raises(ValueError, match="iterations"):
        fit_model_to_demos(CrudeModel(learnable=True), fl.states, fl.actions, fl.lengths, fl.dt, iterations=0)


def test_a_neural_residual_learns_the_physics_the_crude_model_lacks(tmp_path):
    """Issue 13 item 3. Ground truth: the simulator with one effect the crude model lacks,
    a cyclic cross-coupling (pitch cyclic rolls the helicopter, and roll cyclic pitches
    it), four 4 s closed-loop excitation flights, sensors on. The crude model plus a
    neural residual (13 -> 16 -> 6), learned with the crude parameters by maximum
    likelihood of three flights, predicts the fourth, held out, far better than least
    squares on the same three (1 s open loop, measured: rates 0.044 against 0.33 rad/s,
    attitude 1.4 against 6.3 deg; the crude model learned alone: 0.30, 5.6)."""
    from heli_torch.dynamics.residual import NeuralResidualModel, load_residual
    from heli_torch.workflows.train import _prediction

    cfg = SimConfig.from_dict({e: {"enabled": e == "cyclic_cross_coupling"} for e in EFFECTS})
    fl = excitation_flights(SimulatorPlant(HeliSim(cfg, batch_size=4, seed=0)), 4, 4.0, 0.02, seed=0)
    s, a, n = fl.states[:3], fl.actions[:3], fl.lengths[:3]
    lsq = identify(s, a, fl.dt, n).params
    model = NeuralResidualModel(lsq, hidden=16).standardize(s, a, fl.dt, n)
    assert torch.equal(model.accel(s[0], a[0]), CrudeModel(lsq).accel(s[0], a[0]))  # it starts as the crude model
    fit = fit_model_to_demos(model, s, a, n, fl.dt, iterations=2, model_iters=10)
    assert all(b >= a_ for a_, b in zip(fit.log_likelihood, fit.log_likelihood[1:])), fit.log_likelihood
    held = (fl.states[3:], fl.actions[3:], fl.dt, fl.lengths[3:])
    p_res, p_lsq = _prediction(model, *held), _prediction(CrudeModel(lsq), *held)
    assert p_res["rate_rad_s"] < 0.3 * p_lsq["rate_rad_s"] and p_res["att_deg"] < 0.5 * p_lsq["att_deg"], (p_res, p_lsq)
    # saved and loaded (model.params=FILE of train.py and eval.py): the same accelerations
    path = model.save(tmp_path / "model.json")
    loaded = load_dynamics({"params": str(path)}, torch.float64)
    assert isinstance(loaded, NeuralResidualModel) and torch.allclose(loaded.accel(s[1], a[1]), model.accel(s[1], a[1]), atol=1e-12)
    with pytest.raises(ValueError, match="kind must be"):
        load_residual(DEFAULT_PARAMS)
