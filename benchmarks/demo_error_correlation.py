"""How far can any average of the demos get? Their errors against the intended trajectory, at true timing.

    .venv/bin/python benchmarks/demo_error_correlation.py [--data outputs/bench_demos] [--family hard]

For each maneuver, every demo is sampled at the intended trajectory's times through
its true time warp (the ``.truth`` sidecar; ground truth, for this analysis only), and
its error ``e_k(s) = x_k(s) - x*(s)`` is formed. Printed: the mean demo's RMS error, the
RMS error of their mean (the oracle of bench_trajectory.py), their ratio r, and the
error correlation that ratio implies for K demos of equal error,
``rho = (K r^2 - 1) / (K - 1)`` (r = 1/sqrt(K) when the errors are independent). When
rho > 0 the demos share part of their error (the pilots fight the same unmodelled
physics and react with the same sign of delay). No average of them removes that part,
and r stays above ``sqrt((1 + (K - 1) rho) / K)``.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from heli_torch.data import load_demos, read_ground_truth  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "outputs" / "bench_demos"))
    ap.add_argument("--family", default="hard")
    ap.add_argument("--maneuvers", default="flip,loop,racetrack")
    args = ap.parse_args()
    for m in args.maneuvers.split(","):
        root = Path(args.data) / args.family / m
        if not (root / "meta" / "info.json").exists():
            print(f"{root}: not found (bench_trajectory.py flies it)")
            continue
        truth, _ = read_ground_truth(root)
        demos = load_demos(root)
        it = truth["intended_time"].double().numpy()
        iv = truth["intended_state"].double().numpy()
        for name, sl in (("position", slice(0, 3)), ("velocity", slice(3, 6))):
            errs = []
            for k in range(len(demos)):
                n = int(demos.lengths[k])
                s = truth["time_warp"][k, :n].double().numpy()
                x = demos.state[k, :n, sl].double().numpy()
                errs.append(np.stack([np.interp(it, s, x[:, j]) for j in range(3)], 1) - iv[:, sl])
            E = np.stack(errs)
            K = E.shape[0]
            mean_demo = float(np.mean([np.sqrt((e**2).sum(-1).mean()) for e in E]))
            oracle = float(np.sqrt((E.mean(0) ** 2).sum(-1).mean()))
            r = oracle / mean_demo
            rho = (K * r * r - 1) / (K - 1)
            print(f"{args.family}/{m:10s} {name:8s}: mean demo {mean_demo:.3f}, mean of the demos {oracle:.3f}, "
                  f"ratio {r:.2f} (independent errors: {1 / np.sqrt(K):.2f}), implied correlation {rho:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
