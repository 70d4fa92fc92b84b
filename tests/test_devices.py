"""The torch paths (native code off) of the smoother, alignment, EM and control at small
sizes, on every device at hand (the CPU always, CUDA when ``torch.cuda.is_available()``),
in float64 and float32, against the float64 CPU result with the default dispatch (the
native kernels where they run): so CI tests the code a GPU or autograd user runs
without a GPU."""

import math

import pytest
import torch

from heli_torch import native

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
D = torch.float64


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture(params=["float64", "float32"])
def dtype(request):
    return getattr(torch, request.param)


def _tol(dtype):
    return dict(rtol=1e-8, atol=1e-8) if dtype == torch.float64 else dict(rtol=2e-3, atol=2e-3)


def _model(B=2, T=30, n=6, K=3, seed=0):
    from heli_torch.inference.kalman import LinearGaussianSSM

    g = torch.Generator().manual_seed(seed)
    F = torch.eye(n, dtype=D) + 0.2 * torch.randn(B, T - 1, n, n, generator=g, dtype=D) / math.sqrt(n)
    A = torch.randn(B, 1, n, n, generator=g, dtype=D)
    Q = A @ A.mT / n + 0.2 * torch.eye(n, dtype=D)
    H = torch.randn(B, T, K, n, generator=g, dtype=D)
    R = torch.eye(K, dtype=D).expand(B, 1, K, K) * 0.5
    y = torch.randn(B, T, K, generator=g, dtype=D)
    c = 0.1 * torch.randn(B, T - 1, n, generator=g, dtype=D)
    return LinearGaussianSSM(F, c, Q, H, torch.zeros(B, T, K, dtype=D), R, torch.zeros(B, n, dtype=D),
                             torch.eye(n, dtype=D).expand(B, n, n).clone()), y  # fmt: skip


@pytest.mark.parametrize("method", ["parallel", "sequential"])
def test_smoother_on_device(device, dtype, method):
    from heli_torch.inference.kalman import LinearGaussianSSM, kalman_smoother

    m, y = _model()
    ref = kalman_smoother(m, y, method="sequential")
    md = LinearGaussianSSM(*(x.to(device, dtype) for x in m))
    with native.override(mode="off"):
        r = kalman_smoother(md, y.to(device, dtype), method=method)
    assert r.mean.device.type == device.type and r.mean.dtype == dtype and bool(r.ok.all())
    torch.testing.assert_close(r.mean.cpu().double(), ref.mean, **_tol(dtype))
    torch.testing.assert_close(r.log_likelihood.cpu().double(), ref.log_likelihood, rtol=_tol(dtype)["rtol"], atol=1e-6 if dtype == D else 0.05)


def test_information_smoother_on_device(device, dtype):
    from heli_torch.inference.kalman import information_smoother, kalman_smoother

    m, y = _model(B=1)
    ref = kalman_smoother(m, y)
    H, R = m.H[0], m.R[0, 0]
    J = H.mT @ torch.linalg.solve(R, H)
    h = (H.mT @ torch.linalg.solve(R, y[0, :, :, None]))[..., 0]
    args = (m.F[0], m.c[0], m.Q[0], J, h, m.m0[0], m.P0[0])
    with native.override(mode="off"):
        r = information_smoother(*(a.to(device, dtype) for a in args))
    assert r.mean.device.type == device.type and bool(r.ok)
    torch.testing.assert_close(r.mean.cpu().double(), ref.mean[0], **_tol(dtype))


def test_alignment_on_device(device, dtype):
    from heli_torch.inference.alignment import hard_align, soft_align

    g = torch.Generator().manual_seed(2)
    C = torch.rand(3, 20, 40, generator=g, dtype=D) * 4
    log_d = torch.log(torch.tensor([0.25, 0.5, 0.25], dtype=D)).expand(3, 3)
    lengths = torch.tensor([20, 17, 15])
    ref_h = hard_align(C, log_d, lengths, end="fixed")
    ref_s = soft_align(C, log_d, lengths, end="fixed")
    with native.override(mode="off"):
        h = hard_align(C.to(device, dtype), log_d.to(device, dtype), lengths.to(device), end="fixed")
        s = soft_align(C.to(device, dtype), log_d.to(device, dtype), lengths.to(device), end="fixed")
    assert torch.equal(h.tau.cpu(), ref_h.tau)
    torch.testing.assert_close(s.cpu().double(), ref_s, **_tol(dtype))


def test_em_on_device(device, dtype):
    """Trajectory learning end to end on the device (smoother "auto": information form on
    the CPU, the parallel smoother elsewhere) against the float64 CPU run."""
    from synthetic import make_synthetic

    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference.em import learn_trajectory
    from heli_torch.inference.trajectory import TrajectoryLearningConfig

    s = make_synthetic(duration=0.6, n_demos=2, seed=4)
    ref = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(max_iters=1, min_iters=1))
    cfg = TrajectoryLearningConfig(max_iters=1, min_iters=1, dtype=dtype)
    with native.override(mode="off"):
        r = learn_trajectory(s.state.to(device), s.action.to(device), s.lengths.to(device), 1 / s.fps,
                             CrudeModel(dtype=dtype).to(device), cfg)  # fmt: skip
    assert r.state.device.type == device.type and r.state.dtype == dtype
    assert all(h["smoother_ok"] for h in r.history)
    err = (r.state[:, :3].cpu().double() - ref.state[:, :3]).abs().max()
    assert err < (1e-6 if dtype == D and device.type == "cpu" else 0.05), float(err)
    assert torch.equal(r.tau.cpu(), ref.tau) or dtype != D


def test_control_on_device(device, dtype):
    from heli_torch.control import RecedingHorizonController
    from heli_torch.dynamics import CrudeModel
    from heli_torch.state import hover_state

    T = 25
    model = CrudeModel()
    u = torch.zeros(T, 4, dtype=D)
    u[:, 3] = model.hover_collective() + 0.03 * torch.sin(torch.arange(T, dtype=D) * 0.3)
    xr = model.rollout(hover_state(), u[:-1], 0.05)
    x0 = xr[0].expand(2, -1).clone()
    x0[1, 0] += 0.3

    def act(dev, dt, mode):
        with native.override(mode=mode):
            m = CrudeModel(dtype=dt).to(dev)
            mpc = RecedingHorizonController(m, xr.to(dev, dt), u.to(dev, dt), Q=1.0, R=0.1, S=1.0, horizon=10)
            mpc.full_horizon_solve()
            return mpc.act(x0.to(dev, dt), 0).cpu().double()

    ref = act(torch.device("cpu"), D, "auto")
    got = act(device, dtype, "off")
    torch.testing.assert_close(got, ref, rtol=1e-6 if dtype == D else 1e-2, atol=1e-6 if dtype == D else 1e-3)


def test_neural_residual_model_on_device(device, dtype):
    """The crude model plus a learned residual (heli_torch.dynamics.residual) steps on the
    device in its dtype as on the CPU in float64, and its gradient reaches every weight."""
    from heli_torch.dynamics.residual import NeuralResidualModel

    ref = NeuralResidualModel(hidden=8)
    with torch.no_grad():
        ref.l2.weight.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(1))
    x = torch.zeros(4, 13, dtype=torch.float64)
    x[:, 6], x[:, 3:6], x[:, 10:13] = 1.0, torch.tensor([3.0, -1.0, 0.5]), torch.tensor([0.2, -0.1, 0.3])
    u = torch.tensor([0.1, -0.2, 0.05, 0.3], dtype=torch.float64).expand(4, 4)
    m = NeuralResidualModel(hidden=8, dtype=dtype).to(device)
    m.load_state_dict({k: v.to(dtype) for k, v in ref.state_dict().items()})
    out = m.step(x.to(device, dtype), u.to(device, dtype), 0.02)
    assert out.device.type == device.type and out.dtype == dtype
    torch.testing.assert_close(out.cpu().double(), ref.step(x, u, 0.02), **_tol(dtype))
    out.sum().backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in m.parameters())
