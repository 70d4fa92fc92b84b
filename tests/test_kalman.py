"""Kalman smoothers (E-step) and noise M-step, against independent ground truth:
the dense joint posterior, the dense multivariate normal likelihood, brute-force
scans, MAP solves by L-BFGS, Gauss-Newton Hessians, and EM monotonicity."""

import math

import pytest
import torch

from heli_torch.geometry import quat_exp, quat_mul, quat_normalize, quat_rotate_inv
from heli_torch.inference.extended import extended_smoother, linearize
from heli_torch.inference.kalman import LinearGaussianSSM, information_smoother, kalman_smoother, rts_smoother
from heli_torch.inference.mstep import (
    expected_log_likelihood,
    noise_statistics,
    update_observation_noise,
    update_process_noise,
)
from heli_torch.inference.parallel_kalman import associative_scan, parallel_smoother
from heli_torch.state import boxminus, boxplus

D = torch.float64
METHODS = ["sequential", "parallel"]



def _spd(shape, k, g, scale=1.0, jitter=0.2):
    A = torch.randn(*shape, k, k, generator=g, dtype=D)
    return scale * (A @ A.mT / k + jitter * torch.eye(k, dtype=D))


def random_model(B, T, n, K, seed=0, shared_dynamics=False):
    """A well-conditioned random time-varying model with explicit batch dims ``B``."""
    g = torch.Generator().manual_seed(seed)
    bd = () if shared_dynamics else (B,)
    F = torch.eye(n, dtype=D) + 0.4 * torch.randn(*bd, T - 1, n, n, generator=g, dtype=D) / math.sqrt(n)
    c = 0.3 * torch.randn(*bd, T - 1, n, generator=g, dtype=D)
    Q = _spd((*bd, T - 1), n, g, 0.3)
    H = torch.randn(*bd, T, K, n, generator=g, dtype=D)
    e = torch.randn(*bd, T, K, generator=g, dtype=D)
    R = _spd((*bd, T), K, g, 0.5)
    m0 = torch.randn(B, n, generator=g, dtype=D)
    P0 = _spd((B,), n, g, 1.0)
    y = 2 * torch.randn(B, T, K, generator=g, dtype=D)
    return LinearGaussianSSM(F, c, Q, H, e, R, m0, P0), y


def dense_posterior(model, y, mask, b):
    """Posterior of batch element ``b`` by building the (T n) x (T n) precision matrix,
    and log p(y) as one multivariate normal over all observed rows."""
    # the random models carry a leading batch dim unless their dynamics are shared
    F, Q, H, R = (x[b] if x.ndim == 4 else x for x in (model.F, model.Q, model.H, model.R))
    c, e = (x[b] if x.ndim == 3 else x for x in (model.c, model.e))
    m0, P0, yb = model.m0[b], model.P0[b], y[b]
    T, K = yb.shape
    n = m0.shape[0]
    N = T * n
    blk = lambda t: slice(t * n, (t + 1) * n)  # noqa: E731
    Lam = torch.zeros(N, N, dtype=D)
    eta = torch.zeros(N, dtype=D)
    P0i = torch.linalg.inv(P0)
    Lam[blk(0), blk(0)] += P0i
    eta[blk(0)] += P0i @ m0
    for t in range(T - 1):
        Qi = torch.linalg.inv(Q[t])
        i, j = blk(t), blk(t + 1)
        Lam[i, i] += F[t].T @ Qi @ F[t]
        Lam[j, j] += Qi
        Lam[j, i] -= Qi @ F[t]
        Lam[i, j] -= F[t].T @ Qi
        eta[j] += Qi @ c[t]
        eta[i] -= F[t].T @ Qi @ c[t]
    Lam_prior, eta_prior = Lam.clone(), eta.clone()
    rows_H, rows_e, rows_y, Rs = [], [], [], []
    for t in range(T):
        rows = torch.ones(K, dtype=torch.bool) if mask is None else mask[b, t]
        Ht, et, yt, Rt = H[t][rows], e[t][rows], yb[t][rows], R[t][rows][:, rows]
        if Ht.shape[0] == 0:
            continue
        Ri = torch.linalg.inv(Rt)
        Lam[blk(t), blk(t)] += Ht.T @ Ri @ Ht
        eta[blk(t)] += Ht.T @ Ri @ (yt - et)
        Hbig = torch.zeros(Ht.shape[0], N, dtype=D)
        Hbig[:, blk(t)] = Ht
        rows_H.append(Hbig)
        rows_e.append(et)
        rows_y.append(yt)
        Rs.append(Rt)
    Sigma = torch.linalg.inv(Lam)
    mu = Sigma @ eta
    mu_prior = torch.linalg.solve(Lam_prior, eta_prior)
    Sig_prior = torch.linalg.inv(Lam_prior)
    Hb = torch.cat(rows_H)
    cov_y = Hb @ Sig_prior @ Hb.T + torch.block_diag(*Rs)
    ll = torch.distributions.MultivariateNormal(Hb @ mu_prior + torch.cat(rows_e), 0.5 * (cov_y + cov_y.T)).log_prob(
        torch.cat(rows_y)
    )
    means = mu.reshape(T, n)
    covs = torch.stack([Sigma[blk(t), blk(t)] for t in range(T)])
    cross = torch.stack([Sigma[blk(t + 1), blk(t)] for t in range(T - 1)]) if T > 1 else torch.zeros(0, n, n, dtype=D)
    return means, covs, cross, ll, Sigma


def _random_mask(B, T, K, seed):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, T, K, generator=g) > 0.35
    mask[:, 0, 0] = True  # every element keeps some data
    return mask


# --------------------------------------------------------------------------- linear


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("masked", [False, True])
def test_linear_smoother_equals_dense_posterior(method, B, masked):
    T, n, K = 7, 3, 2
    model, y = random_model(B, T, n, K, seed=B + 10 * masked)
    mask = _random_mask(B, T, K, seed=3) if masked else None
    if masked:
        y = torch.where(mask, y, torch.nan)  # masked values must not leak in
    res = kalman_smoother(model, y, mask, method=method)
    assert res.ok.all()
    for b in range(B):
        mu, covs, cross, ll, _ = dense_posterior(model, y, mask, b)
        torch.testing.assert_close(res.mean[b], mu, rtol=0, atol=1e-8)
        torch.testing.assert_close(res.cov[b], covs, rtol=0, atol=1e-8)
        torch.testing.assert_close(res.cross_cov[b], cross, rtol=0, atol=1e-8)
        torch.testing.assert_close(res.log_likelihood[b], ll, rtol=0, atol=1e-8)
        # filtered moments at t = the smoothed ones of the data cut after t
        for t in (0, T // 2):
            cut_mask = torch.zeros(B, T, K, dtype=torch.bool)
            cut_mask[:, : t + 1] = True if mask is None else mask[:, : t + 1]
            mu_t, covs_t, *_ = dense_posterior(model, y, cut_mask, b)
            torch.testing.assert_close(res.filtered_mean[b, t], mu_t[t], rtol=0, atol=1e-8)
            torch.testing.assert_close(res.filtered_cov[b, t], covs_t[t], rtol=0, atol=1e-8)


@pytest.fixture
def native_disabled(monkeypatch):
    """``HELI_TORCH_NATIVE=0`` for this test (read at every call)."""
    monkeypatch.setenv("HELI_TORCH_NATIVE", "0")


def _native_kalman_or_skip():
    from heli_torch.inference import _kalman_native

    if _kalman_native._lib() is None:
        pytest.skip("no native information smoother here (no C compiler or HELI_TORCH_NATIVE=0)")
    return _kalman_native


@pytest.mark.parametrize("path", ["native", "torch"])
@pytest.mark.parametrize("T", [1, 2, 9])
def test_information_smoother_equals_dense_posterior(T, path, request):
    """Observations given only as J = H'^T H', h = H'^T y' of the whitened rows
    (y' = L^-1 (y - e), H' = L^-1 H, R = L L^T), fewer rows than states (J singular)
    and a step with none: the same posterior, filtered moments and log p(y) as the
    dense joint solve (log p(y) up to the whitening's -1/2 sum log det R)."""
    n, K = 4, 2
    model, y = random_model(1, T, n, K, seed=20 + T)
    mask = _random_mask(1, T, K, seed=4)
    if T > 2:
        mask[:, 1] = False
    F, c, Q, H, e, R = (x[0] for x in (model.F, model.c, model.Q, model.H, model.e, model.R))
    J, h, yy, logdet = torch.zeros(T, n, n, dtype=D), torch.zeros(T, n, dtype=D), 0.0, 0.0
    for t in range(T):
        rows = mask[0, t]
        if not rows.any():
            continue
        L = torch.linalg.cholesky(R[t][rows][:, rows])
        Hw = torch.linalg.solve_triangular(L, H[t][rows], upper=False)
        yw = torch.linalg.solve_triangular(L, (y[0, t] - e[t])[rows, None], upper=False)[:, 0]
        J[t], h[t] = Hw.T @ Hw, Hw.T @ yw
        yy += float(yw @ yw)
        logdet += 2 * float(torch.log(torch.diagonal(L)).sum())
    if path == "native":
        _native_kalman_or_skip()
    else:
        request.getfixturevalue("native_disabled")
    res = information_smoother(F, c, Q, J, h, model.m0[0], model.P0[0], yy, int(mask.sum()))
    assert res.ok
    mu, covs, cross, ll, _ = dense_posterior(model, y, mask, 0)
    torch.testing.assert_close(res.mean, mu, rtol=0, atol=1e-8)
    torch.testing.assert_close(res.cov, covs, rtol=0, atol=1e-8)
    torch.testing.assert_close(res.cross_cov, cross, rtol=0, atol=1e-8)
    torch.testing.assert_close(res.log_likelihood - 0.5 * logdet, ll, rtol=0, atol=1e-8)
    ref = rts_smoother(model, torch.where(mask, y, torch.nan), mask)
    torch.testing.assert_close(res.filtered_mean, ref.filtered_mean[0], rtol=0, atol=1e-8)
    torch.testing.assert_close(res.filtered_cov, ref.filtered_cov[0], rtol=0, atol=1e-8)
    with pytest.raises(ValueError, match="J, h"):
        information_smoother(F, c, Q, J, h[:, :-1], model.m0[0], model.P0[0])


def _information_problem(T, n, seed, shared_q=False, dtype=D, sparse=False):
    """A random information-form problem: J_t = H_t^T H_t of rank n // 2 (singular), one
    step with no observation (J = 0, h = 0), time-varying or shared Q. sparse: F's rows
    zero outside random column ranges (as the E-step's random-walk rows, which are
    diagonal), a different pattern per step, one row all zero."""
    g = torch.Generator().manual_seed(seed)
    F = torch.eye(n, dtype=D) + 0.4 * torch.randn(T - 1, n, n, generator=g, dtype=D) / math.sqrt(n)
    if sparse:
        cols = torch.arange(n)
        for t in range(T - 1):
            kind = torch.randint(0, 3, (n,), generator=g)  # 0 dense, 1 diagonal, 2 a column range
            a, b = torch.randint(0, n, (2, n), generator=g).sort(0).values
            keep = torch.where((kind == 0)[:, None], True, torch.where((kind == 1)[:, None], cols == cols[:, None],
                               (cols >= a[:, None]) & (cols <= b[:, None])))  # fmt: skip
            keep[(t * 5) % n] = False
            F[t] = torch.where(keep, F[t], 0.0)
    c = 0.3 * torch.randn(T - 1, n, generator=g, dtype=D)
    Q = _spd((1 if shared_q else T - 1,), n, g, 0.3)
    H = torch.randn(T, max(n // 2, 1), n, generator=g, dtype=D)
    if T > 2:
        H[T // 2] = 0
    yv = torch.randn(T, H.shape[1], generator=g, dtype=D)
    J, h = H.mT @ H, (H.mT @ yv[..., None])[..., 0]
    m0, P0 = torch.randn(n, generator=g, dtype=D), _spd((), n, g, 1.0)
    args = (F, c, Q, J, h, m0, P0)
    return tuple(x.to(dtype) for x in args) + (float((yv * yv).sum()), int(T * H.shape[1]))


def _assert_results_close(a, b, rtol):
    for name, x, z in zip(a._fields, a, b):
        assert x.shape == z.shape and x.dtype == z.dtype, name
        if name == "ok":
            assert bool(x) == bool(z)
            continue
        scale = z.abs().max().item() if z.numel() else 0.0
        torch.testing.assert_close(x, z, rtol=rtol, atol=rtol * scale, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("T, n, shared_q, sparse", [(1, 5, False, False), (2, 3, True, False), (2, 9, False, False),
                                                    (7, 8, True, False), (13, 37, False, False), (6, 17, True, False),
                                                    (13, 37, False, True), (9, 10, True, True)])  # fmt: skip
def test_native_information_smoother_equals_torch(T, n, shared_q, sparse):
    """The native loops (n around and across the SIMD width, shared and per-step Q,
    T = 1 and 2 included, F with zero rows and column ranges, whose zeros the native
    prediction skips) give the torch reference's outputs to 1e-10 relative."""
    kn = _native_kalman_or_skip()
    from heli_torch.inference.kalman import _information_smoother_torch

    args = _information_problem(T, n, seed=T * 100 + n, shared_q=shared_q, sparse=sparse)
    ref = _information_smoother_torch(*args)
    assert ref.ok
    nat = information_smoother(*args)  # dispatches to the native code
    _assert_results_close(nat, ref, 1e-10)
    _assert_results_close(type(ref)(*kn.native_information_smoother(*args)), ref, 1e-10)
    # float32: the native loops in single precision agree loosely with float64
    args32 = tuple(x.float() if isinstance(x, torch.Tensor) else x for x in args)
    n32 = information_smoother(*args32)
    assert n32.mean.dtype == torch.float32 and n32.ok
    for name, x, z in zip(ref._fields[:6], n32[:6], ref[:6]):
        scale = z.abs().max().item() if z.numel() else 0.0
        torch.testing.assert_close(x.double(), z, rtol=1e-3, atol=1e-3 * scale, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("T, n, sparse, late", [(3, 5, False, False), (9, 37, True, False), (41, 12, False, False),
                                                (41, 12, False, True), (300, 37, True, True)])  # fmt: skip
def test_native_smoother_two_threads_equal_one_to_the_bit(T, n, sparse, late, dtype):
    """With two threads a worker takes the forward pass's gains (behind the filter, a
    ring of 8 slots: T = 41 wraps it five times; T = 3 is shorter than one batch) and
    chunks of each backward step, claimed by whichever thread runs. late: the worker
    starts 2 ms late, so the filter claims gains (T = 41: all of them, and every
    backward chunk) and the two share the rest (T = 300). Every output equals the
    one-thread result exactly, and both equal the torch reference. A lost wake-up or a
    claim never finished would hang the call (and the test)."""
    kn = _native_kalman_or_skip()
    from heli_torch.inference.kalman import _information_smoother_torch

    args = _information_problem(T, n, seed=T + n, shared_q=False, sparse=sparse, dtype=dtype)
    from heli_torch import native

    out = {}
    try:
        kn._late_worker = late
        for threads in (1, 2):
            native.set_threads(threads)
            assert kn.smoother_threads() == threads
            for rep in range(3):  # repeated: the handoff's timing differs from call to call
                r = kn.native_information_smoother(*args)
                assert r is not None
                if threads in out:
                    for x, z in zip(r, out[threads]):
                        assert torch.equal(x, z)
                out[threads] = r
    finally:
        native.set_threads(1)  # as tests/conftest.py sets it
        kn._late_worker = False
    for name, x, z in zip(("mean", "cov", "cross", "fmean", "fcov", "ll", "ok"), out[2], out[1]):
        assert torch.equal(x, z), name
    if dtype == torch.float64:
        _assert_results_close(type(_information_smoother_torch(*args))(*out[2]), _information_smoother_torch(*args), 1e-10)


@pytest.mark.parametrize("where", ["P0", "S", "Q"])
def test_information_smoother_not_positive_definite_gives_not_ok(where):
    """A prior, an innovation-side matrix S_t = I + Lp^T J_t Lp, or a predicted covariance
    that is not positive definite: ok is False on both paths (as cholesky_ex's info)."""
    _native_kalman_or_skip()
    from heli_torch.inference.kalman import _information_smoother_torch

    F, c, Q, J, h, m0, P0, yy, rows = _information_problem(6, 5, seed=3)
    if where == "P0":
        P0 = -P0
    elif where == "S":
        J = J.clone()
        J[3] = -50.0 * torch.eye(5, dtype=D)
    else:
        F, Q = F.clone(), Q.clone()
        F[2], Q[2] = 0.0, -torch.eye(5, dtype=D)
    args = (F, c, Q, J, h, m0, P0, yy, rows)
    assert not bool(_information_smoother_torch(*args).ok)
    assert not bool(information_smoother(*args).ok)
    assert bool(information_smoother(*_information_problem(6, 5, seed=3)).ok)


def test_information_smoother_dispatch(monkeypatch):
    """Inputs that need autograd, or HELI_TORCH_NATIVE=0, run the torch code (bit for
    bit the reference; gradients flow)."""
    from heli_torch.inference.kalman import _information_smoother_torch

    args = _information_problem(5, 4, seed=1)
    h = args[4].clone().requires_grad_(True)
    res = information_smoother(*args[:4], h, *args[5:])
    res.log_likelihood.backward()
    assert h.grad is not None and torch.isfinite(h.grad).all()
    monkeypatch.setenv("HELI_TORCH_NATIVE", "0")
    a, b = information_smoother(*args), _information_smoother_torch(*args)
    for x, z in zip(a, b):
        assert torch.equal(x, z)


@pytest.mark.parametrize("block", [None, 3, 4])
@pytest.mark.parametrize("T", [1, 2, 3, 4, 5, 8, 13, 16, 33])
def test_parallel_equals_sequential(T, block):
    """Element-wise scan (block=None) and blocked scans, ragged last blocks included."""
    model, y = random_model(2, T, 4, 3, seed=T)
    a, b = rts_smoother(model, y), parallel_smoother(model, y, block=block)
    for x, z in zip(a, b):
        torch.testing.assert_close(x, z, rtol=0, atol=1e-8)


@pytest.mark.parametrize("masked", [False, True])
def test_parallel_auto_blocks_long_sequence(masked):
    """T = 150 picks ~sqrt(T) blocks on CPU; shared parameters broadcast through them."""
    T, n, K = 150, 3, 2
    model, y = random_model(1, T, n, K, seed=1, shared_dynamics=True)
    model = model._replace(Q=model.Q[:1], R=model.R[0])
    mask = _random_mask(1, T, K, seed=4) if masked else None
    a = rts_smoother(model, y, mask)
    for block in ("auto", None, 11):
        b = parallel_smoother(model, y, mask, block=block)
        for x, z in zip(a, b):
            torch.testing.assert_close(x, z, rtol=0, atol=1e-8)


def test_shared_and_broadcast_parameters():
    """Parameters with no batch dim and a time dim of 1 broadcast like full ones."""
    B, T, n, K = 2, 6, 3, 2
    model, y = random_model(B, T, n, K, seed=5, shared_dynamics=True)
    shared = model._replace(Q=model.Q[:1], R=model.R[0])  # (1, n, n) and (K, K)
    full = model._replace(
        Q=model.Q[:1].expand(B, T - 1, n, n), R=model.R[0].expand(B, T, K, K), F=model.F.expand(B, *model.F.shape)
    )
    for method in METHODS:
        r1, r2 = kalman_smoother(shared, y, method=method), kalman_smoother(full, y, method=method)
        for x, z in zip(r1, r2):
            torch.testing.assert_close(x, z, rtol=0, atol=1e-10)


def test_masked_row_equals_dropped_row():
    B, T, n, K = 2, 9, 3, 3
    model, y = random_model(B, T, n, K, seed=7)
    mask = torch.ones(B, T, K, dtype=torch.bool)
    mask[..., 2] = False
    dropped = model._replace(H=model.H[..., :2, :], e=model.e[..., :2], R=model.R[..., :2, :2])
    y_nan = y.clone()
    y_nan[..., 2] = torch.nan
    for method in METHODS:
        full = kalman_smoother(model, y_nan, mask, method=method)
        ref = kalman_smoother(dropped, y[..., :2], method=method)
        for x, z in zip(full, ref):
            torch.testing.assert_close(x, z, rtol=0, atol=1e-10)


def test_float32_runs_and_agrees_loosely():
    model, y = random_model(3, 40, 5, 3, seed=11)
    ref = parallel_smoother(model, y)
    m32 = LinearGaussianSSM(*(x.float() for x in model))
    runs = [kalman_smoother(m32, y.float(), method=method) for method in METHODS]
    runs.append(parallel_smoother(m32, y.float(), block=6))
    for r in runs:
        assert r.mean.dtype == torch.float32 and r.ok.all()
        torch.testing.assert_close(r.mean.double(), ref.mean, rtol=1e-3, atol=1e-3)
        torch.testing.assert_close(r.cov.double(), ref.cov, rtol=1e-3, atol=1e-3)
        torch.testing.assert_close(r.log_likelihood.double(), ref.log_likelihood, rtol=1e-4, atol=1e-2)


def test_loglik_gradcheck():
    """The smoothers are differentiable: d log p(y) / d (y, Q) by gradcheck."""
    model, y = random_model(1, 5, 2, 2, seed=2)
    q = model.Q.diagonal(dim1=-2, dim2=-1).clone().requires_grad_(True)
    yy = y.clone().requires_grad_(True)
    for method, block in (("sequential", None), ("parallel", None), ("parallel", 2)):

        def fn(q, yy):
            Q = torch.diag_embed(q) + 0.05 * torch.eye(2, dtype=D)
            m = model._replace(Q=Q)
            r = rts_smoother(m, yy) if method == "sequential" else parallel_smoother(m, yy, block=block)
            return r.log_likelihood, r.mean, r.cov

        assert torch.autograd.gradcheck(fn, (q, yy))


def test_bad_inputs_raise_value_error():
    model, y = random_model(1, 5, 3, 2)
    with pytest.raises(ValueError, match="F"):
        rts_smoother(model._replace(F=model.F[..., :2]), y)
    with pytest.raises(ValueError, match="R"):
        parallel_smoother(model._replace(R=model.R[:, :3]), y)
    with pytest.raises(ValueError, match="mask"):
        rts_smoother(model, y, torch.ones(1, 5, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="method"):
        kalman_smoother(model, y, method="magic")
    with pytest.raises(ValueError, match="block"):
        parallel_smoother(model, y, block=0)


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("T", [1, 2, 5, 8, 11])
def test_associative_scan_matches_brute_force(T, reverse):
    """Matrix products (associative, not commutative) with tiny chunks."""
    g = torch.Generator().manual_seed(T)
    M = torch.randn(2, T, 3, 3, generator=g, dtype=D) / 2
    op = lambda a, b: (a[0] @ b[0],)  # noqa: E731  earlier-in-time on the left
    (out,) = associative_scan(op, (M,), reverse=reverse, chunk=2)
    ref = []
    for t in range(T):
        idx = range(t, T) if reverse else range(t + 1)
        P = torch.eye(3, dtype=D).expand(2, 3, 3)
        for k in idx:
            P = P @ M[:, k]
        ref.append(P)
    torch.testing.assert_close(out, torch.stack(ref, 1), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- extended


def _linear_fns(model):
    F, c, H, e = model.F, model.c, model.H, model.e
    f = lambda x, t: (F[t] @ x.unsqueeze(-1)).squeeze(-1) + c[t]  # noqa: E731
    h = lambda x, t: (H[t] @ x.unsqueeze(-1)).squeeze(-1) + e[t]  # noqa: E731
    return f, h


@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize(
    "linearization,method", [("nominal", "parallel"), ("nominal", "sequential"), ("nominal", "information"), ("filter", None)]
)
def test_extended_equals_exact_on_linear_model(B, linearization, method):
    T, n, K = 8, 4, 3
    model, y = random_model(B, T, n, K, seed=4, shared_dynamics=True)
    ref = rts_smoother(model, y)
    f, h = _linear_fns(model)
    kw = {} if method is None else {"method": method}
    r = extended_smoother(f, h, y, model.m0, model.P0, model.Q, model.R, linearization=linearization, iterations=3, **kw)
    assert r.ok.all() and r.converged.all()
    torch.testing.assert_close(r.states, ref.mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(r.cov, ref.cov, rtol=0, atol=1e-8)
    torch.testing.assert_close(r.cross_cov, ref.cross_cov, rtol=0, atol=1e-8)
    torch.testing.assert_close(r.log_likelihood, ref.log_likelihood, rtol=0, atol=1e-8)


def _pendulum(B, T, seed):
    dt, g0 = 0.05, 9.81
    f = lambda x, t: torch.stack((x[..., 0] + dt * x[..., 1], x[..., 1] - dt * g0 * torch.sin(x[..., 0])), -1)  # noqa: E731
    h = lambda x, t: torch.sin(x[..., :1]) + 0.5 * x[..., 1:] ** 2 / 10  # noqa: E731
    Q = torch.diag(torch.tensor([1e-4, 4e-3], dtype=D))
    R = torch.tensor([[0.01]], dtype=D)
    gen = torch.Generator().manual_seed(seed)
    x = torch.tensor([1.2, 0.0], dtype=D).expand(B, 2)
    xs = [x]
    for t in range(T - 1):
        xs.append(f(xs[-1], t) + torch.randn(B, 2, generator=gen, dtype=D) @ torch.linalg.cholesky(Q).T)
    truth = torch.stack(xs, 1)
    y = h(truth, None) + 0.1 * torch.randn(B, T, 1, generator=gen, dtype=D)
    x0 = torch.tensor([1.0, 0.2], dtype=D).expand(B, 2)
    P0 = 0.1 * torch.eye(2, dtype=D)
    return f, h, y, x0, P0, Q, R, truth


def _neg_log_post(states, f, h, y, x0, P0, Q, R, minus=lambda a, b: a - b):
    """0.5 |x_0 [-] x0|^2_P0 + 0.5 sum |x_{t+1} [-] f(x_t)|^2_Q + 0.5 sum |y - h|^2_R."""
    T = states.shape[-2]
    t = torch.arange(T - 1)
    w = minus(states[..., 1:, :], f(states[..., :-1, :], t))
    u = minus(states[..., 0, :], x0)
    v = y - h(states, torch.arange(T))
    q = lambda r, S: (r.unsqueeze(-2) @ torch.linalg.solve(S, r.unsqueeze(-1))).sum()  # noqa: E731
    return 0.5 * (q(u, P0) + q(w, Q) + q(v, R))


def _levenberg_marquardt(resid, z0, iters=100):
    """Dense Levenberg-Marquardt on 0.5 |resid(z)|^2 (an independent reference: no
    Kalman recursion, the full (T n) x (T n) normal equations, adaptive damping).

    Stops when the gradient vanishes or an accepted step no longer moves ``z`` beyond
    round-off (|step| <= 1e-13 (1 + |z|)): the gradient's float64 floor is ~3e-11 on
    the quaternion walk, where without the step test all ``iters`` iterations ran and
    the last ~88 moved ``z`` by under 1e-15 in all."""
    z, lam = z0.clone(), 1e-3
    cost = 0.5 * resid(z).square().sum()
    for _ in range(iters):
        r, J = resid(z), torch.func.jacrev(resid)(z)
        g = J.T @ r
        if g.abs().max() < 1e-12:
            break
        A = J.T @ J
        while True:
            step = torch.linalg.solve(A + lam * torch.diag(torch.diagonal(A)), -g)
            new = 0.5 * resid(z + step).square().sum()
            if new <= cost:
                z, cost, lam = z + step, new, max(lam / 10, 1e-12)
                break
            lam *= 10
        if step.abs().max() <= 1e-13 * (1.0 + z.abs().max()):
            break
    return z


def _gauss_newton_cov(resid, z):
    """Inverse Gauss-Newton Hessian (J^T J)^-1 of whitened residuals at z."""
    J = torch.func.jacrev(resid)(z)
    return torch.linalg.inv(J.T @ J)


@pytest.mark.parametrize("B,method", [(1, "parallel"), (2, "parallel"), (2, "information")])
def test_iterated_eks_reaches_map_pendulum(B, method):
    """The iterated EKS (the dense parallel path, and the information-form path that
    trajectory learning's E-step runs) converges to the MAP."""
    T = 30
    f, h, y, x0, P0, Q, R, truth = _pendulum(B, T, seed=B)
    r = extended_smoother(f, h, y, x0, P0, Q, R, iterations=30, tol=1e-11, method=method)
    assert r.converged.all() and r.iterations > 2
    for b in range(B):
        fun = lambda z: _neg_log_post(z.reshape(T, 2), f, h, y[b], x0[b], P0, Q, R)  # noqa: E731
        z = r.states[b].reshape(-1).clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(fun(z), z)
        assert grad.abs().max() < 1e-7  # stationary: the MAP
        Lq, Lr, Lp = (torch.linalg.cholesky(S) for S in (Q, R, P0))

        def resid(z):
            s = z.reshape(T, 2)
            w = s[1:] - f(s[:-1], None)
            return torch.cat((
                torch.linalg.solve_triangular(Lp, (s[0] - x0[b]).unsqueeze(-1), upper=False).reshape(-1),
                torch.linalg.solve_triangular(Lq, w.unsqueeze(-1), upper=False).reshape(-1),
                torch.linalg.solve_triangular(Lr, (y[b] - h(s, None)).unsqueeze(-1), upper=False).reshape(-1),
            ))  # fmt: skip

        # a dense Levenberg-Marquardt solve from the open-loop rollout agrees
        z_map = _levenberg_marquardt(resid, extended_smoother(f, h, y, x0, P0, Q, R).nominal[b].reshape(-1))
        torch.testing.assert_close(r.states[b].reshape(-1), z_map, rtol=0, atol=1e-8)
        # covariances: exactly the inverse Gauss-Newton Hessian at the MAP
        Sig = _gauss_newton_cov(resid, r.states[b].reshape(-1))
        blocks = torch.stack([Sig[2 * t : 2 * t + 2, 2 * t : 2 * t + 2] for t in range(T)])
        torch.testing.assert_close(r.cov[b], blocks, rtol=1e-6, atol=1e-9)
        cross = torch.stack([Sig[2 * t + 2 : 2 * t + 4, 2 * t : 2 * t + 2] for t in range(T - 1)])
        torch.testing.assert_close(r.cross_cov[b], cross, rtol=1e-6, atol=1e-9)
        # sensible: the exact (Newton) Hessian's inverse agrees to its curvature terms,
        # and the truth lies within a few posterior standard deviations
        Hn = torch.func.hessian(fun)(r.states[b].reshape(-1))
        var = torch.diagonal(torch.linalg.inv(Hn)).reshape(T, 2)
        ratio = torch.diagonal(r.cov[b], dim1=-2, dim2=-1) / var
        assert (ratio.log().abs() < 0.5).all() and ratio.log().mean().abs() < 0.2
        sd = torch.diagonal(r.cov[b], dim1=-2, dim2=-1).sqrt()
        assert ((truth[b] - r.states[b]).abs() / sd).max() < 5


def test_filter_linearization_tracks_pendulum():
    """The classic EKF-RTS runs on a nonlinear model and lands near the MAP."""
    T = 30
    f, h, y, x0, P0, Q, R, _ = _pendulum(2, T, seed=3)
    ekf = extended_smoother(f, h, y, x0, P0, Q, R, linearization="filter")
    it = extended_smoother(f, h, y, x0, P0, Q, R, iterations=30, tol=1e-11)
    assert ekf.ok.all()
    assert (ekf.states - it.states).abs().max() < 0.1
    assert ((ekf.cov.diagonal(dim1=-2, dim2=-1) / it.cov.diagonal(dim1=-2, dim2=-1)).log().abs() < 0.5).all()


def _attitude_problem(B, T, seed):
    """Constant-velocity, constant-rate random walk of a 13-D helicopter state;
    observed: position, body-frame gravity and north directions, body rates."""
    dt = 0.1

    def f(x, t):
        q = quat_mul(x[..., 6:10], quat_exp(dt * x[..., 10:13]))
        return torch.cat((x[..., 0:3] + dt * x[..., 3:6], x[..., 3:6], q, x[..., 10:13]), -1)

    down = torch.tensor([0.0, 0.0, 1.0], dtype=D)
    north = torch.tensor([1.0, 0.0, 0.0], dtype=D)

    def h(x, t):
        q = x[..., 6:10]
        return torch.cat((x[..., 0:3], quat_rotate_inv(q, down.expand(q.shape[:-1] + (3,))),
                          quat_rotate_inv(q, north.expand(q.shape[:-1] + (3,))), x[..., 10:13]), -1)  # fmt: skip

    qd = torch.tensor([1e-4] * 3 + [1e-3] * 3 + [2e-3] * 3 + [1e-2] * 3, dtype=D)
    Q = torch.diag(qd)
    R = 0.01 * torch.eye(12, dtype=D)
    gen = torch.Generator().manual_seed(seed)
    x = torch.zeros(B, 13, dtype=D)
    x[:, 6:10] = quat_normalize(torch.randn(B, 4, generator=gen, dtype=D))
    x[:, 10:13] = torch.tensor([0.6, -0.4, 0.9], dtype=D)
    xs = [x]
    for t in range(T - 1):
        xs.append(boxplus(f(xs[-1], t), torch.randn(B, 12, generator=gen, dtype=D) * qd.sqrt()))
    truth = torch.stack(xs, 1)
    y = h(truth, None) + 0.1 * torch.randn(B, T, 12, generator=gen, dtype=D)
    x0 = boxplus(truth[:, 0], 0.1 * torch.randn(B, 12, generator=gen, dtype=D))
    P0 = 0.05 * torch.eye(12, dtype=D)
    return f, h, y, x0, P0, Q, R, truth


@pytest.mark.parametrize("B,method,curved", [(1, "parallel", None), (2, "information", slice(6, 9))])
def test_iterated_eks_reaches_map_quaternion_walk(B, method, curved):
    """On the manifold: the fixed point is the MAP (dense parallel path; information
    path with the attitude-only noise map, as trajectory learning runs it)."""
    T = 10
    f, h, y, x0, P0, Q, R, truth = _attitude_problem(B, T, seed=B)
    r = extended_smoother(f, h, y, x0, P0, Q, R, boxplus=boxplus, boxminus=boxminus, iterations=30, tol=1e-11,
                          method=method, curved=curved)  # fmt: skip
    assert r.converged.all() and r.ok.all() and r.noise_map is not None
    assert torch.allclose(r.states[..., 6:10].norm(dim=-1), torch.ones((), dtype=D))
    for b in range(B):
        base = r.states[b]

        def fun(z):  # negative log posterior in the tangent around ``base``
            return _neg_log_post(boxplus(base, z.reshape(T, 12)), f, h, y[b], x0[b], P0, Q, R, minus=boxminus)

        z0 = torch.zeros(T * 12, dtype=D, requires_grad=True)
        (grad,) = torch.autograd.grad(fun(z0), z0)
        assert grad.abs().max() < 1e-7  # the EKS fixed point is stationary on the manifold
        Lq, Lr, Lp = (torch.linalg.cholesky(S) for S in (Q, R, P0))
        tt = torch.arange(T)

        def resid(z, base=base):  # whitened residuals in the tangent around ``base``
            s = boxplus(base, z.reshape(T, 12))
            w = boxminus(s[1:], f(s[:-1], tt[:-1]))
            u = boxminus(s[0], x0[b])
            return torch.cat((
                torch.linalg.solve_triangular(Lp, u.unsqueeze(-1), upper=False).reshape(-1),
                torch.linalg.solve_triangular(Lq, w.unsqueeze(-1), upper=False).reshape(-1),
                torch.linalg.solve_triangular(Lr, (y[b] - h(s, tt)).unsqueeze(-1), upper=False).reshape(-1),
            ))  # fmt: skip

        if b == 0:  # dense Levenberg-Marquardt on the manifold from the open-loop rollout
            roll = extended_smoother(f, h, y, x0, P0, Q, R, boxplus=boxplus, boxminus=boxminus).nominal[b]
            z_map = _levenberg_marquardt(lambda z: resid(z, roll), torch.zeros(T * 12, dtype=D))
            assert boxminus(boxplus(roll, z_map.reshape(T, 12)), base).abs().max() < 1e-8
        # covariances: the inverse Gauss-Newton Hessian of the whitened residuals
        Sig = _gauss_newton_cov(resid, torch.zeros(T * 12, dtype=D))
        blocks = torch.stack([Sig[12 * t : 12 * t + 12, 12 * t : 12 * t + 12] for t in range(T)])
        torch.testing.assert_close(r.cov[b], blocks, rtol=1e-6, atol=1e-10)
        # and the truth is within a few posterior standard deviations
        z_true = boxminus(truth[b], base)
        sd = torch.diagonal(r.cov[b], dim1=-2, dim2=-1).sqrt()
        assert (z_true.abs() / sd).max() < 5


def test_linearize_jacobians_match_jacrev():
    T = 5
    f, h, y, x0, P0, Q, R, _ = _attitude_problem(2, T, seed=0)
    g = torch.Generator().manual_seed(1)
    nominal = boxplus(extended_smoother(f, h, y, x0, P0, Q, R, boxplus=boxplus, boxminus=boxminus).nominal,
                      0.2 * torch.randn(2, T, 12, generator=g, dtype=D))  # fmt: skip
    model, Dm = linearize(f, h, nominal, x0, P0, Q, R, boxplus, boxminus)
    for b in range(2):
        for t in range(T - 1):
            xa, xb = nominal[b, t], nominal[b, t + 1]
            tt = torch.tensor(t)
            res = lambda d1, d0: boxminus(boxplus(xb, d1), f(boxplus(xa, d0), tt))  # noqa: E731
            z = torch.zeros(12, dtype=D)
            Dr, Er = torch.func.jacrev(res, argnums=(0, 1))(z, z)
            torch.testing.assert_close(Dm[b, t], Dr, rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(model.F[b, t], -torch.linalg.solve(Dr, Er), rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(model.c[b, t], -torch.linalg.solve(Dr, res(z, z)), rtol=1e-10, atol=1e-12)
        Hr = torch.func.jacrev(lambda d: h(boxplus(nominal[b, 2], d), torch.tensor(2)))(torch.zeros(12, dtype=D))
        torch.testing.assert_close(model.H[b, 2], Hr, rtol=1e-10, atol=1e-12)


def test_linearize_shortcuts_equal_the_plain_jacobians():
    """``active`` (entries carried unchanged, not differentiated) and ``curved`` (D on the
    attitude block only) are exact: the same F, c, Q' and D as the full computation,
    on a helicopter-like state with controls and a drift appended (trajectory
    learning's layout)."""
    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference.extended import linearize_dynamics, linearize_prior

    model = CrudeModel()
    g = torch.Generator().manual_seed(3)
    T = 6
    s = boxplus(torch.tensor([0, 0, -10, 2, 0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=D).expand(T, 13),
                0.3 * torch.randn(T, 12, generator=g, dtype=D))  # fmt: skip
    x = torch.cat((s, 0.2 * torch.randn(T, 4, generator=g, dtype=D), torch.randn(T, 3, generator=g, dtype=D)), -1)

    def f(x, t):
        return torch.cat((model.step(x[..., :13], x[..., 13:17], 0.02), x[..., 13:]), -1)

    n = 19
    Q = torch.diag(torch.rand(n, generator=g, dtype=D) + 0.1)[None]
    full = linearize_dynamics(f, x, Q, boxplus, boxminus)
    fast = linearize_dynamics(f, x, Q, boxplus, boxminus, active=16, curved=slice(6, 9))
    for a, b in zip((full.F, full.c, full.Q, full.noise_map()), (fast.F, fast.c, fast.Q, fast.noise_map())):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert fast.D.shape == (T - 1, 3, 3) and not torch.allclose(fast.D, torch.eye(3, dtype=D))
    x0 = boxplus(x[0], 0.3 * torch.randn(n, generator=g, dtype=D))
    P0 = torch.eye(n, dtype=D) + 0.1
    m_a, P_a = linearize_prior(x0, P0, x[0], boxplus, boxminus)
    m_b, P_b = linearize_prior(x0, P0, x[0], boxplus, boxminus, curved=slice(6, 9))
    torch.testing.assert_close(m_a, m_b, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(P_a, P_b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("decay", [1.0, 0.9])
@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_trajectory_learning_jacobian_hook_equals_forward_mode(bias, dtype, decay):
    """em.z_jacobian (the crude model's native central differences, the SO(3)
    Jacobians in closed form) gives the forward-mode code's F, c, Q' and D on
    trajectory learning's own layout (state, controls, bias, drift of 3 demos), at
    large attitude errors; where native code cannot run it steps aside (None). With a
    drift that reverts (decay a < 1), the carried diagonal (``carry``) is the one
    forward mode finds when it differentiates every direction."""
    from heli_torch.dynamics import CrudeModel
    from heli_torch.dynamics.fast import native_available
    from heli_torch.inference.em import ATTITUDE, z_boxminus, z_boxplus, z_dynamics, z_jacobian
    from heli_torch.inference.extended import linearize_dynamics, linearize_prior
    from heli_torch.inference.trajectory import Layout
    from heli_torch.state import retraction_jacobian

    if not native_available():
        pytest.skip("native code off or unavailable: the hook steps aside (tested below)")
    model = CrudeModel(dtype=dtype)
    lay = Layout(3, bias=bias, drift_decay=decay)
    carry = lay.carry(dtype) if decay != 1.0 else None
    g = torch.Generator().manual_seed(7)
    T, dt = 40, 0.025
    s = boxplus(torch.tensor([0, 0, -10, 3, 0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=torch.float64).expand(T, 13),
                0.8 * torch.randn(T, 12, generator=g, dtype=torch.float64))  # fmt: skip
    rest = 0.3 * torch.randn(T, lay.dim - 12, generator=g, dtype=torch.float64)
    x = torch.cat((s, rest), -1).to(dtype)
    Q = (torch.diag(torch.rand(lay.dim, generator=g, dtype=torch.float64) + 0.1) * 1e-2)[None].to(dtype)
    f = z_dynamics(model, lay, dt)
    ref = linearize_dynamics(f, x, Q, z_boxplus, z_boxminus, active=lay.base, curved=ATTITUDE, carry=carry)
    hook = z_jacobian(model, lay, dt)
    assert hook(x[:-1], x[1:], torch.arange(T - 1)) is not None
    fast = linearize_dynamics(f, x, Q, z_boxplus, z_boxminus, active=lay.base, curved=ATTITUDE, jacobian=hook,
                              retraction_jacobian=retraction_jacobian, carry=carry)  # fmt: skip
    tol = dict(rtol=1e-8, atol=1e-8) if dtype == torch.float64 else dict(rtol=2e-3, atol=2e-3)  # central differences
    for name in ("F", "c", "Q", "D"):
        torch.testing.assert_close(getattr(fast, name), getattr(ref, name), **tol)
    every = linearize_dynamics(f, x, Q, z_boxplus, z_boxminus, curved=ATTITUDE)  # no shortcut: all n directions
    torch.testing.assert_close(ref.F, every.F, **(dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else {}))
    drift_diag = ref.F[:, lay.base :, lay.base :].diagonal(dim1=-2, dim2=-1)
    torch.testing.assert_close(drift_diag, torch.full_like(drift_diag, decay))
    assert (ref.D - torch.eye(3, dtype=dtype)).abs().max() > 0.1  # the attitude block is exercised
    x0 = boxplus(x[0, :13], 0.5 * torch.ones(12, dtype=dtype))
    x0 = torch.cat((x0, x[0, 13:]), -1)
    P0 = torch.eye(lay.dim, dtype=dtype) + 0.1
    for a, b in zip(linearize_prior(x0, P0, x[0], z_boxplus, z_boxminus, curved=ATTITUDE),
                    linearize_prior(x0, P0, x[0], z_boxplus, z_boxminus, curved=ATTITUDE, retraction_jacobian=retraction_jacobian)):
        torch.testing.assert_close(a, b, **(dict(rtol=1e-10, atol=1e-12) if dtype == torch.float64 else {}))  # closed form
    with torch.enable_grad():  # a learnable model under autograd: forward mode
        learn = CrudeModel(learnable=True, dtype=dtype)
        assert z_jacobian(learn, lay, dt)(x[:-1], x[1:], torch.arange(T - 1)) is None


# --------------------------------------------------------------------------- M-step / EM


@pytest.mark.parametrize("masked", [False, True])
def test_noise_statistics_match_dense_expectations(masked):
    B, T, n, K = 2, 6, 3, 2
    model, y = random_model(B, T, n, K, seed=21)
    mask = _random_mask(B, T, K, seed=5) if masked else None
    res = parallel_smoother(model, y, mask)
    st = noise_statistics(res, model, y, mask)
    for b in range(B):
        mu, _, _, _, Sig = dense_posterior(model, y, mask, b)
        mu = mu.reshape(-1)
        for t in range(T - 1):  # w_t = A x + a is linear in the stacked x
            A = torch.zeros(n, T * n, dtype=D)
            A[:, (t + 1) * n : (t + 2) * n] = torch.eye(n, dtype=D)
            A[:, t * n : (t + 1) * n] = -model.F[b, t]
            m = A @ mu - model.c[b, t]
            torch.testing.assert_close(st.process[b, t], torch.outer(m, m) + A @ Sig @ A.T, rtol=0, atol=1e-8)
        for t in range(T):
            A = torch.zeros(K, T * n, dtype=D)
            A[:, t * n : (t + 1) * n] = model.H[b, t]
            m = y[b, t] - model.e[b, t] - A @ mu
            ref = torch.outer(m, m) + A @ Sig @ A.T
            if mask is not None:
                o = mask[b, t].to(D)
                ref = ref * torch.outer(o, o)
            torch.testing.assert_close(st.observation[b, t], ref, rtol=0, atol=1e-8)


@pytest.mark.parametrize("masked", [False, True])
def test_expected_loglik_plus_entropy_is_marginal_loglik(masked):
    """log p(y) = E_q[log p(x, y)] + H[q] for the exact posterior q (EM's identity)."""
    B, T, n, K = 2, 6, 3, 2
    model, y = random_model(B, T, n, K, seed=8)
    mask = _random_mask(B, T, K, seed=9) if masked else None
    res = rts_smoother(model, y, mask)
    st = noise_statistics(res, model, y, mask)
    ecll = expected_log_likelihood(st, model.Q, model.R, model.P0)
    for b in range(B):
        *_, Sig = dense_posterior(model, y, mask, b)
        entropy = 0.5 * torch.logdet(2 * math.pi * math.e * Sig)
        torch.testing.assert_close(ecll[b] + entropy, res.log_likelihood[b], rtol=0, atol=1e-8)


def test_mstep_maximises_expected_loglik():
    B, T, n, K = 1, 30, 3, 2
    model, y = random_model(B, T, n, K, seed=12, shared_dynamics=True)
    res = parallel_smoother(model, y)
    st = noise_statistics(res, model, y)
    for diagonal in (True, False):
        Q, R = update_process_noise(st, diagonal), update_observation_noise(st, diagonal)
        best = expected_log_likelihood(st, Q, R, model.P0)
        g = torch.Generator().manual_seed(0)
        for _ in range(5):
            dq = torch.diag_embed(0.05 * torch.randn(n, generator=g, dtype=D))
            assert expected_log_likelihood(st, Q + dq * Q, R, model.P0) < best
            dr = torch.diag_embed(0.05 * torch.randn(K, generator=g, dtype=D))
            assert expected_log_likelihood(st, Q, R + dr * R, model.P0) < best


def test_update_groups_floor_and_shrinkage():
    B, T, n, K = 1, 10, 4, 3
    model, y = random_model(B, T, n, K, seed=13, shared_dynamics=True)
    mask = _random_mask(B, T, K, seed=2)
    st = noise_statistics(parallel_smoother(model, y, mask), model, y, mask)
    q = torch.diagonal(st.process, dim1=-2, dim2=-1).mean(-2)[0]
    groups = torch.tensor([0, 0, 1, 1])
    Qg = update_process_noise(st, groups=groups)[0, 0].diagonal()
    torch.testing.assert_close(Qg, torch.stack([q[:2].mean()] * 2 + [q[2:].mean()] * 2))
    assert (update_process_noise(st, floor=10.0)[0, 0].diagonal() == 10.0).all()
    Sv = torch.diagonal(st.observation, dim1=-2, dim2=-1)[0]
    o = st.observed[0]
    r = update_observation_noise(st, groups=torch.tensor([0, 0, 1]))[0, 0].diagonal()
    torch.testing.assert_close(r[0], Sv[:, :2].sum() / o[:, :2].sum())
    Qf = update_process_noise(st, diagonal=False, shrinkage=1.0)[0, 0]
    torch.testing.assert_close(Qf, torch.diag(q))


@pytest.mark.parametrize("B", [1, 2])
def test_em_is_monotone_and_recovers_noise(B):
    T, n = 3000, 2
    g = torch.Generator().manual_seed(B)
    F = torch.tensor([[1.0, 0.1], [-0.2, 0.9]], dtype=D)
    H = torch.tensor([[1.0, 0.0], [0.5, 1.0]], dtype=D)
    q_true, r_true = torch.tensor([0.05, 0.1], dtype=D), torch.tensor([0.2, 0.4], dtype=D)
    x = torch.zeros(B, n, dtype=D)
    xs = []
    for _ in range(T):
        xs.append(x)
        x = x @ F.T + torch.randn(B, n, generator=g, dtype=D) * q_true.sqrt()
    X = torch.stack(xs, 1)
    y = X @ H.T + torch.randn(B, T, 2, generator=g, dtype=D) * r_true.sqrt()
    model = LinearGaussianSSM(F, torch.zeros(n, dtype=D), torch.eye(n, dtype=D), H, torch.zeros(2, dtype=D),
                              torch.eye(2, dtype=D), torch.zeros(B, n, dtype=D), torch.eye(n, dtype=D).expand(B, n, n))  # fmt: skip
    lls = []
    for _ in range(30):  # EM is slow here: |q/q* - 1| 0.12 (B=1) / 0.10 (B=2) after 30 iterations, 0.07 after 40
        res = parallel_smoother(model, y)
        lls.append(res.log_likelihood)
        st = noise_statistics(res, model, y)
        model = model._replace(Q=update_process_noise(st), R=update_observation_noise(st))
    lls = torch.stack(lls)
    assert (lls[1:] - lls[:-1] >= -1e-9).all()
    assert lls[-1].sub(lls[0]).min() > 100
    q = model.Q[..., 0, :, :].diagonal(dim1=-2, dim2=-1)
    r = model.R[..., 0, :, :].diagonal(dim1=-2, dim2=-1)
    assert ((q / q_true - 1).abs() < 0.25).all(), q
    assert ((r / r_true - 1).abs() < 0.15).all(), r
