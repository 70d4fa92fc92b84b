"""Trajectory learning (EM with the extended Kalman smoother and DP alignment) against
ground truth: synthetic demos of a crude-model trajectory with known warps and drift."""

import math

import pytest
import torch

from heli_torch.dynamics import CrudeModel
from heli_torch.inference.em import learn_trajectory
from heli_torch.inference.kalman import LinearGaussianSSM, kalman_smoother
from heli_torch.inference.priors import Prior, prior_from_dict
from heli_torch.inference.trajectory import (
    Layout,
    TrajectoryLearningConfig,
    alignment_cost,
    alignment_cost_banded,
    initial_hidden,
    observed_bias,
    compress_observations,
    initial_alignment,
    interpolate_demos_on_grid,
    so3_left_jacobian_inv,
)
from heli_torch.geometry import quat_exp, quat_log, quat_mul
from heli_torch.metrics import aligned_error, position_spread

from synthetic import make_synthetic

D = torch.float64


def test_left_jacobian_inverse_matches_autodiff():
    g = torch.Generator().manual_seed(0)
    for e in [torch.randn(3, generator=g, dtype=D) * 0.7, torch.full((3,), 1e-6, dtype=D)]:
        J = torch.func.jacfwd(lambda a: quat_log(quat_mul(quat_exp(a), quat_exp(e))))(torch.zeros(3, dtype=D))
        assert torch.allclose(J, so3_left_jacobian_inv(e), atol=1e-9)


def test_compressed_observations_give_the_same_posterior_and_likelihood():
    """Information-form compression is exact: same smoothed moments and log-likelihood."""
    g = torch.Generator().manual_seed(1)
    T, n, m = 12, 4, 9
    F = torch.eye(n, dtype=D).repeat(T - 1, 1, 1) + 0.1 * torch.randn(T - 1, n, n, generator=g, dtype=D)
    c = 0.1 * torch.randn(T - 1, n, generator=g, dtype=D)
    Q = torch.eye(n, dtype=D)[None] * 0.2
    H = torch.randn(T, m, n, generator=g, dtype=D)
    y = torch.randn(T, m, generator=g, dtype=D)
    mask = torch.rand(T, m, generator=g) > 0.4
    mask[3] = False  # a step with no observation at all
    R = torch.eye(m, dtype=D)[None]
    base = dict(F=F, c=c, Q=Q.expand(T - 1, n, n), m0=torch.zeros(n, dtype=D), P0=torch.eye(n, dtype=D) * 4)
    full = kalman_smoother(LinearGaussianSSM(H=H, e=torch.zeros_like(y), R=R, **base), y, mask)
    yc, Hc, mc, corr = compress_observations(y, H, mask)
    comp = kalman_smoother(LinearGaussianSSM(H=Hc, e=torch.zeros_like(yc), R=torch.eye(n, dtype=D)[None], **base), yc, mc)
    assert torch.allclose(full.mean, comp.mean, atol=1e-9)
    assert torch.allclose(full.cov, comp.cov, atol=1e-9)
    assert torch.allclose(full.cross_cov, comp.cross_cov, atol=1e-9)
    assert torch.allclose(full.log_likelihood, comp.log_likelihood + corr, atol=1e-8)


def test_initial_alignment_and_grid_interpolation_invert_each_other():
    lengths = torch.tensor([5, 4])
    tau = initial_alignment(lengths, 9, 5)
    assert tau[0].tolist() == [0, 2, 4, 6, 8]
    assert tau[1, :4].tolist() == [0, 3, 5, 8] and tau[1, 4] == -1
    x = torch.zeros(2, 5, 13, dtype=D)
    x[..., 6] = 1
    x[..., 0] = torch.arange(5, dtype=D)
    xs, inside = interpolate_demos_on_grid(x, tau, lengths, 9)
    assert inside.all()
    assert torch.allclose(xs[0, :, 0], torch.arange(9, dtype=D) / 2)


@pytest.fixture(scope="module")
def synthetic():
    return make_synthetic(duration=4.0, n_demos=4, seed=3)


@pytest.fixture(scope="module")
def learned(synthetic):
    s = synthetic
    # prior knowledge as the data were made: drift steps of 0.01 m per 50 Hz frame = 0.071 m/sqrt(s)
    cfg = TrajectoryLearningConfig(max_iters=25, drift_rate=0.01 * math.sqrt(s.fps))
    return learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), cfg)


def test_em_beats_the_demos_and_the_naive_mean(synthetic, learned):
    s = synthetic
    truth = s.truth_state
    err = aligned_error(learned.state, truth)["rms_pos"]
    demo_err = [aligned_error(s.state[k, : s.lengths[k]], truth)["rms_pos"] for k in range(len(s.lengths))]
    tau0 = initial_alignment(s.lengths, learned.state.shape[0], s.state.shape[1])
    xs, _ = interpolate_demos_on_grid(s.state, tau0, s.lengths, learned.state.shape[0])
    naive = aligned_error(xs.mean(0), truth)["rms_pos"]
    assert err < min(demo_err), (err, demo_err)
    assert err <= 0.5 * sum(demo_err) / len(demo_err), (err, demo_err)
    assert err < naive, (err, naive)


def test_banded_alignment_cost_equals_the_dense_one(synthetic):
    """Every stored cell of the banded cost equals the dense matrix's (ground truth: the
    dense batched squared distance), for row blocks that straddle a non-monotone start."""
    s = synthetic
    K, N = s.state.shape[:2]
    layout = Layout(K)
    T = 2 * N
    tau = initial_alignment(s.lengths, T, N)
    mask = torch.arange(N)[None] < s.lengths[:, None]
    gam = observed_bias(CrudeModel(), s.state, s.action, 1 / s.fps, mask)
    z = initial_hidden(s.state, s.action, gam, tau, s.lengths, T, layout)
    z.drift = 0.1 * torch.randn(z.drift.shape, generator=torch.Generator().manual_seed(0), dtype=D)
    var = torch.rand(22, generator=torch.Generator().manual_seed(1), dtype=D) + 0.1
    dense = alignment_cost(z, s.state, s.action, gam, var, layout)
    W = 37
    start = (tau.cummax(1).values - W // 2 + torch.randint(-5, 6, (K, N))).clamp(0, T - W)
    band = alignment_cost_banded(z, s.state, s.action, gam, var, layout, start, W, rows=16)
    ref = dense.gather(-1, start[..., None] + torch.arange(W))
    assert torch.allclose(band.values, ref, rtol=1e-10, atol=1e-8)
    assert torch.equal(band.dense().isfinite(), torch.zeros_like(dense, dtype=torch.bool).scatter_(-1, start[..., None] + torch.arange(W), True))


def test_alignment_step_widens_a_band_the_optimum_leaves(synthetic):
    """With a band far too narrow around a wrong previous alignment, the step must
    widen it (the best path touches its edge) until it returns the full DP's answer."""
    from heli_torch.inference.alignment import hard_align
    from heli_torch.inference.alignment_step import hard_alignment_step as _hard_alignment_step

    s = synthetic
    K, N = s.state.shape[:2]
    layout = Layout(K)
    T = 2 * N
    mask = torch.arange(N)[None] < s.lengths[:, None]
    gam = observed_bias(CrudeModel(), s.state, s.action, 1 / s.fps, mask)
    z = initial_hidden(s.state, s.action, gam, initial_alignment(s.lengths, T, N), s.lengths, T, layout)
    var = torch.ones(22, dtype=D)
    log_d = torch.log(torch.full((K, 3), 1 / 3, dtype=D))
    full = hard_align(alignment_cost(z, s.state, s.action, gam, var, layout), log_d, s.lengths, start="fixed", end="fixed")
    j = torch.arange(N, dtype=D)[None]
    n = s.lengths[:, None].to(D)
    prev = torch.where(j < n, ((T - 1) * (j / (n - 1)) ** 1.5).round(), -1.0).long()  # a wrong previous alignment
    assert (full.tau - prev).abs().max() > 20  # the narrow band below cannot hold the optimum
    got = _hard_alignment_step(z, s.state, s.action, gam, var, layout, prev, log_d, s.lengths, 3)
    assert torch.equal(got.tau, full.tau) and torch.allclose(got.cost, full.cost)


def test_adaptive_banded_alignment_equals_the_full_dp(synthetic):
    """EM with the banded, adaptive alignment step returns the same trajectory and
    alignment as EM with the full DP (band=None) at every iteration."""
    s = make_synthetic(duration=2.0, n_demos=3, seed=11)
    runs = {}
    for name, band in (("full", None), ("banded", 0.15)):
        taus = []
        cfg = TrajectoryLearningConfig(max_iters=4, min_iters=4, band=band, band_min=0.0)
        res = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), cfg,
                               callback=lambda it, rec: taus.append(rec["tau"].clone()))  # fmt: skip
        runs[name] = (res, taus)
    (a, ta), (b, tb) = runs["full"], runs["banded"]
    assert all(torch.equal(x, y) for x, y in zip(ta, tb)) and len(ta) == len(tb)
    assert torch.allclose(a.state, b.state, atol=1e-10)


def test_em_objective_increases(learned):
    obj = learned.objective
    assert len(obj) >= 3
    # the alternation with the DP step is approximate (z fixed at its mean), so allow
    # a tiny relative slack after the first iterations
    for a, b in zip(obj[1:], obj[2:]):
        assert b >= a - 1e-6 * abs(a), obj


def _warp_errors(s, learned) -> torch.Tensor:
    """|tau_hat - tau_true| per frame, in hidden steps, with tau_true the hidden step of
    each frame's nominal time after the learned trajectory is aligned to the truth."""
    # learned hidden step -> truth time: align truth (at hidden resolution) onto learned
    al = aligned_error(learned.state, s.truth_state)
    # al["tau"][i] is the index into the learned trajectory resampled to 2*(Tf-1)+1
    # frames; map back to learned steps
    T = learned.state.shape[0]
    Tf = s.truth_state.shape[0]
    learned_of_truth = al["tau"].to(D) * (T - 1) / (2 * (Tf - 1))
    errs = []
    for k in range(len(s.lengths)):
        n = int(s.lengths[k])
        truth_idx = s.warp[k, :n] / s.truth_dt
        tau_true = torch.from_numpy(
            __import__("numpy").interp(truth_idx.numpy(), torch.arange(Tf, dtype=D).numpy(), learned_of_truth.numpy())
        )
        errs.append((learned.tau[k, :n].to(D) - tau_true).abs())
    return torch.cat(errs)


def test_alignment_recovers_the_true_warp(synthetic, learned):
    """Median |tau_hat - tau_true| <= 2 hidden steps over three synthetic demo sets
    (seeds 3-5; one set alone is a noisy draw: over seeds 3-12 its median ranges
    0.4-3.4 steps, mean 1.4-1.6, with full or diagonal noise covariances)."""
    errs = [_warp_errors(synthetic, learned)]
    for seed in (4, 5):
        s = make_synthetic(duration=4.0, n_demos=4, seed=seed)
        cfg = TrajectoryLearningConfig(max_iters=25, drift_rate=0.01 * math.sqrt(s.fps))
        errs.append(_warp_errors(s, learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), cfg)))
    med = torch.cat(errs).median().item()
    assert med <= 2.0, med


def test_learned_noise_levels_are_sensible(learned):
    obs = learned.noise["observation"]
    # position observation noise: the demos' white noise (0.05 m) plus unexplained drift
    assert (obs[0:3] > 0.02).all() and (obs[0:3] < 0.5).all(), obs
    assert torch.isfinite(learned.state).all()
    assert (learned.state[:, 6:10].norm(dim=-1) - 1).abs().max() < 1e-9


def test_stay_in_place_prior_reduces_spread():
    s = make_synthetic(duration=3.0, n_demos=3, seed=5, drift_step=0.03)
    base = TrajectoryLearningConfig(max_iters=6)
    free = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), base)
    cfg = TrajectoryLearningConfig(max_iters=6, priors=[Prior("stay_in_place", sigma=0.05)])
    pinned = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), cfg)
    assert position_spread(pinned.state) < 0.5 * position_spread(free.state)
    assert position_spread(pinned.state) < 0.3


def test_soft_alignment_runs_and_learns(synthetic):
    s = synthetic
    cfg = TrajectoryLearningConfig(max_iters=6, alignment="soft", gamma=1.0)
    res = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), cfg)
    demo_err = [aligned_error(s.state[k, : s.lengths[k]], s.truth_state)["rms_pos"] for k in range(len(s.lengths))]
    assert aligned_error(res.state, s.truth_state)["rms_pos"] < min(demo_err)


def test_information_and_parallel_smoothers_learn_the_same_trajectory():
    """The E-step fed the information form directly (CPU default) and the compressed
    rows through the parallel smoother: the same EM path (posteriors to rounding)."""
    s = make_synthetic(duration=2.0, n_demos=3, seed=5)
    runs = [
        learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(max_iters=3, smoother=m))
        for m in ("information", "parallel")
    ]  # fmt: skip
    assert torch.equal(runs[0].tau, runs[1].tau)
    for k in ("state", "action", "bias", "drift", "state_std"):
        torch.testing.assert_close(getattr(runs[0], k), getattr(runs[1], k), rtol=0, atol=1e-8)
    for a, b in zip(runs[0].objective, runs[1].objective):
        assert abs(a - b) < 1e-6 * abs(b)
    with pytest.raises(ValueError, match="smoother must be"):
        learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(smoother="magic"))


def test_float32_parallel_smoother_is_recovered_not_passed_over():
    """The GPU's path, float32 through the parallel (covariance-form) smoother: on a 3 s
    synthetic flight its combined covariances lose positive definiteness from EM
    iteration 2 or 3 (a Cholesky failure, which used to end learning). Those E-steps are
    redone by the information smoother and say so in the history; the trajectory is
    then as good as float64's."""
    s = make_synthetic(duration=3.0, n_demos=4, seed=5)
    cfg = dict(max_iters=10)
    ref = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(**cfg))
    f32 = torch.float32
    res = learn_trajectory(s.state.to(f32), s.action.to(f32), s.lengths, 1 / s.fps, CrudeModel(dtype=f32),
                           TrajectoryLearningConfig(**cfg, dtype=f32, smoother="parallel"))  # fmt: skip
    redone = [h["iteration"] for h in res.history if h.get("smoother_fallback") == "information"]
    assert redone, "the scenario no longer exercises the fallback"
    assert all(h["smoother_ok"] for h in res.history)
    e_ref = aligned_error(ref.state, s.truth_state)["rms_pos"]
    e32 = aligned_error(res.state.double(), s.truth_state)["rms_pos"]
    assert e32 < 1.1 * e_ref + 0.005, (e32, e_ref)


def test_rounded_cholesky_recovers_rounding_not_indefiniteness():
    """``_cholesky_rounded``: a covariance PSD in exact arithmetic whose smallest
    eigenvalue rounding pushed just below 0 is factorised (``S + delta I``, delta at
    the rounding level); a truly indefinite matrix is still refused."""
    from heli_torch.inference.linear_gaussian import _cholesky_rounded

    g = torch.Generator().manual_seed(0)
    A = torch.randn(6, 3, generator=g, dtype=torch.float64)
    S = (A @ A.T).float()  # rank 3: eigenvalues 0 in exact arithmetic
    S = S - 1e-6 * torch.eye(6)  # rounding-level negative
    assert torch.linalg.cholesky_ex(S).info != 0
    L, ok = _cholesky_rounded(S[None])
    assert bool(ok.all())
    assert (L[0] @ L[0].T - S).abs().max() < 1e-3 * S.diagonal().max()
    bad = torch.diag(torch.tensor([1.0, -0.5, 1.0]))
    assert not bool(_cholesky_rounded(bad[None])[1].all())


def test_float32_path_runs(synthetic):
    s = make_synthetic(duration=2.0, n_demos=2, seed=7)
    cfg = TrajectoryLearningConfig(max_iters=3, dtype=torch.float32)
    res = learn_trajectory(s.state.float(), s.action.float(), s.lengths, 1 / s.fps, CrudeModel(dtype=torch.float32), cfg)
    assert res.state.dtype == torch.float32 and torch.isfinite(res.state).all()


def test_bad_inputs_raise_clear_errors():
    s = make_synthetic(duration=1.0, n_demos=2, seed=1)
    with pytest.raises(ValueError, match=r"state must be \(K, N, 13\)"):
        learn_trajectory(s.state[..., :12], s.action, s.lengths, 0.02)
    with pytest.raises(ValueError, match="fewer than 2 frames"):
        learn_trajectory(s.state, s.action, torch.tensor([1, 5]), 0.02)
    from heli_torch.dynamics import CrudeModel

    with pytest.raises(ValueError, match="13-state one, got state_dim 14"):  # used to end in an IndexError
        learn_trajectory(s.state, s.action, s.lengths, 0.02, model=CrudeModel(rotor=True, dtype=torch.float64))
    with pytest.raises(ValueError, match="prior kind"):
        Prior("hover_here")
    with pytest.raises(ValueError, match="unknown field"):
        prior_from_dict({"kind": "plane", "normal": [0, 1, 0], "colour": "red"})


def test_centered_drift_spread_matches_monte_carlo():
    """The position variance the centered alignment adds (``centered_spread``): the
    mean variance of a drift about its time average, against 4000 simulated drifts,
    for the random walk (T/6 in closed form) and for drifts that revert (bounded by
    the stationary spread 1 / (1 - a^2) however long)."""
    from heli_torch.inference.alignment_step import centered_spread

    g = torch.Generator().manual_seed(3)
    for a, T in ((1.0, 300), (0.99, 400), (0.9, 60)):
        eps = torch.randn(4000, T, generator=g, dtype=torch.float64)
        d = torch.zeros_like(eps)
        for t in range(1, T):
            d[:, t] = a * d[:, t - 1] + eps[:, t - 1]
        mc = float((d - d.mean(1, keepdim=True)).var(0).mean())
        assert abs(centered_spread(a, T) - mc) < 0.03 * mc, (a, T, centered_spread(a, T), mc)
    assert centered_spread(1.0, 300) == 50.0
    assert abs(centered_spread(1 - 1e-9, 300) - 50.0) < 1e-3  # continuous in a
    assert centered_spread(0.99, 100000) < 1 / (1 - 0.99**2)


def test_a_drift_that_reverts_learns_each_demos_offset():
    """``drift_tau``: the drift reverts, with time constant tau, to each demo's own mean
    mu^k (an M-step), not to 0. Demos offset by up to 1.5 m (a constant offset each,
    zero on average) and learned with tau = 1 s, a quarter of the flight: the learned
    means recover the offsets, and the trajectory is as close to the truth as the
    paper's random walk gets from the demos without offsets (the demos' own drift is
    off, so the offsets are the whole truth)."""
    s = make_synthetic(duration=4.0, n_demos=4, seed=3, drift_step=0.0)
    off = torch.tensor([[1.5, -1.0, 0.5], [-1.0, 1.0, 0.0], [0.5, 0.5, -1.0], [-1.0, -0.5, 0.5]], dtype=torch.float64)
    shifted = s.state.clone()
    for k in range(4):
        shifted[k, : int(s.lengths[k]), 0:3] += off[k]
    cfg = TrajectoryLearningConfig(max_iters=8, drift_tau=1.0)
    means = []
    res = learn_trajectory(shifted, s.action, s.lengths, 1 / s.fps, CrudeModel(), cfg,
                           callback=lambda it, rec: means.append(rec["checkpoint"]["drift_mean"]))  # fmt: skip
    mu = means[-1]
    assert (mu - off).abs().max() < 0.1, mu
    assert (res.drift.mean(1) - off).abs().max() < 0.1  # and no common offset ran into the drifts
    plain = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(max_iters=8))
    e_off = aligned_error(res.state, s.truth_state)["rms_pos"]
    e_plain = aligned_error(plain.state, s.truth_state)["rms_pos"]
    assert e_off < 1.2 * e_plain + 0.02, (e_off, e_plain)
    drift = res.drift - res.drift.mean(1, keepdim=True)
    assert drift.abs().max() < 0.5  # the wander about each mean stays small


def test_drift_cannot_hold_a_misalignment():
    """Demo 0 runs 2 s behind nominal time in mid-maneuver and is offset 2 m: from the
    linear stretch, the paper's alignment (against z at its mean, drift included) lets
    the drift walk metres to follow the wrong alignment and keeps it (the trap); the
    default alignment, which scores positions only against each demo's mean drift
    (``alignment_drift="centered"``), recovers the timing of every frame."""
    from heli_torch.metrics import timing_disagreement

    from synthetic import make_lagging_demo_set

    s = make_lagging_demo_set(lag_s=2.0)
    true = [s.warp[k, : int(s.lengths[k])].numpy() for k in range(len(s.lengths))]
    out = {}
    for mode in ("centered", "tracking", "estimate"):
        res = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(alignment_drift=mode))
        times = [res.tau[k, : int(s.lengths[k])].double().numpy() * res.dt for k in range(len(s.lengths))]
        north = res.drift[0, :, 0]
        out[mode] = timing_disagreement(times, true) + (float(north.max() - north.min()),)
    for mode in ("centered", "tracking"):
        med, worst, _ = out[mode]
        assert med < 0.1 and worst < 0.4, (mode, out)
    # the scenario is a real trap: with the drift estimate in the alignment cost the
    # drift absorbs metres of position error and the alignment stays wrong
    assert out["estimate"][1] > 0.6 and out["estimate"][2] > 3.0, out


def test_cross_track_variance_is_blind_to_timing_and_sees_tracking_error():
    """``alignment_step.cross_track_variance``, against ground truth: a hidden path flown
    at 8 m/s round a circle of radius 40 m, and demos that fly it dt late (dt = 0, 0.5,
    1 s: an along-track error of up to 8 m) with a tracking error of known std sigma per
    axis (0.3 or 2 m) across the path. The estimate is sigma^2 whatever dt (to the arc's third
    order; the chord's sagitta alone would be 0.8 m at 1 s), while the whole residual's
    variance grows with (v dt)^2; the tracking view then gives each
    demo's positions the larger of the drift prior's spread and that variance."""
    from heli_torch.inference.alignment_step import alignment_view, cross_track_variance
    from heli_torch.inference.trajectory import HiddenTrajectory, Layout

    g = torch.Generator().manual_seed(0)
    T, dt, R, v = 800, 0.05, 40.0, 8.0
    t = torch.arange(T, dtype=torch.float64) * dt
    w = v / R

    def path(tt):
        p = torch.stack([R * torch.cos(w * tt), R * torch.sin(w * tt), -10.0 + 0 * tt], -1)
        vel = torch.stack([-v * torch.sin(w * tt), v * torch.cos(w * tt), 0 * tt], -1)
        return p, vel

    p, vel = path(t)
    state = torch.zeros(T, 13, dtype=torch.float64)
    state[:, 0:3], state[:, 3:6], state[:, 6] = p, vel, 1.0
    cases = [(0.0, 0.3), (0.5, 0.3), (1.0, 0.3), (0.0, 2.0), (1.0, 2.0)]
    K = len(cases)
    demo = state[None].repeat(K, 1, 1)
    for k, (lag, sig) in enumerate(cases):
        pk, vk = path(t - lag)
        vh = vk / vk.norm(dim=-1, keepdim=True)
        e = sig * torch.randn(T, 3, generator=g, dtype=torch.float64)
        e = e - (e * vh).sum(-1, keepdim=True) * vh  # across the path: 2 axes of std sigma
        demo[k, :, 0:3] = pk + e
    tau = torch.arange(T)[None].repeat(K, 1)
    z = HiddenTrajectory(state, torch.zeros(T, 4, dtype=torch.float64), torch.zeros(T, 6, dtype=torch.float64),
                         torch.zeros(K, T, 3, dtype=torch.float64))  # fmt: skip
    est = cross_track_variance(z, demo, tau, z.drift)
    whole = ((demo[..., 0:3] - state[None, :, 0:3]) ** 2).sum(-1).mean(1) / 3
    for k, (lag, sig) in enumerate(cases):
        # a lag leaves only the third-order part of the arc, R (w dt)^3 / 6 ~ 5 cm at 1 s
        assert abs(float(est[k]) / sig**2 - 1) < 0.1, (k, est.sqrt(), whole.sqrt())
    assert whole[2] > 20 * est[2]  # 1 s late at 8 m/s: the whole residual is mostly timing
    layout = Layout(K, True, True, 1.0)
    Q = torch.eye(layout.dim, dtype=torch.float64) * 1e-4
    obs_var = torch.full((22,), 0.01, dtype=torch.float64)
    _, var = alignment_view(z, obs_var, Q, layout, "tracking", demo, tau)
    _, var_c = alignment_view(z, obs_var, Q, layout, "centered")
    assert var.shape == (K, 22) and torch.equal(var[:, 3:], var_c[None, 3:].expand(K, -1))
    floor = float(var_c[0])  # sensor + the drift prior's spread about its mean: 0.01 + 1e-4 T / 6
    assert torch.allclose(var[:, 0], torch.clamp(est, min=floor))
    assert var[3, 0] > 10 * var[0, 0]  # the demo flown 2 m off the path weighs its positions less
    with pytest.raises(ValueError, match="tracking"):
        alignment_view(z, obs_var, Q, layout, "tracking")
