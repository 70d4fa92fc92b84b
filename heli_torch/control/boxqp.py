"""Small box-constrained QPs, batched: the control step of control-limited DDP.

Solves, per batch element,

    min_x  1/2 x^T H x + g^T x    s.t.  lower <= x <= upper        (H positive definite)

and returns the minimiser with its *free* set (the coordinates not held at a bound by
an outward gradient). Tassa, Mansard & Todorov (2014), "Control-limited differential
dynamic programming", use the free set to form the feedback gains on the free
subspace only (the clamped rows of K are zero).

Two exact methods:

- ``"newton"``: the paper's projected Newton method (Tassa's ``boxQP``): Newton steps
  on the free subspace, projection onto the box, Armijo backtracking; per-element
  convergence masks, all step sizes of the backtracking tried in one batched call.
- ``"enumerate"``: for few controls (m <= 5, the helicopter has 4), every one of the
  3^m active-set patterns (each coordinate at its lower bound, free, or at its upper
  bound) is solved in one batched linear solve, and the feasible candidate of least
  objective is the minimiser (H > 0: the box QP's unique minimiser solves the
  equality-constrained QP of its own active set, and every feasible candidate is
  feasible for the box QP). Deviation from Tassa et al.: a fixed, small number of
  batched tensor ops instead of an iteration, which is what makes it fast in torch.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["BoxQPResult", "box_qp", "masked_system"]


class BoxQPResult(NamedTuple):
    """``x (B, m)`` the minimiser; ``free (B, m)`` bool, the free set."""

    x: Tensor
    free: Tensor


def masked_system(H: Tensor, free: Tensor) -> Tensor:
    """``H_ff`` padded with identity on the clamped coordinates: ``F H F + (I - F)``,
    ``F = diag(free)``; solving it with a right side that is zero on the clamped rows
    gives ``H_ff^{-1}`` on the free rows and zero elsewhere. ``(..., m, m)``."""
    f = free.to(H.dtype)
    return H * (f[..., :, None] * f[..., None, :]) + torch.diag_embed(1.0 - f)


def _objective(H: Tensor, g: Tensor, x: Tensor) -> Tensor:
    """``1/2 x^T H x + g^T x`` for ``H (B, m, m)`` and ``x (B, m)`` or ``(B, k, m)``."""
    return (x * (0.5 * _hx(H, x) + g)).sum(-1)


def _hx(H: Tensor, x: Tensor) -> Tensor:
    """``H x`` for ``H (B, m, m)`` and ``x (B, m)``, or row-wise for ``x (B, k, m)``."""
    return (H @ x[..., None])[..., 0] if x.ndim == 2 else x @ H.mT


_PATTERNS: dict[tuple[int, torch.dtype, torch.device], tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] = {}


def _patterns(m: int, dtype: torch.dtype, device: torch.device):
    key = (m, dtype, device)
    if key not in _PATTERNS:
        pat = torch.tensor(list(itertools.product((-1, 0, 1), repeat=m)), device=device)  # (P, m)
        f = (pat == 0).to(dtype)
        _PATTERNS[key] = (pat < 0, pat > 0, f, f[:, :, None] * f[:, None, :], torch.diag_embed(1.0 - f))
    return _PATTERNS[key]


def _enumerate(H: Tensor, g: Tensor, lower: Tensor, upper: Tensor, tol: float) -> BoxQPResult:
    at_lo, at_hi, f, ff, fixed_eye = _patterns(H.shape[-1], H.dtype, H.device)
    lo, hi = lower[:, None], upper[:, None]  # (B, 1, m)
    c = torch.where(at_lo, lo, torch.where(at_hi, hi, torch.zeros_like(lo)))  # (B, P, m) values held
    finite = torch.isfinite(c).all(-1)
    c = torch.where(torch.isfinite(c), c, torch.zeros_like(c))
    M = H[:, None] * ff + fixed_eye  # (B, P, m, m)
    rhs = -f * (g[:, None] + c @ H.mT) + (1.0 - f) * c
    x = torch.linalg.solve_ex(M, rhs)[0]
    scale = tol * (1.0 + torch.maximum(lo.abs().nan_to_num(posinf=0.0), hi.abs().nan_to_num(posinf=0.0)))
    feasible = finite & ((x >= lo - scale) & (x <= hi + scale)).all(-1)
    obj = torch.where(feasible, _objective(H, g[:, None], x), torch.full_like(x[..., 0], torch.inf))
    best = obj.argmin(-1)  # (B,)
    xb = torch.take_along_dim(x, best[:, None, None], dim=1)[:, 0]
    return BoxQPResult(torch.minimum(torch.maximum(xb, lower), upper), f[best] > 0.5)


def _newton(
    H: Tensor,
    g: Tensor,
    lower: Tensor,
    upper: Tensor,
    x0: Tensor | None,
    max_iter: int,
    tol: float,
    armijo: float = 0.1,
    step_dec: float = 0.6,
    n_steps: int = 30,
) -> BoxQPResult:
    x = torch.zeros_like(g) if x0 is None else x0
    x = torch.minimum(torch.maximum(x, lower), upper)
    steps = step_dec ** torch.arange(n_steps, dtype=H.dtype, device=H.device)  # (S,)
    done = torch.zeros(g.shape[0], dtype=torch.bool, device=g.device)
    value = _objective(H, g, x)
    for _ in range(max_iter):
        grad = g + _hx(H, x)
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        fl = free.to(H.dtype)
        # Newton target on the free subspace with the clamped coordinates held
        grad_c = g + _hx(H, x * (1.0 - fl))
        target = torch.linalg.solve_ex(masked_system(H, free), -fl * grad_c)[0]
        search = fl * (target - x)
        sdotg = (search * grad).sum(-1)
        gnorm = (fl * grad).norm(dim=-1)
        done = done | (gnorm < tol) | (~free).all(-1) | (sdotg >= 0)
        if bool(done.all()):
            break
        # projected Armijo backtracking, every step size at once
        xc = torch.minimum(torch.maximum(x[:, None] + steps[:, None] * search[:, None], lower[:, None]), upper[:, None])
        vc = _objective(H, g[:, None], xc)  # (B, S)
        ok = (vc - value[:, None]) / (steps * sdotg[:, None]) >= armijo
        found = ok.any(-1)
        first = ok.to(torch.int8).argmax(-1)
        xn = torch.take_along_dim(xc, first[:, None, None], dim=1)[:, 0]
        vn = torch.take_along_dim(vc, first[:, None], dim=1)[:, 0]
        upd = ~done & found
        small = (value - vn).abs() < tol * (1.0 + value.abs())
        x = torch.where(upd[:, None], xn, x)
        value = torch.where(upd, vn, value)
        done = done | ~found | (upd & small)
    grad = g + _hx(H, x)
    clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
    return BoxQPResult(x, ~clamped)


def box_qp(
    H: Tensor,
    g: Tensor,
    lower: Tensor,
    upper: Tensor,
    x0: Tensor | None = None,
    method: str = "auto",
    max_iter: int = 100,
    tol: float | None = None,
) -> BoxQPResult:
    """Minimise ``1/2 x^T H x + g^T x`` over ``lower <= x <= upper`` (see the module doc).

    Args:
        H: ``(B, m, m)`` symmetric positive definite.
        g: ``(B, m)``.
        lower, upper: ``(B, m)`` bounds (``-inf`` / ``inf`` allowed), ``lower <= upper``.
        x0: ``(B, m)`` warm start for ``"newton"``.
        method: ``"enumerate"``, ``"newton"`` or ``"auto"`` (enumerate when m <= 5).
        max_iter: Newton iterations.
        tol: feasibility / gradient tolerance (default ``sqrt(eps)``-scaled for the dtype).

    Returns:
        :class:`BoxQPResult`.
    """
    if H.ndim != 3 or H.shape[-1] != H.shape[-2] or g.shape != H.shape[:-1]:
        raise ValueError(f"H must be (B, m, m) and g (B, m); got {tuple(H.shape)} and {tuple(g.shape)}")
    lower = torch.as_tensor(lower, dtype=g.dtype, device=g.device).expand_as(g)
    upper = torch.as_tensor(upper, dtype=g.dtype, device=g.device).expand_as(g)
    if tol is None:
        tol = 1e-2 * torch.finfo(g.dtype).eps ** 0.5
    if method == "auto":
        method = "enumerate" if H.shape[-1] <= 5 else "newton"
    if method == "enumerate":
        return _enumerate(H, g, lower, upper, tol)
    if method == "newton":
        return _newton(H, g, lower, upper, x0, max_iter, tol)
    raise ValueError(f"method must be 'auto', 'enumerate' or 'newton', got {method!r}")
