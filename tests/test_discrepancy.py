"""Discrepancy discovery: every candidate term recovers its coefficient from data made
with exactly that term (refitted with the crude model, or against a fixed baseline for
the parameter terms, per flight for the changing wind, from shifted logs for the
latency); hidden-state filters are exact under the zero-order hold; the augmented model
is a DynamicsModel (Jacobians, files, crude special case, sensor kinematics, recording
corrections); selection names the right effect and none on a null case, and the
backward re-test drops a term that only stood in for a missing one."""

from __future__ import annotations

import json

import pytest
import torch

from heli_torch.discrepancy import AugmentedModel, TERMS, TermConsts, discover, load_augmented
from heli_torch.discrepancy.design import build_design, crude_interval_accel
from heli_torch.discrepancy.select import SelectionOptions, _backward, _Stepwise, fit_columns, select_terms
from heli_torch.discrepancy.terms import hidden_path, shifted_controls
from heli_torch.dynamics.crude import DEFAULT_PARAMS, CrudeModel
from heli_torch.dynamics.excitation import excitation_flights
from heli_torch.state import STATE_DIM, hover_state

CONSTS = TermConsts.from_params(DEFAULT_PARAMS)
DT = 0.02

# coefficient values used to generate data (physical sizes)
TRUE = {
    "translational_lift": [3.0], "ground_effect": [1.0], "rotor_speed_droop": [0.004, 0.05, 0.3],
    "quadratic_drag": [0.05, 0.1, 0.1], "wind": [2.0, -1.5], "actuator_lag": [1.0],
    "collective_yaw_coupling": [-0.1, -2.0, 1.0], "cyclic_cross_coupling": [4.0, -4.0],
    "mass_change": [-0.01], "cg_offset": [0.1, -0.08], "gyro_bias": [0.02, -0.015, 0.01],
    "attitude_offset": [0.03, -0.02], "control_saturation": [1.0],
}  # fmt: skip
# the parameter terms lie in the crude columns' span: recovered against a fixed baseline
FIXED = {"control_scaling": [0.1, -0.12, 0.05, 0.08], "mass_offset": [-0.15], "inertia_offset": [-0.2, -0.1, 0.15]}
ETA = {"mass_change": (0.0, 3.0), "rotor_speed_droop": (0.4, 0.3), "control_saturation": 0.4}


def _eta(name):
    if name in ETA:
        return ETA[name]
    g = TERMS[name].grid
    return g[len(g) // 2]


def _jeta(name):
    e = _eta(name)
    return list(e) if isinstance(e, tuple) else e


class _AugPlant:
    """An AugmentedModel flown as a Plant: measures the 13-D state (no noise), hidden
    states start in equilibrium with the first control."""

    state_dim = STATE_DIM

    def __init__(self, model, altitude):
        self.model, self.altitude, self.true_state = model, altitude, None

    def reset(self, n, gen):
        self.x = hover_state((n,), self.altitude)
        self.true_state = self.x

    def measure(self):
        return self.x[:, :STATE_DIM].clone()

    def step(self, u, dt):
        if self.x.shape[-1] < self.model.state_dim:
            self.x = self.model.extend_state(self.x, u)
        self.x = self.model.step(self.x, u, dt)
        self.true_state = self.x[:, :STATE_DIM]


def _fly(model, K=4, T=10.0, altitude=30.0, amplitude=1.0, seed=0):
    return excitation_flights(_AugPlant(model, altitude), K, T, DT, seed=seed, amplitude=amplitude)


@pytest.mark.parametrize("name", sorted(TRUE))
def test_term_recovers_its_coefficient(name):
    """Data from crude + exactly this term (noise-free): the joint fit of crude and term
    at the true hyper-parameter returns the coefficient (discretisation error only)."""
    eta = _eta(name)
    m = AugmentedModel(DEFAULT_PARAMS, [{"effect": name, "eta": _jeta(name), "coefs": TRUE[name]}], CONSTS)
    low = name == "ground_effect"
    fl = _fly(m, K=3, T=5.0, altitude=1.2 if low else 30.0, amplitude=0.25 if low else 1.0)
    d = build_design(fl.states, fl.actions, DT, None, CONSTS, terms=[(name, eta)])
    th, _ = fit_columns(d, d.columns([(name, eta)]))
    c = th[d.n_crude :]
    truth = torch.tensor(TRUE[name], dtype=c.dtype)
    Xt = d.X[d.valid][..., d.n_crude :]
    assert float((Xt @ (c - truth)).norm() / (Xt @ truth).norm()) < 0.02, (name, c.tolist(), truth.tolist())  # what it adds
    if name == "rotor_speed_droop":  # the collective's profile load moves with the power in these flights: collinear
        c, truth = c[[0, 2]], truth[[0, 2]]
    assert torch.allclose(c, truth, rtol=0.03, atol=0.03 * truth.abs().max()), (name, c.tolist(), truth.tolist())
    # the refitted crude parameters stay the generating ones (concealment undone)
    assert abs(float(th[9]) - DEFAULT_PARAMS["C_4"]) < 0.02 * abs(DEFAULT_PARAMS["C_4"])


@pytest.mark.parametrize("name", sorted(FIXED))
def test_parameter_term_names_the_wrong_parameter_of_a_fixed_model(name):
    """A helicopter whose control gains / mass / inertia differ from the model's: against
    the model kept fixed the term returns the error; refitted, it can explain nothing
    (its columns lie in the crude columns' span, by construction)."""
    eta = _eta(name)
    m = AugmentedModel(DEFAULT_PARAMS, [{"effect": name, "eta": _jeta(name), "coefs": FIXED[name]}], CONSTS)
    fl = _fly(m, K=3, T=5.0)
    base = crude_interval_accel(fl.states, fl.actions, DEFAULT_PARAMS)
    d = build_design(fl.states, fl.actions, DT, None, CONSTS, terms=[(name, eta)], baseline=base)
    assert not d.refit and d.base_cols == []
    th, r = fit_columns(d, d.columns([(name, eta)]))
    truth = torch.tensor(FIXED[name], dtype=th.dtype)
    assert torch.allclose(th, truth, rtol=0.03, atol=0.03 * truth.abs().max()), (name, th.tolist())
    # refitted, the crude columns reproduce the term's (its columns lie in their span, up to the quadrature:
    # Simpson for the terms, the trapezoid for the crude columns)
    X = d.X[d.valid][:, :6]  # (n, 6 rows, P)
    Xc, Xt = X[..., : d.n_crude].reshape(-1, d.n_crude), X[..., d.n_crude :].reshape(-1, X.shape[-1] - d.n_crude)
    proj = Xc @ torch.linalg.lstsq(Xc, Xt).solution
    assert float((Xt - proj).norm() / Xt.norm()) < 1e-3


def _wind_flights(winds, T):
    """One flight of ``T`` s per steady wind ``[w_n, w_e]`` (crude model + the wind term):
    ``(states, actions)`` stacked."""
    fls = [_fly(AugmentedModel(DEFAULT_PARAMS, [{"effect": "wind", "coefs": w}], CONSTS), K=1, T=T, seed=k)
           for k, w in enumerate(winds)]  # fmt: skip
    return torch.cat([f.states for f in fls]), torch.cat([f.actions for f in fls])


def test_changing_wind_is_recovered_per_flight():
    """Three flights in three steady winds: the per-flight term returns each one; the
    augmented model predicts with their mean."""
    winds = [[2.0, -1.5], [0.0, 0.0], [-1.0, 2.5]]
    states, actions = _wind_flights(winds, 5.0)
    d = build_design(states, actions, DT, None, CONSTS, terms=["changing_wind"])
    key = ("changing_wind", None)
    d.blocks = {key: d.blocks[key]}
    th, _ = fit_columns(d, d.columns([key]))
    assert torch.allclose(th[d.n_crude :].reshape(3, 2), torch.tensor(winds, dtype=th.dtype), atol=0.03)
    assert d.n_basis[key] == 1 and d.blocks[key][1] == 6
    # hat functions in time: two knots over 5 s (spacing 30 s), still exact for a steady wind
    d2 = build_design(states, actions, DT, None, CONSTS, terms=["changing_wind"])
    k2 = ("changing_wind", 30.0)
    th2, _ = fit_columns(d2, d2.columns([k2]))
    v = th2[d2.n_crude :].reshape(3, d2.n_basis[k2], 2)
    assert torch.allclose(v, torch.tensor(winds, dtype=th.dtype)[:, None].expand_as(v), atol=0.1)  # knot 2 at 30 s: extrapolated


def test_adaptive_wind_is_estimated_from_each_flights_past():
    """A windy and a calm flight, velocities measured with noise: the adaptive model
    (the per-flight wind as hidden states, Kalman-filtered from the recording) starts at
    the training mean, reaches each flight's own wind within seconds, uses only frames
    before the one it estimates at, and rolls out exactly as the model with that wind."""
    winds = [[2.0, -1.5], [0.0, 0.0]]
    x, u = _wind_flights(winds, 6.0)
    g = torch.Generator().manual_seed(0)
    x = x.clone()
    x[..., 3:6] += 0.02 * torch.randn(x[..., 3:6].shape, generator=g, dtype=x.dtype)
    rows = [{"episode": k, "t_s": 0.0, "wind_n_m_s": w[0], "wind_e_m_s": w[1]} for k, w in enumerate(winds)]
    term = {"effect": "changing_wind", "eta": None, "coefs": [1.0, -0.75], "stderr": [0.05, 0.05], "per_episode": rows}
    ad = AugmentedModel(DEFAULT_PARAMS, [term], CONSTS, adaptive=True)
    term["noise_std"] = ad.residual_noise(x, u, DT)[0]  # as discovery sets it, from the training flights
    assert all(v > 0 for v in term["noise_std"][:3]) and term["noise_std"][3:] == [0.0] * 3
    ad = AugmentedModel(DEFAULT_PARAMS, [term], CONSTS, adaptive=True)
    assert ad.state_dim == STATE_DIM + 2 and AugmentedModel(DEFAULT_PARAMS, [term], CONSTS).state_dim == STATE_DIM
    h = ad.hidden_from_recording(x, u, DT)
    assert torch.allclose(h[:, 0], torch.tensor([1.0, -0.75], dtype=h.dtype).expand(2, 2))  # nothing seen yet: the prior
    late = h[:, int(3.0 / DT) :]
    assert (late - torch.tensor(winds, dtype=h.dtype)[:, None]).abs().max() < 0.3, late[:, ::50].tolist()
    # causal: the frames after t do not change the estimate at t
    t = int(4.0 / DT)
    x2, u2 = x.clone(), u.clone()
    x2[:, t + 1 :, 3:6] += 5.0
    u2[:, t:] *= 0.5  # u_t acts after frame t
    h2 = ad.hidden_from_recording(x2, u2, DT)
    assert torch.equal(h2[:, : t + 1], h[:, : t + 1]) and not torch.allclose(h2[:, t + 2 :], h[:, t + 2 :])
    # the adaptive state rolls out as the wind model with that value
    k, s = 0, int(5.0 / DT)
    w_est = h[k, s]
    x0 = torch.cat((x[k, s, :STATE_DIM], w_est))[None]
    r_ad = ad.rollout(x0, u[k : k + 1, s : s + 50], DT)
    m = AugmentedModel(DEFAULT_PARAMS, [{"effect": "wind", "coefs": w_est.tolist()}], CONSTS)
    r_w = m.rollout(x[k : k + 1, s, :STATE_DIM], u[k : k + 1, s : s + 50], DT)
    assert torch.allclose(r_ad[..., :STATE_DIM], r_w, atol=1e-9) and torch.equal(r_ad[..., STATE_DIM:], w_est.expand(1, 51, 2))
    # and a file round trip keeps what the filter needs
    back = AugmentedModel.from_dict(ad.to_dict(), adaptive=True)
    assert torch.allclose(back.hidden_from_recording(x, u, DT), h)


@pytest.mark.parametrize("frames", [2, -2])
def test_recording_latency_is_recovered_from_a_shifted_log(frames):
    """Flights of the crude model whose log is shifted by ``frames`` (actions logged ahead
    of the state: > 0; behind: < 0): the latency term at the true offset returns 1 (the
    whole control is offset); the augmented model's corrected actions are the applied ones."""
    fl = _fly(AugmentedModel(DEFAULT_PARAMS, [], CONSTS), K=3, T=5.0)
    n = abs(frames)
    s, a = (fl.states[:, :-n], fl.actions[:, n:]) if frames > 0 else (fl.states[:, n:], fl.actions[:, :-n])
    delta = frames * DT
    d = build_design(s, a, DT, None, CONSTS, terms=["recording_latency"])
    key = ("recording_latency", delta)
    d.blocks = {key: d.blocks[key]}
    th, _ = fit_columns(d, d.columns([key]))
    assert abs(float(th[-1]) - 1.0) < 0.03, th[-1]
    aug = AugmentedModel(DEFAULT_PARAMS, [{"effect": "recording_latency", "eta": delta, "coefs": [1.0]}], CONSTS)
    assert aug.state_dim == STATE_DIM and torch.allclose(aug.accel(s[:, 10], a[:, 10]), CrudeModel(DEFAULT_PARAMS).accel(s[:, 10], a[:, 10]))
    applied = fl.actions[:, : s.shape[1]] if frames > 0 else fl.actions[:, n:]
    corr = aug.correct_actions(a, DT)
    assert torch.allclose(corr[:, n + 1 : -n - 1], applied[:, n + 1 : -n - 1], atol=1e-12)


def test_shifted_controls_are_the_interval_average():
    """``shifted_controls`` is the mean over each interval of the held input offset by
    delta, against a fine grid (fractional and negative offsets)."""
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(2, 30, 4, generator=gen, dtype=torch.float64)
    for delta in (0.013, -0.027, 0.04):
        z = shifted_controls(u, DT, delta)
        fine = torch.arange(1000, dtype=torch.float64) / 1000 * DT  # times inside one interval
        for t in (5, 17):
            src = ((t * DT + fine - delta) / DT + 1e-12).floor().long().clamp(0, 29)
            assert torch.allclose(z[:, t], u[:, src].mean(1), atol=2e-3), delta


@pytest.mark.parametrize("name,eta", [("actuator_lag", None), ("rotor_speed_droop", (0.4, 0.3)), ("rotor_speed_droop", (1.0, 0.0)),
                                      ("mass_change", None)])  # fmt: skip
def test_hidden_path_is_exact_under_zoh(name, eta):
    """The filtered hidden states equal a fine RK4 integration of zdot under held u
    (the droop with and without the governor's integral: a band-pass or a lag)."""
    term = TERMS[name]
    eta = _eta(name) if eta is None else eta
    gen = torch.Generator().manual_seed(1)
    u = (0.3 * torch.rand(2, 30, 4, generator=gen, dtype=torch.float64) - 0.15) + torch.tensor([0, 0, 0, 0.25])
    x = hover_state((2, 30)).clone()
    x[..., 3:6] = torch.randn(2, 30, 3, generator=gen, dtype=torch.float64)  # the droop's load reads the velocity
    z, zm = hidden_path(term, u, DT, CONSTS, eta, x)
    zz = term.hidden_init(x[:, 0], u[:, 0], CONSTS, eta)
    assert torch.allclose(zz, z[:, 0], atol=1e-12)
    n = 10
    for t in range(29):
        for i in range(n):
            f = lambda s: term.hidden_rate(s, x[:, t], u[:, t], CONSTS, eta)  # noqa: E731
            h = DT / n
            k1 = f(zz)
            k2 = f(zz + 0.5 * h * k1)
            k3 = f(zz + 0.5 * h * k2)
            k4 = f(zz + h * k3)
            zz = zz + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            if i == n // 2 - 1:
                assert torch.allclose(zz, zm[:, t], atol=1e-9)
        assert torch.allclose(zz, z[:, t + 1], atol=1e-9)
    if name == "rotor_speed_droop":  # in equilibrium with a held load: d = v (lag) or 0 (integral)
        v = term.source(x[:, 0], u[:, 0], CONSTS)
        z0 = term.equilibrium(v, eta)
        assert torch.allclose(term.hidden_rate(z0, x[:, 0], u[:, 0], CONSTS, eta), torch.zeros_like(z0), atol=1e-12)


def test_induced_velocity_is_momentum_theory():
    """Glauert's v_i: hover v_h; axial climb -V_c/2 + sqrt(V_c^2/4 + v_h^2); fast forward
    flight v_h^2 / V; the equation holds everywhere it is solved."""
    from heli_torch.discrepancy.terms import induced_velocity
    from heli_torch.state import GRAVITY

    T = torch.tensor([GRAVITY, 4 * GRAVITY, GRAVITY, GRAVITY, 1.3 * GRAVITY, 0.7 * GRAVITY], dtype=torch.float64)
    V = torch.tensor([0.0, 0.0, 0.0, 30.0, 4.0, 2.0], dtype=torch.float64)
    Vc = torch.tensor([0.0, 0.0, 2.0, 0.0, -1.5, 1.0], dtype=torch.float64)
    v = induced_velocity(T, V, Vc, 3.0)
    vh2 = 9.0 * T / GRAVITY
    assert torch.allclose(v[:2], torch.tensor([3.0, 6.0], dtype=torch.float64), atol=1e-6)
    assert abs(float(v[2]) - (-1.0 + (1.0 + 9.0) ** 0.5)) < 1e-6
    assert abs(float(v[3]) - 9.0 / 30.0) < 0.01 * 9.0 / 30.0
    assert torch.allclose(v * torch.sqrt(V**2 + (Vc + v) ** 2), vh2, rtol=1e-6)


def test_no_terms_is_the_crude_model_and_roundtrips(tmp_path):
    crude = CrudeModel(DEFAULT_PARAMS)
    aug = AugmentedModel(DEFAULT_PARAMS, [], CONSTS)
    gen = torch.Generator().manual_seed(0)
    for B in (1, 5):
        x = hover_state((B,)) + 0.1 * torch.randn(B, 13, generator=gen, dtype=torch.float64)
        x[:, 6:10] = x[:, 6:10] / x[:, 6:10].norm(dim=-1, keepdim=True)
        u = 0.2 * torch.randn(B, 4, generator=gen, dtype=torch.float64)
        assert torch.allclose(aug.accel(x, u), crude.accel(x, u), atol=1e-12)
    terms = [{"effect": n, "eta": list(_eta(n)) if isinstance(_eta(n), tuple) else _eta(n), "coefs": TRUE[n]} for n in TRUE]
    full = AugmentedModel(DEFAULT_PARAMS, terms, CONSTS)
    p = full.save(tmp_path / "m.json")
    back = load_augmented(p)
    x = full.extend_state(hover_state((3,)), torch.tensor([0.0, 0.0, 0.0, 0.25]).expand(3, 4))
    u = torch.tensor([[0.1, -0.1, 0.05, 0.3]]).expand(3, 4)
    assert torch.allclose(full.accel(x, u), back.accel(x, u))
    assert json.loads(p.read_text())["kind"] == "heli_torch.augmented_model"
    with pytest.raises(ValueError, match="effect"):
        AugmentedModel(DEFAULT_PARAMS, [{"effect": "magic", "coefs": [1.0]}], CONSTS)
    with pytest.raises(ValueError, match="coefs"):
        AugmentedModel(DEFAULT_PARAMS, [{"effect": "wind", "coefs": [1.0]}], CONSTS)
    # float32 works
    m32 = AugmentedModel(DEFAULT_PARAMS, terms, CONSTS, dtype=torch.float32)
    assert m32.step(x.float(), u.float(), DT).dtype == torch.float32


def test_augmented_linearize_matches_jacrev():
    terms = [{"effect": "actuator_lag", "eta": 0.03, "coefs": [1.0]}, {"effect": "translational_lift", "eta": 3.0,
             "coefs": [0.3]}, {"effect": "mass_change", "eta": [0.0, 60.0], "coefs": [-0.01]},
             {"effect": "rotor_speed_droop", "eta": [0.4, 0.0], "coefs": [0.004, 0.05, 0.2]},
             {"effect": "gyro_bias", "coefs": [0.02, -0.01, 0.01]}, {"effect": "attitude_offset", "coefs": [0.02, -0.01]}]  # fmt: skip
    m = AugmentedModel(DEFAULT_PARAMS, terms, CONSTS)
    gen = torch.Generator().manual_seed(3)
    x13 = hover_state((2,)) + torch.cat((torch.zeros(2, 3), torch.randn(2, 3, generator=gen, dtype=torch.float64),
                                        torch.zeros(2, 4), 0.3 * torch.randn(2, 3, generator=gen, dtype=torch.float64)), -1)
    u = torch.tensor([[0.1, -0.1, 0.05, 0.3], [0.0, 0.1, -0.05, 0.2]], dtype=torch.float64)
    x = m.extend_state(x13, u + 0.05)
    xn, A, B = m.linearize(x, u, DT)
    from heli_torch.state import boxminus, boxplus

    for b in range(1):
        fx = lambda dx: boxminus(m.step(boxplus(x[b], dx), u[b], DT), xn[b])  # noqa: E731
        fu = lambda du: boxminus(m.step(x[b], u[b] + du, DT), xn[b])  # noqa: E731
        Aj = torch.func.jacrev(fx)(torch.zeros(x.shape[-1] - 1, dtype=torch.float64))
        Bj = torch.func.jacrev(fu)(torch.zeros(4, dtype=torch.float64))
        assert torch.allclose(A[b], Aj, atol=1e-8) and torch.allclose(B[b], Bj, atol=1e-8)


def test_sensor_terms_act_in_recorded_coordinates():
    """A helicopter at rest in hover whose gyros read a bias b: the model (in recorded
    coordinates) keeps the attitude still although the recorded rates are b; an attitude
    offset d tilts the hover thrust in the recorded axes (a_u = T d_pitch, a_v = -T d_roll)."""
    b = torch.tensor([0.02, -0.03, 0.01], dtype=torch.float64)
    m = AugmentedModel(DEFAULT_PARAMS, [{"effect": "gyro_bias", "coefs": b.tolist()}], CONSTS)
    u = torch.tensor([0.0, 0.0, 0.0, -9.80665 / DEFAULT_PARAMS["C_4"]], dtype=torch.float64)
    x = hover_state(()).clone()
    x[10:13] = b  # recorded rates: the bias only
    from heli_torch.geometry import quat_angle_between

    xn = m.step(x, u, DT)
    assert float(quat_angle_between(xn[6:10], x[6:10])) < 1e-6  # still (the E q r products move the rates by ~1e-4 b)
    plain = CrudeModel(DEFAULT_PARAMS).step(x, u, DT)
    assert float(quat_angle_between(plain[6:10], x[6:10])) > 0.5 * float(b.norm()) * DT  # turns with the (damped) rates
    d = torch.tensor([0.01, -0.02], dtype=torch.float64)
    m2 = AugmentedModel(DEFAULT_PARAMS, [{"effect": "attitude_offset", "coefs": d.tolist()}], CONSTS)
    a = m2.accel(hover_state(()), u) - CrudeModel(DEFAULT_PARAMS).accel(hover_state(()), u)
    T, D0 = 9.80665, DEFAULT_PARAMS["D_0"]  # -d x (0, D_0, -T): the tail rotor's side force turns too
    assert torch.allclose(a[:3], torch.tensor([T * float(d[1]), -T * float(d[0]), -D0 * float(d[0])], dtype=torch.float64), atol=1e-9)


def test_backward_retest_drops_a_term_that_stood_in_for_a_missing_one():
    """A log whose actions are 2 frames ahead of the state: a servo lag alone explains
    much of it (a stand-in: a lag is a smoothed delay); once the latency's own term is in,
    the re-test removes the lag and keeps the latency."""
    fl = _fly(AugmentedModel(DEFAULT_PARAMS, [], CONSTS), K=4, T=12.0, seed=2)
    s, a = _noisy(fl)[:, :-2], fl.actions[:, 2:]
    d = build_design(s, a, DT, None, CONSTS, terms=[("actuator_lag", 0.05), ("recording_latency", 0.04)])
    opts = SelectionOptions()
    st = _Stepwise(d, opts)
    lag, lat = ("actuator_lag", 0.05), ("recording_latency", 0.04)
    g_alone = st.gains([], [lag], "actuator_lag")
    assert min(g_alone) > opts.min_gain, g_alone  # it helps alone, held out and in sample
    st.chosen = [lag, lat]
    removed, gain, history = set(), {}, []
    _backward(st, removed, gain, history)
    assert st.chosen == [lat] and removed == {"actuator_lag"}
    assert history[-1][0]["term"] == "actuator_lag" and "removed_cv_gain" in history[-1][0]
    sel = select_terms(d, None, opts)  # and the whole selection names the latency alone
    assert [k[0] for k in sel.terms] == ["recording_latency"]


def _two_value_design(c_a: float, c_b: float):
    """A fixed-baseline design whose one term (``actuator_lag``, sign +1) has two grid
    values: residual ``y = c_a x_a + c_b x_b + noise`` on ``acc_p`` with independent
    columns ``x_a`` (value 0.03) and ``x_b`` (value 0.08), so with ``|c_a| > |c_b|`` the
    value 0.03 has the better CV and its coefficient has the sign of ``c_a``."""
    from heli_torch.discrepancy.design import Design

    g = torch.Generator().manual_seed(0)
    K, M = 2, 400
    xa, xb = (torch.randn(K, M, generator=g, dtype=torch.float64) for _ in range(2))
    X = torch.zeros(K, M, 9, 2, dtype=torch.float64)
    X[..., 3, 0], X[..., 3, 1] = xa, xb
    Y = torch.zeros(K, M, 9, dtype=torch.float64)
    Y[..., 3] = c_a * xa + c_b * xb + 0.1 * torch.randn(K, M, generator=g, dtype=torch.float64)
    seg = (torch.arange(M)[None, :] // 100 + 4 * torch.arange(K)[:, None]).long()
    return Design(Y=Y, X=X, valid=torch.ones(K, M, dtype=torch.bool), sigma=torch.ones(9, dtype=torch.float64),
                  blocks={("actuator_lag", 0.03): (0, 1), ("actuator_lag", 0.08): (1, 1)},
                  quat_c=torch.zeros(K, M, 4, dtype=torch.float64), t_c=torch.arange(M, dtype=torch.float64),
                  regime={}, seg=seg, dt=0.1, window=1, consts=CONSTS, n_segments=4 * K, refit=False)  # fmt: skip


def _rival_design(same: bool):
    """``actuator_lag`` and ``recording_latency`` on ``acc_p`` with columns ``x_a`` and
    ``x_b``. ``same``: ``x_b = x_a + 0.05 n`` and the residual is ``(x_a + x_b) / 2 +
    noise``, which either column explains equally (the data cannot tell them apart);
    else independent columns and the residual ``x_a + noise``."""
    d = _two_value_design(1.0, 0.0)
    if same:
        g = torch.Generator().manual_seed(2)
        xa = d.X[..., 3, 0]
        d.X[..., 3, 1] = xa + 0.05 * torch.randn(xa.shape, generator=g, dtype=xa.dtype)
        d.Y[..., 3] = d.Y[..., 3] - xa + 0.5 * (xa + d.X[..., 3, 1])
    d.blocks = {("actuator_lag", 0.03): (0, 1), ("recording_latency", 0.06): (1, 1)}
    return d


@pytest.mark.parametrize("same", [True, False])
def test_an_effect_the_data_cannot_tell_apart_is_reported_beside_the_one_named(same):
    """Two effects with (nearly) the same column: whichever is named, the other is
    reported as indistinguishable; with independent columns nothing is."""
    d = _rival_design(same)
    sel = select_terms(d, None, SelectionOptions())
    assert len(sel.terms) == 1, sel.history
    name = sel.terms[0][0]
    other = {"actuator_lag": "recording_latency", "recording_latency": "actuator_lag"}[name]
    alts = [a["effect"] for a in sel.alternatives.get(name, [])]
    assert alts == ([other] if same else []), (same, sel.alternatives, sel.history)


def test_backward_retest_re_chooses_only_values_that_pass_the_acceptance_tests():
    """The value with the better CV has an unphysical sign (y = -x_a + x_b / 2): the
    forward step accepts 0.08; the re-test must keep it there, not move it to 0.03 (which
    fails the sign test) and remove the term. With y = +x_a + x_b / 2 it does move to 0.03."""
    a, b = ("actuator_lag", 0.03), ("actuator_lag", 0.08)
    d = _two_value_design(-1.0, 0.5)
    st = _Stepwise(d, SelectionOptions())
    assert not st.test([a], a)[0] and st.accepts([], [b], b)[0]  # the construction holds
    assert st.gains([], [a], "actuator_lag")[0] > st.gains([], [b], "actuator_lag")[0]
    sel = select_terms(d, None, SelectionOptions())
    assert sel.terms == [b], (sel.terms, sel.history)
    for c_a, want in ((-1.0, b), (1.0, a)):
        st = _Stepwise(_two_value_design(c_a, 0.5), SelectionOptions())
        st.chosen, removed = [b], set()
        _backward(st, removed, {}, [])
        assert st.chosen == [want] and not removed, (c_a, st.chosen, removed)


def test_a_coefficient_with_the_wrong_sign_is_held_at_zero_not_the_term_rejected():
    """A droop whose cyclic-load part acts with the unphysical sign (thrust rises with the
    cyclic load): the free fit of the droop has that sign, so the old pass/fail sign test
    rejected the whole term; the sign-constrained fit holds exactly that coefficient at 0,
    estimates the power part, and the droop is named (with what was held reported)."""
    eta = _eta("rotor_speed_droop")
    key = ("rotor_speed_droop", eta)
    m = AugmentedModel(DEFAULT_PARAMS, [{"effect": "rotor_speed_droop", "eta": _jeta("rotor_speed_droop"),
                                         "coefs": [0.004, 0.0, -0.03]}], CONSTS)  # fmt: skip
    fl = _fly(m, K=2, T=6.0, seed=1)
    d = build_design(fl.states, fl.actions, DT, None, CONSTS, terms=[key])
    ok, c, _ = _Stepwise(d, SelectionOptions()).test([key], key)
    assert not ok and float(c[2]) < 0  # the construction holds: the free fit breaks the sign
    sel = select_terms(d, None, SelectionOptions())
    assert 2 in d.dropped[key] and 0 not in d.dropped[key], d.dropped
    assert sel.terms == [key], sel.history
    c = sel.coefs["rotor_speed_droop"]
    assert float(c[2]) == 0.0 and float(c[0]) > 0
    r = discover(fl.states, fl.actions, DT, holdout=0.0, evaluate=False, candidates=["rotor_speed_droop"])
    assert r.findings[0]["effect"] == "rotor_speed_droop"
    assert "thrust_loss_per_cyclic_load" in r.findings[0]["held_at_zero"]


def _noisy(fl, std=(0.01, 0.02, 0.005), seed=0):
    g = torch.Generator().manual_seed(seed)
    s = fl.states.clone()
    s[..., 0:3] += std[0] * torch.randn(s[..., 0:3].shape, generator=g, dtype=s.dtype)
    s[..., 3:6] += std[1] * torch.randn(s[..., 3:6].shape, generator=g, dtype=s.dtype)
    s[..., 10:13] += std[2] * torch.randn(s[..., 10:13].shape, generator=g, dtype=s.dtype)
    return s


def _crude_error(d, names):
    p = d.report()["model"]["augmented"]["crude_params"]
    return max(abs(p[k] - DEFAULT_PARAMS[k]) / abs(DEFAULT_PARAMS[k]) for k in names)


GAINS = ("B_x", "B_y", "B_z", "C_1", "C_2", "C_3", "C_4")


COMPOSED_TRUTH = [{"effect": "wind", "coefs": [2.0, -1.5]}, {"effect": "actuator_lag", "eta": 0.05, "coefs": [1.0]},
                  {"effect": "collective_yaw_coupling", "eta": 3.0, "coefs": [-0.1, -2.0, 1.0]}]  # fmt: skip


@pytest.fixture(scope="module")
def composed_flights():
    """The crude model flying with a servo lag (50 ms), a wind and the collective-yaw
    coupling, composed as in a helicopter (4 closed-loop flights of 8 s)."""
    return _fly(AugmentedModel(DEFAULT_PARAMS, COMPOSED_TRUTH, CONSTS, composed=True), K=4, T=8.0, seed=2)


def test_the_terms_are_relinearised_at_the_joint_model(composed_flights):
    """Truth: the crude model flying with a servo lag (50 ms), a wind and the collective-
    yaw coupling, composed as in a helicopter (the rotor and its torque act on the servo
    positions and the air velocity). The crude model identified without them has absorbed
    what it could, and terms built on its gains, on the stick and on the ground speed
    cannot explain the data (``relinearise=0``, the old plug-in: the lag 30 ms at fraction
    1.6, the wind 35 % too strong, the refitted gains 25 % off). Re-linearised at the joint
    model (the default), every coefficient is the truth's."""
    truth, fl = COMPOSED_TRUTH, composed_flights
    cands = ["wind", "actuator_lag", "recording_latency", "collective_yaw_coupling", "mass_offset"]
    out = {}
    for r in (3, 0):
        d = discover(_noisy(fl), fl.actions, DT, holdout=0.0, evaluate=False, candidates=cands,
                     options=SelectionOptions(relinearise=r))  # fmt: skip
        by = {f["effect"]: f for f in d.findings}
        coef = {n: [v["value"] for v in f["coefficients"].values()] for n, f in by.items()}
        err = max(abs(a - b) / max(abs(b), 0.5) for t in truth if t["effect"] in coef for a, b in zip(coef[t["effect"]], t["coefs"]))
        out[r] = (d, by, err, _crude_error(d, GAINS))
    d, by, err, crude_err = out[3]
    assert sorted(by) == ["actuator_lag", "collective_yaw_coupling", "wind"], sorted(by)
    assert by["actuator_lag"]["hyper"]["servo_tau_s"] == 0.05 and by["collective_yaw_coupling"]["hyper"]["hover_induced_velocity_m_s"] == 3.0
    assert err < 0.03 and crude_err < 0.01, (err, crude_err)
    assert d.augmented.composed and d.extra["relinearised"][-1]["change"] < SelectionOptions().relinearise_tol
    _, by0, err0, crude_err0 = out[0]
    assert err0 > 0.2 and crude_err0 > 0.1, (err0, crude_err0)  # what the re-linearisation removes


def test_each_input_effect_is_composed_with_its_own_inputs(composed_flights):
    """A servo lag and a logging delay both act on the rotor's inputs; which one it is
    shows only with the other terms composed with its inputs. Named the delay (as the
    forward step did in the benchmark's triple, seed 4, by 0.003 of CV gain), the
    composed stage tries the lag as its own model, at its own fixed point, and the truth
    (the 50 ms lag) wins with the point it is composed at (not the delay's, which the
    stage used for every term before: then the lag was named at the delay's point)."""
    import importlib

    from heli_torch.dynamics.identify import identify

    D = importlib.import_module("heli_torch.discrepancy.discover")
    fl = composed_flights
    x, u = _noisy(fl), fl.actions
    lengths = torch.full((x.shape[0],), x.shape[1])
    cands = ["wind", "actuator_lag", "recording_latency", "collective_yaw_coupling", "mass_offset"]
    opts = SelectionOptions()
    consts = TermConsts.from_params(identify(x, u, DT).params)
    full = build_design(x, u, DT, lengths, consts, cands)
    named = select_terms(full, ["wind", "recording_latency", "collective_yaw_coupling"], opts)
    assert ("recording_latency", 0.06) in named.terms
    point = D._self_consistent(x, u, DT, lengths, full, named, (consts, [], None), None, opts)
    assert [e[0].name for e in point[1]] == ["recording_latency"]
    design, sel, point = D._composed_stage(x, u, DT, lengths, cands, full, named, point, None, opts)
    assert sorted(sel.terms, key=str) == [("actuator_lag", 0.05), ("collective_yaw_coupling", 3.0), ("wind", None)]
    assert [e[0].name for e in point[1]] == ["actuator_lag"]  # its fixed point (the next pass moves it to 50 ms)
    rival = sel.history[-1][0]
    assert rival["rival"] == "recording_latency" and rival["cv"] > rival["cv_winner"] and rival["t"] > 2.0, rival
    assert "recording_latency" not in {a["effect"] for a in sel.alternatives.get("actuator_lag", [])}


def test_a_logging_delay_is_fitted_with_the_gains_it_hid():
    """A log 3 frames (60 ms) ahead of the state: the crude model identified on it has
    lost 10-45 % of its control gains; re-linearised, the latency is fitted at fraction 1
    and the gains within 2 %."""
    fl = _fly(AugmentedModel(DEFAULT_PARAMS, [], CONSTS), K=4, T=8.0, seed=3)
    s, a = _noisy(fl)[:, :-3], fl.actions[:, 3:]
    from heli_torch.dynamics.identify import identify

    before = identify(s, a, DT).params
    assert max(abs(before[k] - DEFAULT_PARAMS[k]) / abs(DEFAULT_PARAMS[k]) for k in GAINS) > 0.1
    d = discover(s, a, DT, holdout=0.0, evaluate=False, candidates=["recording_latency", "actuator_lag"])
    assert [f["effect"] for f in d.findings] == ["recording_latency"]
    f = d.findings[0]
    assert f["hyper"]["latency_s"] == 0.06 and abs(f["coefficients"]["latency_fraction"]["value"] - 1.0) < 0.03
    assert _crude_error(d, GAINS) < 0.02


def test_selection_names_the_effect_and_nothing_on_null():
    """Closed-loop, noisy, baseline identified on the same data (concealment): the
    hidden effect is named first; with no effect nothing is found."""
    cases = {"cg_offset": [{"effect": "cg_offset", "coefs": [0.15, -0.1]}], None: []}
    for name, terms in cases.items():
        m = AugmentedModel(DEFAULT_PARAMS, terms, CONSTS)
        fl = _fly(m, K=4, T=12.0, seed=2)
        d = discover(_noisy(fl), fl.actions, DT, holdout=0.0, evaluate=False,
                     candidates=["cg_offset", "cyclic_cross_coupling", "translational_lift", "wind"])
        found = [f["effect"] for f in d.findings]
        if name is None:
            assert found == [], found
        else:
            assert found[:1] == [name], found
            assert d.findings[0]["variance_explained"] > 0.5


def test_bad_input_raises():
    with pytest.raises(ValueError, match="dt"):
        build_design(torch.zeros(1, 50, 13), torch.zeros(1, 50, 4), -1.0, None, CONSTS)
    with pytest.raises(ValueError, match="candidates"):
        discover(torch.zeros(1, 50, 13), torch.zeros(1, 50, 4), DT, candidates=["nope"])
    with pytest.raises(ValueError, match="candidate"):
        d = build_design(*_tiny(), DT, None, CONSTS, terms=["wind"])
        select_terms(d, ["cg_offset"], SelectionOptions())


def _tiny():
    m = AugmentedModel(DEFAULT_PARAMS, [], CONSTS)
    fl = _fly(m, K=1, T=3.0)
    return fl.states, fl.actions
