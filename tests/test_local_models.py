"""Local models (paper section 4) against ground truth."""

import math

import pytest
import torch

from heli_torch.dynamics import CrudeModel, TimeVaryingCrudeModel, identify
from heli_torch.dynamics.crude import PARAM_NAMES
from heli_torch.models.local import LocalModelConfig, fit_local_models, load_local_models, save_local_models
from heli_torch.state import boxminus, hover_state

D = torch.float64


def _flights(model, K=4, duration=4.0, fps=50, seed=0, noise=0.0):
    """Open-loop flights of ``model`` (time index = hidden step at 2 x fps) with the same
    nominal controls plus per-flight random excitation."""
    g = torch.Generator().manual_seed(seed)
    dt = 1.0 / fps
    N = int(duration * fps)
    t = torch.arange(N, dtype=D) * dt
    base = torch.zeros(N, 4, dtype=D)
    base[:, 3] = 0.233 + 0.05 * torch.sin(2 * math.pi * t / 2.0)
    base[:, 1] = 0.05 * torch.sin(2 * math.pi * t / 1.5)
    base[:, 0] = 0.04 * torch.sin(2 * math.pi * t / 1.8)
    u = base[None].repeat(K, 1, 1) + 0.04 * torch.randn(K, N, 4, generator=g, dtype=D)
    x = hover_state((K,), 20.0)
    xs = [x]
    for j in range(N - 1):
        # two hidden steps per frame; the local model index advances by 2 per frame
        x = model.step(x, u[:, j], dt / 2, t=torch.full((K,), 2 * j))
        x = model.step(x, u[:, j], dt / 2, t=torch.full((K,), 2 * j + 1))
        xs.append(x)
    X = torch.stack(xs, 1)
    if noise:
        X = X.clone()
        X[..., 0:6] += noise * torch.randn(X[..., 0:6].shape, generator=g, dtype=D)
    return X, u, torch.full((K,), N), dt


def test_equal_weights_and_no_ridge_equal_least_squares():
    crude = CrudeModel()
    X, u, L, dt = _flights(crude, K=3, duration=3.0)
    tau = (2 * torch.arange(X.shape[1]))[None].expand(3, -1)
    lm = fit_local_models(X, u, L, tau, dt, dt / 2, 5, crude, LocalModelConfig(sigma_s=1e6, ridge=0.0, correct=False))
    ls = identify(X, u, dt, L, iterations=0)
    for t in range(5):
        assert torch.allclose(lm.theta[t], ls.theta, rtol=1e-8, atol=1e-8)


def _rollout_error(model, X, u, dt, horizon, starts, tv):
    """Open-loop ``horizon``-frame rollouts from every start frame, all starts flown as
    one batch (start-major, ``S K`` rows; each row its own time index)."""
    K, S = X.shape[0], len(starts)
    j0 = torch.tensor(starts)
    x = X[:, j0].transpose(0, 1).reshape(S * K, -1)
    for i in range(horizon):
        j = j0 + i
        uj = u[:, j].transpose(0, 1).reshape(S * K, -1)
        if tv:
            tj = (2 * j).repeat_interleave(K)
            x = model.step(x, uj, dt / 2, t=tj)
            x = model.step(x, uj, dt / 2, t=tj + 1)
        else:
            x = model.step(x, uj, dt)
    return boxminus(x.reshape(S, K, -1), X[:, j0 + horizon].transpose(0, 1))  # (S, K, 12)


def test_local_models_beat_the_crude_model_on_held_out_data(tmp_path):
    """Truth: the collective gain and pitch damping change along the trajectory. The
    local models fitted on aligned demos predict held-out flights better over 1 s, per
    axis group, than the best single crude model."""
    T = 400  # hidden steps (4 s at 100 Hz)
    base = CrudeModel()
    theta = base.theta.repeat(T, 1).clone()
    s = torch.arange(T, dtype=D) / T
    theta[:, PARAM_NAMES.index("C_4")] *= 1 + 0.35 * torch.sin(2 * math.pi * s)
    theta[:, PARAM_NAMES.index("B_y")] *= 1 + 0.5 * torch.cos(2 * math.pi * s)
    theta[:, PARAM_NAMES.index("D_2")] = 2.0 * torch.sin(4 * math.pi * s)
    truth = TimeVaryingCrudeModel(theta)
    X, u, L, dt = _flights(truth, K=6, duration=4.0, seed=1, noise=0.01)
    train, test = slice(0, 5), slice(5, 6)
    tau = (2 * torch.arange(X.shape[1]))[None].expand(5, -1)
    crude = identify(X[train], u[train], dt, L[train]).model
    lm = fit_local_models(X[train], u[train], L[train], tau, dt, dt / 2, T, crude, LocalModelConfig(sigma_s=0.4, ridge=5.0))
    H = 50  # 1 s
    starts = list(range(0, X.shape[1] - H - 1, 10))
    e_crude = _rollout_error(crude, X[test], u[test], dt, H, starts, tv=False)
    e_local = _rollout_error(lm.model, X[test], u[test], dt, H, starts, tv=True)
    for name, sl in (("pos", slice(0, 3)), ("vel", slice(3, 6)), ("att", slice(6, 9)), ("rate", slice(9, 12))):
        rc = e_crude[..., sl].norm(dim=-1).pow(2).mean().sqrt()
        rl = e_local[..., sl].norm(dim=-1).pow(2).mean().sqrt()
        assert rl < 0.7 * rc, (name, float(rl), float(rc))
    # and the local thrust acceleration at the flown collective follows the truth (C_4
    # and D_4 alone are nearly collinear within one window, which the ridge resolves)
    u4 = u[train, :, 3].mean(0).repeat_interleave(2)[50:350]
    c4, d4 = PARAM_NAMES.index("C_4"), PARAM_NAMES.index("D_4")
    a_loc = lm.theta[50:350, c4] * u4 + lm.theta[50:350, d4]
    a_true = theta[50:350, c4] * u4 + theta[50:350, d4]
    a_glob = crude.theta[c4] * u4 + crude.theta[d4]
    assert (a_loc - a_true).abs().mean() < 0.8 * (a_glob - a_true).abs().mean()
    # round trip through files
    save_local_models(tmp_path / "local", lm)
    lm2 = load_local_models(tmp_path / "local")
    assert torch.allclose(lm2.theta, lm.theta)


def test_bad_inputs():
    crude = CrudeModel()
    X, u, L, dt = _flights(crude, K=2, duration=1.0)
    with pytest.raises(ValueError, match="sigma_s"):
        fit_local_models(X, u, L, torch.zeros(2, X.shape[1], dtype=torch.long), dt, dt / 2, 10, crude, LocalModelConfig(sigma_s=0))
    with pytest.raises(ValueError, match="tau must be"):
        fit_local_models(X, u, L, torch.zeros(2, 3, dtype=torch.long), dt, dt / 2, 10, crude)


def test_pooled_recordings_equal_one_fit_on_all_of_them():
    """Own flights pooled through ``extra`` (paper section 6: refit with the controller's
    flights) give exactly the fit of one dataset holding all flights."""
    from heli_torch.models.local import AlignedRecording

    crude = CrudeModel()
    X, u, L, dt = _flights(crude, K=4, duration=2.0, seed=3, noise=0.01)
    tau = (2 * torch.arange(X.shape[1]))[None].expand(4, -1).contiguous()
    cfg = LocalModelConfig(sigma_s=0.5, ridge=5.0)
    whole = fit_local_models(X, u, L, tau, dt, dt / 2, 200, crude, cfg)
    extra = [AlignedRecording(X[2:3], u[2:3], L[2:3], tau[2:3], dt), AlignedRecording(X[3:], u[3:], L[3:], tau[3:], dt)]
    pooled = fit_local_models(X[:2], u[:2], L[:2], tau[:2], dt, dt / 2, 200, crude, cfg, extra=extra)
    assert torch.allclose(pooled.theta, whole.theta, rtol=1e-9, atol=1e-10)
    assert torch.allclose(pooled.n_eff, whole.n_eff)
    alone = fit_local_models(X[:2], u[:2], L[:2], tau[:2], dt, dt / 2, 200, crude, cfg)
    assert not torch.allclose(alone.theta, whole.theta, atol=1e-6)  # the extra data did count
    with pytest.raises(ValueError, match=r"extra\[0\]\.tau"):
        fit_local_models(X[:2], u[:2], L[:2], tau[:2], dt, dt / 2, 200, crude, cfg,
                         extra=[AlignedRecording(X[2:3], u[2:3], L[2:3], tau[2:3, :5], dt)])


def test_gaussian_sums_on_the_grid_equal_the_dense_sum():
    """The binned FFT convolution (samples on the hidden grid) equals the dense
    ``sum_s exp(-(t - t_s)^2 / sigma^2) Z_s``; off the grid the dense sum is used."""
    from heli_torch.models.local import _gaussian_sums

    g = torch.Generator().manual_seed(0)
    T, dth, sigma = 700, 0.01, 0.8
    steps = torch.randint(0, T, (900,), generator=g)
    Z = torch.randn(900, 7, generator=g, dtype=D)
    t_s = steps.to(D) * dth
    th = torch.arange(T, dtype=D) * dth
    dense = torch.exp(-((th[:, None] - t_s[None]) ** 2) / sigma**2) @ Z
    assert torch.allclose(_gaussian_sums(Z, t_s, T, dth, sigma), dense, rtol=1e-9, atol=1e-9)
    off = t_s + 0.3 * dth  # off the grid: the dense path, exactly
    dense_off = torch.exp(-((th[:, None] - off[None]) ** 2) / sigma**2) @ Z
    assert torch.equal(_gaussian_sums(Z, off, T, dth, sigma), dense_off)


def test_local_rotor_models_follow_a_collective_coefficient_that_changes_sign():
    """Autorotation (workflows/autorotation.py): the simulator's dOmegadot/du_4 is
    positive in the glide and negative in the flare. Truth: a 14-D model whose E_5 goes
    from +10 to -30 half-way; the local 14-D models recover each value near its time,
    while one least-squares fit over the whole flight gets neither."""
    from heli_torch.dynamics.crude import ROTOR_PARAM_NAMES

    rotor = {"D_5": -60.0, "C_5": -0.05, "F_5": 1.0, "G_5": -2.0, "H_5": 4.0}
    K, fps, N = 4, 50, 250
    dt, T = 1.0 / fps, 2 * N
    base = CrudeModel({**rotor, "E_5": 0.0}, rotor=True, dtype=D)
    names = list(base.param_names)
    theta = base.theta.expand(T, -1).clone()
    tt = torch.arange(T, dtype=D)
    e5 = -10.0 - 20.0 * torch.tanh((tt - T / 2) / 20.0)  # +10 -> -30
    theta[:, names.index("E_5")] = e5
    truth = TimeVaryingCrudeModel(theta, rotor=True, omega0=base.omega0)
    g = torch.Generator().manual_seed(3)
    x = hover_state((K,), 60.0).to(D)
    x = torch.cat((x, torch.full((K, 1), base.omega0, dtype=D)), -1)
    x[:, 3] = 8.0
    xs, us = [], []
    for j in range(N):
        u = torch.zeros(K, 4, dtype=D)
        u[:, 3] = 0.1 + 0.15 * torch.randn(K, generator=g, dtype=D)
        u[:, :3] = 0.05 * torch.randn(K, 3, generator=g, dtype=D)
        xs.append(x.clone())
        us.append(u)
        x = truth.step(x, u, dt / 2, t=torch.full((K,), 2 * j))
        x = truth.step(x, u, dt / 2, t=torch.full((K,), 2 * j + 1))
    X, U, L = torch.stack(xs, 1), torch.stack(us, 1), torch.full((K,), N)
    assert X[:, -1, 13].min() > 0.4 * base.omega0  # the rotor still turns
    glob = identify(X, U, dt, L, rotor=True, omega0=base.omega0)
    prior = CrudeModel(glob.params, rotor=True, omega0=base.omega0, dtype=D)
    tau = (2 * torch.arange(N))[None].expand(K, -1)
    # no ridge: the rotor row's collective column is weakly excited, and a prior of a few
    # samples already pulls E_5 most of the way to the single fit's value
    lm = fit_local_models(X, U, L, tau, dt, dt / 2, T, prior, LocalModelConfig(sigma_s=0.25, ridge=0.0))
    i = lm.names.index("E_5")
    early, late = float(lm.theta[T // 5, i]), float(lm.theta[4 * T // 5, i])
    assert early == pytest.approx(10.0, abs=4.0) and late == pytest.approx(-30.0, abs=6.0)
    assert -25.0 < glob.params["E_5"] < 5.0  # the single fit: in between
    assert set(ROTOR_PARAM_NAMES) <= set(lm.names)
