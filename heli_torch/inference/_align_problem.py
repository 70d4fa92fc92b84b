"""The alignment problem shared by the hard DP and soft-DTW (private): banded storage,
input checks, boundary costs, admissible rows, the kernel/torch choice.

:func:`_prepare` turns the user's arguments into a :class:`_Problem`: the cost ``C
(K, N, T)`` (or its banded values), ``log d`` per demo, start and end costs ``b0,
bend (K, T)``, and for every row ``j`` the admissible cells ``[lo_j, hi_j)``: reachable
from the start support with steps ``1..S``, able to reach the end support, inside the
optional band and the stored cells. Errors name the input and what was expected.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from . import _align_kernels

_INF = math.inf


class BandedCost(NamedTuple):
    """A cost matrix ``C (K, N, T)`` stored on a band of ``W`` cells per row::

        C[k, j, t] = values[k, j, t - start[k, j]]   for start[k, j] <= t < start[k, j] + W
                   = +inf                            elsewhere

    values: (K, N, W) float32/float64. start: (K, N) long, ``0 <= start <= T - W``.
    T: the number of hidden steps.
    """

    values: Tensor
    start: Tensor
    T: int

    def dense(self) -> Tensor:
        """The full ``(K, N, T)`` matrix (+inf off the band)."""
        K, N, W = self.values.shape
        out = self.values.new_full((K, N, self.T), _INF)
        idx = self.start[..., None] + torch.arange(W, device=self.values.device)
        return out.scatter_(-1, idx, self.values)


class _Problem(NamedTuple):
    C: Tensor  # (K, N, T), or (K, N, W) banded values when coff is given
    log_step: Tensor  # (K, S)
    b0: Tensor  # (K, T) start cost
    bend: Tensor  # (K, T) end cost
    lengths: Tensor  # (K,) long
    lo: Tensor  # (K, N) long, first admissible t of row j
    hi: Tensor  # (K, N) long, one past the last admissible t
    desc: str  # the constraints, for error messages
    coff: Tensor | None = None  # (K, N) long: banded storage, C[k, j, t] = C[k, j, t - coff[k, j]]
    T: int = 0  # hidden steps


def _desc(x) -> str:
    if isinstance(x, Tensor):
        return f"tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    return f"{type(x).__name__} {x!r}"


def _check_gamma(gamma) -> float:
    gamma = float(gamma)
    if not (gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"gamma must be finite and > 0; got {gamma}")
    return gamma


def _check_lengths(lengths, K: int, N: int, device, name: str) -> Tensor:
    if lengths is None:
        return torch.full((K,), N, dtype=torch.long, device=device)
    lengths = torch.as_tensor(lengths, device=device)
    if lengths.shape != (K,) or lengths.is_floating_point() or lengths.is_complex():
        raise ValueError(f"{name}: lengths must be an integer tensor of shape ({K},); got {_desc(lengths)}")
    lengths = lengths.long()
    if K and (int(lengths.min()) < 1 or int(lengths.max()) > N):
        raise ValueError(f"{name}: lengths must lie in 1..{N}; got {lengths.tolist()}")
    return lengths


def _frame_mask(lengths: Tensor, N: int) -> Tensor:
    """(K, N) bool, True for frames j < N_k."""
    return torch.arange(N, device=lengths.device) < lengths[:, None]


def _boundary(spec, K: int, T: int, C: Tensor, which: str, name: str) -> Tensor:
    """(K, T) start or end cost from a spec (see hard_align)."""
    if isinstance(spec, Tensor):
        cost = spec.to(device=C.device, dtype=C.dtype)
        if cost.shape not in ((T,), (K, T)):
            raise ValueError(f"{name}: {which} cost must have shape ({T},) or ({K}, {T}); got {_desc(spec)}")
        if torch.isnan(cost).any() or (cost == -_INF).any():
            raise ValueError(f"{name}: {which} cost must not contain NaN or -inf")
        return cost.expand(K, T)
    cost = torch.zeros((K, T), dtype=C.dtype, device=C.device)
    t = torch.arange(T, device=C.device)
    if isinstance(spec, str) and spec == "free":
        return cost
    if isinstance(spec, str) and spec == "fixed":
        allowed = t == (0 if which == "start" else T - 1)
    elif isinstance(spec, int) and not isinstance(spec, bool) and spec >= 1:
        allowed = t < spec if which == "start" else t >= T - spec
    else:
        raise ValueError(f"{name}: {which} must be 'fixed', 'free', an int window >= 1 or a cost tensor; got {spec!r}")
    return cost.masked_fill(~allowed, _INF)


def _support(cost: Tensor) -> tuple[Tensor, Tensor]:
    """First and last t with finite cost, (K,) each (first = T when none)."""
    T = cost.shape[-1]
    fin = torch.isfinite(cost)
    first = torch.where(fin.any(-1), fin.int().argmax(-1), T)
    last = T - 1 - fin.flip(-1).int().argmax(-1)
    return first, last


def _floor(x: Tensor) -> Tensor:
    """floor as long. (torch.floor / ceil of a small tensor can take milliseconds when
    torch runs several threads on a busy machine; truncation does not.)"""
    i = x.long()
    return i - (i > x).long()


def _prepare(C, log_step, lengths, start, end, band, band_center, name: str) -> _Problem:
    coff = None
    if isinstance(C, BandedCost):
        V, coff, T = C.values, C.start, int(C.T)
        if not isinstance(V, Tensor) or V.ndim != 3 or V.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name}: BandedCost.values must be a float32/float64 tensor (K, N_max, W); got {_desc(V)}")
        K, N, W = V.shape
        if min(K, N, W) < 1 or W > T:
            raise ValueError(f"{name}: BandedCost.values must be non-empty with W <= T = {T}; got shape {tuple(V.shape)}")
        if not isinstance(coff, Tensor) or coff.shape != (K, N) or coff.is_floating_point():
            raise ValueError(f"{name}: BandedCost.start must be an integer tensor ({K}, {N}); got {_desc(coff)}")
        coff = coff.to(device=V.device, dtype=torch.long).contiguous()
        if K and (int(coff.min()) < 0 or int(coff.max()) > T - W):
            raise ValueError(f"{name}: BandedCost.start must lie in 0..T-W = {T - W}; got {int(coff.min())}..{int(coff.max())}")
        C = V
    else:
        if not isinstance(C, Tensor) or C.ndim != 3 or C.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name}: C must be a float32/float64 tensor (K, N_max, T); got {_desc(C)}")
        K, N, T = C.shape
        if min(K, N, T) < 1:
            raise ValueError(f"{name}: C must be non-empty; got shape {tuple(C.shape)}")
    log_step = torch.as_tensor(log_step, dtype=C.dtype, device=C.device)
    if log_step.ndim == 1:
        log_step = log_step.expand(K, -1)
    if log_step.ndim != 2 or log_step.shape[0] != K or not 1 <= log_step.shape[1] <= 127:
        raise ValueError(f"{name}: log_step must be (S,) or ({K}, S) with 1 <= S <= 127; got {_desc(log_step)}")
    if torch.isnan(log_step).any() or (log_step == _INF).any():
        raise ValueError(f"{name}: log_step must not contain NaN or +inf")
    S = log_step.shape[1]
    lengths = _check_lengths(lengths, K, N, C.device, name)
    b0 = _boundary(start, K, T, C, "start", name)
    bend = _boundary(end, K, T, C, "end", name)

    # Admissible rows: reachable from the start support with steps 1..S, able to reach
    # the end support, inside the band. A superset of the cells of finite R is enough.
    j = torch.arange(N, device=C.device)[None, :]
    n = lengths[:, None]
    a0, e0 = _support(b0.detach())
    a1, e1 = _support(bend.detach())
    lo = torch.maximum(a0[:, None] + j, a1[:, None] - (n - 1 - j) * S)
    hi = torch.minimum(e0[:, None] + j * S, e1[:, None] - (n - 1 - j)) + 1
    if band is not None:
        if isinstance(band, bool) or not isinstance(band, int) or band < 0:
            raise ValueError(f"{name}: band must be an int >= 0 (half-width in hidden steps); got {band!r}")
        if band_center is None:
            center = j * ((T - 1) / (n - 1).clamp_min(1).to(torch.float64))
        else:
            if not isinstance(band_center, Tensor) or band_center.shape != (K, N):
                raise ValueError(f"{name}: band_center must be a ({K}, {N}) tensor; got {_desc(band_center)}")
            center = band_center.to(device=C.device, dtype=torch.float64)
        lo = torch.maximum(lo, -_floor(band - center))  # ceil(center - band)
        hi = torch.minimum(hi, _floor(center + band) + 1)
    elif band_center is not None:
        raise ValueError(f"{name}: band_center given without band")
    if coff is not None:  # only the stored cells
        lo = torch.maximum(lo, coff)
        hi = torch.minimum(hi, coff + C.shape[-1])
    rows = j < n
    lo = torch.where(rows, lo.clamp(0, T), 0)
    hi = torch.where(rows, hi.clamp(0, T), 0)
    spec = lambda v: "tensor" if isinstance(v, Tensor) else repr(v)  # noqa: E731
    desc = f"T = {T} hidden steps, steps 1..{S}, start={spec(start)}, end={spec(end)}, band={band}"
    if coff is not None:
        desc += f", banded storage of {C.shape[-1]} cells per row"
    prob = _Problem(C, log_step, b0, bend, lengths, lo.contiguous(), hi.contiguous(), desc, coff, T)
    empty = (rows & (hi <= lo)).any(-1)
    if empty.any():
        _raise_infeasible(empty, prob, name)
    return prob


def _raise_infeasible(bad: Tensor, prob: _Problem, name: str):
    ks = bad.nonzero().flatten().tolist()
    raise ValueError(
        f"{name}: demo(s) {ks} (N_k = {prob.lengths[bad].tolist()}) have no admissible alignment with {prob.desc} "
        f"(e.g. N_k > T, a fixed end beyond (N_k - 1) * S steps, forbidden steps or infinite costs)"
    )


def _check_feasible(cost: Tensor, prob: _Problem, name: str) -> None:
    if torch.isnan(cost).any():
        ks = torch.isnan(cost).nonzero().flatten().tolist()
        raise ValueError(f"{name}: the cost of demo(s) {ks} is NaN: C or the boundary costs contain NaN")
    bad = torch.isinf(cost)
    if bad.any():
        _raise_infeasible(bad.to(prob.lengths.device), prob, name)


def _step_counts(tau: Tensor, lengths: Tensor, S: int) -> Tensor:
    """(K, S) long, number of steps tau_j - tau_{j-1} = s within each demo."""
    diff = tau[:, 1:] - tau[:, :-1]
    valid = _frame_mask(lengths, tau.shape[1])[:, 1:]
    s = torch.arange(1, S + 1, device=tau.device)
    return ((diff[..., None] == s) & valid[..., None]).sum(1)


def _use_kernel(C: Tensor, backend: str) -> bool:
    if backend not in ("auto", "kernel", "torch"):
        raise ValueError(f"backend must be 'auto', 'kernel' or 'torch'; got {backend!r}")
    if backend == "torch":
        return False
    ok = C.device.type == "cpu" and _align_kernels.load() is not None
    if backend == "kernel" and not ok:
        raise ValueError("backend='kernel' needs CPU tensors and a working C compiler (see heli_torch.inference._align_kernels)")
    return ok


def _masked_cost(prob: _Problem) -> Tensor:
    """C with +inf outside the admissible rows [lo, hi) (and on padded frames)."""
    T = prob.C.shape[-1]
    t = torch.arange(T, device=prob.C.device)
    inside = (t >= prob.lo[..., None]) & (t < prob.hi[..., None])
    return prob.C.detach().masked_fill(~inside, _INF)


def _shifted(Rpad: Tensor, S: int, T: int, nl: Tensor) -> Tensor:
    """(K, S, T) candidates ``R[j-1, t-s] - log d_s`` from a left-padded row (K, S+T...)."""
    return torch.stack([Rpad[:, S - s : S - s + T] + nl[:, s - 1, None] for s in range(1, S + 1)], dim=1)
