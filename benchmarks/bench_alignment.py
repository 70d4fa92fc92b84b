"""Benchmark: time alignment of demos to a hidden trajectory, ours vs the peers.

Hard alignment (cost matrix + DP + backtracking): heli_torch ``gaussian_nll_cost`` +
``hard_align`` vs torchdtw (``torch.cdist`` + C++ ``dtw_path``) and dtaidistance (C
DTW: cost only, and full matrix + path). Soft alignment (forward + backward to the
observations): ``gaussian_nll_cost`` + ``soft_align`` + ``backward`` vs pysdtw (numba,
CPU) and tslearn's ``soft_dtw`` (value only). Times are the best of ``--repeat`` runs in
this process; "ns/cell" divides by the full grid ``sum_k N_k x T`` for every
implementation (ours skips cells no alignment reaches and, with a band, cells outside
it: the "visited" column says how many it computed).

Sizes: flip (5 demos x 500 frames x 1000 hidden steps x 13 features) and airshow
(5 x 6000 x 12000 x 13). Run::

    .venv/bin/python benchmarks/bench_alignment.py                # both sizes
    .venv/bin/python benchmarks/bench_alignment.py --sizes flip   # quick (~1 min)

Rows ``[x86-64-v2]``, ``[x86-64-v3]``, ``[native]``: our kernel built for that target
(``--targets``), timed in the same run; the rows marked * run what trajectory learning
runs (the target in force, the dispatcher's pick).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch import native
from heli_torch.inference import _align_kernels
from heli_torch.inference.alignment import _prepare, gaussian_nll_cost, hard_align, soft_align

SIZES = {"flip": (5, 500, 1000, 13), "airshow": (5, 6000, 12000, 13)}
D_STEP = (0.25, 0.5, 0.25)


def make_data(K, N, T, D, seed=0, dtype=torch.float64):
    """Hidden trajectory z (T, D), demos y (K, N, D) = z[tau] + noise with steps ~ d."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(T, dtype=torch.float64)[:, None]
    freq = torch.rand(1, D, generator=g, dtype=torch.float64) * 0.05 + 0.01
    z = torch.sin(t * freq + torch.rand(1, D, generator=g, dtype=torch.float64) * 6) * 3
    steps = torch.multinomial(torch.tensor(D_STEP), K * (N - 1), replacement=True, generator=g).view(K, N - 1) + 1
    tau = torch.cat((torch.zeros(K, 1, dtype=torch.long), steps.cumsum(-1)), -1).clamp(max=T - 1)
    y = z[tau] + 0.3 * torch.randn(K, N, D, generator=g, dtype=torch.float64)
    var = torch.full((D,), 0.3**2, dtype=torch.float64)
    return y.to(dtype), z.to(dtype), var.to(dtype), tau


def best_time(fn, repeat):
    """(cpu seconds, wall seconds) of the run with the least CPU time. CPU time of this
    process (all its threads) is the measure: on a shared machine wall time mostly
    measures the other tenants."""
    best = (math.inf, math.inf)
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        best = min(best, (time.process_time() - c0, time.perf_counter() - t0))
    return best


def visited_cells(C, log_step, lengths, **kw):
    prob = _prepare(C, log_step, lengths, kw.get("start", "fixed"), kw.get("end", "free"), kw.get("band"), kw.get("band_center"), "bench")
    return int((prob.hi - prob.lo).clamp_min(0).sum())


class Table:
    def __init__(self):
        self.rows = []
        self.refs = {}

    def add(self, size, task, impl, times, cells, visited=None, note="", ref=False):
        """times: (cpu, wall) seconds; ref: this row is ours, the one the peers of
        (size, task) are compared with."""
        seconds, wall = times
        self.rows.append((size, task, impl, seconds, cells, visited, note, wall))
        if ref:
            self.refs[(size, task)] = seconds / cells
        print(f"  {task:<5} {impl:<44} {seconds * 1e3:10.1f} ms cpu {wall * 1e3:10.1f} ms wall {seconds / cells * 1e9:7.2f} ns/cell  {note}", flush=True)

    def print(self):
        print("\n" + "=" * 118)
        print(f"{'size':<8} {'task':<5} {'implementation':<44} {'cpu ms':>10} {'wall ms':>10} {'ns/cell':>8} {'visited':>8} {'ours/peer':>10}  note")
        for size, task, impl, s, cells, vis, note, wall in self.rows:
            ref = self.refs.get((size, task))
            ratio = f"{ref / (s / cells):10.2f}" if ref is not None and not impl.startswith("ours") else " " * 10
            v = f"{vis / cells:7.0%}" if vis is not None else "   100%"
            print(f"{size:<8} {task:<5} {impl:<44} {s * 1e3:10.1f} {wall * 1e3:10.1f} {s / cells * 1e9:8.2f} {v:>8} {ratio}  {note}")
        print("ns/cell: CPU ns per grid cell. ours/peer = ns/cell of the row marked * / the peer's: < 1 means ours is faster.")


def bench_size(name, K, N, T, D, repeat, table, soft_demos, peers, band, targets=()):
    print(f"\n[{name}] K={K} N={N} T={T} D={D}, float64, torch threads={torch.get_num_threads()}", flush=True)
    y, z, var, tau = make_data(K, N, T, D, seed=1)
    lengths = torch.full((K,), N)
    log_step = torch.log(torch.tensor(D_STEP, dtype=torch.float64))
    cells = K * N * T

    # ---------------------------------------------------------------- hard
    C = gaussian_nll_cost(y, z, var=var)
    vis = visited_cells(C, log_step, lengths)
    t_cost = best_time(lambda: gaussian_nll_cost(y, z, var=var), repeat)
    table.add(name, "hard", "ours: cost matrix only (gaussian_nll_cost)", t_cost, cells)
    t_dp = best_time(lambda: hard_align(C, log_step, lengths), repeat)
    table.add(name, "hard", "ours: DP + backtrack only (kernel)", t_dp, cells, vis)
    t_ours = best_time(lambda: hard_align(gaussian_nll_cost(y, z, var=var), log_step, lengths), repeat)
    table.add(name, "hard", "ours*: cost + DP + path (kernel)", t_ours, cells, vis, ref=True)
    for tgt in targets:  # the kernel built for each target, in this run
        with native.override(target=tgt, mode="on"):
            t_tgt = best_time(lambda: hard_align(gaussian_nll_cost(y, z, var=var), log_step, lengths, backend="kernel"), repeat)
        table.add(name, "hard", f"ours: cost + DP + path [{tgt}]", t_tgt, cells, vis)
    res = hard_align(C, log_step, lengths)
    print(f"        (mean |tau - planted tau| = {(res.tau - tau).abs().double().mean().item():.2f} hidden steps)")
    if band:
        center = (tau + torch.randint(-5, 6, tau.shape)).double()
        vb = visited_cells(C, log_step, lengths, band=band, band_center=center)
        t_band = best_time(lambda: hard_align(gaussian_nll_cost(y, z, var=var), log_step, lengths, band=band, band_center=center), repeat)
        table.add(name, "hard", f"ours: cost + DP + path, band +-{band} (kernel)", t_band, cells, vb, f"{t_band[0] / vb * 1e9:.2f} ns/visited")
    reps_torch = 1 if name == "airshow" else repeat
    t_torch = best_time(lambda: hard_align(gaussian_nll_cost(y, z, var=var), log_step, lengths, backend="torch"), reps_torch)
    table.add(name, "hard", "ours: cost + DP + path (torch backend)", t_torch, cells, vis)
    del C, res

    if "torchdtw" in peers:
        import torchdtw

        def run_torchdtw():
            for k in range(K):
                torchdtw.dtw_path(torch.cdist(y[k], z))

        table.add(name, "hard", "torchdtw: cdist + dtw_path (C++)", best_time(run_torchdtw, repeat), cells)
        Dk = [torch.cdist(y[k], z) for k in range(K)]
        table.add(name, "hard", "torchdtw: dtw_path only", best_time(lambda: [torchdtw.dtw_path(d) for d in Dk], repeat), cells)
        del Dk
    if "dtaidistance" in peers:
        from dtaidistance import dtw, dtw_ndim

        yn, zn = y.numpy(), z.numpy()
        table.add(name, "hard", "dtaidistance: distance_fast (C, cost only)",
                  best_time(lambda: [dtw_ndim.distance_fast(yn[k], zn) for k in range(K)], repeat), cells)  # fmt: skip
        if name == "flip":

            def run_dtai_path():
                for k in range(K):
                    _, paths = dtw_ndim.warping_paths_fast(yn[k], zn)
                    dtw.best_path(paths)

            table.add(name, "hard", "dtaidistance: warping_paths_fast + best_path", best_time(run_dtai_path, repeat), cells)

    # ---------------------------------------------------------------- soft
    Ks = min(K, soft_demos)
    ys, cells_s = y[:Ks], Ks * N * T
    ls = lengths[:Ks]
    note = f"{Ks} demo(s)" if Ks < K else ""

    def ours_soft(**kw):
        yy = ys.clone().requires_grad_(True)
        soft_align(gaussian_nll_cost(yy, z, var=var), log_step, ls, gamma=1.0, **kw).sum().backward()

    vis_s = visited_cells(torch.empty(Ks, N, T, dtype=torch.float64), log_step, ls)
    table.add(name, "soft", "ours*: cost + soft_align fwd+bwd (kernel)", best_time(ours_soft, repeat), cells_s, vis_s, note, ref=True)
    for tgt in targets:
        with native.override(target=tgt, mode="on"):
            t_tgt = best_time(lambda: ours_soft(backend="kernel"), repeat)
        table.add(name, "soft", f"ours: cost + soft fwd+bwd [{tgt}]", t_tgt, cells_s, vis_s, note)
    with torch.no_grad():
        Cs = gaussian_nll_cost(ys, z, var=var)
        table.add(name, "soft", "ours: soft_align forward only (kernel)", best_time(lambda: soft_align(Cs, log_step, ls), repeat), cells_s, vis_s, note)
        del Cs
    if band:
        center = (tau[:Ks] + torch.randint(-5, 6, tau[:Ks].shape)).double()
        vb = visited_cells(torch.empty(Ks, N, T, dtype=torch.float64), log_step, ls, band=band, band_center=center)
        t_band = best_time(lambda: ours_soft(band=band, band_center=center), repeat)
        table.add(name, "soft", f"ours: cost + soft fwd+bwd, band +-{band} (kernel)", t_band, cells_s, vb, f"{t_band[0] / vb * 1e9:.2f} ns/visited {note}")
    if name == "flip":
        table.add(name, "soft", "ours: cost + soft fwd+bwd (torch backend)", best_time(lambda: ours_soft(backend="torch"), 1), cells_s, vis_s, note)
    if "pysdtw" in peers:
        import pysdtw

        sdtw = pysdtw.SoftDTW(gamma=1.0, use_cuda=False)
        sdtw(torch.rand(1, 5, D, dtype=torch.float64, requires_grad=True), torch.rand(1, 7, D, dtype=torch.float64)).sum().backward()  # JIT

        def run_pysdtw():
            yy = ys.clone().requires_grad_(True)
            sdtw(yy, z.expand(Ks, T, D)).sum().backward()

        table.add(name, "soft", "pysdtw: fwd+bwd (numba, CPU)", best_time(run_pysdtw, 1 if name == "airshow" else repeat), cells_s, None, note)
    if "tslearn" in peers:
        from tslearn.metrics import soft_dtw

        yn, zn = ys.numpy(), z.numpy()
        soft_dtw(yn[0, :5], zn[:7], gamma=1.0)  # JIT
        table.add(name, "soft", "tslearn: soft_dtw value only (numba)",
                  best_time(lambda: [soft_dtw(yn[k], zn, gamma=1.0) for k in range(Ks)], 1 if name == "airshow" else repeat), cells_s, None, note)  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["flip", "airshow"], choices=list(SIZES))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads; ours runs demos in this many threads (default 1: on a busy 2-core machine every OpenMP barrier of torch waits for a descheduled thread, which makes multi-threaded timings meaningless)")
    ap.add_argument("--airshow-soft-demos", type=int, default=2, help="demos in the airshow soft rows (memory: ~3 x 0.6 GB per demo for ours, more for pysdtw)")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--targets", nargs="*", default=None,
                    help="native build targets timed side by side (default: x86-64-v2 x86-64-v3 native on x86-64); "
                         "the rows marked * use the one in force with the dispatcher's pick")  # fmt: skip
    args = ap.parse_args()
    targets = args.targets
    if targets is None:
        targets = ["x86-64-v2", "x86-64-v3", "native"] if platform.machine() in ("x86_64", "AMD64") else ["native"]
    if args.threads:
        torch.set_num_threads(args.threads)

    peers = []
    if not args.no_peers:
        for mod in ("torchdtw", "dtaidistance", "pysdtw", "tslearn"):
            try:
                __import__(mod)
                peers.append(mod)
            except Exception as err:  # noqa: BLE001 - a peer that fails to import is reported, not fatal
                print(f"peer {mod} unavailable: {err}")
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    print(f"CPU: {cpu}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; torch {torch.__version__}, numpy {np.__version__}")
    pick = native.choice("align")
    print(f"kernel: {'compiled' if _align_kernels.load() is not None else 'UNAVAILABLE (torch path)'} (target {native.target()}, "
          f"dispatcher picks {pick['use']}: {pick['why']}); targets timed: {', '.join(targets) or 'none'}; peers: {', '.join(peers) or 'none'}")
    table = Table()
    for name in args.sizes:
        K, N, T, D = SIZES[name]
        bench_size(name, K, N, T, D, args.repeat, table, args.airshow_soft_demos if name == "airshow" else K, peers,
                   band=50 if name == "flip" else 200, targets=targets)  # fmt: skip
    table.print()
    print(f"load average at the end {os.getloadavg()[0]:.1f} (other processes on this machine inflate all rows alike)")


if __name__ == "__main__":
    main()
