"""Demo quality: human-like demonstrations against the intended trajectory.

For each maneuver: the intended trajectory (PerfectPilot, wind and sensor noise off),
the PerfectPilot again in the full-effects world (wind on: "a good controller"), and
5 HumanPilot demos (seeds 1000 * seed + k, as ``make_demos`` uses). Prints, per
maneuver, each demo's duration and RMS position error against the intended trajectory
after the true time warp, the perfect pilot's RMS and the ratio human / perfect.
For the autorotation: touchdown vertical speed and rotor speed per flight.

    python benchmarks/bench_demos.py [--maneuvers flip,loop,tictoc,airshow,autorotation] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch.sim import SimConfig
from heli_torch.sim.fly import fly, intended_trajectory, position_rms
from heli_torch.sim.maneuvers import get_maneuver
from heli_torch.sim.pilot import HumanPilot, PerfectPilot


def touchdown(result, b: int) -> tuple[float, float]:
    """Vertical speed (m/s, down) just before the first ground contact and the rotor
    speed (rad/s) at it; NaN if it never touched down."""
    x = result.true_states[b]
    hit = torch.nonzero(x[:, 2] >= -0.01)
    if len(hit) == 0:
        return float("nan"), float("nan")
    j = int(hit[0])
    return float(x[max(j - 1, 0), 5]), float(result.true_rotor_speed[b, j])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maneuvers", default="flip,loop,tictoc,airshow,autorotation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--demos", type=int, default=5)
    args = ap.parse_args()
    cfg = SimConfig()
    print(f"{'maneuver':12s} {'demo':>6s} {'dur s':>7s} {'RMS m':>7s} {'crash':>6s}  notes")
    for name in args.maneuvers.split(","):
        t0 = time.perf_counter()
        m = get_maneuver(name)
        it = intended_trajectory(m, cfg)
        pilots = [PerfectPilot()] + [HumanPilot(seed=1000 * args.seed + k) for k in range(args.demos)]
        r = fly(m, pilots, cfg, seed=args.seed)
        rms = position_rms(r, it)
        for b in range(len(pilots)):
            who = "perfect" if b == 0 else f"h{b - 1}"
            note = ""
            if name == "autorotation":
                vz, om = touchdown(r, b)
                note = f"touchdown {vz:.2f} m/s, rotor {om:.0f} rad/s ({om / cfg.nominal_rotor_speed:.0%})"
            dur = (int(r.lengths[b]) - 1) / r.fps
            print(f"{name:12s} {who:>6s} {dur:7.2f} {float(rms[b]):7.2f} {str(bool(r.crashed[b])):>6s}  {note}")
        human = rms[1:]
        print(
            f"{name:12s} {'summary':>6s}  intended {m.duration:.1f} s (crashed {it.crashed}); human RMS mean "
            f"{float(human.mean()):.2f} m [{float(human.min()):.2f}, {float(human.max()):.2f}], "
            f"ratio human/perfect {float(human.mean() / rms[0].clamp_min(1e-9)):.1f}x; "
            f"{time.perf_counter() - t0:.0f} s wall"
        )


if __name__ == "__main__":
    main()
