"""Smoother speed at the trajectory-learning size: 37 tangent states, 17 observations.

Runs, in one process and interleaved per repeat (so that machine load hits all alike):

- ours E-step: ``information_smoother`` exactly as the E-step of trajectory learning
  calls it (one shared Q; the native dispatcher's pick for this machine: native code
  where it was measured faster than the torch loop, else the torch loop);
- ours: ``extended_smoother`` (linearised around a nominal, all t at once) with the
  parallel (associative scan) and the sequential (RTS) linear smoother, the classic
  EKF-RTS (``linearization="filter"``), and the linear smoothers alone on the
  linearised model; and ``information_smoother`` (what trajectory learning runs on the
  CPU) on the same linearised model in information form, ``J_t = H_t^T R^-1 H_t``,
  ``h_t = H_t^T R^-1 (y_t - e_t)`` (built outside the timing), both its native (C)
  loop and its torch reference loop;
- dynamax (JAX, jit-compiled, compile time excluded): its serial extended Kalman
  smoother on the same nonlinear model, and its serial and parallel linear smoothers
  on the same linearised model;
- pykalman: its (numpy) Kalman smoother on the same linearised model.

Prints CPU microseconds per time step (the fastest of at least ``--repeats`` calls and
``--min-time`` seconds per method; wall-clock beside it) and the ratio to dynamax's
extended smoother, and checks that the linear smoothers agree. ``--threads 2`` gives
every method two threads (ours: up to two, each call's pick of one or two as the
library does by default, or exactly two with ``--fixed-threads``; torch's and XLA's
intra-op pools), and the ratio is then of the wall-clock, as CPU time adds up the
threads.

The model (``--model``) is by default the E-step's: its transition has the zero pattern
of trajectory learning's augmented state (12 dense vehicle-state rows over 22 columns;
the bias and drift random walks diagonal), which the native smoother skips and the
peers, dense, do not; ``--model dense`` times a dense transition.

Usage: python benchmarks/bench_smoother.py [--T 1000 6000] [--threads 1] [--repeats 3]
       [--min-time 0.5] [--fixed-threads] [--model estep|dense] [--targets x86-64-v2 x86-64-v3 native]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path


def _parse():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=int, nargs="+", default=[1000, 6000])
    ap.add_argument("--n", type=int, default=37)
    ap.add_argument("--k", type=int, default=17)
    ap.add_argument("--model", choices=("estep", "dense"), default="estep",
                    help="the transition's zero pattern: the E-step's (12 dense rows over 22 columns, the rest "
                         "diagonal: what trajectory learning runs) or dense")  # fmt: skip
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads for torch, XLA and BLAS")
    ap.add_argument("--repeats", type=int, default=3, help="calls of every method at least")
    ap.add_argument("--fixed-threads", action="store_true",
                    help="with --threads 2: our native rows on exactly two threads, not the default pick per call")
    ap.add_argument("--min-time", type=float, default=0.5,
                    help="and more calls of a method until they add up to this many seconds (short calls are "
                         "the noisiest: a 30 ms call meets another tenant's time slice)")  # fmt: skip
    ap.add_argument("--ekf-max-T", type=int, default=1000, help="skip our per-step EKF-RTS above this T")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--no-dynamax-parallel", action="store_true",
                    help="skip dynamax's parallel linear smoother (its jit compile takes minutes)")
    ap.add_argument("--targets", nargs="*", default=None,
                    help="native build targets timed side by side (default: x86-64-v2 x86-64-v3 native on x86-64, "
                         "else native); the E-step row uses the one in force (HELI_TORCH_NATIVE_TARGET)")  # fmt: skip
    return ap.parse_args()


ARGS = _parse()
# thread settings must be in place before numpy / jax are imported
for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(var, str(ARGS.threads))
if ARGS.threads == 1:
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch import native  # noqa: E402
from heli_torch.inference.extended import extended_smoother, linearize  # noqa: E402
from heli_torch.inference.kalman import (  # noqa: E402
    _information_smoother_torch,
    information_smoother,
    kalman_smoother,
)

torch.set_num_threads(ARGS.threads)
D = torch.float64


# the E-step's transition pattern (trajectory learning's augmented state, n = 37 on the
# flip's 5 demos): 12 vehicle-state rows, each over at most the 12 states and 10 bias
# terms; the bias terms and the per-demo drifts (the other 25 rows) are random walks, so
# their rows are diagonal
ESTEP_DENSE_ROWS, ESTEP_DENSE_COLS = 12, 22


def problem(T: int, n: int, k: int, seed: int = 0, model: str = "estep"):
    """A stable mildly nonlinear model f(x) = A x + 0.05 sin(x), h(x) = H x; ``model``
    ``"estep"``: A with the E-step's zero pattern (above; its Jacobian keeps it),
    ``"dense"``: A dense."""
    g = np.random.default_rng(seed)
    A = np.eye(n) + 0.05 * g.standard_normal((n, n)) / np.sqrt(n)
    if model == "estep":
        if n < ESTEP_DENSE_COLS:
            raise SystemExit(f"--model estep needs --n >= {ESTEP_DENSE_COLS} (got {n}); use --model dense")
        mask = np.eye(n, dtype=bool)
        mask[:ESTEP_DENSE_ROWS, :ESTEP_DENSE_COLS] = True
        A = np.where(mask, A, 0.0)
    A /= max(1.0, np.abs(np.linalg.eigvals(A)).max() / 0.995)
    H = g.standard_normal((k, n)) / np.sqrt(n)
    Q = 0.01 * np.eye(n)
    R = 0.1 * np.eye(k)
    x = np.zeros(n)
    ys = []
    for _ in range(T):
        ys.append(H @ x + np.sqrt(0.1) * g.standard_normal(k))
        x = A @ x + 0.05 * np.sin(x) + 0.1 * g.standard_normal(n)
    return A, H, Q, R, np.stack(ys)


def torch_fns(A, H):
    At, Ht = torch.tensor(A, dtype=D), torch.tensor(H, dtype=D)
    f = lambda x, t: x @ At.T + 0.05 * torch.sin(x)  # noqa: E731
    h = lambda x, t: x @ Ht.T  # noqa: E731
    return f, h


def timed(fn, sync=lambda r: r):
    """(CPU seconds of this process, wall seconds, result): CPU time is the measure, as
    on a shared machine wall time mostly measures the other tenants (every peer runs on
    one thread here, so the two agree on a quiet machine)."""
    c0, t0 = time.process_time(), time.perf_counter()
    r = sync(fn())
    return time.process_time() - c0, time.perf_counter() - t0, r


SETTLE_CALLS = 12  # the most calls a native row makes for its thread pick to time both counts


def main() -> None:
    print(f"# smoother benchmark: n={ARGS.n} states, k={ARGS.k} observations, model {ARGS.model}, float64, "
          f"threads={ARGS.threads}, torch {torch.__version__}, best of >= {ARGS.repeats} calls and >= {ARGS.min_time:g} s "
          "per method")  # fmt: skip
    peers = {}
    if not ARGS.no_peers:
        try:
            import jax

            jax.config.update("jax_enable_x64", True)
            import jax.numpy as jnp
            from dynamax.linear_gaussian_ssm import inference as dlin
            from dynamax.linear_gaussian_ssm import parallel_inference as dpar
            from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_smoother

            peers["dynamax"] = (jax, jnp, dlin, dpar, ParamsNLGSSM, extended_kalman_smoother)
            print(f"# dynamax with jax {jax.__version__}")
        except ImportError as err:
            print(f"# dynamax not available ({err}); pip install dynamax 'jax[cpu]'")
        try:
            import pykalman

            peers["pykalman"] = pykalman
        except ImportError:
            print("# pykalman not available; pip install pykalman")
    targets = ARGS.targets
    if targets is None:
        targets = ["x86-64-v2", "x86-64-v3", "native"] if platform.machine() in ("x86_64", "AMD64") else ["native"]
    print(f"# CPU: {_cpu()}; load average {os.getloadavg()[0]:.1f}")
    for tgt in targets:
        lib = native.library("kalman", tgt)
        vb = lib.kalman_vector_bytes() if lib is not None else None
        print(f"# ours information native [{tgt}]: " + (f"compiled, SIMD {vb} bytes" if lib is not None else
              f"NOT AVAILABLE ({native.status()['failed'].get(('kalman', tgt), 'native code off')})"))  # fmt: skip
    from heli_torch.inference import _kalman_native as kn

    # --threads 1: one; more: the library's default (one or two per call, each call's
    # pick from the calls' own times), or exactly two with --fixed-threads
    native.set_threads(ARGS.threads if ARGS.threads == 1 or ARGS.fixed_threads else None)
    how = "set" if native.threads_fixed() else "up to, picked per call"
    print(f"# ours native rows: {min(native.threads(), 2)} thread(s), {how} (--threads {ARGS.threads})")
    pick = native.choice("kalman")
    print(f"# ours E-step: target {native.target()}, dispatcher picks {pick['use']} ({pick['why']})")
    rows = []
    for T in ARGS.T:
        n, k = ARGS.n, ARGS.k
        A, H, Q, R, y = problem(T, n, k, model=ARGS.model)
        f, h = torch_fns(A, H)
        yt = torch.tensor(y, dtype=D)
        Qt, Rt = torch.tensor(Q, dtype=D), torch.tensor(R, dtype=D)
        x0, P0 = torch.zeros(n, dtype=D), torch.eye(n, dtype=D)
        nominal = torch.zeros(T, n, dtype=D)
        model, _ = linearize(f, h, nominal, x0, P0, Qt, Rt)
        cases = {
            "ours EKS nominal+parallel": lambda: extended_smoother(f, h, yt, x0, P0, Qt, Rt, nominal, method="parallel"),
            "ours EKS nominal+sequential": lambda: extended_smoother(
                f, h, yt, x0, P0, Qt, Rt, nominal, method="sequential"
            ),
            "ours linear parallel": lambda: kalman_smoother(model, yt, method="parallel"),
            "ours linear sequential": lambda: kalman_smoother(model, yt, method="sequential"),
        }
        # the same linearised model in information form (whitened by R = L L^T)
        Lr = torch.linalg.cholesky(model.R.expand(T, k, k))
        Hw = torch.linalg.solve_triangular(Lr, model.H.expand(T, k, n), upper=False)
        yw = torch.linalg.solve_triangular(Lr, (yt - model.e.expand(T, k))[..., None], upper=False)[..., 0]
        info = (model.F, model.c, model.Q.expand(1, n, n) if model.Q.ndim == 2 else model.Q, Hw.mT @ Hw,
                (Hw.mT @ yw[..., None])[..., 0], model.m0, model.P0, float((yw * yw).sum()), T * k)  # fmt: skip
        from heli_torch.inference._kalman_native import SmootherWorkspace

        ws = SmootherWorkspace()  # as EM's E-step calls it: two reused output buffers
        cases["ours E-step"] = lambda: information_smoother(*info, workspace=ws)

        def on_target(tgt):
            wst = SmootherWorkspace()  # reused outputs, as EM calls it: the rows then time the
            # build's loops, not the page faults of 3 n^2 T fresh values (which, first after
            # the torch rows, cost the v2 row 30-70 us per step at T = 6000 in some runs)

            def run():
                with native.override(target=tgt, mode="on"):
                    return information_smoother(*info, workspace=wst)

            return run

        for tgt in targets:
            if native.library("kalman", tgt) is not None:
                cases[f"ours information native [{tgt}]"] = on_target(tgt)
        cases["ours information torch"] = lambda: _information_smoother_torch(*info)
        if T <= ARGS.ekf_max_T:
            cases["ours EKF-RTS (filter lin.)"] = lambda: extended_smoother(
                f, h, yt, x0, P0, Qt, Rt, linearization="filter"
            )
        sync = {}
        ref_linear = {}
        if "dynamax" in peers:
            jax, jnp, dlin, dpar, ParamsNLGSSM, eks = peers["dynamax"]
            Aj, Hj = jnp.asarray(A), jnp.asarray(H)
            params = ParamsNLGSSM(
                initial_mean=jnp.zeros(n), initial_covariance=jnp.eye(n),
                dynamics_function=lambda x: Aj @ x + 0.05 * jnp.sin(x), dynamics_covariance=jnp.asarray(Q),
                emission_function=lambda x: Hj @ x, emission_covariance=jnp.asarray(R),
            )  # fmt: skip
            yj = jnp.asarray(y)
            eks_jit = jax.jit(lambda yy: eks(params, yy))
            # the linearised model in dynamax's convention: entry t+1 maps z_t -> z_{t+1}
            Fd = jnp.concatenate((jnp.zeros((1, n, n)), jnp.asarray(model.F.numpy())))
            bd = jnp.concatenate((jnp.zeros((1, n)), jnp.asarray(model.c.numpy())))
            lparams = dlin.ParamsLGSSM(
                initial=dlin.ParamsLGSSMInitial(mean=jnp.zeros(n), cov=jnp.eye(n)),
                dynamics=dlin.ParamsLGSSMDynamics(weights=Fd, bias=bd, input_weights=jnp.zeros((n, 0)),
                                                  cov=jnp.asarray(Q)),
                emissions=dlin.ParamsLGSSMEmissions(weights=jnp.asarray(H), bias=jnp.zeros(k),
                                                    input_weights=jnp.zeros((k, 0)), cov=jnp.asarray(R)),
            )  # fmt: skip
            lin_ser = jax.jit(lambda yy: dlin.lgssm_smoother(lparams, yy))
            lin_par = jax.jit(lambda yy: dpar.lgssm_smoother(lparams, yy))
            block = lambda r: jax.block_until_ready(r)  # noqa: E731
            jitted = [("dynamax EKS (jit, serial)", eks_jit), ("dynamax linear serial (jit)", lin_ser)]
            if not ARGS.no_dynamax_parallel:
                jitted.append(("dynamax linear parallel (jit)", lin_par))
            for name, fn in jitted:
                t0 = time.perf_counter()
                block(fn(yj))  # compile
                print(f"# {name}: compiled in {time.perf_counter() - t0:.1f} s (T={T})")
                cases[name] = (lambda fn=fn: fn(yj))
                sync[name] = block
            ref_linear["dynamax linear serial (jit)"] = None
        if "pykalman" in peers:
            kf = peers["pykalman"].KalmanFilter(
                transition_matrices=model.F.numpy(), transition_offsets=model.c.numpy(),
                transition_covariance=Q, observation_matrices=H, observation_offsets=np.zeros(k),
                observation_covariance=R, initial_state_mean=np.zeros(n), initial_state_covariance=np.eye(n),
            )  # fmt: skip
            cases["pykalman linear (numpy)"] = lambda: kf.smooth(y)
        best = {name: float("inf") for name in cases}
        wall = dict(best)
        results = {}
        calls = dict.fromkeys(cases, 0)
        spent = dict.fromkeys(cases, 0.0)
        # the native rows' thread pick, where it runs (--threads > 1, not --fixed-threads):
        # such a row also stays until the pick has timed both counts (a warm-up, calls into
        # fresh buffers, two in use, then a probe of the other), at most SETTLE_CALLS
        # calls. Without it a row of 3 calls (T = 6000 in 0.5 s) never leaves the first
        # count, and reads two threads' time in the minutes when they run 2x slower
        # (README "Kalman smoother": "one or two threads, picked per call")
        picking = ARGS.threads > 1 and not ARGS.fixed_threads

        def pick_unsettled(name):
            if not picking or not name.startswith(("ours information native [", "ours E-step")):
                return False
            tgt = native.target() if name == "ours E-step" else name[name.index("[") + 1:-1]
            runs = [s["calls"] for key, s in kn.chooser.summary().items() if key[0] == tgt and key[-1] == T.bit_length()]
            return calls[name] < SETTLE_CALLS and not (runs and min(runs[0].get(1, 0), runs[0].get(2, 0)) >= 2)

        # passes over the methods, alternated, so that a slow phase of the machine is
        # shared; a method drops out after --repeats calls and --min-time seconds
        while True:
            due = [name for name in cases
                   if calls[name] < ARGS.repeats or spent[name] < ARGS.min_time or pick_unsettled(name)]
            if not due:
                break
            for name in due:
                dt, dw, r = timed(cases[name], sync.get(name, lambda r: r))
                best[name] = min(best[name], dt)
                wall[name] = min(wall[name], dw)
                calls[name] += 1
                spent[name] += dw
                results[name] = r
        print(f"# T={T}: calls per method " + ", ".join(f"{name} {c}" for name, c in calls.items()))
        for key, s in kn.chooser.summary().items():  # the default thread count: each call's pick
            if key[-1] == T.bit_length():
                print(f"# T={T}: native threads picked, {key[0]}: {s['calls'][1]} timed calls on 1, {s['calls'][2]} on 2; "
                      f"us per step (latest estimates) {s['us_per_step']}, now {s['threads']}")
        # agreement of the linear smoothers on the same linearised model
        ours = results["ours linear parallel"]
        checks = {name: results[name].mean.numpy() for name in results
                  if name.startswith(("ours linear sequential", "ours information", "ours E-step"))}
        for name in ("dynamax linear serial (jit)", "dynamax linear parallel (jit)"):  # the latter skipped by --no-dynamax-parallel
            if name in results:
                checks[name] = np.asarray(results[name].smoothed_means)
        if "pykalman linear (numpy)" in results:
            checks["pykalman linear (numpy)"] = results["pykalman linear (numpy)"][0]
        diffs = {name: float(np.abs(v - ours.mean.numpy()).max()) for name, v in checks.items()}
        # the ratio's measure: CPU time on one thread; wall-clock on more, where CPU time
        # adds up the threads (ours: two on two cores; XLA's, torch's: their pools)
        measure = best if ARGS.threads == 1 else wall
        base = measure.get("dynamax EKS (jit, serial)")
        for name, dt in best.items():
            ratio = None if base is None else measure[name] / base
            rows.append((T, name, dt / T * 1e6, wall[name] / T * 1e6, ratio, diffs.get(name)))
    print(f"{'T':>6}  {'method':<40} {'us/step':>10} {'(wall)':>8} {'x dynamax EKS':>14} {'max|mean diff|':>15}")
    for T, name, us, uw, ratio, diff in rows:
        r = "" if ratio is None else f"{ratio:.2f}"
        d = "" if diff is None else f"{diff:.1e}"
        print(f"{T:>6}  {name:<40} {us:>10.1f} {uw:>8.1f} {r:>14} {d:>15}")
    print("# us/step: CPU microseconds per step (all threads), the best of --repeats; (wall): wall-clock, the best; "
          f"x dynamax EKS: of the {'CPU time' if ARGS.threads == 1 else 'wall-clock'}")
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    sys.stdout.flush()


def _cpu() -> str:
    name, flags = platform.processor() or platform.machine(), ""
    try:
        with open("/proc/cpuinfo") as f:
            for ln in f:
                if ln.startswith("model name") and name == (platform.processor() or platform.machine()):
                    name = ln.split(":", 1)[1].strip()
                elif ln.startswith("flags"):
                    flags = ln
                    break
    except OSError:
        pass
    isa = [x for x in ("avx2", "fma", "avx512f") if f" {x} " in f" {flags} "]
    return f"{name} ({', '.join(isa) or 'no AVX2'}), {os.cpu_count()} cores"


if __name__ == "__main__":
    main()
