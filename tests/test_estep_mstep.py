"""Trajectory learning's E-step and M-step pieces against ground truth: the summed,
structured second moments against the dense per-time ones, the expected complete-data
log-likelihood in information form against log p(y) (exact posterior: ELL + entropy =
log p(y)), and EM's handling of the smoother's status."""

import math

import pytest
import torch

from heli_torch.inference.extended import dense_information
from heli_torch.inference.kalman import LinearGaussianSSM, kalman_smoother
from heli_torch.inference.mstep import expected_log_likelihood_information, process_second_moment

D = torch.float64


def _spd(shape, k, g, scale=1.0, jitter=0.2):
    A = torch.randn(*shape, k, k, generator=g, dtype=D)
    return scale * (A @ A.mT / k + jitter * torch.eye(k, dtype=D))


def _problem(T=7, n=6, r=3, K=4, seed=0):
    """A linear model whose F_t differ from the identity in their first r rows only."""
    g = torch.Generator().manual_seed(seed)
    F = torch.eye(n, dtype=D).repeat(T - 1, 1, 1)
    F[:, :r] += 0.4 * torch.randn(T - 1, r, n, generator=g, dtype=D)
    c = 0.3 * torch.randn(T - 1, n, generator=g, dtype=D)
    Q = _spd((1,), n, g, 0.3)
    H = torch.randn(T, K, n, generator=g, dtype=D)
    e = torch.zeros(T, K, dtype=D)
    R = _spd((T,), K, g, 0.5)
    m0 = torch.randn(n, generator=g, dtype=D)
    P0 = _spd((), n, g, 1.0)
    y = 2 * torch.randn(T, K, generator=g, dtype=D)
    return F, c, Q, H, e, R, m0, P0, y, g


def _dense_second_moment(F, c, mean, cov, cross, Dfull=None):
    S = 0
    for t in range(F.shape[0]):
        res = mean[t + 1] - F[t] @ mean[t] - c[t]
        E = torch.outer(res, res) + cov[t + 1] - F[t] @ cross[t].T - cross[t] @ F[t].T + F[t] @ cov[t] @ F[t].T
        S = S + (E if Dfull is None else Dfull[t] @ E @ Dfull[t].T)
    return S


def test_structured_process_second_moment_equals_the_dense_one():
    F, c, Q, H, e, R, m0, P0, y, g = _problem()
    T, n = y.shape[0], F.shape[-1]
    res = kalman_smoother(LinearGaussianSSM(F, c, Q, H, e, R, m0, P0), y)
    mean, cov, cross = res.mean, res.cov, res.cross_cov
    dense = _dense_second_moment(F, c, mean, cov, cross)
    torch.testing.assert_close(process_second_moment(F, c, mean, cov, cross), dense, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(process_second_moment(F, c, mean, cov, cross, dyn_rows=3), dense, rtol=1e-10, atol=1e-12)
    cs = slice(1, 3)
    Dc = torch.eye(2, dtype=D) + 0.3 * torch.randn(T - 1, 2, 2, generator=g, dtype=D)
    Dfull = torch.eye(n, dtype=D).repeat(T - 1, 1, 1)
    Dfull[:, cs, cs] = Dc
    dense_D = _dense_second_moment(F, c, mean, cov, cross, Dfull)
    got = process_second_moment(F, c, mean, cov, cross, dyn_rows=3, D=Dc, curved=cs)
    torch.testing.assert_close(got, dense_D, rtol=1e-10, atol=1e-12)
    # dyn_cols: the first rows zero after column k (trajectory learning: no drift in the dynamics)
    Fk = F.clone()
    Fk[:, :3, 4:] = 0
    res = kalman_smoother(LinearGaussianSSM(Fk, c, Q, H, e, R, m0, P0), y)
    mean, cov, cross = res.mean, res.cov, res.cross_cov
    for Dm, Dd, crv in ((None, None, None), (Dc, Dfull, cs)):
        dense = _dense_second_moment(Fk, c, mean, cov, cross, Dd)
        got = process_second_moment(Fk, c, mean, cov, cross, dyn_rows=3, D=Dm, curved=crv, dyn_cols=4)
        torch.testing.assert_close(got, dense, rtol=1e-10, atol=1e-12)
    # rows after r diagonal but not 1 (a drift that reverts, a_t varying with t)
    Fa = Fk.clone()
    Fa[:, 3:, 3:] = torch.diag_embed(0.5 + 0.5 * torch.rand(T - 1, n - 3, generator=g, dtype=D))
    res = kalman_smoother(LinearGaussianSSM(Fa, c, Q, H, e, R, m0, P0), y)
    mean, cov, cross = res.mean, res.cov, res.cross_cov
    for Dm, Dd, crv in ((None, None, None), (Dc, Dfull, cs)):
        dense = _dense_second_moment(Fa, c, mean, cov, cross, Dd)
        for cols in (None, 4):
            got = process_second_moment(Fa, c, mean, cov, cross, dyn_rows=3, D=Dm, curved=crv, dyn_cols=cols)
            torch.testing.assert_close(got, dense, rtol=1e-10, atol=1e-12)


def _posterior_entropy(cov, cross):
    """Entropy of a Gaussian Markov chain from its marginals and lag-one covariances:
    ``H = sum_t H(x_t, x_{t+1}) - sum_{t=1}^{T-2} H(x_t)``."""
    n = cov.shape[-1]

    def h(S):
        return 0.5 * (torch.logdet(S) + S.shape[-1] * (1 + math.log(2 * math.pi)))

    total = 0.0
    for t in range(cov.shape[0] - 1):
        pair = torch.cat((torch.cat((cov[t], cross[t].T), 1), torch.cat((cross[t], cov[t + 1]), 1)), 0)
        total = total + h(pair)
    for t in range(1, cov.shape[0] - 1):
        total = total - h(cov[t])
    assert n == cov.shape[-1]
    return total


def test_expected_log_likelihood_plus_entropy_is_the_marginal_likelihood():
    """At the exact posterior q, ``E_q[log p(x, y)] + H(q) = log p(y)`` (the ELBO is tight):
    with the observations in information form, the structured process term and a noise
    map D (``Q' = D^-1 Q D^-T``, the density picking up ``log |det D|``)."""
    F, c, Q, H, e, R, m0, P0, y, g = _problem(seed=1)
    T, n = y.shape[0], F.shape[-1]
    res = kalman_smoother(LinearGaussianSSM(F, c, Q, H, e, R, m0, P0), y)
    info = dense_information(H, e, R, y)
    ell = expected_log_likelihood_information(
        F, c, Q, info.J, info.h, info.yy, info.rows, info.logdet, m0, P0, res.mean, res.cov, res.cross_cov, dyn_rows=3
    )
    torch.testing.assert_close(ell + _posterior_entropy(res.cov, res.cross_cov), res.log_likelihood, rtol=1e-10, atol=1e-9)
    # a noise map on entries 1:3: smooth the model with Q'_t = D^-1 Q D^-T
    cs = slice(1, 3)
    Dc = torch.eye(2, dtype=D) + 0.3 * torch.randn(T - 1, 2, 2, generator=g, dtype=D)
    Dfull = torch.eye(n, dtype=D).repeat(T - 1, 1, 1)
    Dfull[:, cs, cs] = Dc
    Di = torch.linalg.inv(Dfull)
    Qt = Di @ Q @ Di.mT
    res = kalman_smoother(LinearGaussianSSM(F, c, Qt, H, e, R, m0, P0), y)
    ell = expected_log_likelihood_information(
        F, c, Q, info.J, info.h, info.yy, info.rows, info.logdet, m0, P0, res.mean, res.cov, res.cross_cov,
        D=Dc, curved=cs, dyn_rows=3,
    )  # fmt: skip
    torch.testing.assert_close(ell + _posterior_entropy(res.cov, res.cross_cov), res.log_likelihood, rtol=1e-10, atol=1e-9)
    # and a posterior that is not the exact one gives strictly less (the test can fail)
    bad = res.mean + 0.1
    ell_bad = expected_log_likelihood_information(
        F, c, Q, info.J, info.h, info.yy, info.rows, info.logdet, m0, P0, bad, res.cov, res.cross_cov,
        D=Dc, curved=cs, dyn_rows=3,
    )  # fmt: skip
    assert ell_bad + _posterior_entropy(res.cov, res.cross_cov) < res.log_likelihood - 1e-3


# --------------------------------------------------------------------------- EM and the smoother's status


def _small_demos():
    from synthetic import make_synthetic

    return make_synthetic(duration=1.0, n_demos=2, seed=5)


def test_em_records_the_smoother_status_every_iteration():
    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference.em import learn_trajectory
    from heli_torch.inference.trajectory import TrajectoryLearningConfig

    s = _small_demos()
    res = learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(), TrajectoryLearningConfig(max_iters=2, min_iters=2))
    assert len(res.history) == 2
    assert all(r["smoother_ok"] is True for r in res.history)
    assert res.history[0]["linearizations"] == 4 and res.history[1]["linearizations"] == 1


@pytest.mark.parametrize("smoother,failing", [("information", ("information_smoother",)),
                                              ("parallel", ("kalman_smoother", "information_smoother"))])
def test_em_raises_when_the_smoother_fails(monkeypatch, smoother, failing):
    """A failed factorisation is a clear error, never passed over: the smoother is made
    to report failure (ok=False) exactly as a lost positive definiteness does (the
    parallel one, and the information smoother that would redo its E-step)."""
    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference import extended
    from heli_torch.inference.em import learn_trajectory
    from heli_torch.inference.trajectory import TrajectoryLearningConfig

    for name in failing:
        real = getattr(extended, name)
        monkeypatch.setattr(extended, name, lambda *a, _real=real, **k: _real(*a, **k)._replace(ok=torch.tensor(False)))
    s = _small_demos()
    with pytest.raises(RuntimeError, match="factorisation failed at iteration 0"):
        learn_trajectory(s.state, s.action, s.lengths, 1 / s.fps, CrudeModel(),
                         TrajectoryLearningConfig(max_iters=2, smoother=smoother))  # fmt: skip


def test_em_redoes_a_failed_parallel_e_step_with_the_information_smoother(monkeypatch):
    """A parallel E-step that reports failure is redone by the information smoother
    (which factorises I + U J U^T, positive definite by construction), and the
    iteration's record says so; the result is the information smoother's."""
    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference import extended
    from heli_torch.inference.em import learn_trajectory
    from heli_torch.inference.trajectory import TrajectoryLearningConfig

    s = _small_demos()
    args = (s.state, s.action, s.lengths, 1 / s.fps, CrudeModel())
    ref = learn_trajectory(*args, TrajectoryLearningConfig(max_iters=2, smoother="information"))
    real = extended.kalman_smoother
    monkeypatch.setattr(extended, "kalman_smoother", lambda *a, **k: real(*a, **k)._replace(ok=torch.tensor(False)))
    res = learn_trajectory(*args, TrajectoryLearningConfig(max_iters=2, smoother="parallel"))
    assert [h.get("smoother_fallback") for h in res.history] == ["information"] * len(res.history)
    torch.testing.assert_close(res.state, ref.state, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("bias,drift,soft", [(True, True, False), (False, True, True), (True, False, False)])
def test_structured_observations_and_slot_moments_equal_the_per_slot_sums(bias, drift, soft):
    """build_observations forms J_t, h_t, yy from each demo's fixed map plus the attitude
    correction, and the M-step sums E[r r^T] per demo the same way: both against the
    plain per-slot sums over the slot Jacobians H (sum_slots w H^T Lam H, ...), at
    large attitude errors, a full observation covariance and uneven (soft) weights."""
    from heli_torch.inference.mstep import _slot_second_moments, demo_second_moments, observation_second_moment
    from heli_torch.inference.observations import build_observations, slots_from_tau
    from heli_torch.inference.trajectory import HiddenTrajectory, Layout
    from heli_torch.state import boxplus

    g = torch.Generator().manual_seed(11)
    K, N, T = 3, 9, 14
    lay = Layout(K, bias=bias, drift=drift)
    n = lay.dim
    s = boxplus(torch.tensor([0, 0, -5, 1, 0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=D).expand(T, 13), 0.9 * torch.randn(T, 12, generator=g, dtype=D))
    z = HiddenTrajectory(s, torch.randn(T, 4, generator=g, dtype=D), torch.randn(T, 6, generator=g, dtype=D),
                         torch.randn(K, T, 3, generator=g, dtype=D))  # fmt: skip
    ds = boxplus(s[:N].expand(K, N, 13), 0.7 * torch.randn(K, N, 12, generator=g, dtype=D))
    tau = torch.stack([torch.sort(torch.randperm(T, generator=g)[:N]).values for _ in range(K)])
    slots = slots_from_tau(ds, torch.randn(K, N, 4, generator=g, dtype=D), torch.randn(K, N, 6, generator=g, dtype=D), tau, T)
    if soft:
        slots.w = slots.w * (0.2 + torch.rand(T, K, generator=g, dtype=D))
    rows = 22 if bias else 16
    Sigma = _spd((), rows, g, 0.3)
    L = torch.linalg.cholesky(Sigma)
    obs = build_observations(z, slots, lay, L, [])
    # the plain sums over slots
    Lam = torch.cholesky_inverse(L)
    J = torch.zeros(T, n, n, dtype=D)
    h = torch.zeros(T, n, dtype=D)
    yy = torch.zeros((), dtype=D)
    for m in range(obs.slot_t.shape[0]):
        Hf = torch.zeros(rows, n, dtype=D)
        Hf[:, obs.slot_cols[m]] = obs.slot_H[m, :rows]
        t, w, r = obs.slot_t[m], obs.slot_w[m], obs.slot_r[m, :rows]
        J[t] += w * Hf.T @ Lam @ Hf
        h[t] += w * Hf.T @ Lam @ r
        yy += w * r @ Lam @ r
    assert not torch.allclose(obs.slot_H[:, 6:9, 6:9], torch.eye(3, dtype=D).expand_as(obs.slot_H[:, 6:9, 6:9]), atol=0.05)
    torch.testing.assert_close(obs.J, J, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(obs.h, h, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(obs.yy, yy, rtol=1e-10, atol=1e-10)
    mean = 0.3 * torch.randn(T, n, generator=g, dtype=D)
    cov = _spd((T,), n, g, 0.2)
    ref = _slot_second_moments(obs, mean, cov, rows) * obs.slot_w[:, None, None]
    per_demo = torch.stack([ref[obs.slot_k == k].sum(0) for k in range(K)])
    torch.testing.assert_close(demo_second_moments(obs, mean, cov, rows, K), per_demo, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(observation_second_moment(obs, mean, cov, rows)[0], ref.sum(0), rtol=1e-10, atol=1e-10)
