"""Time alignment (heli_torch.inference.alignment) against ground truth.

Ground truths: enumeration of every step sequence (hard minimum, soft sum over paths),
an explicit HMM forward-backward written here independently, a naive soft-DP whose
gradient comes from autograd through every cell, torch.autograd.gradcheck, and
torch.distributions for the Gaussian cost. Both backends (compiled kernel, torch) are
checked against the same references.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from heli_torch.inference import _align_kernels
from heli_torch.inference.alignment import (
    BandedCost,
    estimate_step_probs,
    gaussian_nll_cost,
    hard_align,
    soft_align,
    soft_alignment_posterior,
)

F64 = torch.float64
BACKENDS = ["torch", pytest.param("kernel", marks=pytest.mark.skipif(_align_kernels.load() is None, reason="no C compiler"))]
CONSTRAINTS = [("fixed", "free"), ("fixed", "fixed"), ("free", "free"), ("free", "fixed"), (2, 3)]


def _boundary(spec, T, which):
    """(T,) cost written independently of the library: 0 allowed, inf forbidden."""
    t = torch.arange(T)
    if spec == "free":
        ok = torch.ones(T, dtype=torch.bool)
    elif spec == "fixed":
        ok = t == (0 if which == "start" else T - 1)
    else:
        ok = t < spec if which == "start" else t >= T - spec
    return torch.where(ok, 0.0, math.inf).to(F64)


def _paths(C, log_step, n, b0, bend):
    """All (tau, J(tau)) of one demo (C (N, T), first n frames), by enumeration."""
    T, S = C.shape[1], log_step.shape[-1]
    out = []
    for t0 in range(T):
        for steps in itertools.product(range(1, S + 1), repeat=n - 1):
            tau = [t0]
            for s in steps:
                tau.append(tau[-1] + s)
            if tau[-1] >= T:
                continue
            J = b0[t0] + bend[tau[-1]] + sum(C[j, tau[j]] for j in range(n)) - sum(log_step[s - 1] for s in steps)
            if math.isfinite(float(J)):
                out.append((tau, float(J)))
    return out


def _random_problem(K, N, T, S=3, dtype=F64, seed=0):
    g = torch.Generator().manual_seed(seed)
    C = torch.rand(K, N, T, generator=g, dtype=F64) * 3
    d = torch.rand(K, S, generator=g, dtype=F64) + 0.2
    log_step = torch.log(d / d.sum(-1, keepdim=True))
    shortest = min(N, max(1, N - 2, math.ceil((T - 1) / S) + 1))  # a fixed end stays reachable
    lengths = torch.randint(shortest, N + 1, (K,), generator=g)
    lengths[0] = N
    return C.to(dtype), log_step.to(dtype), lengths


def _hmm_forward_backward(C, log_step, n, b0, bend):
    """Explicit HMM on hidden state t: pi(t) = exp(-b0), A[t, t+s] = d_s, emission
    exp(-C[j, t]), end weight exp(-bend). Returns (Z, posterior (n, T), expected steps (S,))."""
    T, S = C.shape[1], log_step.shape[-1]
    A = torch.zeros(T, T, dtype=F64)
    for s in range(1, S + 1):
        A += torch.diag(torch.full((T - s,), math.exp(float(log_step[s - 1])), dtype=F64), s)
    e = torch.exp(-C[:n])
    alpha = [torch.exp(-b0) * e[0]]
    for j in range(1, n):
        alpha.append((alpha[-1] @ A) * e[j])
    omega = torch.exp(-bend)
    beta = [omega]
    for j in range(n - 2, -1, -1):
        beta.insert(0, A @ (e[j + 1] * beta[0]))
    Z = (alpha[-1] * omega).sum()
    post = torch.stack([a * b for a, b in zip(alpha, beta)]) / Z
    steps = torch.zeros(S, dtype=F64)
    for j in range(1, n):
        xi = alpha[j - 1][:, None] * A * (e[j] * beta[j])[None, :] / Z  # P(tau_{j-1} = t, tau_j = t')
        for s in range(1, S + 1):
            steps[s - 1] += torch.diagonal(xi, s).sum()
    return Z, post, steps


def _naive_soft(C, log_step, lengths, gamma, b0, bend):
    """Soft-DP cell by cell with autograd through everything (the reference gradient)."""
    K, N, T = C.shape
    S = log_step.shape[-1]
    vals = []
    for k in range(K):
        rows = [[C[k, 0, t] + b0[k, t] for t in range(T)]]
        for j in range(1, int(lengths[k])):
            row = []
            for t in range(T):
                a = [rows[-1][t - s] - log_step[k, s - 1] for s in range(1, S + 1) if t - s >= 0]
                a = [x for x in a if torch.isfinite(x)]  # unreachable predecessors drop out
                if not a:
                    row.append(C.new_tensor(math.inf))
                    continue
                row.append(C[k, j, t] - gamma * torch.logsumexp(-torch.stack(a) / gamma, 0))
            rows.append(row)
        last = torch.stack(rows[-1]) + bend[k]
        vals.append(-gamma * torch.logsumexp(-last / gamma, 0))
    return torch.stack(vals)


# ----------------------------------------------------------------------------- hard DP


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("start,end", CONSTRAINTS)
@pytest.mark.parametrize("K,N,T", [(1, 4, 8), (4, 5, 9)])
def test_hard_equals_brute_force(backend, start, end, K, N, T):
    C, log_step, lengths = _random_problem(K, N, T, seed=K * 100 + N)
    b0, bend = _boundary(start, T, "start"), _boundary(end, T, "end")
    res = hard_align(C, log_step, lengths, start=start, end=end, backend=backend)
    assert res.tau.shape == (K, N) and res.tau.dtype == torch.long
    for k in range(K):
        n = int(lengths[k])
        paths = _paths(C[k], log_step[k], n, b0, bend)
        best_tau, best_J = min(paths, key=lambda p: p[1])
        assert res.cost[k].item() == pytest.approx(best_J, abs=1e-12)
        assert res.tau[k, :n].tolist() == best_tau
        assert (res.tau[k, n:] == -1).all()
        steps = torch.diff(torch.tensor(best_tau))
        assert res.step_counts[k].tolist() == [float((steps == s).sum()) for s in (1, 2, 3)]


@pytest.mark.parametrize("S", [1, 2, 4])
def test_hard_other_step_sets_and_backends_agree(S):
    C, log_step, _ = _random_problem(3, 5, 11, S=S, seed=S)
    lengths = torch.tensor([5, 4, 5])
    a = hard_align(C, log_step, lengths, end="fixed" if S > 2 else "free", backend="torch")
    b = hard_align(C, log_step, lengths, end="fixed" if S > 2 else "free")
    assert torch.equal(a.tau, b.tau) and torch.allclose(a.cost, b.cost, rtol=0, atol=1e-12)
    for k in range(3):
        n = int(lengths[k])
        J = min(p[1] for p in _paths(C[k], log_step[k], n, _boundary("fixed", 11, "start"), _boundary("fixed" if S > 2 else "free", 11, "end")))
        assert a.cost[k].item() == pytest.approx(J, abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_hard_padding_ignores_padded_frames_and_matches_single_demos(backend):
    C, log_step, lengths = _random_problem(4, 7, 15, seed=3)
    lengths = torch.tensor([7, 3, 5, 1])
    Cp = C.clone()
    for k in range(4):
        Cp[k, lengths[k] :] = float("nan")
    res = hard_align(Cp, log_step, lengths, backend=backend)
    for k in range(4):
        n = int(lengths[k])
        one = hard_align(C[k : k + 1, :n], log_step[k], backend=backend)
        assert torch.equal(res.tau[k, :n], one.tau[0]) and (res.tau[k, n:] == -1).all()
        assert res.cost[k].item() == pytest.approx(one.cost[0].item(), abs=1e-12)


def _banded(C, start, W):
    """BandedCost of the dense C, written independently of the library (a loop)."""
    K, N, T = C.shape
    V = torch.empty(K, N, W, dtype=C.dtype)
    for k in range(K):
        for j in range(N):
            V[k, j] = C[k, j, int(start[k, j]) : int(start[k, j]) + W]
    return BandedCost(V, start, T)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", range(4))
def test_banded_storage_equals_the_full_dp_when_the_optimum_lies_in_the_band(backend, seed):
    """Ground truth: the full DP (itself checked against brute force above). With the
    band around the full optimum the banded DP must return the same path and cost; with
    the band shifted so that the optimum may leave it, it must equal the full DP on the
    cost with +inf off the band (every stored cell counts, no other does)."""
    K, N, T = 4, 14, 30
    C, log_step, lengths = _random_problem(K, N, T, seed=seed)
    full = hard_align(C, log_step, lengths, end="fixed", backend="torch")
    g = torch.Generator().manual_seed(seed)
    band = 2 + seed
    W = 2 * band + 1
    center = full.tau.cummax(1).values
    start = (center - band + torch.randint(-1, 2, (K, N), generator=g)).clamp(0, T - W)
    inside = ((full.tau - start >= 0) & (full.tau - start < W)) | (full.tau < 0)
    Bc = _banded(C, start, W)
    res = hard_align(Bc, log_step, lengths, end="fixed", backend=backend)
    ok = inside.all(-1)
    assert ok.any()
    assert torch.equal(res.tau[ok], full.tau[ok]) and torch.allclose(res.cost[ok], full.cost[ok], atol=1e-12)
    assert (res.cost >= full.cost - 1e-12).all()  # a subset of the paths
    off = torch.full_like(C, math.inf)
    for k in range(K):
        for j in range(N):
            off[k, j, int(start[k, j]) : int(start[k, j]) + W] = C[k, j, int(start[k, j]) : int(start[k, j]) + W]
    ref = hard_align(off, log_step, lengths, end="fixed", backend="torch")
    assert torch.equal(res.tau, ref.tau) and torch.allclose(res.cost, ref.cost, atol=1e-12)
    shifted = (start + torch.randint(-3, 4, (K, N), generator=g)).clamp(0, T - W)
    try:
        dense = hard_align(_banded(C, shifted, W).dense(), log_step, lengths, end="fixed", backend="torch")
    except ValueError:  # no admissible path in that band: banded must say so too
        with pytest.raises(ValueError, match="no admissible alignment"):
            hard_align(_banded(C, shifted, W), log_step, lengths, end="fixed", backend=backend)
    else:
        got = hard_align(_banded(C, shifted, W), log_step, lengths, end="fixed", backend=backend)
        assert torch.equal(got.tau, dense.tau) and torch.allclose(got.cost, dense.cost, atol=1e-12)


def test_banded_cost_rejects_bad_storage():
    C, log_step, lengths = _random_problem(2, 5, 10)
    with pytest.raises(ValueError, match="BandedCost.start"):
        hard_align(BandedCost(C[..., :4], torch.full((2, 5), 7), 10), log_step, lengths)
    with pytest.raises(ValueError, match="BandedCost.start"):
        hard_align(BandedCost(C[..., :4], torch.zeros(2, 4, dtype=torch.long), 10), log_step, lengths)


@pytest.mark.parametrize("backend", BACKENDS)
def test_band_restricts_to_the_band_and_wide_band_changes_nothing(backend):
    K, N, T = 3, 6, 13
    C, log_step, lengths = _random_problem(K, N, T, seed=5)
    free = hard_align(C, log_step, lengths, end="fixed", backend=backend)
    wide = hard_align(C, log_step, lengths, end="fixed", band=T, backend=backend)
    assert torch.equal(free.tau, wide.tau) and torch.allclose(free.cost, wide.cost)
    center = (torch.randint(1, 3, (K, N)).cumsum(-1) + torch.randint(-2, 3, (K, N))).double()  # a plausible warp
    W = 3
    res = hard_align(C, log_step, lengths, start="free", band=W, band_center=center, backend=backend)
    for k in range(K):
        n = int(lengths[k])
        ok = [(tau, J) for tau, J in _paths(C[k], log_step[k], n, _boundary("free", T, "start"), _boundary("free", T, "end"))
              if all(abs(tau[j] - center[k, j].item()) <= W for j in range(n))]  # fmt: skip
        if not ok:
            continue
        tau, J = min(ok, key=lambda p: p[1])
        assert res.tau[k, :n].tolist() == tau and res.cost[k].item() == pytest.approx(J, abs=1e-12)


def test_tensor_boundary_costs_are_priors():
    K, N, T = 2, 4, 8
    C, log_step, lengths = _random_problem(K, N, T, seed=7)
    g = torch.Generator().manual_seed(1)
    b0 = torch.rand(K, T, generator=g, dtype=F64) * 2
    bend = torch.rand(T, generator=g, dtype=F64) * 2
    res = hard_align(C, log_step, lengths, start=b0, end=bend)
    post = soft_alignment_posterior(C, log_step, lengths, start=b0, end=bend)
    for k in range(K):
        paths = _paths(C[k], log_step[k], int(lengths[k]), b0[k], bend)
        assert res.cost[k].item() == pytest.approx(min(J for _, J in paths), abs=1e-12)
        lse = -torch.logsumexp(torch.tensor([-J for _, J in paths], dtype=F64), 0)
        assert post.value[k].item() == pytest.approx(lse.item(), abs=1e-12)


def test_infeasible_demo_is_named():
    C = torch.rand(3, 6, 10, dtype=F64)
    log_step = torch.log(torch.tensor([0.2, 0.5, 0.3], dtype=F64))
    with pytest.raises(ValueError, match=r"demo\(s\) \[1\]"):
        hard_align(C, log_step, torch.tensor([6, 2, 5]), end="fixed")  # 1 step cannot reach T-1 = 9
    with pytest.raises(ValueError, match=r"demo\(s\) \[0, 2\]"):
        soft_align(torch.rand(3, 12, 10, dtype=F64), log_step, torch.tensor([12, 10, 11]))  # N_k > T
    only_two = torch.log(torch.tensor([0.0, 1.0, 0.0], dtype=F64))  # steps of 2 only
    C = torch.rand(3, 6, 11, dtype=F64)
    with pytest.raises(ValueError, match=r"demo\(s\) \[1\]"):  # found by the DP: 4 steps of 2 miss t = 10
        hard_align(C, only_two, torch.tensor([6, 5, 6]), end="fixed")
    assert hard_align(C, only_two, torch.tensor([6, 6, 6]), end="fixed").tau[:, -1].tolist() == [10, 10, 10]


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(C=torch.rand(4, 5)),
        dict(C=torch.rand(2, 4, 5, dtype=torch.float16)),
        dict(log_step=torch.zeros(3, 3)),
        dict(log_step=torch.tensor([0.0, float("nan"), 0.0])),
        dict(lengths=torch.tensor([0, 4])),
        dict(lengths=torch.tensor([1.0, 4.0])),
        dict(start="middle"),
        dict(end=torch.zeros(4)),
        dict(band=-1),
        dict(band=2, band_center=torch.zeros(3, 4)),
        dict(backend="gpu"),
    ],
)
def test_bad_input_raises_value_error(kwargs):
    args = dict(C=torch.rand(2, 4, 9, dtype=F64), log_step=torch.log(torch.full((3,), 1 / 3, dtype=F64)), lengths=None)
    args.update(kwargs)
    C, log_step, lengths = args.pop("C"), args.pop("log_step"), args.pop("lengths")
    with pytest.raises(ValueError):
        hard_align(C, log_step, lengths, **args)
    with pytest.raises(ValueError):
        soft_align(C, log_step, lengths, **args)


# ----------------------------------------------------------------------------- soft DP


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("start,end", CONSTRAINTS)
def test_soft_gamma1_is_hmm_marginal_and_forward_backward(backend, start, end):
    K, N, T = 3, 5, 9
    C, log_step, lengths = _random_problem(K, N, T, seed=11)
    b0, bend = _boundary(start, T, "start"), _boundary(end, T, "end")
    value = soft_align(C, log_step, lengths, gamma=1.0, start=start, end=end, backend=backend)
    post = soft_alignment_posterior(C, log_step, lengths, gamma=1.0, start=start, end=end, backend=backend)
    assert torch.allclose(value, post.value, rtol=0, atol=1e-13)
    for k in range(K):
        n = int(lengths[k])
        Z, occ, steps = _hmm_forward_backward(C[k], log_step[k], n, b0, bend)
        brute = sum(math.exp(-J) for _, J in _paths(C[k], log_step[k], n, b0, bend))
        assert math.exp(-value[k].item()) == pytest.approx(brute, rel=1e-12)
        assert Z.item() == pytest.approx(brute, rel=1e-12)
        assert (post.occupancy[k, :n] - occ).abs().max().item() < 1e-10
        assert (post.occupancy[k, n:] == 0).all()
        assert (post.step_counts[k] - steps).abs().max().item() < 1e-10
        t = torch.arange(T, dtype=F64)
        assert torch.allclose(post.tau_mean[k, :n], occ @ t, atol=1e-10) and (post.tau_mean[k, n:] == -1).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_forbidden_step_has_exactly_zero_weight(backend):
    K, N, T = 2, 5, 13
    C, _, lengths = _random_problem(K, N, T, seed=53)
    C = C * 40  # large costs: weights far below exp(-100) occur
    log_step = torch.log(torch.tensor([0.5, 0.0, 0.5], dtype=F64))  # steps of 2 forbidden
    post = soft_alignment_posterior(C, log_step, lengths, gamma=0.5, backend=backend)
    assert (post.step_counts[:, 1] == 0).all()
    hard = hard_align(C, log_step, lengths, backend=backend)
    assert (hard.step_counts[:, 1] == 0).all()
    b0, bend = _boundary("fixed", T, "start"), _boundary("free", T, "end")
    for k in range(K):
        Z, occ, steps = _hmm_forward_backward(C[k] / 0.5, log_step / 0.5, int(lengths[k]), b0, bend)
        assert (post.occupancy[k, : lengths[k]] - occ).abs().max().item() < 1e-10
        assert post.value[k].item() == pytest.approx(-0.5 * math.log(Z.item()), rel=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_soft_tends_to_hard_as_gamma_goes_to_zero(backend):
    K, N, T = 3, 6, 10
    C, log_step, _ = _random_problem(K, N, T, seed=13)
    lengths = torch.tensor([6, 5, 6])
    hard = hard_align(C, log_step, lengths, end="fixed", backend=backend)
    b0, bend = _boundary("fixed", T, "start"), _boundary("fixed", T, "end")
    for k in range(K):
        paths = sorted(_paths(C[k], log_step[k], int(lengths[k]), b0, bend), key=lambda p: p[1])
        gap = paths[1][1] - paths[0][1]
        for gamma in (1.0, 0.1, gap / 40):
            v = soft_align(C[k : k + 1], log_step[k], lengths[k : k + 1], gamma=gamma, end="fixed", backend=backend)
            err = hard.cost[k].item() - v.item()
            assert -1e-12 <= err <= gamma * math.log(len(paths)) + 1e-12  # O(gamma log #paths)
        post = soft_alignment_posterior(C[k : k + 1], log_step[k], lengths[k : k + 1], gamma=gap / 40, end="fixed", backend=backend)
        n = int(lengths[k])
        onehot = torch.nn.functional.one_hot(hard.tau[k, :n], T).to(F64)
        # every other path has weight <= exp(-gap / gamma) = exp(-40) relative to the best
        assert (post.occupancy[0, :n] - onehot).abs().max().item() < len(paths) * math.exp(-40) + 1e-12
        assert torch.allclose(post.step_counts[0], hard.step_counts[k], atol=len(paths) * math.exp(-40) * N)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("K", [1, 3])
def test_soft_gradcheck_float64(backend, K):
    N, T = 4, 8
    C, log_step, lengths = _random_problem(K, N, T, seed=17 + K)
    b0 = torch.rand(K, T, dtype=F64)
    C.requires_grad_(True)
    log_step.requires_grad_(True)
    b0.requires_grad_(True)
    bend = torch.rand(T, dtype=F64, requires_grad=True)
    fast = K > 1  # the full Jacobian of the batch is checked at K = 1 (and against autograd below)
    for gamma in (1.0, 0.3):
        f = lambda C, ls, b0, bend: soft_align(C, ls, lengths, gamma=gamma, start=b0, end=bend, backend=backend)  # noqa: E731
        assert torch.autograd.gradcheck(f, (C, log_step, b0, bend), eps=1e-6, atol=1e-7, fast_mode=fast)
    f = lambda C, ls: soft_align(C, ls, lengths, gamma=0.5, end="fixed", backend=backend)  # noqa: E731
    assert torch.autograd.gradcheck(f, (C, log_step), eps=1e-6, atol=1e-7, fast_mode=fast)


@pytest.mark.parametrize("backend", BACKENDS)
def test_soft_gradient_equals_naive_autograd(backend):
    K, N, T = 3, 5, 9
    C, log_step, lengths = _random_problem(K, N, T, seed=19)
    b0 = torch.rand(K, T, dtype=F64)
    bend = torch.rand(K, T, dtype=F64)
    inputs = [x.clone().requires_grad_(True) for x in (C, log_step, b0, bend)]
    w = torch.rand(K, dtype=F64)  # a non-uniform upstream gradient
    (soft_align(inputs[0], inputs[1], lengths, gamma=0.7, start=inputs[2], end=inputs[3], backend=backend) * w).sum().backward()
    ref = [x.clone().requires_grad_(True) for x in (C, log_step, b0, bend)]
    (_naive_soft(ref[0], ref[1], lengths, 0.7, ref[2], ref[3]) * w).sum().backward()
    for a, b in zip(inputs, ref):
        assert torch.allclose(a.grad, b.grad, rtol=0, atol=1e-12)
    # and the occupancy is the gradient of the value
    post = soft_alignment_posterior(C, log_step, lengths, gamma=0.7, start=b0, end=bend, backend=backend)
    assert torch.allclose(post.occupancy * w[:, None, None], inputs[0].grad, atol=1e-12)
    assert torch.allclose(-post.step_counts * w[:, None], inputs[1].grad, atol=1e-12)


def test_soft_gradient_flows_through_broadcast_log_step_and_padding():
    K, N, T = 3, 6, 12
    C, _, lengths = _random_problem(K, N, T, seed=23)
    lengths = torch.tensor([6, 2, 4])
    log_step = torch.log(torch.tensor([0.25, 0.5, 0.25], dtype=F64)).requires_grad_(True)
    C.requires_grad_(True)
    soft_align(C, log_step, lengths).sum().backward()
    post = soft_alignment_posterior(C.detach(), log_step.detach(), lengths)
    assert torch.allclose(log_step.grad, -post.step_counts.sum(0), atol=1e-12)
    for k in range(K):
        assert (C.grad[k, lengths[k] :] == 0).all()
        assert torch.allclose(C.grad[k, : lengths[k]].sum(-1), torch.ones(int(lengths[k]), dtype=F64), atol=1e-12)


@pytest.mark.parametrize("gamma", [1.0, 0.05])
def test_kernel_and_torch_paths_agree(gamma):
    if _align_kernels.load() is None:
        pytest.skip("no C compiler")
    K, N, T = 4, 30, 50
    g = torch.Generator().manual_seed(29)
    C = torch.rand(K, N, T, generator=g, dtype=F64) * 10
    log_step = torch.log(torch.tensor([0.2, 0.5, 0.3], dtype=F64))
    lengths = torch.tensor([30, 25, 19, 30])
    center = (torch.arange(N, dtype=F64) * 1.7)[None].expand(K, N)
    for kw in (dict(), dict(end="fixed"), dict(start="free", band=6, band_center=center)):
        a = soft_alignment_posterior(C, log_step, lengths, gamma=gamma, backend="torch", **kw)
        b = soft_alignment_posterior(C, log_step, lengths, gamma=gamma, backend="kernel", **kw)
        assert torch.allclose(a.value, b.value, rtol=1e-13, atol=0)
        assert (a.occupancy - b.occupancy).abs().max() < 1e-12
        assert torch.allclose(a.step_counts, b.step_counts, atol=1e-10)
        ha = hard_align(C, log_step, lengths, backend="torch", **kw)
        hb = hard_align(C, log_step, lengths, backend="kernel", **kw)
        assert torch.equal(ha.tau, hb.tau) and torch.allclose(ha.cost, hb.cost, rtol=1e-14, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_path(backend):
    K, N, T = 3, 20, 45
    C, log_step, lengths = _random_problem(K, N, T, seed=31)
    C32, ls32 = C.float().requires_grad_(True), log_step.float()
    hard64 = hard_align(C, log_step, lengths, backend=backend)
    hard32 = hard_align(C32.detach(), ls32, lengths, backend=backend)
    assert hard32.cost.dtype == torch.float32 and torch.equal(hard32.tau, hard64.tau)
    assert torch.allclose(hard32.cost.double(), hard64.cost, rtol=1e-5)
    for gamma in (1.0, 0.1):
        v32 = soft_align(C32, ls32, lengths, gamma=gamma, backend=backend)
        v32.sum().backward()
        C64 = C.clone().requires_grad_(True)
        v64 = soft_align(C64, log_step, lengths, gamma=gamma, backend=backend)
        v64.sum().backward()
        assert v32.dtype == torch.float32 and torch.allclose(v32.double(), v64, rtol=1e-5)
        assert (C32.grad.double() - C64.grad).abs().max() < 1e-5 / gamma
        C32.grad = None


# ----------------------------------------------------------------------------- M-step for d


def test_estimate_step_probs_closed_form():
    tau = torch.tensor([[0, 1, 3, 6, 8, 9], [0, 2, 4, 5, -1, -1], [0, -1, -1, -1, -1, -1]])
    counts = torch.tensor([[2.0, 2.0, 1.0], [1.0, 2.0, 0.0], [0.0, 0.0, 0.0]], dtype=F64)
    for c in (0.0, 1.0, 0.5):
        got = estimate_step_probs(tau, pseudocount=c)
        want = torch.log((counts + c) / (counts + c).sum(-1, keepdim=True))
        want[2] = math.log(1 / 3)  # no steps: uniform
        assert torch.allclose(got, want.to(got.dtype), atol=1e-12)
        assert torch.allclose(estimate_step_probs(counts, pseudocount=c), want, atol=1e-12)
    assert torch.allclose(estimate_step_probs(tau, torch.tensor([6, 4, 1])), estimate_step_probs(tau))
    assert estimate_step_probs(tau[:1], num_steps=4).shape == (1, 4)
    with pytest.raises(ValueError, match="demo 0"):
        estimate_step_probs(tau, num_steps=2)
    with pytest.raises(ValueError):
        estimate_step_probs(-counts)


def test_estimate_step_probs_from_soft_posterior_is_mle():
    """The closed form maximises sum_s E[n_s] log d_s over the simplex (checked against
    random points of the simplex)."""
    C, log_step, lengths = _random_problem(2, 6, 14, seed=37)
    post = soft_alignment_posterior(C, log_step, lengths)
    ld = estimate_step_probs(post.step_counts, pseudocount=0.0)
    assert torch.allclose(ld.exp().sum(-1), torch.ones(2, dtype=F64))
    best = (post.step_counts * ld).sum(-1)
    other = torch.distributions.Dirichlet(torch.ones(3, dtype=F64)).sample((500, 2)).log()
    assert ((post.step_counts * other).sum(-1) <= best + 1e-12).all()


# ----------------------------------------------------------------------------- Gaussian cost


def _reference_nll(y, mean, cov):
    """-log N(y_j | mean_t, cov_t) for every (k, j, t) from torch.distributions."""
    K, N, D = y.shape
    T = mean.shape[-2]
    mean = mean.expand(K, T, D)
    cov = cov.expand(K, T, D, D)
    dist = torch.distributions.MultivariateNormal(mean[:, None], covariance_matrix=cov[:, None])  # (K, 1, T)
    return -dist.log_prob(y[:, :, None, :])


@pytest.mark.parametrize("K", [1, 3])
def test_gaussian_nll_cost_matches_torch_distributions(K):
    N, T, D = 6, 9, 4
    g = torch.Generator().manual_seed(41)
    y = torch.randn(K, N, D, generator=g, dtype=F64) * 3 + 10
    mean = torch.randn(T, D, generator=g, dtype=F64) * 3 + 10
    mean_k = torch.randn(K, T, D, generator=g, dtype=F64)
    var_d = torch.rand(D, generator=g, dtype=F64) + 0.1
    var_td = torch.rand(T, D, generator=g, dtype=F64) + 0.1
    var_ktd = torch.rand(K, T, D, generator=g, dtype=F64) + 0.1
    Aq = torch.randn(T, D, D, generator=g, dtype=F64)
    cov_t = Aq @ Aq.mT + 0.5 * torch.eye(D, dtype=F64)
    cov_kt = cov_t.expand(K, T, D, D) + torch.rand(K, 1, 1, 1, generator=g, dtype=F64) * torch.eye(D, dtype=F64)
    cases = [
        (mean, dict(), torch.eye(D, dtype=F64)),
        (mean, dict(var=var_d), torch.diag_embed(var_d)),
        (mean_k, dict(var=var_td), torch.diag_embed(var_td)),
        (mean, dict(var=var_ktd), torch.diag_embed(var_ktd)),
        (mean, dict(cov=cov_t[0]), cov_t[0]),
        (mean, dict(cov=cov_t), cov_t),
        (mean_k, dict(cov=cov_kt), cov_kt),
        (mean_k, dict(cov=cov_t), cov_t),
        (mean_k, dict(cov=cov_t[0]), cov_t[0]),
    ]
    for m, kw, cov in cases:
        got = gaussian_nll_cost(y, m, **kw)
        assert got.shape == (K, N, T)
        assert torch.allclose(got, _reference_nll(y, m, cov), rtol=1e-10, atol=1e-9)


def test_gaussian_nll_cost_masks_and_gradient():
    K, N, T, D = 2, 5, 7, 3
    g = torch.Generator().manual_seed(43)
    y = torch.randn(K, N, D, generator=g, dtype=F64)
    mean = torch.randn(T, D, generator=g, dtype=F64)
    var = torch.rand(T, D, generator=g, dtype=F64) + 0.2
    mask = torch.rand(K, N, D, generator=g) > 0.3
    lengths = torch.tensor([5, 3])
    y_nan = torch.where(mask, y, float("nan"))
    got = gaussian_nll_cost(y_nan, mean, var=var, mask=mask, lengths=lengths)
    for k in range(K):
        for j in range(N):
            for t in range(T):
                obs = mask[k, j]
                want = 0.0
                if j < lengths[k] and obs.any():
                    d = torch.distributions.Normal(mean[t, obs], var[t, obs].sqrt())
                    want = -d.log_prob(y[k, j, obs]).sum().item()
                assert got[k, j, t].item() == pytest.approx(want, abs=1e-10)
    yv = y.clone().requires_grad_(True)
    mv = mean.clone().requires_grad_(True)
    f = lambda yv, mv: gaussian_nll_cost(yv, mv, var=var, lengths=lengths)  # noqa: E731
    assert torch.autograd.gradcheck(f, (yv, mv))
    with pytest.raises(ValueError):
        gaussian_nll_cost(y, mean, cov=torch.eye(D, dtype=F64), mask=mask)
    with pytest.raises(ValueError):
        gaussian_nll_cost(y, mean[:, :2])
    with pytest.raises(ValueError):
        gaussian_nll_cost(y, mean, var=var, cov=torch.eye(D))
    with pytest.raises(ValueError):
        gaussian_nll_cost(y, mean, var=-var)
    with pytest.raises(ValueError):
        gaussian_nll_cost(y, mean, cov=-torch.eye(D, dtype=F64))


def test_alignment_recovers_a_planted_warp():
    """End to end: demos sampled from the generative model (eq. 2-3); the hard and soft
    alignments of the noisy demos recover the planted tau, d is re-estimated."""
    g = torch.Generator().manual_seed(47)
    T, D, K, N = 120, 3, 3, 50
    t = torch.arange(T, dtype=F64)
    z = torch.stack([torch.sin(t / 7), torch.cos(t / 11), torch.sin(t / 5 + 1)], -1)  # (T, D)
    d = torch.tensor([0.2, 0.5, 0.3], dtype=F64)
    steps = torch.multinomial(d, K * (N - 1), replacement=True, generator=g).view(K, N - 1) + 1
    tau = torch.cat((torch.zeros(K, 1, dtype=torch.long), steps.cumsum(-1)), -1).clamp(max=T - 1)
    lengths = torch.full((K,), N)
    y = z[tau] + 0.01 * torch.randn(K, N, D, generator=g, dtype=F64)
    C = gaussian_nll_cost(y, z, var=torch.full((D,), 0.01**2, dtype=F64))
    res = hard_align(C, torch.log(d), lengths)
    agree = (res.tau == tau).double().mean().item()
    assert agree > 0.95
    post = soft_alignment_posterior(C, torch.log(d), lengths)
    assert (post.tau_mean - tau).abs().mean().item() < 0.2
    ld = estimate_step_probs(res.tau, pseudocount=0.0)
    assert torch.allclose(ld.exp().mean(0), d, atol=0.12)


def _planted_reference(N: int, seed: int, channel: slice, lagging: bool = False):
    """An estimate of ``M = 2 (N - 1) + 1`` frames (so :func:`aligned_error` does not
    resample it) that holds timing information only in ``channel`` (smooth random
    signals; all else constant: zero position, level attitude), and the reference
    ``estimate[tau]`` at a planted ``tau`` (steps 1..3 in pairs (1, 3), (3, 1), (2, 2), so
    that ``tau`` ends at ``M - 1``); ``lagging``: all steps 1 first, then all 3, a
    path that leaves the diagonal by ``(N - 1) / 2``."""
    g = torch.Generator().manual_seed(seed)
    M = 2 * (N - 1) + 1
    t = torch.arange(M, dtype=F64)[:, None]
    est = torch.zeros(M, 13, dtype=F64)
    est[:, 6] = 1.0
    freq = 0.02 + 0.05 * torch.rand(1, 3, generator=g, dtype=F64)
    phase = 6.3 * torch.rand(1, 3, generator=g, dtype=F64)
    est[:, channel] = torch.sin(freq * t + phase) + 0.3 * torch.sin(2.7 * freq * t + 2 * phase)
    pairs = torch.tensor([[1, 3], [3, 1], [2, 2]])[torch.randint(0, 3, ((N - 1) // 2,), generator=g)].reshape(-1)
    if lagging:
        pairs = torch.tensor([1, 3]).repeat_interleave((N - 1) // 2)
    tau = torch.cat((torch.zeros(1, dtype=torch.long), pairs.cumsum(0)))
    assert int(tau[-1]) == M - 1
    return est, est[tau], tau


@pytest.mark.parametrize("channel, weights", [(slice(3, 6), {"velocity_weight_s": 1.0}), (slice(10, 13), {"rate_weight_m_s_per_rad": 2.0})])
def test_aligned_error_weights_recover_a_warp_seen_only_in_velocity_or_rates(channel, weights):
    """heli_torch.metrics.aligned_error: the velocity and rate terms of its cost find a
    planted warp that the default cost (position + attitude) cannot see."""
    from heli_torch.metrics import aligned_error

    est, ref, tau = _planted_reference(41, 3, channel)
    on = aligned_error(est, ref, position_weight=0.0, attitude_weight_m_per_rad=0.0, **weights)
    assert torch.equal(on["tau"], tau)
    assert on["rms_pos"] == 0.0 and on["rms_att_deg"] == 0.0
    blind = aligned_error(est, ref)  # all costs 0: ties, not the planted warp
    assert not torch.equal(blind["tau"], tau)
    # the cost built a few rows at a time is the same cost
    assert torch.equal(aligned_error(est, ref, position_weight=0.0, rows=3, **weights)["tau"], on["tau"])


def test_aligned_error_band_widens_until_it_holds_the_full_dp_path():
    """A band narrower than the path's excursion from the diagonal is doubled until the
    path fits: the full DP's answer, here the planted warp."""
    from heli_torch.metrics import aligned_error

    est, ref, tau = _planted_reference(41, 5, slice(3, 6), lagging=True)
    assert int((tau - 2 * torch.arange(41)).abs().max()) == 20
    w = {"position_weight": 0.0, "attitude_weight_m_per_rad": 0.0, "velocity_weight_s": 1.0}
    full = aligned_error(est, ref, **w)
    assert torch.equal(full["tau"], tau)
    for band in (0.01, 0.1, 0.5):
        assert torch.equal(aligned_error(est, ref, band=band, **w)["tau"], tau)


def test_aligned_error_rejects_bad_weights():
    from heli_torch.metrics import aligned_error

    est, ref, _ = _planted_reference(9, 0, slice(3, 6))
    with pytest.raises(ValueError, match="velocity_weight_s"):
        aligned_error(est, ref, velocity_weight_s=-1.0)
    with pytest.raises(ValueError, match="not all 0"):
        aligned_error(est, ref, position_weight=0.0, attitude_weight_m_per_rad=0.0)
    with pytest.raises(ValueError, match="band"):
        aligned_error(est, ref, band=0.0)
