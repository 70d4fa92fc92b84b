"""iLQR / control-limited DDP, the tracking cost and receding horizon, against ground
truth: the Riccati recursion, a bounded least-squares QP solver, autograd, and an exact
model flying its own trajectories."""

import math

import pytest
import torch
from scipy.optimize import lsq_linear

from heli_torch.control import (
    EuclideanSpace,
    HeliStateSpace,
    ILQRStatus,
    QuadraticValue,
    RecedingHorizonController,
    TrackingCost,
    box_qp,
    ilqr,
    linearize_fd,
)
from heli_torch.control.cost import so3_right_jacobian_inv
from heli_torch.dynamics import CrudeModel, TimeVaryingCrudeModel
from heli_torch.geometry import quat_exp, quat_log, quat_mul, quat_normalize
from heli_torch.state import boxminus, boxplus, hover_state

D64 = torch.float64
INF = float("inf")
DT = 0.05



class LinearModel:
    """Euclidean time-varying affine system ``x' = A_t x + B_t u + c_t`` (DynamicsModel-like)."""

    def __init__(self, A, B, c):
        self.A, self.B, self.c = A, B, c

    def step(self, x, u, dt, t=None, bias=None):
        return (self.A[t] @ x[..., None])[..., 0] + (self.B[t] @ u[..., None])[..., 0] + self.c[t]

    def linearize(self, x, u, dt, t=None, bias=None):
        return self.step(x, u, dt, t), self.A[t], self.B[t]


def _lq_problem(batch, n=5, m=2, H=12, dtype=D64, seed=0, rate=True):
    g = torch.Generator().manual_seed(seed)
    T = H + 1

    def rn(*s):
        return torch.randn(*s, generator=g, dtype=D64)

    A = torch.eye(n, dtype=D64) + 0.3 * rn(T, n, n)  # some eigenvalues outside the unit circle
    model = LinearModel(A.to(dtype), rn(T, n, m).to(dtype), (0.1 * rn(T, n)).to(dtype))
    L = rn(T, n, n)
    Q = L @ L.mT / n + 0.1 * torch.eye(n, dtype=D64)  # time-varying, full
    R = torch.rand(m, generator=g, dtype=D64) + 0.5
    S = torch.tensor([[0.7, 0.2], [0.2, 0.4]], dtype=D64)[:m, :m] if rate else None
    Qf = 2 * torch.eye(n, dtype=D64)
    xr, ur = rn(batch, T, n), rn(batch, T, m)
    cost = TrackingCost(xr.to(dtype), ur.to(dtype), Q.to(dtype), R.to(dtype), S, Qf, space=EuclideanSpace())
    x0, u0, up = rn(batch, n).to(dtype), rn(batch, H, m).to(dtype), rn(batch, m).to(dtype)
    ref = dict(A=A, B=model.B.double(), c=model.c.double(), Q=Q, R=R, S=S, Qf=Qf, xr=xr, ur=ur)
    return model, cost, x0, u0, up, ref


def _riccati(p, b, x0, u_prev, H, rate_at_0=True):
    """Independent reference: Riccati recursion in homogeneous coordinates
    ``zhat = (x, u_prev, 1)``, cost ``1/2 [zhat; u]^T C [zhat; u]``; returns gains
    ``Kh (m, N)``, values ``Ph (N, N)`` and the optimal controls from ``x0``."""
    A, Bm, c, Q, R, S, Qf, xr, ur = (p[k] for k in ("A", "B", "c", "Q", "R", "S", "Qf", "xr", "ur"))
    n, m = Bm.shape[-2:]
    N = n + m + 1
    S = torch.zeros(m, m, dtype=D64) if S is None else S
    G = torch.zeros(n, N, dtype=D64)
    G[:, :n], G[:, -1] = torch.eye(n, dtype=D64), -xr[b, H]
    Ps, Ks = [None] * (H + 1), [None] * H
    Ps[H] = G.T @ Qf @ G
    for k in range(H - 1, -1, -1):
        Ah = torch.zeros(N, N, dtype=D64)
        Ah[:n, :n], Ah[:n, -1], Ah[-1, -1] = A[k], c[k], 1.0
        Bh = torch.zeros(N, m, dtype=D64)
        Bh[:n], Bh[n : n + m] = Bm[k], torch.eye(m, dtype=D64)
        Gx = torch.zeros(n, N + m, dtype=D64)
        Gx[:, :n], Gx[:, N - 1] = torch.eye(n, dtype=D64), -xr[b, k]
        Gu = torch.zeros(m, N + m, dtype=D64)
        Gu[:, N:], Gu[:, N - 1] = torch.eye(m, dtype=D64), -ur[b, k]
        Gr = torch.zeros(m, N + m, dtype=D64)
        Gr[:, N:], Gr[:, n : n + m] = torch.eye(m, dtype=D64), -torch.eye(m, dtype=D64)
        Gr[:, N - 1] = -(ur[b, k] - ur[b, max(k - 1, 0)])  # desired control rate
        Sk = S if (k > 0 or rate_at_0) else 0 * S
        C = Gx.T @ Q[k] @ Gx + Gu.T @ torch.diag(R) @ Gu + Gr.T @ Sk @ Gr
        F = torch.cat((Ah, Bh), 1)
        Qk = C + F.T @ Ps[k + 1] @ F
        Ks[k] = -torch.linalg.solve(Qk[N:, N:], Qk[N:, :N])
        Ps[k] = Qk[:N, :N] + Qk[N:, :N].T @ Ks[k]
        Ps[k] = 0.5 * (Ps[k] + Ps[k].T)
    z = torch.cat((x0, u_prev, torch.ones(1, dtype=D64)))
    us = []
    for k in range(H):
        uk = Ks[k] @ z
        us.append(uk)
        z = torch.cat((A[k] @ z[:n] + Bm[k] @ uk + c[k], uk, torch.ones(1, dtype=D64)))
    return Ks, Ps, torch.stack(us)


# --------------------------------------------------------------------------- LQ = Riccati


@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("with_prev", [True, False])
def test_one_iteration_equals_riccati(batch, with_prev):
    H = 12
    model, cost, x0, u0, up, p = _lq_problem(batch, H=H)
    res = ilqr(model, x0, u0, cost, DT, u_prev=up if with_prev else None, u_min=-INF, u_max=INF, max_iter=1)
    n, m = 5, 2
    # the nominal of the (only) backward pass: u0 rolled out from x0
    xs = [x0]
    for k in range(H):
        xs.append(model.step(xs[-1], u0[:, k], DT, torch.full((batch,), k)))
    for b in range(batch):
        u_prev_b = up[b] if with_prev else u0[b, 0]
        Ks, Ps, us = _riccati(p, b, x0[b], u_prev_b, H, rate_at_0=with_prev)
        assert torch.allclose(res.u[b], us, atol=1e-8, rtol=0)
        for k in range(H):
            assert torch.allclose(res.K[b, k], Ks[k][:, :n], atol=1e-8, rtol=0)
            assert torch.allclose(res.K_prev[b, k], Ks[k][:, n : n + m], atol=1e-8, rtol=0)
        for k in range(H + 1):
            assert torch.allclose(res.V_xx[b, k], Ps[k][: n + m, : n + m], atol=1e-8, rtol=0)
            u_before = (up[b] if with_prev else u0[b, 0]) if k == 0 else u0[b, k - 1]
            zbar = torch.cat((xs[k][b], u_before, torch.ones(1, dtype=D64)))
            assert torch.allclose(res.V_x[b, k], (Ps[k] @ zbar)[: n + m], atol=1e-8, rtol=0)
        z0 = torch.cat((x0[b], u_prev_b, torch.ones(1, dtype=D64)))
        assert torch.allclose(res.cost[b], 0.5 * z0 @ Ps[0] @ z0, atol=1e-8, rtol=1e-12)
    assert (res.status == ILQRStatus.MAX_ITER).all()
    # a second backward pass finds nothing left to gain
    res2 = ilqr(model, x0, u0, cost, DT, u_prev=up if with_prev else None, u_min=-INF, u_max=INF, max_iter=5)
    assert res2.converged.all() and (res2.iterations == 2).all()
    assert torch.allclose(res2.u, res.u, atol=1e-10)


def test_float32_matches_float64():
    model, cost, x0, u0, up, _ = _lq_problem(3)
    ref = ilqr(model, x0, u0, cost, DT, u_prev=up, u_min=-0.5, u_max=0.5, max_iter=20)
    model32, cost32, x032, u032, up32, _ = _lq_problem(3, dtype=torch.float32)
    res = ilqr(model32, x032, u032, cost32, DT, u_prev=up32, u_min=-0.5, u_max=0.5, max_iter=20)
    assert res.u.dtype == torch.float32 and res.converged.all()
    assert torch.allclose(res.u.double(), ref.u, atol=2e-3)
    assert torch.allclose(res.cost.double(), ref.cost, rtol=1e-4)


def test_float32_on_the_crude_model():
    model = CrudeModel()
    H = 15
    xr, ur = _references(model, H + 1)
    x0 = xr[:, 0].clone()
    x0[:, :3] += 0.3
    ref = ilqr(model, x0, ur[:, :H], TrackingCost(xr, ur, W_Q, 0.1, 1.0), DT, max_iter=30, linearization="fd")
    c32 = TrackingCost(xr.float(), ur.float(), W_Q.float(), 0.1, 1.0)
    res = ilqr(model, x0.float(), ur[:, :H].float(), c32, DT, max_iter=30, linearization="fd")
    assert res.u.dtype == torch.float32 and res.converged.all()
    assert torch.allclose(res.u.double(), ref.u, atol=2e-3)
    assert torch.allclose(res.cost.double(), ref.cost, rtol=1e-4)


def test_bad_input_raises():
    model, cost, x0, u0, up, _ = _lq_problem(2)
    with pytest.raises(ValueError, match="x0"):
        ilqr(model, x0[0], u0, cost, DT)
    with pytest.raises(ValueError, match="u_init"):
        ilqr(model, x0, u0[:1], cost, DT)
    with pytest.raises(ValueError, match="u_prev"):
        ilqr(model, x0, u0, cost, DT, u_prev=up[:, :1])
    with pytest.raises(ValueError, match="linearization"):
        ilqr(model, x0, u0, cost, DT, linearization="magic")
    with pytest.raises(ValueError, match="R must be"):
        TrackingCost(cost.x_ref, cost.u_ref, 1.0, torch.ones(3), space=EuclideanSpace())
    with pytest.raises(ValueError, match="method"):
        box_qp(torch.eye(2)[None], torch.zeros(1, 2), -1.0, 1.0, method="simplex")


# --------------------------------------------------------------------------- box constraints


def _bvls(H, g, lo, hi):
    L = torch.linalg.cholesky(H)
    res = lsq_linear(L.T.numpy(), -torch.linalg.solve(L, g).numpy(), bounds=(lo.numpy(), hi.numpy()),
                     method="bvls", tol=1e-15)  # fmt: skip
    return torch.from_numpy(res.x)


@pytest.mark.parametrize("method", ["enumerate", "newton"])
@pytest.mark.parametrize("batch", [1, 12])
def test_box_qp_matches_bounded_least_squares(method, batch):
    g = torch.Generator().manual_seed(3)
    m = 4
    A = torch.randn(batch, m, m, generator=g, dtype=D64)
    H = A @ A.mT + 0.1 * torch.eye(m, dtype=D64)
    q = 3 * torch.randn(batch, m, generator=g, dtype=D64)
    lo = -torch.rand(batch, m, generator=g, dtype=D64)
    hi = torch.rand(batch, m, generator=g, dtype=D64)
    lo[0, 0], hi[-1, -1] = -INF, INF  # one-sided coordinates
    res = box_qp(H, q, lo, hi, method=method)
    for b in range(batch):
        assert torch.allclose(res.x[b], _bvls(H[b], q[b], lo[b], hi[b]), atol=1e-9)
    assert ((res.x >= lo) & (res.x <= hi)).all()
    grad = q + (H @ res.x[..., None])[..., 0]
    # KKT: zero gradient on the free set, outward gradient on the clamped set
    assert torch.allclose(torch.where(res.free, grad, 0.0), torch.zeros_like(grad), atol=1e-8)
    at_lo, at_hi = ~res.free & (res.x == lo), ~res.free & (res.x == hi)
    assert (at_lo | at_hi | res.free).all()
    assert (grad[at_lo] > 0).all() and (grad[at_hi] < 0).all()


def test_single_step_constrained_solution_is_the_qp_solution():
    """H = 1: the problem is a box QP in u_0; a clamped unconstrained step is worse."""
    n, m = 4, 3
    A = torch.eye(n, dtype=D64).expand(2, n, n)
    # u_1 and u_2 push the same way: when u_1 saturates, u_2 should make up for it
    Bm = torch.tensor([[1.0, 0.9, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]], dtype=D64).expand(2, n, m)
    model = LinearModel(A, Bm, torch.zeros(2, n, dtype=D64))
    xr = torch.zeros(1, 2, n, dtype=D64)
    xr[0, 1] = torch.tensor([1.0, 0.0, 0.1, 0.0], dtype=D64)
    ur = torch.zeros(1, 2, m, dtype=D64)
    R = 0.1 * torch.eye(m, dtype=D64)
    Qf = torch.eye(n, dtype=D64) * 5
    cost = TrackingCost(xr, ur, 1.0, R, None, Qf, space=EuclideanSpace())
    x0 = torch.zeros(1, n, dtype=D64)
    res = ilqr(model, x0, torch.zeros(1, 1, m, dtype=D64), cost, DT, u_min=-0.3, u_max=0.3, max_iter=10)
    # l = 1/2 |x0 - xr0|^2 + 1/2 u^T R u + 1/2 (A x0 + B u - xr1)^T Qf (A x0 + B u - xr1)
    Hq = R + Bm[0].T @ Qf @ Bm[0]
    gq = Bm[0].T @ Qf @ (A[0] @ x0[0] - xr[0, 1])
    u_qp = _bvls(Hq, gq, torch.full((m,), -0.3, dtype=D64), torch.full((m,), 0.3, dtype=D64))
    assert res.converged.all()
    assert torch.allclose(res.u[0, 0], u_qp, atol=1e-9)
    assert (res.u.abs() <= 0.3).all() and (res.u.abs() == 0.3).any()
    u_clamp = torch.linalg.solve(Hq, -gq).clamp(-0.3, 0.3)

    def obj(u):
        return 0.5 * u @ Hq @ u + gq @ u

    assert obj(u_clamp) > obj(u_qp) + 1e-2


# --------------------------------------------------------------------------- helicopter problems


def _bump(t, t0, t1):
    s = ((t - t0) / (t1 - t0)).clamp(0, 1)
    return 0.5 - 0.5 * torch.cos(2 * math.pi * s)


def _references(model, T):
    """Feasible references from the crude model with smooth controls: a climbing turn
    and a flip-like pitch rotation (about 250 degrees of pitch, through inverted, in 64 steps)."""
    t = torch.arange(T, dtype=D64) * DT
    uh = model.hover_collective()
    turn = torch.zeros(T, 4, dtype=D64)
    turn[:, 3] = uh + 0.08 * _bump(t, 0.0, 3.0)
    turn[:, 0] = 0.03 * _bump(t, 0.2, 2.5)
    turn[:, 1] = -0.02 * _bump(t, 0.1, 1.5)
    turn[:, 2] = 0.06 * _bump(t, 0.3, 3.0)
    flip = torch.zeros(T, 4, dtype=D64)
    flip[:, 3] = uh
    flip[:, 1] = -0.9 * _bump(t, 0.2, 3.2)
    u = torch.stack((turn, flip))
    x = model.rollout(hover_state((2,)), u[:, :-1], DT)
    return x, u


W_Q = torch.tensor([1.0] * 3 + [0.1] * 3 + [1.0] * 3 + [0.1] * 3, dtype=D64)


def test_crude_model_iterations_decrease_cost_and_stop_per_element():
    model = CrudeModel()
    H = 20
    xr, ur = _references(model, H + 1)
    xr, ur = xr[[0, 1, 1]], ur[[0, 1, 1]]
    cost = TrackingCost(xr, ur, W_Q, 0.1, 1.0)
    x0 = xr[:, 0].clone()
    x0[1, :3] += torch.tensor([0.5, -0.3, 0.2], dtype=D64)
    x0[2, 3:6] += torch.tensor([1.0, 0.5, -0.5], dtype=D64)
    # element 0 starts at its optimum (exact model, feasible reference)
    res = ilqr(model, x0, ur[:, :H], cost, DT, max_iter=30, linearization="fd")
    assert res.converged.all()
    assert res.iterations[0] == 1 and (res.iterations[1:] > 2).all()
    assert (res.costs[:, 1:] <= res.costs[:, :-1] + 1e-12).all()
    assert res.cost[0] < 1e-20 and (res.cost[1:] > 1e-3).all()
    # elements are independent: each alone gives the same solution
    for b in (1, 2):
        cb = TrackingCost(xr[b], ur[b], W_Q, 0.1, 1.0)
        rb = ilqr(model, x0[b : b + 1], ur[b : b + 1, :H], cb, DT, max_iter=30, linearization="fd")
        assert torch.allclose(rb.u[0], res.u[b], atol=1e-9)
        assert rb.iterations[0] == res.iterations[b]


@pytest.mark.parametrize("qp", ["enumerate", "newton"])
def test_crude_model_controls_stay_in_box_and_clamped_gains_vanish(qp):
    model = CrudeModel()
    H = 15
    xr, ur = _references(model, H + 1)
    cost = TrackingCost(xr[:1], ur[:1], W_Q, 0.01, 0.1)
    x0 = xr[:1, 0].clone()
    x0[:, 2] += 3.0  # 3 m low: wants more collective than allowed
    u_max = torch.tensor([0.05, 0.05, 0.05, 0.3], dtype=D64)
    res = ilqr(model, x0, ur[:1, :H], cost, DT, u_min=-u_max, u_max=u_max, max_iter=60, linearization="fd", qp=qp)
    assert res.converged.all()
    assert (res.u <= u_max).all() and (res.u >= -u_max).all()
    sat = res.u[0, :, 3] == u_max[3]
    assert sat.sum() >= 3
    # Tassa et al.: no feedback through a clamped control
    assert (res.K[0, sat, 3] == 0).all() and (res.K_prev[0, sat, 3] == 0).all()
    assert (res.K[0, ~sat, 3].abs().amax(-1) > 0).all()


def test_failure_of_one_element_is_a_value():
    model = CrudeModel()
    H = 10
    xr, ur = _references(model, H + 1)
    cost = TrackingCost(xr, ur, W_Q, 0.1, 1.0)
    x0 = xr[:, 0].clone()
    x0[0, 0] += 1.0
    x0[1, 3] = float("nan")  # this flight cannot be solved
    res = ilqr(model, x0, ur[:, :H], cost, DT, max_iter=20, linearization="fd")
    assert res.status[0] == ILQRStatus.CONVERGED
    assert res.status[1] == ILQRStatus.FAILED and not res.converged[1]
    assert torch.isfinite(res.u[0]).all()


def test_time_offsets_and_time_varying_model():
    """Per-element t0 index both the references and a time-varying model."""
    base = CrudeModel()
    T = 30
    theta = base.theta.expand(T, -1).clone()
    theta[:, 14] = torch.linspace(-2.0, 2.0, T, dtype=D64)  # D_4 (vertical force) drifts with time
    model = TimeVaryingCrudeModel(theta)
    u = torch.full((1, T - 1, 4), 0.0, dtype=D64)
    u[..., 3] = base.hover_collective()
    xr = model.rollout(hover_state((1,)), u, DT)
    cost = TrackingCost(xr, torch.cat((u, u[:, -1:]), 1), W_Q, 0.1)
    H, t0 = 8, torch.tensor([0, 11])
    x0 = xr[0, t0].clone()
    x0[:, 2] += 0.5
    u0 = u[:, :H].expand(2, H, 4)
    res = ilqr(model, x0, u0, cost, DT, t0=t0, max_iter=20, linearization="fd")
    assert res.converged.all()
    for b in range(2):
        ub = ilqr(model, x0[b : b + 1], u0[:1], cost, DT, t0=int(t0[b]), max_iter=20, linearization="fd")
        assert torch.allclose(ub.u[0], res.u[b], atol=1e-9)
    # the time index matters: the same start at t0 = 0 gives other controls
    assert not torch.allclose(res.u[1], ilqr(model, x0[1:], u0[:1], cost, DT, t0=0, max_iter=20).u[0], atol=1e-3)


def test_rotor_speed_state_14d():
    """The autorotation extension (14-D state, 13-D tangent) goes through unchanged."""
    from heli_torch.dynamics.crude import NOMINAL_ROTOR_SPEED

    model = CrudeModel(rotor=True)
    x0 = torch.cat((hover_state((2,)), torch.full((2, 1), NOMINAL_ROTOR_SPEED, dtype=D64)), -1)
    u = torch.zeros(2, 10, 4, dtype=D64)
    u[..., 3] = 0.25
    xr = model.rollout(x0, u, DT)
    cost = TrackingCost(xr, torch.cat((u, u[:, -1:]), 1), torch.ones(13, dtype=D64), 0.1, 0.1)
    xp = x0.clone()
    xp[:, 2] += 0.5
    xp[0, 13] -= 5.0
    res = ilqr(model, xp, u, cost, DT, max_iter=30, linearization="fd")
    assert res.K.shape == (2, 10, 4, 13) and res.V_xx.shape == (2, 11, 17, 17)
    assert res.converged.all() and (res.costs[:, -1] < res.costs[:, 0]).all()
    assert res.cost[0] > res.cost[1]  # the rotor-speed error costs


# --------------------------------------------------------------------------- derivatives


def _random_states(n, gen):
    pos = torch.randn(n, 3, generator=gen, dtype=D64)
    vel = torch.randn(n, 3, generator=gen, dtype=D64)
    q = quat_normalize(torch.randn(n, 4, generator=gen, dtype=D64))
    w = torch.randn(n, 3, generator=gen, dtype=D64)
    return torch.cat((pos, vel, q, w), -1)


@pytest.mark.parametrize("batch", [1, 5])
def test_cost_gradient_and_gauss_newton_hessian_match_autograd(batch):
    g = torch.Generator().manual_seed(7)
    K, m = 3, 4
    x = _random_states(batch * K, g).reshape(batch, K, 13)
    xr = _random_states(batch * K, g).reshape(batch, K, 13)
    u = torch.randn(batch, K, m, generator=g, dtype=D64)
    ur = torch.randn(batch, K, m, generator=g, dtype=D64)
    up = torch.randn(batch, K, m, generator=g, dtype=D64)
    L = torch.randn(12, 12, generator=g, dtype=D64)
    cost = TrackingCost(xr, ur, L @ L.T / 12, torch.tensor([0.5, 1.0, 2.0, 0.3], dtype=D64), 0.7, 3.0)
    tau = torch.arange(K)[None].expand(batch, K)
    l, gr, Hs = cost.quadratize(x, u, up, tau)

    def stage(w, xi, ui, upi, ti, b):
        cb = TrackingCost(xr[b], ur[b], cost.Q[0], cost.R[0], cost.S[0])
        xp = boxplus(xi, w[:12])
        return cb.stage(xp[None, None], (ui + w[16:])[None, None], (upi + w[12:16])[None, None],
                        ti.reshape(1, 1))[0, 0]  # fmt: skip

    w0 = torch.zeros(20, dtype=D64)
    for b in range(batch):
        for k in range(K):
            args = (x[b, k], u[b, k], up[b, k], tau[b, k], b)
            assert torch.allclose(l[b, k], stage(w0, *args), atol=1e-12)
            assert torch.allclose(gr[b, k], torch.func.jacrev(stage)(w0, *args), atol=1e-10)
            # Gauss-Newton Hessian: the exact one without the log-map curvature
            J = torch.func.jacrev(lambda e: boxminus(boxplus(x[b, k], e), xr[b, k]))(w0[:12])
            assert torch.allclose(Hs[b, k, :12, :12], J.T @ cost.Q[0] @ J, atol=1e-10)
            assert torch.allclose(Hs[b, k, 12:, 12:], torch.func.hessian(stage)(w0, *args)[12:, 12:], atol=1e-10)
    # at zero attitude error the Gauss-Newton Hessian is the exact Hessian
    xa = x.clone()
    xa[..., 6:10] = xr[..., 6:10]
    _, _, Ha = cost.quadratize(xa, u, up, tau)
    for b in range(batch):
        Hex = torch.func.hessian(stage)(w0, xa[b, 0], u[b, 0], up[b, 0], tau[b, 0], b)
        assert torch.allclose(Ha[b, 0], Hex, atol=1e-10)


@pytest.mark.parametrize("batch", [1, 4])
def test_terminal_and_value_derivatives_match_autograd(batch):
    g = torch.Generator().manual_seed(8)
    x = _random_states(batch, g)
    xr = _random_states(batch, g)[:, None]
    cost = TrackingCost(xr, torch.zeros(batch, 1, 4, dtype=D64), 1.0, 1.0, None, torch.arange(1.0, 13.0, dtype=D64))
    tau = torch.zeros(batch, dtype=torch.long)
    l, gT, HT = cost.quadratize_terminal(x, tau, 4)
    P = torch.randn(batch, 16, 16, generator=g, dtype=D64)
    value = QuadraticValue(_random_states(batch, g), torch.randn(batch, 4, generator=g, dtype=D64),
                           torch.randn(batch, 16, generator=g, dtype=D64), P @ P.mT)  # fmt: skip
    up = torch.randn(batch, 4, generator=g, dtype=D64)
    V, gV, HV = value.quadratize(x, up, HeliStateSpace())
    for b in range(batch):

        def term(w, b=b):
            cb = TrackingCost(xr[b], torch.zeros(1, 4, dtype=D64), 1.0, 1.0, None, cost.Q_terminal)
            return cb.terminal(boxplus(x[b], w[:12])[None, None], tau[b].reshape(1, 1))[0, 0]

        def val(w, b=b):
            v1 = QuadraticValue(*(f[b : b + 1] for f in value))
            return v1.value(boxplus(x[b], w[:12])[None, None], (up[b] + w[12:])[None, None], HeliStateSpace())[0, 0]

        w0 = torch.zeros(16, dtype=D64)
        assert torch.allclose(l[b], term(w0)) and torch.allclose(V[b], val(w0))
        assert torch.allclose(gT[b], torch.func.jacrev(term)(w0), atol=1e-10)
        assert torch.allclose(gV[b], torch.func.jacrev(val)(w0), atol=1e-10)
        J = torch.func.jacrev(lambda e: boxminus(boxplus(x[b], e), value.x[b]))(w0[:12])
        assert torch.allclose(HV[b, :12, :12], J.T @ value.V_xx[b, :12, :12] @ J, atol=1e-10)
        assert torch.allclose(HT[b, 12:], torch.zeros(4, 16, dtype=D64))


def test_so3_right_jacobian_inverse_all_branches():
    for th in (0.0, 1e-5, 0.3, 2.0, math.pi - 1e-3):
        axis = torch.tensor([0.3, -0.5, 0.8], dtype=D64)
        phi = th * axis / axis.norm()
        q = quat_exp(phi)
        J = torch.func.jacrev(lambda d: quat_log(quat_mul(q, quat_exp(d))))(torch.zeros(3, dtype=D64))
        assert torch.allclose(so3_right_jacobian_inv(phi), J, atol=1e-9), th


@pytest.mark.parametrize("batch", [1, 6])
def test_finite_difference_linearization_matches_jacfwd(batch):
    model = CrudeModel()
    g = torch.Generator().manual_seed(9)
    x = _random_states(batch, g)
    u = 0.5 * torch.randn(batch, 4, generator=g, dtype=D64)
    t = torch.zeros(batch, dtype=torch.long)
    xn, A, B = model.linearize(x, u, DT, t)
    xn2, A2, B2 = linearize_fd(model, x, u, DT, t, HeliStateSpace())
    assert torch.allclose(xn, xn2, atol=1e-14)
    assert torch.allclose(A2, A, atol=1e-7) and torch.allclose(B2, B, atol=1e-7)


# --------------------------------------------------------------------------- receding horizon


def test_receding_horizon_with_exact_cost_to_go_reproduces_full_solution():
    """Principle of optimality on an LQ problem: the re-solve over [t, t+H] with the full
    solution's cost-to-go as terminal cost gives the full solution's controls."""
    T, n, m = 25, 5, 2
    model, cost, x0, _, _, _ = _lq_problem(1, H=T - 1, seed=4)
    mpc = RecedingHorizonController(model, cost.x_ref[0], cost.u_ref[0], Q=cost.Q, R=cost.R, S=cost.S,
                                    Q_terminal=cost.Q_terminal, space=EuclideanSpace(), horizon=6,
                                    u_min=-INF, u_max=INF, full_max_iter=3)  # fmt: skip
    full = mpc.full_horizon_solve(x0)
    assert full.converged.all()
    x = x0.expand(2, n).clone()
    x[1] += 0.3  # off the optimal path: the re-solve must still follow the full policy
    u_last = None
    for t in range(T - 1):
        u = mpc.act(x, t)
        assert torch.allclose(u[0], full.u[0, t], atol=1e-8)
        # the full policy, with its feedback on the state and on the previous control
        u_pol = full.u[0, t] + full.K[0, t] @ (x[1] - full.x[0, t])
        if t > 0:
            u_pol = u_pol + full.K_prev[0, t] @ (u_last[1] - full.u[0, t - 1])
        assert torch.allclose(u[1], u_pol, atol=1e-8)
        assert mpc.plan.u.shape[1] == min(6, T - 1 - t)  # the horizon shrinks at the end
        x = model.step(x, u, DT, torch.full((2,), t))
        u_last = u
    assert torch.allclose(x[0], full.x[0, -1], atol=1e-8)


def test_receding_horizon_flies_exact_model_exactly_and_substep_feedback():
    model = CrudeModel()
    T = 20
    xr, ur = _references(model, T)
    mpc = RecedingHorizonController(model, xr, ur, Q=W_Q, R=0.1, S=1.0, horizon=10)
    x = xr[:, 0].clone()
    for t in range(T - 1):
        u = mpc.act(x, t)
        assert torch.allclose(u, ur[:, t], atol=1e-12, rtol=0)
        if t == 3:  # sub-steps of a faster simulator: zero deviation gives the plan's control
            assert torch.allclose(mpc.feedback(x, 0.0), u, atol=1e-14)
            xs = model.step(x, u, 0.02)
            assert torch.allclose(mpc.feedback(xs, 0.02), u, atol=1e-12)
            assert not torch.allclose(mpc.feedback(boxplus(xs, 0.1 * torch.ones(2, 12, dtype=D64)), 0.02), u)
        x = model.step(x, u, DT)
    assert torch.allclose(x, xr[:, -1], atol=1e-10)


def test_receding_horizon_tracks_climbing_turn_and_flip_under_noise():
    model = CrudeModel()
    T = 64
    xr, ur = _references(model, T)
    mpc = RecedingHorizonController(model, xr, ur, Q=W_Q, R=0.1, S=1.0, horizon=20, iters_per_step=1)
    # process noise per 0.05 s step, in the tangent space: 1 mm, 1 cm/s, 1 mrad, 10 mrad/s
    sigma = torch.tensor([1e-3] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-2] * 3, dtype=D64)
    x, x_open = xr[:, 0].clone(), xr[:, 0].clone()
    err, err_open = [], []
    gen = torch.Generator().manual_seed(1)
    for t in range(T - 1):
        u = mpc.act(x, t)
        assert (u.abs() <= 1).all()
        noise = torch.randn(2, 12, generator=gen, dtype=D64) * sigma
        x = boxplus(model.step(x, u, DT), noise)
        x_open = boxplus(model.step(x_open, ur[:, t], DT), noise)
        err.append(boxminus(x, xr[:, t + 1]))
        err_open.append(boxminus(x_open, xr[:, t + 1]))
    err, err_open = torch.stack(err, 1), torch.stack(err_open, 1)  # (2 flights, T-1, 12)
    pos, rot = err[..., 0:3].norm(dim=-1), err[..., 6:9].norm(dim=-1)
    # closed loop: errors at the level the noise drives them to (cm, a degree), not growing
    assert pos.max() < 0.05 and rot.max() < math.radians(2.0)
    assert (pos[:, -20:].mean(-1) < 2 * pos[:, : T // 2].mean(-1) + 0.01).all()
    # the open-loop replay of the same controls under the same noise drifts away
    pos_open = err_open[..., 0:3].norm(dim=-1)
    assert (pos_open[:, -10:].mean(-1) > 4 * pos[:, -10:].mean(-1)).all()


# --------------------------------------------------------------------------- fast paths


def _fast_models():
    from heli_torch.dynamics.crude import NOMINAL_ROTOR_SPEED

    T = 30
    theta = CrudeModel().theta.expand(T, -1).clone()
    s = torch.sin(torch.arange(T, dtype=D64) * 0.3)[:, None]
    theta = theta * (1.0 + 0.1 * s * torch.linspace(-1.0, 1.0, theta.shape[-1], dtype=D64))
    theta[:, 14] = 0.5 * s[:, 0]  # D_4 drifts
    from heli_torch.dynamics.residual import NeuralResidualModel

    res = NeuralResidualModel(hidden=5, learnable=False, seed=2)
    g = torch.Generator().manual_seed(4)
    with torch.no_grad():  # a residual that acts: nonzero output layer, scalings off 0 and 1
        res.l2.weight.copy_(torch.randn(6, 5, generator=g, dtype=D64))
        res.l2.bias.copy_(0.1 * torch.randn(6, generator=g, dtype=D64))
        res.mu.copy_(0.2 * torch.randn(13, generator=g, dtype=D64))
        res.s_in.copy_(0.5 + torch.rand(13, generator=g, dtype=D64))
        res.s_out.copy_(0.5 + torch.rand(6, generator=g, dtype=D64))
    for q in res.parameters():
        q.requires_grad_(False)
    return {
        "crude": (CrudeModel(), None),
        "rotor": (CrudeModel(rotor=True), NOMINAL_ROTOR_SPEED),
        "local": (TimeVaryingCrudeModel(theta), None),
        "residual": (res, None),
    }


def _fast_states(n, gen, omega=None):
    x = _random_states(n, gen)
    if omega is not None:
        x = torch.cat((x, omega + 5.0 * torch.randn(n, 1, generator=gen, dtype=D64)), -1)
    return x


@pytest.mark.parametrize("kind", ["crude", "rotor", "local", "residual"])
def test_fast_kernel_step_and_linearization_match_the_model(kind):
    """The crude model's fast kernel (native where a C compiler is, and its torch
    form) computes the model's own step; its native central differences match the
    torch ones and forward-mode AD. ``residual``: the crude model plus a neural
    residual (``crude.c`` evaluates the MLP inside the acceleration)."""
    from heli_torch.dynamics.fast import fast_kernel, native_available

    model, omega = _fast_models()[kind]
    g = torch.Generator().manual_seed(11)
    x = _fast_states(7, g, omega)
    u = 0.5 * torch.randn(7, 4, generator=g, dtype=D64)
    t = torch.tensor([-2, 0, 3, 9, 17, 29, 40])  # clamped like the model
    ref = model.step(x, u, DT, t)
    kern = fast_kernel(model)
    assert torch.allclose(kern.step(x, u, DT, t), ref, atol=1e-13, rtol=0)
    assert torch.allclose(kern.torch_step(x, u, DT, t), ref, atol=1e-13, rtol=0)
    for f in (kern.step, kern.torch_step):  # broadcasting like the model's step
        assert torch.allclose(f(x[:1].expand(3, -1), u[:1], DT, t[:1]), ref[:1].expand(3, -1), atol=1e-13)
    k32 = fast_kernel(model, torch.float32)
    scale = ref.abs().amax(0) + 1.0
    assert (((k32.step(x.float(), u.float(), DT, t) - ref) / scale).abs() < 1e-5).all()
    assert (((k32.torch_step(x.float(), u.float(), DT, t) - ref) / scale).abs() < 1e-5).all()
    lin = kern.linearize_fd(x, u, DT, t)
    assert (lin is not None) == native_available()
    if lin is not None:
        xn, A, B = lin
        xn2, A2, B2 = linearize_fd(model, x, u, DT, t, HeliStateSpace())
        assert torch.allclose(xn, ref, atol=1e-13) and torch.allclose(A, A2, atol=1e-8) and torch.allclose(B, B2, atol=1e-8)
        _, A3, B3 = model.linearize(x, u, DT, t)
        tol = 1e-6 if kind == "rotor" else 1e-7  # O(h^2) truncation, larger with rotor speed ~170 rad/s
        assert torch.allclose(A, A3, atol=tol) and torch.allclose(B, B3, atol=tol)
    # a model that overrides the equations gets no kernel
    class Other(CrudeModel):
        def accel(self, x, u, t=None):
            return 2 * super().accel(x, u, t)

    assert fast_kernel(Other()) is None and fast_kernel(LinearModel(None, None, None)) is None


def test_fast_boxminus_matches_boxminus():
    from heli_torch.control.cost import fast_boxminus

    g = torch.Generator().manual_seed(12)
    x0, x1 = _random_states(200, g), _random_states(200, g)
    x1[:100, 6:10] = quat_normalize(x0[:100, 6:10] + 1e-7 * torch.randn(100, 4, generator=g, dtype=D64))  # Taylor branch
    x1[100:150, 6:10] *= -1.0  # the sign of q is ignored
    assert torch.allclose(fast_boxminus(x1, x0), boxminus(x1, x0), atol=1e-14, rtol=0)
    assert (fast_boxminus(x0, x0).abs() < 1e-15).all()  # (the product rounds, with FMA, to ~1e-17)
    assert torch.allclose(fast_boxminus(x1.float(), x0.float()), boxminus(x1, x0).float(), atol=1e-5)


def test_native_backward_equals_torch_backward():
    """The native LQ recursion (with its box QPs and Cholesky failures) equals the torch one."""
    from heli_torch.control.ilqr import _backward

    g = torch.Generator().manual_seed(13)
    Bsz, H, d, m = 3, 6, 5, 3
    D, D1 = d + m, d + m + 1
    Fh = torch.zeros(Bsz, H, D1, D1 + m, dtype=D64)
    Fh[..., :d, :d] = torch.eye(d, dtype=D64) + 0.3 * torch.randn(Bsz, H, d, d, generator=g, dtype=D64)
    Fh[..., :d, D1:] = torch.randn(Bsz, H, d, m, generator=g, dtype=D64)
    Fh[..., d:D, D1:] = torch.eye(m, dtype=D64)
    Fh[..., D, D] = 1.0
    L = torch.randn(Bsz, H, D1 + m, D1 + m, generator=g, dtype=D64)
    Lh = L @ L.mT / (D1 + m) + 0.1 * torch.eye(D1 + m, dtype=D64)
    Lh[..., D, D1:] *= 5.0  # larger gradients Q_u: steps that leave the box
    Lh[..., D1:, D] *= 5.0
    Lh[2, 3, D1:, D1:] = -10.0 * torch.eye(m, dtype=D64)  # Q_uu not positive definite here
    LT = torch.randn(Bsz, D1, D1, generator=g, dtype=D64)
    VhT = LT @ LT.mT / D1
    mu = torch.tensor([0.0, 0.5, 0.0], dtype=D64)
    lo = torch.full((Bsz, H, m), -0.2, dtype=D64)
    hi = torch.full((Bsz, H, m), 0.3, dtype=D64)
    hi[0, :, 1] = INF
    args = (Fh, Lh, VhT, mu, lo, hi, torch.zeros(Bsz, H, m, dtype=D64), True, "enumerate")
    a, b = _backward(*args, native=True), _backward(*args, native=False)
    assert a.ok.tolist() == b.ok.tolist() == [True, True, False]
    ok = a.ok
    assert ((a.k[ok] == lo[ok]) | (a.k[ok] == hi[ok])).sum() >= 5  # the box QP ran
    for f in ("K", "k", "V_x", "V_xx", "dV1", "dV2"):
        assert torch.allclose(getattr(a, f)[ok], getattr(b, f)[ok], atol=1e-10, rtol=1e-10), f


@pytest.mark.parametrize("kind", ["crude", "rotor", "local"])
def test_fast_ilqr_equals_all_torch_ilqr_with_active_bounds(kind, monkeypatch):
    """The fast paths (native forward pass, native backward pass with box QPs, native
    central differences) give the iterates of the all-torch solver, and so does the
    torch fallback where no native code can run."""

    model, omega = _fast_models()[kind]
    H = 12
    x0 = hover_state((2,))
    if omega is not None:
        x0 = torch.cat((x0, torch.full((2, 1), omega, dtype=D64)), -1)
    u = torch.zeros(2, H, 4, dtype=D64)
    u[..., 3] = CrudeModel().hover_collective()
    xr = model.rollout(x0, u, DT, 3)
    n = x0.shape[-1]
    cost = TrackingCost(xr, torch.cat((u, u[:, -1:]), 1), torch.ones(n - 1, dtype=D64), 0.01, 0.1)
    xs = x0.clone()
    xs[0, 2] += 2.0  # 2 m low: wants more collective than allowed
    xs[1, 3:6] += torch.tensor([1.0, -0.5, 0.5], dtype=D64)
    u_max = torch.tensor([0.1, 0.1, 0.1, 0.3], dtype=D64)
    kw = dict(t0=torch.tensor([3, 5]), u_min=-u_max, u_max=u_max, max_iter=4, linearization="fd", u_prev=u[:, 0])
    res = ilqr(model, xs, u, cost, DT, **kw)
    ref = ilqr(model, xs, u, cost, DT, fast=False, **kw)
    assert (res.u[0, :, 3] == u_max[3]).sum() >= 2  # bounds active
    for f in ("x", "u", "K", "k", "V_xx", "cost"):
        # to the rounding of the central differences (eps / h ~ 1e-11 relative in A, B)
        a, b = getattr(res, f), getattr(ref, f)
        assert torch.allclose(a, b, atol=1e-7 * max(1.0, float(b.abs().max())), rtol=0), f
    assert (res.status == ref.status).all() and (res.iterations == ref.iterations).all()
    monkeypatch.setenv("HELI_TORCH_NATIVE", "crude=torch,lqr=torch")  # as without a compiler
    res2 = ilqr(model, xs, u, cost, DT, **kw)
    assert torch.allclose(res2.u, res.u, atol=1e-10) and torch.allclose(res2.K, res.K, atol=1e-8)


def test_a_failed_re_solve_falls_back_to_the_full_solution_policy():
    """A model that turns non-finite after the full solve (a diverging rollout): the
    re-solve of that flight is replaced by the full solution's LQ policy, finite, and
    the other flight's re-solve is untouched."""

    class Poisoned(CrudeModel):
        poison = False

        def accel(self, x, u, t=None):
            a = super().accel(x, u, t)
            if self.poison:  # flight 1 only
                a = a.clone()
                a[1] = float("nan")
            return a

    model = Poisoned()
    T = 20
    xr, ur = _references(model, T)
    mpc = RecedingHorizonController(model, xr, ur, Q=W_Q, R=0.1, S=1.0, horizon=10, fast=False)
    clean = RecedingHorizonController(CrudeModel(), xr, ur, Q=W_Q, R=0.1, S=1.0, horizon=10, fast=False)
    mpc.full_horizon_solve()
    clean.full_horizon_solve()
    x = boxplus(xr[:, 0], 0.05 * torch.ones(2, 12, dtype=D64))
    model.poison = True
    u = mpc.act(x, 0)
    assert torch.isfinite(u).all() and mpc.fallbacks == 1
    f = mpc.full
    want = (f.u[1, 0] + f.K[1, 0] @ boxminus(x[1], f.x[1, 0])).clamp(-1, 1)
    assert torch.allclose(u[1], want, atol=1e-12)
    assert torch.allclose(u[0], clean.act(x, 0)[0], atol=1e-12)


def test_fast_kernel_is_reused_and_rebuilt_when_theta_changes():
    from heli_torch.dynamics.fast import fast_kernel

    model = CrudeModel(dtype=torch.float64)
    k = fast_kernel(model)
    assert fast_kernel(model) is k and fast_kernel(model, torch.float32) is not k
    x, u = hover_state((2,), 10.0), torch.full((2, 4), 0.1, dtype=torch.float64)
    with torch.no_grad():
        model.theta.mul_(1.5)  # in place: the cached kernel must not be used
    k2 = fast_kernel(model)
    assert k2 is not k
    assert torch.allclose(k2.step(x, u, 0.05), model.step(x, u, 0.05), rtol=1e-12, atol=1e-12)
    model.theta = model.theta * 0.5  # replaced
    k3 = fast_kernel(model)
    assert k3 is not k2 and torch.allclose(k3.step(x, u, 0.05), model.step(x, u, 0.05), rtol=1e-12, atol=1e-12)
