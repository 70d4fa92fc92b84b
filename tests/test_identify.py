"""Identification of the crude model, its prediction error and its command, against ground truth.

Ground truths: the crude model's own parameters (data it generated), the exact
quadrature order on noise-free data, closed forms (ridge normal equations, Gram
additivity over episodes, prediction errors of a constant acceleration offset),
an independent Savitzky-Golay reference (scipy), the exact score covariance of a known
noise process, and calibration of the standard errors over independent groups.
"""

import json
import math

import pytest
import torch

from heli_torch.dynamics import CrudeModel
from heli_torch.dynamics._lsq import hac_meat, spectral_meat
from heli_torch.dynamics.crude import DEFAULT_PARAMS, DEFAULT_ROTOR_PARAMS, PARAM_NAMES, ROTOR_PARAM_NAMES
from heli_torch.dynamics.excitation import (
    MeasurementNoise,
    ModelPlant,
    SimulatorPlant,
    add_measurement_noise,
    excitation_flights,
)
from heli_torch.dynamics.identify import (
    _integrand,
    _integrand_rate,
    fit_and_score,
    identify,
    kernel_weights,
    load_params,
    multistep_prediction_error,
    one_step_error,
)
from heli_torch.state import hover_state

D = torch.float64
DT = 0.02
# The crude model with nonzero trims D_0..D_3 (D_4 stays 0: checked in absolute terms).
TRUTH = dict(DEFAULT_PARAMS, D_1=0.5, D_2=-0.4, D_3=0.3)
ROTOR_TRUTH = {**TRUTH, **DEFAULT_ROTOR_PARAMS, "F_5": -0.3, "H_5": 0.5}
SIGNIFICANT = [k for k, v in TRUTH.items() if abs(v) >= 0.1]



@pytest.fixture(scope="module")
def flights():
    """48 closed-loop excitation flights of 16 s at 50 Hz, realistic measurement noise."""
    return excitation_flights(CrudeModel(TRUTH), 48, 16.0, DT, seed=0)


@pytest.fixture(scope="module")
def clean_fine():
    """Noise-free open-loop flights at 200 Hz, controls held 40 ms (so any frame rate of
    25, 50, 100 Hz is a zero-order-hold recording of the same flight)."""
    g = torch.Generator().manual_seed(3)
    K, n_hold, hold = 12, 75, 8  # 3 s, controls change every 8 frames of 5 ms
    m = CrudeModel(TRUTH)
    u = torch.rand(K, n_hold, 4, generator=g, dtype=D) * 0.6 - 0.3
    u[..., 3] += m.hover_collective()
    u = u.repeat_interleave(hold, 1)
    x0 = hover_state((K,))
    x0[:, 3:6] = torch.randn(K, 3, generator=g, dtype=D) * 3
    x0[:, 10:13] = torch.randn(K, 3, generator=g, dtype=D)
    with torch.no_grad():
        xs = m.rollout(x0, u, 0.005)[:, :-1]
    return xs, u


def _rel(res, truth, names):
    return {k: (res.params[k] - truth[k]) / abs(truth[k]) for k in names}


# --------------------------------------------------------------------------- recovery


def test_recovers_crude_parameters_at_realistic_noise(flights):
    res = identify(flights.states, flights.actions, DT)
    rel = _rel(res, TRUTH, SIGNIFICANT)
    assert max(abs(v) for v in rel.values()) < 0.01, rel
    assert abs(res.params["D_4"]) < 0.02 and abs(res.params["D_4"]) < 4 * res.stderr["D_4"]
    z = res.z_scores(TRUTH)
    assert max(abs(v) for v in z.values()) < 4.5, z
    # the residual model sees the injected measurement noise (0.05 m/s, 0.01 rad/s)
    for ch, sig in [("vel_n", 0.05), ("vel_e", 0.05), ("vel_d", 0.05), ("rate_p", 0.01), ("rate_r", 0.01)]:
        assert abs(res.noise[ch]["meas_std"] / sig - 1) < 0.1, (ch, res.noise[ch])
    assert res.model.params == res.params and res.n_samples == 48 * (800 - res.window)


def test_rotor_extension_recovers_its_parameters():
    fl = excitation_flights(CrudeModel(ROTOR_TRUTH, rotor=True), 40, 12.0, DT, seed=1, noise=MeasurementNoise(rotor=0.1))
    res = identify(fl.states, fl.actions, DT, rotor=True)
    assert res.model.rotor and set(res.params) == set(PARAM_NAMES + ROTOR_PARAM_NAMES)
    rel = _rel(res, ROTOR_TRUTH, [k for k in ROTOR_TRUTH if abs(ROTOR_TRUTH[k]) >= 0.1])
    assert max(abs(rel[k]) for k in SIGNIFICANT) < 0.01, rel
    # the rotor equation is limited by the tachometer noise: within 4 standard errors, 6 %
    for k in ROTOR_PARAM_NAMES:
        assert abs(rel[k]) < 0.06 and abs(res.z_scores(ROTOR_TRUTH)[k]) < 4, (k, rel[k], res.stderr[k])
    # without the extension the thrust scale s = (Omega/Omega_0)^2 is missing: C_4 absorbs it
    plain = identify(fl.states[..., :13], fl.actions, DT)
    assert plain.residual_std["acc_w"] > 1.1 * res.residual_std["acc_w"]
    assert abs(plain.params["C_4"] / ROTOR_TRUTH["C_4"] - 1) > 0.02


def test_quadrature_reaches_fourth_order_on_noise_free_data(clean_fine):
    """Exact ZOH, gravity and attitude handling: the identification error of noise-free
    data falls as h^4 with the Euler-Maclaurin correction and as h^2 without."""
    xs, u = clean_fine
    errs = {}
    for step in (2, 4, 8):  # 100, 50, 25 Hz
        h = 0.005 * step
        for it in (0, 1):
            r = identify(xs[:, ::step], u[:, ::step], h, window=1, iterations=it)
            errs[step, it] = max(abs(v) for v in _rel(r, TRUTH, SIGNIFICANT).values())
    order = lambda it: math.log(errs[8, it] / errs[2, it]) / math.log(4)  # noqa: E731
    assert 1.7 < order(0) < 2.3, errs
    assert order(1) > 3.5, errs
    assert errs[4, 1] < 1e-4 < errs[4, 0], errs


def test_finite_difference_is_biased_where_the_integral_form_is_exact(clean_fine):
    xs, u = clean_fine
    exact = identify(xs[:, ::4], u[:, ::4], 0.02, window=4)
    fd = identify(xs[:, ::4], u[:, ::4], 0.02, method="finite_difference", window=4)
    assert max(abs(v) for v in _rel(exact, TRUTH, SIGNIFICANT).values()) < 1e-4
    assert max(abs(v) for v in _rel(fd, TRUTH, SIGNIFICANT).values()) > 3e-3
    assert fd.kernel == "savgol" and fd.stderr_method == "spectral"


def test_integrand_rate_matches_jacrev():
    g = torch.Generator().manual_seed(0)
    x = torch.cat((torch.randn(5, 6, generator=g, dtype=D), torch.nn.functional.normalize(torch.randn(5, 4, generator=g, dtype=D), dim=-1),
                   torch.randn(5, 3, generator=g, dtype=D), 160 + torch.rand(5, 1, generator=g, dtype=D)), -1)  # fmt: skip
    u = torch.rand(5, 4, generator=g, dtype=D) - 0.5
    xdot = CrudeModel(ROTOR_TRUTH, rotor=True).derivative(x, u)
    J = torch.func.vmap(torch.func.jacrev(lambda xi, ui: _integrand(xi, ui, True, 167.55)))(x, u)
    ref = torch.einsum("bfn,bn->bf", J, xdot)
    assert torch.allclose(_integrand_rate(x, u, xdot, True, 167.55), ref, rtol=1e-7, atol=1e-7)


# --------------------------------------------------------------------------- standard errors


def test_standard_errors_are_calibrated_over_independent_groups(flights):
    """20 independent groups of 2 flights: z-scores of every parameter have std near 1."""
    Z = []
    for g in range(20):
        sl = slice(2 * g, 2 * g + 2)
        r = identify(flights.states[sl], flights.actions[sl], DT)
        Z.append([(r.params[k] - TRUTH[k]) / r.stderr[k] for k in PARAM_NAMES])
    Z = torch.tensor(Z)
    assert 0.7 < float(Z.std()) < 1.5 and abs(float(Z.mean())) < 0.3, Z.std(0)
    assert ((Z.std(0) > 0.5) & (Z.std(0) < 2.0)).all(), dict(zip(PARAM_NAMES, Z.std(0).tolist()))


def test_spectral_meat_matches_the_exact_score_covariance():
    """Score of slow regressors times differenced white noise, e_{t+1} - e_t: the exact
    covariance X^T Gamma X is tiny next to the naive sum of squares; the spectral
    estimate gets it, the lag-window HAC is far less accurate."""
    g = torch.Generator().manual_seed(1)
    K, M, sig = 8, 3000, 0.5
    t = torch.arange(M, dtype=D)
    X = torch.stack((torch.sin(2 * math.pi * t / 400), torch.cos(2 * math.pi * t / 150 + 1)), -1)
    X = X.expand(K, M, 2)[:, :, None, :].clone()  # (K, M, 1, 2)
    e = torch.randn(K, M + 1, generator=g, dtype=D) * sig
    r = (e[:, 1:] - e[:, :-1])[..., None]
    valid = torch.ones(K, M, dtype=torch.bool)
    # exact: Gamma = sig^2 (2 on the diagonal, -1 next to it)
    Xm = X[:, :, 0, :]
    exact = sig**2 * (2 * torch.einsum("kmp,kmq->pq", Xm, Xm) - 2 * torch.einsum("kmp,kmq->pq", Xm[:, 1:], Xm[:, :-1]))
    exact = 0.5 * (exact + exact.T)
    S = spectral_meat(X, r, valid)
    assert torch.allclose(torch.diagonal(S), torch.diagonal(exact), rtol=0.3), (S, exact)
    naive = torch.einsum("kmp,km,kmq->pq", Xm, r[..., 0] ** 2, Xm)
    assert (torch.diagonal(naive) > 50 * torch.diagonal(exact)).all()
    H = hac_meat(X, r, valid, lag=5)
    assert (torch.diagonal(H) - torch.diagonal(exact)).abs().max() > (torch.diagonal(S) - torch.diagonal(exact)).abs().max()


# --------------------------------------------------------------------------- ridge, episodes, inputs


def test_ridge_pulls_toward_the_prior_by_the_normal_equations(flights):
    x, u = flights.states[:4], flights.actions[:4]
    ols = identify(x, u, DT, iterations=0)
    prior = {k: 1.1 * v + 0.2 for k, v in TRUTH.items()}
    lam = {"A_x": 3e4, "B_x": 2e3, "C_4": 5e3, "E_z": 1e4, "D_1": 1e3}
    rid = identify(x, u, DT, ridge=lam, prior=prior, iterations=0)
    G = ols.gram
    L = torch.diag(torch.tensor([lam.get(k, 0.0) for k in PARAM_NAMES], dtype=D))
    th0 = torch.tensor([prior[k] for k in PARAM_NAMES], dtype=D)
    expected = torch.linalg.solve(G + L, G @ ols.theta + L @ th0)
    assert torch.allclose(rid.theta, expected, rtol=1e-8, atol=1e-10)
    for k in lam:  # shrunk toward the prior, not away
        assert abs(rid.params[k] - prior[k]) < abs(ols.params[k] - prior[k])
    huge = identify(x, u, DT, ridge=1e14, prior=prior, iterations=0)
    assert all(abs(huge.params[k] - prior[k]) < 1e-4 * (1 + abs(prior[k])) for k in PARAM_NAMES)
    toward_zero = identify(x, u, DT, ridge={"D_1": 1e12}, iterations=0)
    assert abs(toward_zero.params["D_1"]) < 1e-5


def test_collinear_regressors_are_reported_and_ridge_resolves_them(flights):
    x, u = flights.states[:2], flights.actions[:2].clone()
    u[..., 3] = 0.25  # constant collective: C_4 u_4 and D_4 are the same regressor
    res = identify(x, u, DT)
    assert set(res.rank_deficient) == {"C_4", "D_4"}
    assert math.isinf(res.stderr["C_4"]) and math.isfinite(res.stderr["A_z"])
    fixed = identify(x, u, DT, ridge={"D_4": 10.0})
    assert fixed.rank_deficient == () and math.isfinite(fixed.stderr["C_4"])


@pytest.mark.parametrize("K", [1, 3])
def test_padded_episodes_equal_separate_episodes(flights, K):
    """Masked padding and no difference across episodes: Gram matrices add and
    theta = (sum G_k)^-1 sum G_k theta_k (exact with iterations=0)."""
    lengths = torch.tensor([800, 530, 310][:K])
    x, u = flights.states[:K].clone(), flights.actions[:K].clone()
    for k in range(K):  # garbage in the padding
        x[k, lengths[k] :] = float("nan")
        u[k, lengths[k] :] = 7.0
    joint = identify(x, u, DT, lengths=lengths, iterations=0)
    parts = [identify(x[k, : lengths[k]], u[k, : lengths[k]], DT, iterations=0) for k in range(K)]
    G = sum(p.gram for p in parts)
    assert torch.allclose(joint.gram, G, rtol=1e-10)
    th = torch.linalg.solve(G, sum(p.gram @ p.theta for p in parts))
    assert torch.allclose(joint.theta, th, rtol=1e-8, atol=1e-10)
    assert joint.n_samples == sum(p.n_samples for p in parts)
    if K > 1:  # stitching the episodes into one would difference across the boundary
        stitched = identify(torch.cat([x[k, : lengths[k]] for k in range(K)])[None],
                            torch.cat([u[k, : lengths[k]] for k in range(K)])[None], DT, iterations=0)  # fmt: skip
        assert not torch.allclose(stitched.gram, G, rtol=1e-3)


def test_float32_inputs_work(flights):
    x, u = flights.states[:4], flights.actions[:4]
    r64 = identify(x, u, DT)
    r32 = identify(x.float(), u.float(), DT)
    assert all(abs(r32.params[k] - r64.params[k]) < 0.2 * r64.stderr[k] for k in PARAM_NAMES)


def test_bad_inputs_raise_naming_the_input(flights):
    x, u = flights.states[:2, :100], flights.actions[:2, :100]
    cases = [
        (dict(states=x[..., :12]), "states"),
        (dict(actions=u[:, :50]), "actions"),
        (dict(rotor=True), "14"),
        (dict(ridge={"A_q": 1.0}), "A_q"),
        (dict(ridge=-1.0), "ridge"),
        (dict(prior={"bogus": 1.0}), "bogus"),
        (dict(method="magic"), "method"),
        (dict(kernel="tri"), "kernel"),
        (dict(lengths=torch.tensor([100, 101])), "lengths"),
        (dict(window=200), "samples"),
        (dict(dt=-0.02), "dt"),
    ]
    for kw, word in cases:
        args = dict(states=x, actions=u, dt=DT)
        args.update(kw)
        with pytest.raises(ValueError, match=word):
            identify(**args)
    xn = x.clone()
    xn[0, 5, 3] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        identify(xn, u, DT)


def test_kernel_weights_are_the_savitzky_golay_derivative():
    """Reference: the derivative at the centre of a least-squares quadratic through
    k+1 unit-spaced samples, fitted to each unit vector (numpy), i.e. the SG filter."""
    import numpy as np

    for k in (2, 4, 10):
        tau = np.arange(k + 1) - k / 2
        V = np.stack([np.ones_like(tau), tau, tau**2], -1)
        c = torch.from_numpy(np.linalg.lstsq(V, np.eye(k + 1), rcond=None)[0][1])  # d/dtau at 0
        w = kernel_weights("savgol", k)
        # sum_i c_i x_i = sum_j w_j (x_{j+1} - x_j)  <=>  w_j = sum_{i > j} c_i
        assert torch.allclose(w, c.flip(0).cumsum(0).flip(0)[1:], atol=1e-12)
    assert torch.allclose(kernel_weights("box", 5), torch.full((5,), 0.2, dtype=D))


# --------------------------------------------------------------------------- prediction error


def _hover_data(K, N, params):
    """Exact hover of the crude model with ``params`` (trim collective), ``(K, N, 13)``."""
    m = CrudeModel(params)
    u = torch.zeros(K, N, 4, dtype=D)
    u[..., 3] = m.hover_collective()
    x0 = hover_state((K,))
    return m.rollout(x0, u[:, :-1], DT), u


@pytest.mark.parametrize("K", [1, 3])
def test_prediction_error_of_a_constant_offset_is_closed_form(K):
    """A_z = B_z = 0: an offset delta in D_4 (D_3) integrates to 1/2 delta T^2 in
    position (yaw) and delta T in velocity (yaw rate), exactly under RK4."""
    base = dict(TRUTH, A_z=0.0, B_z=0.0, D_0=0.0, D_1=0.0, D_2=0.0, D_3=0.0)
    x, u = _hover_data(K, 120, base)
    assert torch.allclose(x[..., 2], torch.full_like(x[..., 2], -10.0), atol=1e-9)  # hover holds
    lengths = torch.tensor([120, 100, 80][:K])
    delta, T = 0.3, 1.0
    err = multistep_prediction_error(CrudeModel(dict(base, D_4=base["D_4"] + delta)), x, u, DT, T, lengths, stride=7)
    assert math.isclose(err["pos_m"], 0.5 * delta * T**2, rel_tol=1e-9)
    assert math.isclose(err["vel_m_s"], delta * T, rel_tol=1e-9)
    assert err["att_deg"] < 1e-9 and err["per_axis"]["pos_n"] < 1e-9
    assert err["n_rollouts"] == sum(math.ceil((int(n) - 50) / 7) for n in lengths) and err["n_nonfinite"] == 0
    assert math.isclose(err["mean_over_horizon"]["pos_m"], 0.5 * delta * math.sqrt(sum((j * DT) ** 4 for j in range(1, 51)) / 50), rel_tol=1e-9)
    yaw = multistep_prediction_error(CrudeModel(dict(base, D_3=base["D_3"] + delta)), x, u, DT, T, lengths)
    assert math.isclose(yaw["att_deg"], math.degrees(0.5 * delta * T**2), rel_tol=1e-6)
    assert math.isclose(yaw["per_axis"]["rate_r"], delta * T, rel_tol=1e-9)
    exact = one_step_error(CrudeModel(base), x, u, DT, lengths)
    assert exact["pos_m"] < 1e-12 and exact["n_rollouts"] == int((lengths - 1).sum())


def test_true_model_predicts_clean_flights_exactly(flights):
    x, u = flights.true_states[:3, :300], flights.actions[:3, :300]
    err = multistep_prediction_error(CrudeModel(TRUTH), x, u, DT, horizon_s=1.0)
    assert err["pos_m"] < 1e-9 and err["att_deg"] < 1e-7
    worse = multistep_prediction_error(CrudeModel(dict(TRUTH, C_1=30.0)), x, u, DT, horizon_s=1.0)
    assert worse["att_deg"] > 0.1


def test_fit_and_score_holds_out_episodes(flights):
    res, fit = fit_and_score(flights.states[:5], flights.actions[:5], DT, holdout=0.4)
    assert fit["train_episodes"] == [0, 1, 2] and fit["test_episodes"] == [3, 4]
    assert fit["prediction"]["pos_m"] < 0.5 and fit["prediction"]["horizon_s"] == 1.0
    _, single = fit_and_score(flights.states[:1], flights.actions[:1], DT, holdout=0.25)
    assert single["test_episodes"] == [0] and single["prediction"]["n_rollouts"] > 0


# --------------------------------------------------------------------------- excitation


def test_measurement_noise_has_the_stated_statistics():
    x = hover_state((4, 3000))
    nz = MeasurementNoise(corr=0.5)
    y = add_measurement_noise(x, nz, seed=2)
    dv = y[..., 3:6] - x[..., 3:6]
    assert abs(float(dv.std()) / nz.vel - 1) < 0.05
    rho = float((dv[:, 1:] * dv[:, :-1]).mean() / (dv * dv).mean())
    assert abs(rho - 0.5) < 0.05
    att = 2 * torch.atan2(y[..., 7:10].norm(dim=-1), y[..., 6])
    assert abs(float(att.pow(2).mean().sqrt()) / math.radians(nz.att_deg * math.sqrt(3)) - 1) < 0.05


class _FakeSim:
    """Duck-typed simulator: the crude model, a dict measurement, rotor speed constant."""

    def __init__(self, batch_size):
        self.batch_size = batch_size
        self.model = CrudeModel(TRUTH)

    def reset(self, state, rotor_speed=None, action=None):
        self.state = state.clone()
        self.rotor_speed = torch.full((self.batch_size,), 160.0, dtype=D)

    def step(self, action, dt):
        self.state = self.model.step(self.state, action, dt)

    def measure(self):
        return {"state": self.state + 0.0, "rotor_speed": self.rotor_speed + 0.0}


def test_excitation_flies_any_plant_the_same_way():
    a = excitation_flights(CrudeModel(TRUTH), 2, 2.0, DT, seed=4, noise=MeasurementNoise.none())
    b = excitation_flights(SimulatorPlant(_FakeSim(2)), 2, 2.0, DT, seed=4)
    assert torch.allclose(a.states, b.states, atol=1e-12) and torch.allclose(a.actions, b.actions, atol=1e-12)
    c = excitation_flights(SimulatorPlant(_FakeSim(2), rotor=True), 2, 0.5, DT, seed=4)
    assert c.states.shape == (2, 25, 14) and torch.all(c.states[..., 13] == 160.0)
    step_fn = ModelPlant(lambda x, u, dt: CrudeModel(TRUTH).step(x, u, dt), noise=MeasurementNoise.none())
    d = excitation_flights(step_fn, 2, 2.0, DT, seed=4)
    assert torch.allclose(a.states, d.states, atol=1e-12)
    assert a.actions.abs().max() <= 1 and a.states[..., 10:13].abs().amax() > 1.0  # rich, within limits
    with pytest.raises(ValueError, match="noise"):
        excitation_flights(SimulatorPlant(_FakeSim(2)), 2, 1.0, DT, noise=MeasurementNoise())
    with pytest.raises(ValueError, match="batch_size"):
        excitation_flights(SimulatorPlant(_FakeSim(3)), 2, 1.0, DT)


def test_excitation_flies_the_simulator():
    from heli_torch.sim import HeliSim

    fl = excitation_flights(SimulatorPlant(HeliSim(batch_size=2, seed=0), rotor=True), 2, 1.0, DT, seed=0)
    assert fl.states.shape == (2, 50, 14) and torch.isfinite(fl.states).all()
    assert fl.true_states is not None and (fl.states - fl.true_states).abs().max() > 0


# --------------------------------------------------------------------------- parameter files and command


def test_load_params_accepts_flat_and_nested_and_names_unknown_keys(tmp_path):
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps({"A_x": -0.2, "D_5": 80}))
    assert load_params(flat) == {"A_x": -0.2, "D_5": 80.0}
    nested = tmp_path / "nested.json"
    nested.write_text(json.dumps({"params": {"B_x": -12.0}, "stderr": {"B_x": 0.1}}))
    assert load_params(nested) == {"B_x": -12.0}
    for text, word in [({"A_x": 1, "Q_9": 2, "Z": 3}, r"\['Q_9', 'Z'\]"), ({"A_x": "fast"}, "A_x"), ([1, 2], "object")]:
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(text))
        with pytest.raises(ValueError, match=word):
            load_params(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="JSON"):
        load_params(bad)


def test_command_end_to_end(flights, tmp_path, capsys):
    from heli_torch.data.io import write_dataset
    from heli_torch.workflows.identify import main

    root = tmp_path / "flights"
    eps = [{"state": flights.states[k, :n].float(), "action": flights.actions[k, :n].float(), "task": "excitation"}
           for k, n in ((0, 200), (1, 160))]  # fmt: skip
    write_dataset(root, eps, fps=50)
    out = tmp_path / "p" / "crude.json"
    assert main([f"root={root}", f"out={out}", "holdout=0.5", "window=5"]) == 0
    obj = json.loads(out.read_text())
    assert list(obj["params"]) == list(PARAM_NAMES) and set(obj["stderr"]) == set(PARAM_NAMES)
    assert obj["fit"]["test_episodes"] == [1] and obj["fit"]["prediction"]["n_rollouts"] > 0
    assert obj["dataset"]["episodes"] == 2 and obj["dataset"]["frames"] == 360
    assert load_params(out) == obj["params"]
    assert abs(obj["params"]["C_1"] / TRUTH["C_1"] - 1) < 0.05
    assert "open-loop prediction" in capsys.readouterr().out
    assert main([f"root={root}", f"out={out}"]) == 2  # exists
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "overwrite=true" in err and len(err.splitlines()) == 1
    assert main([f"root={root}", f"out={out}", "overwrite=true", "rotor=true"]) == 2  # no rotor speed
    assert "rotor_speed" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, word",
    [
        (["root=/nonexistent", "out=x.json", "ridge=abc"], "ridge"),
        (["root=/nonexistent", "out=x.json", "holdout=1.5"], "holdout"),
        (["root=/nonexistent", "out=x.json", "speed=3"], "speed"),
        (["root=/nonexistent"], "out"),
        (["root=/nonexistent", "out=x.json"], "nonexistent"),
        (["just-a-word"], "key=value"),
    ],
)
def test_command_rejects_bad_arguments_in_one_line(args, word, capsys, tmp_path, monkeypatch):
    from heli_torch.workflows.identify import main

    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and word in err and "Traceback" not in err
