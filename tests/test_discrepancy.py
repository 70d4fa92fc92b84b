"""Discrepancy discovery: every candidate term recovers its coefficient from data made
with exactly that term; hidden-state filters are exact under the zero-order hold; the
augmented model is a DynamicsModel (Jacobians, files, crude special case); selection
names the right effect and none on a null case."""

from __future__ import annotations

import json

import pytest
import torch

from heli_torch.discrepancy import AugmentedModel, TERMS, TermConsts, discover, load_augmented
from heli_torch.discrepancy.design import build_design
from heli_torch.discrepancy.select import SelectionOptions, fit_columns, select_terms
from heli_torch.discrepancy.terms import hidden_path
from heli_torch.dynamics.crude import DEFAULT_PARAMS, CrudeModel
from heli_torch.dynamics.excitation import excitation_flights
from heli_torch.state import STATE_DIM, hover_state

CONSTS = TermConsts.from_params(DEFAULT_PARAMS)
DT = 0.02

# coefficient values used to generate data (physical sizes)
TRUE = {
    "translational_lift": [3.0], "ground_effect": [1.0], "rotor_speed_droop": [0.004],
    "quadratic_drag": [0.05, 0.1, 0.1], "wind": [2.0, -1.5], "actuator_lag": [1.0],
    "collective_yaw_coupling": [-0.1, -2.0, 1.0], "cyclic_cross_coupling": [4.0, -4.0],
    "mass_change": [-0.01], "cg_offset": [0.1, -0.08],
}  # fmt: skip


def _eta(name):
    g = TERMS[name].grid
    return g[len(g) // 2]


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
    m = AugmentedModel(DEFAULT_PARAMS, [{"effect": name, "eta": list(eta) if isinstance(eta, tuple) else eta,
                                          "coefs": TRUE[name]}], CONSTS)  # fmt: skip
    low = name == "ground_effect"
    fl = _fly(m, K=3, T=5.0, altitude=1.2 if low else 30.0, amplitude=0.25 if low else 1.0)
    d = build_design(fl.states, fl.actions, DT, None, CONSTS, terms=[name])
    d.blocks = {k: v for k, v in d.blocks.items() if k == (name, eta)}
    th, _ = fit_columns(d, d.columns([(name, eta)]))
    c = th[d.n_crude :]
    truth = torch.tensor(TRUE[name], dtype=c.dtype)
    assert torch.allclose(c, truth, rtol=0.03, atol=0.03 * truth.abs().max()), (name, c.tolist(), truth.tolist())
    # the refitted crude parameters stay the generating ones (concealment undone)
    assert abs(float(th[9]) - DEFAULT_PARAMS["C_4"]) < 0.02 * abs(DEFAULT_PARAMS["C_4"])


@pytest.mark.parametrize("name", ["actuator_lag", "rotor_speed_droop", "mass_change"])
def test_hidden_path_is_exact_under_zoh(name):
    """The filtered hidden states equal a fine RK4 integration of zdot under held u."""
    term, eta = TERMS[name], _eta(name)
    gen = torch.Generator().manual_seed(1)
    u = (0.3 * torch.rand(2, 30, 4, generator=gen, dtype=torch.float64) - 0.15) + torch.tensor([0, 0, 0, 0.25])
    x = hover_state((2, 30)).clone()
    x[..., 3:6] = torch.randn(2, 30, 3, generator=gen, dtype=torch.float64)  # the droop's load reads the velocity
    z, zm = hidden_path(term, u, DT, CONSTS, eta, x)
    zz = term.hidden_init(x[:, 0], u[:, 0], CONSTS, eta)
    n = 40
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
             "coefs": [0.3]}, {"effect": "mass_change", "coefs": [-0.01]}]  # fmt: skip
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


def _noisy(fl, std=(0.01, 0.02, 0.005), seed=0):
    g = torch.Generator().manual_seed(seed)
    s = fl.states.clone()
    s[..., 0:3] += std[0] * torch.randn(s[..., 0:3].shape, generator=g, dtype=s.dtype)
    s[..., 3:6] += std[1] * torch.randn(s[..., 3:6].shape, generator=g, dtype=s.dtype)
    s[..., 10:13] += std[2] * torch.randn(s[..., 10:13].shape, generator=g, dtype=s.dtype)
    return s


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
