"""The torch paths on an accelerator against the CPU path, in the same run (issue 13).

    .venv/bin/python benchmarks/bench_gpu.py [--device cuda] [--dtype float32|float64] [--quick]

Four workloads, each timed on ``--device`` and on the CPU (the CPU row runs whatever
the library runs there: the native kernels where they apply, as a CPU user gets), with
the throughput of each and their ratio:

* smoother: the parallel-in-time Kalman smoother (kalman_smoother, method="parallel"),
  a batch of B problems, n = 37 tangent states (trajectory learning's size at 5 demos),
  17 observed rows per step;
* alignment: hard DP and soft-DTW on a batch of cost matrices (100 maneuvers x 5 demos
  = 500 rows of N frames against T hidden steps);
* EM: learn_trajectory on 100 maneuvers of 5 synthetic demos each. Deviation: EM is not
  batched across maneuvers (each is its own learn_trajectory call; within one, the demos
  are batched), so this row is maneuvers per second, run one after another;
* control: a batch of 256 closed-loop flights under the receding-horizon iLQR controller
  (one re-solve per step), steps per second for the whole batch.

``--quick`` shrinks every size (a smoke test that the script and the device paths run;
its numbers are not throughput figures). Without CUDA it runs the CPU rows only and
says so. Quote the card's name (printed) with any figure. Status: written for issue 13
and run here only with ``--quick`` on the CPU; it has not run on a GPU.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _time(fn, dev: torch.device, repeats: int) -> float:
    fn()  # warm-up (kernels, caches, lazy compilation)
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    _sync(dev)
    return (time.perf_counter() - t0) / repeats


def smoother_case(dev, dtype, quick):
    from heli_torch.inference.kalman import LinearGaussianSSM, kalman_smoother

    B, T, n, K = (4, 50, 37, 17) if quick else (100, 500, 37, 17)
    g = torch.Generator().manual_seed(0)
    F = torch.eye(n, dtype=torch.float64) + 0.1 * torch.randn(B, T - 1, n, n, generator=g, dtype=torch.float64) / math.sqrt(n)
    A = torch.randn(B, 1, n, n, generator=g, dtype=torch.float64)
    Q = A @ A.mT / n + 0.1 * torch.eye(n, dtype=torch.float64)
    H = torch.randn(B, T, K, n, generator=g, dtype=torch.float64)
    y = torch.randn(B, T, K, generator=g, dtype=torch.float64)
    m = LinearGaussianSSM(F, torch.zeros(B, T - 1, n, dtype=torch.float64), Q, H, torch.zeros(B, T, K, dtype=torch.float64),
                          torch.eye(K, dtype=torch.float64).expand(B, 1, K, K), torch.zeros(B, n, dtype=torch.float64),
                          torch.eye(n, dtype=torch.float64).expand(B, n, n))  # fmt: skip

    def make(d):
        md = LinearGaussianSSM(*(x.to(d, dtype) for x in m))
        yd = y.to(d, dtype)
        return lambda: kalman_smoother(md, yd, method="parallel")

    return f"smoother (parallel, B={B}, T={T}, n={n}, {K} rows)", B, "problems", make


def alignment_case(dev, dtype, quick):
    from heli_torch.inference.alignment import hard_align, soft_align

    M, N, T = (10, 60, 120) if quick else (500, 300, 600)
    C = torch.rand(M, N, T, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    log_d = torch.log(torch.tensor([0.25, 0.5, 0.25], dtype=torch.float64)).expand(M, 3)

    def make(d):
        Cd, ld = C.to(d, dtype), log_d.to(d, dtype)
        return lambda: (hard_align(Cd, ld, end="fixed"), soft_align(Cd, ld, end="fixed"))

    return f"alignment (hard + soft-DTW, {M} demos x N={N} x T={T})", M, "demos", make


def em_case(dev, dtype, quick):
    from synthetic import make_synthetic

    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference.em import learn_trajectory
    from heli_torch.inference.trajectory import TrajectoryLearningConfig

    M, dur, iters = (1, 1.0, 2) if quick else (100, 4.0, 10)
    sets = [make_synthetic(duration=dur, n_demos=5, seed=s) for s in range(min(M, 4))]

    def make(d):
        cfg = TrajectoryLearningConfig(max_iters=iters, min_iters=iters, dtype=dtype, smoother="auto")
        model = CrudeModel(dtype=dtype).to(d)
        data = [(s.state.to(d, dtype), s.action.to(d, dtype), s.lengths.to(d), 1 / s.fps) for s in sets]

        def run():
            for i in range(M):
                learn_trajectory(*data[i % len(data)], model, cfg)

        return run

    return f"EM ({M} maneuvers x 5 demos, {dur:.0f} s each, {iters} iterations; sequential over maneuvers)", M, "maneuvers", make


def control_case(dev, dtype, quick):
    from bench_control import DT, H, Q, reference

    from heli_torch.control.mpc import RecedingHorizonController
    from heli_torch.dynamics import CrudeModel

    batch, T, steps = (8, 60, 3) if quick else (256, 200, 20)
    model0 = CrudeModel()
    xr, ur = reference(model0, T)

    def make(d):
        model = CrudeModel(dtype=dtype).to(d)
        x_ref, u_ref = xr.to(d, dtype), ur.to(d, dtype)
        mpc = RecedingHorizonController(model, x_ref, u_ref, Q=Q.to(d, dtype), R=0.1, S=1.0, horizon=min(H, T - 1), iters_per_step=1,
                                       dt_control=DT)
        mpc.full_horizon_solve()
        x = x_ref[0].expand(batch, -1).clone()

        def run():
            for t in range(steps):
                u = mpc.act(x, t)
                x.copy_(model.step(x, u, DT))

        return run

    return f"control ({batch} flights batched, {steps} closed-loop steps)", batch * steps, "flight-steps", make


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--only", default="smoother,alignment,em,control")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    dev = torch.device(args.device)
    have = dev.type != "cuda" or torch.cuda.is_available()
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" and have else str(dev)
    print(f"device: {name if have else 'no CUDA device: CPU rows only'}; dtype {args.dtype}; torch {torch.__version__}"
          f"{'; --quick (smoke test, not throughput figures)' if args.quick else ''}")  # fmt: skip
    cpu = torch.device("cpu")
    reps = args.repeats or (1 if args.quick else 3)
    cases = {"smoother": smoother_case, "alignment": alignment_case, "em": em_case, "control": control_case}
    for key in args.only.split(","):
        label, units, unit_name, make = cases[key](dev, dtype, args.quick)
        t_cpu = _time(make(cpu), cpu, reps)
        line = f"{label}: CPU {units / t_cpu:.3g} {unit_name}/s ({t_cpu:.3f} s)"
        if have and dev.type != "cpu":
            t_dev = _time(make(dev), dev, reps)
            line += f"; {name} {units / t_dev:.3g} {unit_name}/s ({t_dev:.3f} s); ratio {t_cpu / t_dev:.2f}x"
        print(line, flush=True)


if __name__ == "__main__":
    main()
