"""Feedforward controls of a hand-specified target by inverting the model."""

import torch

from heli_torch.control.feedforward import inverse_controls, maneuver_reference
from heli_torch.dynamics import CrudeModel
from heli_torch.geometry import quat_rotate_inv
from heli_torch.sim.maneuvers import get_maneuver
from heli_torch.state import GRAVITY, hover_state

D = torch.float64


def test_inverse_controls_recover_the_controls_that_made_the_accelerations():
    g = torch.Generator().manual_seed(0)
    m = CrudeModel(dtype=D)
    x = hover_state((50,), 20.0).to(D)
    x[:, 3:6] = torch.randn(50, 3, generator=g, dtype=D) * 3
    x[:, 10:13] = torch.randn(50, 3, generator=g, dtype=D)
    u = (torch.rand(50, 4, generator=g, dtype=D) * 2 - 1) * 0.9
    u_hat = inverse_controls(m, x, m.accel(x, u), eps=1e-12)
    assert torch.allclose(u_hat, u, atol=1e-8)
    # out of reach: clamped to the bounds
    a = m.accel(x, u)
    a[:, 3] += 1e3
    assert (inverse_controls(m, x, a)[:, 0] == 1.0).all()


def test_maneuver_reference_makes_the_model_produce_the_tables_accelerations():
    m = CrudeModel(dtype=D)
    man = get_maneuver("flip")
    x, u = maneuver_reference(man, m, 0.05)
    assert x.shape == (int(round(man.duration / 0.05)) + 1, 13) and u.shape == (x.shape[0], 4)
    assert u.abs().max() <= 1.0
    ref = man.at(torch.arange(x.shape[0], dtype=D) * 0.05)
    a = m.accel(x, u)
    want_w = quat_rotate_inv(ref.quat, ref.acc - ref.acc.new_tensor([0.0, 0.0, GRAVITY]))[:, 2]
    ok = u.abs().amax(-1) < 0.999  # rows inside the bounds are met exactly
    assert ok.float().mean() > 0.8
    assert torch.allclose(a[ok, 2], want_w[ok], atol=1e-5)
    assert torch.allclose(a[ok, 3:6], ref.ang_acc[ok], atol=1e-5)
