"""Gradients through trajectory learning (heli_torch.inference.learning) at
trajectory-learning sizes: K = 5 demos (37 tangent states: 12 state + 4 controls + 6
bias + 3 x 5 drift; 22 observed rows per demo frame), T >= 100 hidden steps, float64.

gradcheck differentiates with respect to a small parameterisation that maps into the
smoother (the crude model's 18 parameters, the log-std of each noise block, the log
scale of the bias and drift priors, the step probabilities: 25-28 columns), in
``fast_mode`` (the analytical Jacobian projected on random vectors against the
numerical directional derivative: 2 evaluations instead of 2 per column, ~1 s each at
this size, so a test takes seconds; a wrong column fails it with probability 1). Fisher's identity (the expected complete-data
log-likelihood under the exact posterior has the marginal likelihood's gradient) is an
independent reference, and central differences on a real demo set (the foreign
racetrack recordings) a third."""

import math
from pathlib import Path

import pytest
import torch

from heli_torch.dynamics import CrudeModel
from heli_torch.inference.em import pack
from heli_torch.inference.learning import EStepInputs, em_objective, expected_log_likelihood, marginal_log_likelihood
from heli_torch.inference.observations import observed_bias, slots_from_tau
from heli_torch.inference.trajectory import Layout, initial_alignment, initial_hidden

from synthetic import make_synthetic

D = torch.float64
FOREIGN = Path("/work/shared/foreign/racetrack")


def _inputs(state, action, lengths, dt, model):
    K, N, _ = state.shape
    T = int(round(2 * (lengths.double().mean().item() - 1))) + 1
    layout = Layout(K)
    mask = torch.arange(N)[None] < lengths[:, None]
    with torch.no_grad():
        gamma = observed_bias(model, state, action, dt, mask)
    tau = initial_alignment(lengths, T, N)
    z = initial_hidden(state, action, gamma, tau, lengths, T, layout)
    x = pack(z, layout)
    return EStepInputs(layout, dt / 2, x, x[0].clone(), slots_from_tau(state, action, gamma, tau, T), []), tau


@pytest.fixture(scope="module")
def problem():
    s = make_synthetic(duration=1.1, n_demos=5, seed=11)  # ~55 frames a demo: T >= 100
    inp, tau = _inputs(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel())
    assert inp.layout.dim == 37 and inp.nominal.shape[0] >= 100
    return inp, tau, s.lengths


# log-std per hidden step of each block (EM's defaults) and the priors' std
SD_STATE = torch.tensor([0.005] * 3 + [0.02] * 3 + [0.003] * 3 + [0.05] * 3, dtype=D)
SD_OBS = torch.tensor([0.5] * 6 + [0.1] * 3 + [0.3] * 3 + [0.1] * 4 + [2.0, 2.0, 3.0, 5.0, 5.0, 5.0], dtype=D)


def _unpack_phi(phi, K):
    """phi = (18 crude parameters, 5 noise log-std shifts: state, control, bias, drift,
    observation; 2 prior log-scales: bias, drift) -> (theta, Q, Sigma_y, P0)."""
    th, a, p = phi[:18], phi[18:23], phi[23:25]
    sd_q = torch.cat((SD_STATE * a[0].exp(), 0.03 * a[1].exp().expand(4), torch.tensor([0.1, 0.1, 0.2, 0.5, 0.5, 0.5], dtype=D) * a[2].exp(),
                      0.02 * a[3].exp().expand(3 * K)))  # fmt: skip
    Q = torch.diag(sd_q**2)
    Sy = torch.diag((SD_OBS * a[4].exp()) ** 2)
    sd0 = torch.cat((torch.full((16,), 10.0, dtype=D), 2.0 * p[0].exp().expand(6), 1.0 * p[1].exp().expand(3 * K)))
    return th, Q, Sy, torch.diag(sd0**2)


class _Model(CrudeModel):
    """The crude model with its parameters given as a tensor (gradcheck's input)."""

    def __init__(self, theta):
        super().__init__()
        del self.theta
        self.theta = theta


def _phi0(seed=0):
    g = torch.Generator().manual_seed(seed)
    th = CrudeModel().theta.to(D)
    return torch.cat((th, 0.1 * torch.randn(7, generator=g, dtype=D))).requires_grad_(True)


def test_marginal_likelihood_gradcheck_at_trajectory_learning_size(problem):
    inp, _, _ = problem
    K = inp.layout.n_demos

    def fn(phi):
        th, Q, Sy, P0 = _unpack_phi(phi, K)
        return marginal_log_likelihood(_Model(th), inp, Q, Sy, P0)

    assert torch.autograd.gradcheck(fn, (_phi0(),), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_em_objective_gradcheck_with_step_probabilities(problem):
    """The EM objective (marginal likelihood + sum log d), with the log step probabilities."""
    inp, tau, lengths = problem
    K = inp.layout.n_demos

    def fn(phi, log_d):
        th, Q, Sy, P0 = _unpack_phi(phi, K)
        return em_objective(_Model(th), inp, Q, Sy, P0, tau, lengths, log_d.expand(K, 3))

    phi = _phi0(1)
    log_d = torch.log(torch.tensor([[0.2, 0.5, 0.3]], dtype=D)).requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (phi, log_d), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_fisher_identity_the_em_gradient_is_the_marginal_likelihoods(problem):
    """At q = p(dz | y; phi0), d E_q[log p(dz, y; phi)] / d phi = d log p(y; phi) / d phi
    (the two code paths share only the linearisation): the gradient EM's model step
    ascends is the marginal likelihood's."""
    from heli_torch.inference.em import ATTITUDE, z_boxminus, z_boxplus, z_dynamics
    from heli_torch.inference.extended import extended_smoother_information
    from heli_torch.inference.learning import _observe

    inp, _, _ = problem
    K = inp.layout.n_demos
    phi = _phi0(2)
    th, Q, Sy, P0 = _unpack_phi(phi, K)
    g_ml = torch.autograd.grad(marginal_log_likelihood(_Model(th), inp, Q, Sy, P0), phi)[0]
    with torch.no_grad():
        r = extended_smoother_information(
            z_dynamics(_Model(th), inp.layout, inp.dt), _observe(inp, Sy), inp.x_init0, P0, Q[None], inp.nominal,
            boxplus=z_boxplus, boxminus=z_boxminus, iterations=1, active=inp.layout.base, curved=ATTITUDE,
        )  # fmt: skip
    post = (r.linear.mean, r.linear.cov, r.linear.cross_cov)
    th, Q, Sy, P0 = _unpack_phi(phi, K)
    g_ell = torch.autograd.grad(expected_log_likelihood(_Model(th), inp, Q, Sy, P0, post), phi)[0]
    torch.testing.assert_close(g_ell, g_ml, rtol=1e-6, atol=1e-6 * float(g_ml.abs().max()))
    assert float(g_ml.abs().max()) > 1.0  # a real gradient, not zeros


@pytest.mark.skipif(not (FOREIGN / "meta" / "info.json").exists(), reason="needs ../shared/foreign/racetrack")
def test_gradient_matches_finite_differences_on_real_demos():
    """The racetrack recordings (another helicopter, its own pilot; first 2 s of each of
    the 5 demos): autograd's directional derivative of the marginal likelihood against
    central differences, along random directions of phi."""
    from heli_torch.data import load_demos

    demos = load_demos(FOREIGN, dtype=D)
    n = 101
    state, action = demos.state[:, :n].contiguous(), demos.action[:, :n].contiguous()
    lengths = demos.lengths.clamp(max=n)
    inp, _ = _inputs(state, action, lengths, demos.dt, CrudeModel())
    K = inp.layout.n_demos

    def fn(phi):
        th, Q, Sy, P0 = _unpack_phi(phi, K)
        return marginal_log_likelihood(_Model(th), inp, Q, Sy, P0)

    phi = _phi0(3)
    grad = torch.autograd.grad(fn(phi), phi)[0]
    g = torch.Generator().manual_seed(4)
    scale = torch.cat((CrudeModel().theta.to(D).abs().clamp(min=0.1), torch.ones(7, dtype=D)))
    for _ in range(3):
        v = torch.randn(25, generator=g, dtype=D) * scale
        v = v / v.norm()
        h = 1e-5
        with torch.no_grad():
            fd = (fn(phi + h * v) - fn(phi - h * v)) / (2 * h)
        ad = grad @ v
        assert abs(float(fd - ad)) <= 1e-5 * max(1.0, abs(float(ad))), (float(fd), float(ad))


def test_extended_smoother_gradcheck_at_the_smoother_benchmark_size():
    """The extended smoother's log-likelihood (dense rows turned into information form,
    method="information": EM's E-step code) at the size of benchmarks/bench_smoother.py:
    37 tangent states, 17 observed rows, T = 100, with respect to the dynamics' gain
    and offset, the log-scales of Q, R and P0 and a nonlinear observation gain."""
    from heli_torch.inference.extended import extended_smoother

    T, n, K = 100, 37, 17
    g = torch.Generator().manual_seed(5)
    W = 0.5 * torch.randn(n, n, generator=g, dtype=D) / math.sqrt(n)
    Hm = torch.randn(K, n, generator=g, dtype=D) / math.sqrt(n)
    y = 0.3 * torch.randn(T, K, generator=g, dtype=D)
    x0 = 0.1 * torch.randn(n, generator=g, dtype=D)

    def fn(phi):
        def f(x, t):
            return x + 0.05 * torch.tanh(x @ W.T) * phi[0].exp() + 0.01 * phi[1]

        def h(x, t):
            return x @ Hm.T + 0.1 * phi[5] * torch.sin(x[..., :K])

        eye = torch.eye(n, dtype=D)
        Q = (1e-2 * phi[2].exp()) * eye[None]
        R = (0.1 * phi[3].exp()) * torch.eye(K, dtype=D)[None]
        P0 = phi[4].exp() * eye
        r = extended_smoother(f, h, y, x0, P0, Q, R, iterations=1, method="information")
        return r.log_likelihood

    phi = torch.tensor([0.0, 0.5, 0.1, -0.2, 0.0, 1.0], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(fn, (phi,), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)
