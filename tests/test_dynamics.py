"""Physics of the crude model, the geometry and the shared integrator, against closed forms."""

import math

import pytest
import torch

from heli_torch.dynamics import CrudeModel, TimeVaryingCrudeModel
from heli_torch.dynamics.crude import AXIS_TERMS, PARAM_NAMES, crude_accel, crude_features
from heli_torch.geometry import (
    quat_exp,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_rotmat,
    rotmat_to_quat,
    quat_canonical,
    quat_from_euler,
    quat_to_euler,
)
from heli_torch.state import GRAVITY, boxminus, boxplus, hover_state

D = torch.float64


def _random_states(n, gen, rotor=False):
    pos = torch.randn(n, 3, generator=gen, dtype=D) * 5
    vel = torch.randn(n, 3, generator=gen, dtype=D) * 3
    q = quat_normalize(torch.randn(n, 4, generator=gen, dtype=D))
    w = torch.randn(n, 3, generator=gen, dtype=D)
    parts = [pos, vel, q, w]
    if rotor:
        parts.append(150 + 20 * torch.rand(n, 1, generator=gen, dtype=D))
    return torch.cat(parts, -1)


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("batch", [1, 10])
def test_exp_log_roundtrip_and_rotation(batch):
    g = torch.Generator().manual_seed(1)
    q = quat_normalize(torch.randn(batch, 4, generator=g, dtype=D))
    assert torch.allclose(quat_canonical(quat_exp(quat_log(q))), quat_canonical(q), atol=1e-12)
    R = quat_to_rotmat(q)
    v = torch.randn(batch, 3, generator=g, dtype=D)
    assert torch.allclose(R @ v[..., None], quat_rotate(q, v)[..., None], atol=1e-12)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=D).expand(batch, 3, 3), atol=1e-12)
    assert torch.allclose(rotmat_to_quat(R), quat_canonical(q), atol=1e-12)
    # Hamilton composition: R(q1 q2) = R(q1) R(q2)
    q2 = quat_normalize(torch.randn(batch, 4, generator=g, dtype=D))
    assert torch.allclose(quat_to_rotmat(quat_mul(q, q2)), R @ quat_to_rotmat(q2), atol=1e-12)


def test_exp_closed_form_and_small_angle_branch():
    phi = torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=D)
    assert torch.allclose(quat_exp(phi), torch.tensor([[math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]], dtype=D))
    tiny = torch.tensor([[1e-9, -2e-9, 3e-9]], dtype=D)
    assert torch.allclose(quat_log(quat_exp(tiny)), tiny, rtol=1e-9, atol=0)
    # derivative of exp at zero is 1/2 I on the vector part
    J = torch.func.jacrev(lambda p: quat_exp(p)[1:])(torch.zeros(3, dtype=D))
    assert torch.allclose(J, 0.5 * torch.eye(3, dtype=D), atol=1e-12)


def test_euler_roundtrip_and_yaw_convention():
    e = torch.tensor([[0.1, -0.2, 0.3]], dtype=D)
    assert torch.allclose(quat_to_euler(quat_from_euler(*e.unbind(-1))), e, atol=1e-12)
    # yaw of +90 deg turns the nose (body x) to the east
    q = quat_from_euler(torch.tensor(0.0, dtype=D), torch.tensor(0.0, dtype=D), torch.tensor(math.pi / 2, dtype=D))
    assert torch.allclose(quat_rotate(q, torch.tensor([1.0, 0, 0], dtype=D)), torch.tensor([0.0, 1, 0], dtype=D), atol=1e-12)


def test_boxplus_boxminus_inverse():
    g = torch.Generator().manual_seed(2)
    x = _random_states(50, g)
    dx = torch.randn(50, 12, generator=g, dtype=D)
    dx[:, 6:9] *= 0.5  # rotation part inside the injectivity radius
    assert torch.allclose(boxminus(boxplus(x, dx), x), dx, atol=1e-12)
    y = _random_states(50, g)
    assert torch.allclose(boxplus(x, boxminus(y, x))[..., :6], y[..., :6], atol=1e-12)
    assert torch.allclose(quat_canonical(boxplus(x, boxminus(y, x))[..., 6:10]), quat_canonical(y[..., 6:10]), atol=1e-12)


# --------------------------------------------------------------------------- physics


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_zero_thrust_falls_at_g(dtype):
    """No drag terms, zero collective offsets: the helicopter is in free fall."""
    params = {k: 0.0 for k in PARAM_NAMES}
    m = CrudeModel(params)
    x = hover_state((4,), altitude=100.0, dtype=dtype)
    # arbitrary attitudes: free fall does not depend on attitude
    x[:, 6:10] = quat_normalize(torch.randn(4, 4, generator=torch.Generator().manual_seed(0), dtype=dtype))
    u = torch.zeros(4, 4, dtype=dtype)
    dt, n = 0.02, 50
    for _ in range(n):
        x = m.step(x, u, dt)
    t = dt * n
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(x[:, 5], torch.full((4,), GRAVITY * t, dtype=dtype), rtol=tol, atol=tol)
    torch.testing.assert_close(x[:, 2], torch.full((4,), -100 + 0.5 * GRAVITY * t * t, dtype=dtype), rtol=tol, atol=tol)


def test_trim_collective_holds_hover():
    m = CrudeModel({"D_0": 0.0})  # no side thrust, so level hover is an equilibrium
    x0 = hover_state((2,), altitude=20.0)
    u = torch.zeros(2, 4, dtype=D)
    u[:, 3] = m.hover_collective()
    x = m.rollout(x0, u[:, None].expand(2, 500, 4), 0.02)
    assert (x - x0[:, None]).abs().max() < 1e-9


def test_side_thrust_trim_needs_roll():
    """With the tail-rotor side thrust D_0, hover needs a roll angle sin(phi) = -D_0 / g."""
    m = CrudeModel()
    D0 = m.params["D_0"]
    phi = math.asin(-D0 / GRAVITY)
    x = hover_state((1,), altitude=20.0)
    x[:, 6:10] = quat_from_euler(torch.tensor([phi], dtype=D), torch.zeros(1, dtype=D), torch.zeros(1, dtype=D))
    # collective so that the thrust balances the remaining weight component
    u = torch.zeros(1, 4, dtype=D)
    u[:, 3] = (-GRAVITY * math.cos(phi) - m.params["D_4"]) / m.params["C_4"]
    a = m.derivative(x, u)
    assert a[:, 3:6].abs().max() < 1e-12


def test_quaternion_norm_stays_one_over_many_steps():
    m = CrudeModel()
    g = torch.Generator().manual_seed(3)
    x = _random_states(8, g)
    x[:, 10:13] *= 3.0
    u = torch.rand(8, 4, generator=g, dtype=D) * 2 - 1
    for _ in range(500):  # 5 s of fast rotation; the norm is restored every step, so more steps test nothing new
        x = m.step(x, u, 0.01)
    assert torch.isfinite(x).all()
    assert (x[:, 6:10].norm(dim=-1) - 1).abs().max() < 1e-12


def test_integrator_reaches_order_four():
    """Global error of RK4 against a fine reference falls as dt^4 (fitted slope)."""
    m = CrudeModel()
    g = torch.Generator().manual_seed(4)
    x0 = _random_states(3, g)
    u = torch.tensor([[0.1, -0.05, 0.02, 0.3]], dtype=D).expand(3, 4)
    T = 1.0
    ref = x0
    n_ref = 1024  # its own error, ~(1/1024)^4, is 4096x below the finest step's below
    for _ in range(n_ref):
        ref = m.step(ref, u, T / n_ref)
    errs, hs = [], []
    for n in (16, 32, 64, 128):
        x = x0
        for _ in range(n):
            x = m.step(x, u, T / n)
        errs.append(boxminus(x, ref).norm(dim=-1).max().item())
        hs.append(T / n)
    slope = torch.linalg.lstsq(
        torch.stack((torch.log(torch.tensor(hs)), torch.ones(4)), -1).double(),
        torch.log(torch.tensor(errs)).double()[:, None],
    ).solution[0, 0].item()
    assert 3.7 < slope < 4.4, (slope, errs)


@pytest.mark.parametrize("rotor", [False, True])
@pytest.mark.parametrize("batch", [1, 7])
def test_linearize_matches_jacrev(rotor, batch):
    m = CrudeModel(rotor=rotor)
    g = torch.Generator().manual_seed(5)
    x = _random_states(batch, g, rotor=rotor)
    u = torch.rand(batch, 4, generator=g, dtype=D) * 2 - 1
    dt = 0.02
    xn, A, B = m.linearize(x, u, dt)
    n = x.shape[-1]
    for b in range(batch):

        def f(dx, du, b=b):
            return boxminus(m.step(boxplus(x[b], dx), u[b] + du, dt), xn[b])

        Ar, Br = torch.func.jacrev(f, argnums=(0, 1))(torch.zeros(n - 1, dtype=D), torch.zeros(4, dtype=D))
        assert torch.allclose(A[b], Ar, atol=1e-8, rtol=0)
        assert torch.allclose(B[b], Br, atol=1e-8, rtol=0)
    # and against central finite differences of the tangent map
    eps = 1e-6
    dx = torch.zeros(batch, n - 1, dtype=D)
    dx[:, 9] = eps  # perturb p
    fd = (boxminus(m.step(boxplus(x, dx), u, dt), xn) - boxminus(m.step(boxplus(x, -dx), u, dt), xn)) / (2 * eps)
    assert torch.allclose(A[..., 9], fd, atol=1e-7)


def test_features_reproduce_accel_and_axis_names():
    g = torch.Generator().manual_seed(6)
    x = _random_states(20, g, rotor=True)
    u = torch.rand(20, 4, generator=g, dtype=D) * 2 - 1
    m = CrudeModel(rotor=True)
    feats = crude_features(x, u, rotor=True)
    names = m.param_names
    axes = list(AXIS_TERMS) + [("D_5", "C_5", "E_5", "F_5", "G_5", "H_5")]
    manual = torch.stack([(f * torch.stack([m.theta[names.index(k)] for k in ax])).sum(-1) for f, ax in zip(feats, axes)], -1)
    assert torch.allclose(manual, m.accel(x, u), atol=1e-12)
    # direct check of one formula: qdot = B_y q + C_2 u_2 s + D_2 + E_y p r
    p = m.params
    s = (x[:, 13] / m.omega0) ** 2
    qdot = p["B_y"] * x[:, 11] + p["C_2"] * u[:, 1] * s + p["D_2"] + p["E_y"] * x[:, 10] * x[:, 12]
    assert torch.allclose(m.accel(x, u)[:, 4], qdot, atol=1e-12)


def test_time_varying_model_selects_parameters_per_step():
    base = CrudeModel()
    theta = base.theta.repeat(5, 1).clone()
    theta[3, PARAM_NAMES.index("C_4")] *= 2
    tv = TimeVaryingCrudeModel(theta)
    g = torch.Generator().manual_seed(7)
    x = _random_states(5, g)
    u = torch.rand(5, 4, generator=g, dtype=D)
    t = torch.arange(5)
    a = tv.accel(x, u, t)
    a0 = base.accel(x, u)
    assert torch.allclose(a[[0, 1, 2, 4]], a0[[0, 1, 2, 4]])
    assert not torch.allclose(a[3], a0[3])
    assert torch.allclose(crude_accel(x[3], u[3], theta[3]), a[3])
    with pytest.raises(ValueError, match="theta must have shape"):
        TimeVaryingCrudeModel(theta[0])


def test_unknown_parameter_name_is_rejected():
    with pytest.raises(ValueError, match="unknown crude-model parameter"):
        CrudeModel({"A_q": 1.0})


def test_bias_enters_as_acceleration():
    m = CrudeModel()
    x = hover_state((1,))
    u = torch.zeros(1, 4, dtype=D)
    bias = torch.tensor([[0, 0, -1.0, 0, 0, 0]], dtype=D)
    d0 = m.derivative(x, u)
    d1 = m.derivative(x, u, bias=bias)
    assert torch.allclose(d1[:, 5] - d0[:, 5], torch.tensor([-1.0], dtype=D))
