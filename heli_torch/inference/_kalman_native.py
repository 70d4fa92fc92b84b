"""The loops of :func:`~.kalman.information_smoother` in one native call (CPU, float32/64).

The same equations as the torch code (read that docstring), per step a few products of
``n x n`` matrices (n ~ 37): at that size each torch op costs more in dispatch than in
flops, so the forward filter and the backward RTS pass are written in C
(``heli_torch/native/src/kalman.c``, ``kalman_impl.h``), built on first use by
:mod:`heli_torch.native` (``-O3`` for the target in force, ``-march=native`` by default)
and called through ctypes. None where it cannot run (or was measured slower than the
torch loop on this machine), and the caller runs the torch loop.

Every factor is kept as an upper triangle ``U = L^T`` and every product is written as
sums of whole rows (``C[i, :] = sum_k a_ik B[k, :]``) in SIMD vectors of the target's
register width (VL = 8 doubles with AVX-512, 4 with AVX2, 2 with SSE; rows padded to a
multiple of VL), four rows of C at a time (the triangular solves: four rows, then their
4 x 4 triangle), the sums held in registers. The compiler fuses multiply-adds (FMA), so
the rounding differs from the torch code's (~1e-15 relative at n = 37; the tests hold
them to 1e-10). Per step, with ``U_p^T U_p = P_{t|t-1}``:

    forward  W = F_{t-1} P_{t-1},   P_{t|t-1} = Q + F_{t-1} W^T (upper triangle), both over
             each row's nonzero columns of F only (exact: a skipped term is 0 b)
    float64  V = U_p^{-T},  P_{t|t-1}^{-1} = V^T V,  G_{t-1}^T = P_{t|t-1}^{-1} W
             Lambda_t = P_{t|t-1}^{-1} + J_t = U_l^T U_l,  Y = U_l^{-T},  P_t = Y^T Y
             logdet_t = 2 sum_i (log U_p[i, i] + log U_l[i, i])
    float32  G_{t-1}^T = P_{t|t-1}^{-1} W              (two triangular solves with U_p)
             S_t = I + U_p J_t U_p^T = U_s^T U_s,  X = U_s^{-T} U_p (= Ls^-1 Lp^T of the torch
             code),  P_t = X^T X,  logdet_t = 2 sum_i log U_s[i, i]
    both     v = h_t - J_t m_{t|t-1},  m_t = m_{t|t-1} + P_t v
             quad_t = -2 h_t^T m_{t|t-1} + m_{t|t-1}^T J_t m_{t|t-1} - v^T P_t v  (= |X v|^2)
    backward m^s_t = m_t + G_t (m^s_{t+1} - m_{t+1|t})
             Cov(dx_{t+1}, dx_t | y) = Y = P^s_{t+1} G_t^T
             P^s_t = P_t + G_t (P^s_{t+1} - P_{t+1|t}) G_t^T = P_t + G_t (Y - F_t P_t)  (lower)

The float64 update is the information form with explicit inverses (``log det S_t = log
det P_{t|t-1} + log det Lambda_t``, as ``S_t = U_p Lambda_t U_p^T``): its four
triangular steps cost ``n^3 / 6`` each (a triangular inverse of I, a product of two
triangles), so the gain and the update take ``2 n^3`` multiply-adds against ``3.2 n^3``
for the S form. Its rounding grows with ``cond(P_{t|t-1})`` (~1e4 in the E-step: results
within 1e-12 of the torch code's), so float32 keeps the S form, whose ``S_t >= I``.
With the E-step's transition (12 dense rows over 22 columns, 25 diagonal: the bias and
drift random walks) the prediction costs ``0.3 n^3`` instead of ``1.5 n^3``. Per step at
n = 37 on the E-step's pattern, ~3.8 n^3 in all against 6.2 n^3 before these two
(README "Kalman smoother"). Each step also prefetches the next step's n x n blocks (F,
Q, J and the three outputs it will write; backward, the three it will read), a share
after each phase, as they are out of cache.

On two threads (:func:`smoother_threads`: where the native kernels may use two), the work
that is off the filter's critical path moves to a second one. Forward, the gain
``G_{t-1}^T`` (an ``n^3`` product for float64, two triangular solves for float32) and the
stores of ``G_{t-1}^T`` and ``F P_{t-1}`` run on a worker, pipelined behind the filter
through a ring of 8 slots (``M``, the factor the gain needs, and ``W``); idle, the worker
spins for about a step, then sleeps on a condition variable until 4 more are posted.
Backward, each step's rows are cut into chunks (``Y`` and ``D`` by count, ``P^s_t``'s
lower triangle by area), two phases a step. All of it is claimed, not assigned: the
filter runs a gain itself when the ring is full, and either thread takes the next
chunk, so a worker the OS deschedules (other processes, the OpenMP threads that torch
leaves spinning after a parallel op) costs its share of the work, not a stall. Every
value is computed by the same operations in the same order as on one thread, so the
results are equal to the bit (``tests/test_kalman.py``). E-step pattern, AMD EPYC
Zen 5, quiet, wall-clock: x86-64-v2 35 -> 26 us per step, x86-64-v3 22 -> 18, native
17 -> 15 (README "Kalman smoother"). But not at every moment: on the same 2-vCPU VM, in
other minutes, two threads took 1.6-2x one thread's time (both threads slower, neither
waiting), so by default each call's count is picked from the calls' own times
(:class:`ThreadChooser`); a count that is set is used as given.

The backward pass's last form, exact as ``P_{t+1|t} G_t^T = F_t P_t``, takes one ``n^3``
product less than the first, which the torch code uses. No workspace in time beyond the outputs:
the forward pass keeps ``m_{t+1|t}`` in ``mean[t]``, ``F_t P_t`` in ``cov[t]`` and
``G_t^T`` in ``cross[t]``, which the backward pass reads just before it overwrites them. A Cholesky factorisation fails where a pivot
is not > 0 (NaN included), like LAPACK's ``potrf``; its count is returned and the loop
goes on (the outputs are then not to be trusted, as with the torch code).
"""

from __future__ import annotations

import ctypes
import math
import threading
import time

import torch
from torch import Tensor

from .. import native

_LOG_2PI = math.log(2.0 * math.pi)


def _lib():
    """The compiled library to use (``heli_torch/native/src/kalman.c``), or None: native
    code off, no compiler, or measured slower than the torch loop here."""
    return native.get("kalman")


def _probe() -> tuple[float, float]:
    """Seconds of the smoother natively and in torch at the E-step's state size (n = 37,
    T = 48, a shared Q, J of rank 17), the best of 3."""
    from .kalman import _information_smoother_torch

    args = probe_problem(48, 37, 17)
    best = [float("inf"), float("inf")]
    for _ in range(3):
        for i, f in enumerate((native_information_smoother, _information_smoother_torch)):
            t0 = time.perf_counter()
            f(*args)
            best[i] = min(best[i], time.perf_counter() - t0)
    return best[0], best[1]


def probe_problem(T: int, n: int, k: int, seed: int = 0, dtype=torch.float64):
    """A random information-form problem ``(F, c, Q, J, h, m0, P0, yy, rows)`` of the
    E-step's shape: a stable ``F``, one shared ``Q``, ``J_t = H_t^T H_t`` of rank ``k``."""
    g = torch.Generator().manual_seed(seed)
    eye = torch.eye(n, dtype=torch.float64)
    F = eye + 0.05 * torch.randn(T - 1, n, n, generator=g, dtype=torch.float64) / n**0.5
    c = 0.1 * torch.randn(T - 1, n, generator=g, dtype=torch.float64)
    Q = (0.01 * eye)[None]
    H = torch.randn(T, k, n, generator=g, dtype=torch.float64) / n**0.5
    y = torch.randn(T, k, generator=g, dtype=torch.float64)
    J, h = H.mT @ H, (H.mT @ y[..., None])[..., 0]
    out = (F, c, Q, J, h, torch.zeros(n, dtype=torch.float64), eye.clone())
    return (*(x.to(dtype) for x in out), float((y * y).sum()), T * k)


class SmootherWorkspace:
    """Output buffers for a loop of smoother calls of one size that keeps only its latest
    result (EM's E-step): two sets, used in turn, so that a result stays valid until the
    second call after it. Why: fresh outputs are fresh memory at every call, and after
    the torch work between E-steps faulting it in cost the airshow's smoother ~30 % of its
    time (README "Kalman smoother"); reused buffers are already mapped. Sizes that change
    get new buffers."""

    def __init__(self):
        self._bufs: list = [None, None]
        self._next = 0
        self.fresh = False  # whether the last take() gave new buffers (their first touch is slow)

    def take(self, h: Tensor, T: int, n: int):
        """``(mean, fmean, cov, fcov, cross)`` for ``T`` steps of ``n`` states, dtype and
        device of ``h``."""
        i = self._next
        self._next ^= 1
        b = self._bufs[i]
        self.fresh = b is None or b[0].shape != (T, n) or b[0].dtype != h.dtype or b[0].device != h.device
        if self.fresh:
            b = (h.new_empty(T, n), h.new_empty(T, n), *_outputs(h, T, n))
            self._bufs[i] = b
        return b


class ThreadChooser:
    """One or two threads for each call of the native smoother, from the calls' own
    wall-clock times per step, per problem (build target, dtype, n, T to a power of 2).

    Why: whether the second thread pays depends on where the machine runs the two
    threads, and that changes while a process runs. On the 2-vCPU development VM (AMD
    EPYC Zen 5, native build, the C harness alternating one and two threads call by
    call) two threads took 15-17 us per step against 19-20 on one in some minutes, and
    32-33 against 20 in others: then both threads ran slower (the forward pass 15 us
    per step against 11, the backward 12.6 against 5) while neither waited for the
    other more than 5 % of the call, i.e. the shared cache lines cost more, not the
    hand-offs. The threads give the same results to the bit, so the choice only moves
    the time.

    The policy: the first ``warmup`` calls of a problem run on two threads, unrecorded,
    and so does every call that writes into fresh buffers of a workspace (EM's two
    reused ones: their first touch times the page faults, not the threads). Then the other
    count is probed for ``probe`` calls in a row, and the faster kept: the fastest of
    the probe's calls against the fastest of as many calls just before it (a call's
    time only ever gains from interference, another process or a busy second core, so
    the fastest is the measure, and the same number of calls on both sides keeps the
    comparison fair). The other is probed again after ``every`` calls, then after twice
    as many each time (up to ``max_every``), and from ``every`` again once a probe
    wins. When the fastest of the last ``window`` calls in use is slower than the
    other's last probe, the other is probed at once. A count set with
    ``heli_torch.native.set_threads`` or ``HELI_TORCH_NATIVE_THREADS`` bypasses the
    chooser (:func:`smoother_threads`). One chooser per process (:data:`chooser`), its
    state behind a lock, as smoothers may run in several Python threads."""

    def __init__(self, warmup: int = 1, probe: int = 2, every: int = 8, max_every: int = 32, window: int = 3):
        if not 1 <= probe <= window:
            raise ValueError(f"ThreadChooser: expected 1 <= probe <= window, got probe={probe}, window={window}")
        self.warmup, self.probe, self.every, self.max_every, self.window = warmup, probe, every, max_every, window
        self._state: dict = {}
        self._lock = threading.Lock()

    def _get(self, key):
        s = self._state.get(key)
        if s is None:  # the first probe once `probe` calls in use are recorded
            s = self._state[key] = {"calls": 0, "choice": 2, "recent": {1: [], 2: []}, "every": self.every,
                                    "probe_at": self.warmup + self.probe, "probing": 0, "runs": {1: 0, 2: 0}}  # fmt: skip
        return s

    @staticmethod
    def _est(s, k):
        r = s["recent"][k]
        return min(r) if r else None

    def pick(self, key) -> int:
        """The thread count (1 or 2) for the next call of problem ``key``."""
        with self._lock:
            s = self._get(key)
            return 3 - s["choice"] if s["probing"] or s["calls"] == s["probe_at"] else s["choice"]

    def record(self, key, threads: int, seconds_per_step: float) -> None:
        """The wall-clock time per step of the call that :meth:`pick` gave ``threads``."""
        with self._lock:
            self._record(key, threads, seconds_per_step)

    def _record(self, key, threads: int, seconds_per_step: float) -> None:
        s = self._get(key)
        calls = s["calls"]
        s["calls"] += 1
        s["runs"][threads] += 1
        if calls < self.warmup:
            return
        choice, recent = s["choice"], s["recent"]
        if threads != choice:  # a probe's call
            if not s["probing"]:
                recent[threads] = []
                s["probing"] = self.probe
            recent[threads].append(seconds_per_step)
            s["probing"] -= 1
            if s["probing"]:
                return
            mine = recent[choice][-self.probe :]
            if not mine or min(recent[threads]) < min(mine):  # won: now the count in use
                s["choice"], s["every"] = threads, self.every
                recent[choice] = mine
            s["probe_at"] = s["calls"] + s["every"]  # the other's next probe: 8, 16, 32, 32 calls on
            s["every"] = min(2 * s["every"], self.max_every)
            return
        r = recent[choice]
        r.append(seconds_per_step)
        del r[: -self.window]
        other = self._est(s, 3 - choice)
        if other is not None and min(r) > other:
            s["probe_at"] = s["calls"]  # the count in use got slower than the other's last probe

    def report(self) -> list[dict]:
        """:meth:`summary` as JSON-ready rows (train.py's summary.json ``native``)."""
        return [{"target": k[0], "dtype": k[1], "n": k[2], "T_below": 2 ** k[3], **v} for k, v in self.summary().items()]

    def summary(self) -> dict:
        """Per problem key: the count in use, its timed calls on 1 and 2 threads, and the
        estimates (us per step: the count in use's fastest recent call, the other's
        latest probe)."""
        with self._lock:
            state = {key: {**s, "recent": {k: list(v) for k, v in s["recent"].items()}, "runs": dict(s["runs"])}
                     for key, s in self._state.items()}  # fmt: skip
        return {
            key: {"threads": s["choice"], "calls": dict(s["runs"]),
                  "us_per_step": {k: None if self._est(s, k) is None else round(self._est(s, k) * 1e6, 2) for k in (1, 2)}}
            for key, s in state.items()
        }  # fmt: skip


chooser = ThreadChooser()


def smoother_threads(key=None) -> int:
    """Threads the native smoother runs on: 1 where the native kernels may use only one
    (:func:`heli_torch.native.threads`); 2 where a count >= 2 is set
    (:func:`heli_torch.native.threads_fixed`); by default, where this process may run on
    two CPUs or more, the :data:`chooser`'s pick for problem ``key`` (2 without a key).
    The results are the same to the bit on one thread and on two."""
    if native.threads() < 2:
        return 1
    if key is None or native.threads_fixed():
        return 2
    return chooser.pick(key)


_late_worker = False  # tests: the second thread starts 2 ms late, so the filter claims its share


def native_information_smoother(F, c, Q, J, h, m0, P0, yy, rows, workspace: SmootherWorkspace | None = None):
    """``(mean, cov, cross, filtered_mean, filtered_cov, log_likelihood, ok)`` of
    :func:`~.kalman.information_smoother` (shapes checked by it), or None where the
    native code cannot run (not the CPU, mixed or other dtypes, autograd, no compiler,
    ``HELI_TORCH_NATIVE=0``)."""
    ts = (F, c, Q, J, h, m0, P0)
    dtype = h.dtype
    if dtype not in (torch.float64, torch.float32) or any(t.dtype != dtype or t.device.type != "cpu" for t in ts):
        return None
    if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
        return None
    extra = [x for x in (yy, rows) if isinstance(x, Tensor)]
    if any(x.device.type != "cpu" or x.requires_grad for x in extra):
        return None
    lib = _lib()
    if lib is None:
        return None
    T, n = h.shape
    F, c, Q, J, h, m0, P0 = (t.detach().contiguous() for t in ts)
    if workspace is not None:
        mean, fmean, cov, fcov, cross = workspace.take(h, T, n)
    else:
        mean, fmean = h.new_empty(T, n), h.new_empty(T, n)
        cov, fcov, cross = _outputs(h, T, n)
    ll2, status = ctypes.c_double(), ctypes.c_int()
    fn = lib.info_smoother_f64 if dtype == torch.float64 else lib.info_smoother_f32
    p = ctypes.c_void_p
    key = (native.target(), str(dtype).removeprefix("torch."), n, T.bit_length())
    adaptive = T > 2 and native.threads() >= 2 and not native.threads_fixed()  # (T <= 2: one thread in C)
    threads = chooser.pick(key) if adaptive else smoother_threads()
    t0 = time.perf_counter()
    fn(T, n, int(Q.shape[0] == 1), -2 if _late_worker and threads == 2 else threads,
       *(p(t.data_ptr()) for t in (F, c, Q, J, h, m0, P0, mean, cov, cross, fmean, fcov)),
       ctypes.byref(ll2), ctypes.byref(status))  # fmt: skip
    if adaptive and not (workspace is not None and workspace.fresh):  # (a first touch times the page faults)
        chooser.record(key, threads, (time.perf_counter() - t0) / T)
    fails = status.value
    if fails < 0:
        raise MemoryError("information_smoother: native workspace could not be allocated")
    yy_t = torch.as_tensor(yy, dtype=dtype)
    rows_t = torch.as_tensor(rows, dtype=dtype)
    ll = -0.5 * (yy_t + torch.tensor(ll2.value, dtype=dtype) + rows_t * _LOG_2PI)
    ok = torch.tensor(fails == 0)
    return mean, cov, cross, fmean, fcov, ll, ok


_HUGE = 2 << 20  # a transparent huge page on x86-64 / aarch64 Linux
_madvise = None


def _outputs(h: Tensor, T: int, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """``cov (T, n, n)``, ``fcov (T, n, n)``, ``cross (T-1, n, n)``: views of one fresh
    buffer which, when large, is marked ``MADV_HUGEPAGE`` before its first touch. Why:
    the outputs are fresh memory at every call (3 n^2 T values: 0.2 GB at T = 6000), and
    faulting it in 4 KB pages cost 20-27 us per step of the smoother's ~70-100 (AMD EPYC,
    x86-64-v2 build, T = 6000: 92-99 us per step with 4 KB pages, 72 with huge pages; what
    ``THP_MEM_ALLOC_ENABLE=1`` gives torch's whole allocator). Where the kernel refuses it
    (THP ``never``, not Linux), the pages are the usual ones; the values are the same."""
    nn_ = n * n
    sizes = (T * nn_, T * nn_, max(T - 1, 0) * nn_)
    buf = h.new_empty(sum(sizes))
    nbytes = buf.numel() * buf.element_size()
    if nbytes >= 2 * _HUGE:
        _advise_huge(buf.data_ptr(), nbytes)
    cov, fcov, cross = torch.split(buf, sizes)
    return cov.view(T, n, n), fcov.view(T, n, n), cross.view(max(T - 1, 0), n, n)


def _advise_huge(addr: int, nbytes: int) -> None:
    """``madvise(MADV_HUGEPAGE)`` on the whole huge pages inside ``[addr, addr + nbytes)``
    (Linux; a no-op elsewhere or on failure)."""
    global _madvise
    if _madvise is None:
        import ctypes.util
        import sys

        _madvise = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
                f = libc.madvise
                f.argtypes, f.restype = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int), ctypes.c_int
                _madvise = f
            except (OSError, AttributeError):
                _madvise = False
    if not _madvise:
        return
    start = (addr + _HUGE - 1) // _HUGE * _HUGE
    end = (addr + nbytes) // _HUGE * _HUGE
    if end > start:
        _madvise(start, end - start, 14)  # MADV_HUGEPAGE


native.register_probe("kalman", _probe)
