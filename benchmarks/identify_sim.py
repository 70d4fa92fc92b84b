"""Identify the crude model of the simulator and report its held-out prediction error.

    .venv/bin/python benchmarks/identify_sim.py [--episodes 20] [--duration 60] [--seed 0] [--out conf/identified/sim_crude.json]

Excitation flights (a stabilising feedback around hover plus multisine/filtered-noise
inputs, heli_torch.dynamics.excitation) are flown in the full-effects simulator and
recorded through its sensors; the crude model is identified by least squares
(heli_torch.dynamics.identify) on 75 % of the episodes and scored by 1 s open-loop
prediction on the rest. The parameters are the learner's default crude model
(`conf/identified/sim_crude.json`, used by train.py): the paper's "single generic model
learned from a large corpus of data that is not specific to the trajectory".
"""

import argparse
import json
import time
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch.dynamics.excitation import SimulatorPlant, excitation_flights
from heli_torch.dynamics.identify import fit_and_score
from heli_torch.sim import HeliSim, SimConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "conf" / "identified" / "sim_crude.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    sim = HeliSim(SimConfig(), batch_size=args.episodes, seed=args.seed)
    fl = excitation_flights(SimulatorPlant(sim), args.episodes, args.duration, 0.02, seed=args.seed)
    t_fly = time.perf_counter() - t0
    result, fit = fit_and_score(fl.states, fl.actions, fl.dt, fl.lengths, holdout=0.25, horizon_s=1.0)
    pred = fit["prediction"]
    out = {
        "params": result.params,
        "stderr": result.stderr,
        "fit": {"holdout_1s_prediction": pred, "one_step": fit["one_step"], "residual_std": fit["residual_std"]},
        "source": {
            "what": "crude model identified on full-effects simulator excitation flights",
            "command": "python benchmarks/identify_sim.py",
            "episodes": args.episodes, "duration_s": args.duration, "fps": 50, "seed": args.seed,
        },
    }  # fmt: skip
    Path(args.out).write_text(json.dumps(out, indent=2, default=float) + "\n")
    print(f"flew {args.episodes} x {args.duration:.0f} s in {t_fly:.1f} s; identified on {len(fit['train_episodes'])}, held out {len(fit['test_episodes'])}")
    print("held-out 1 s open-loop prediction RMS:", json.dumps(pred, default=float))
    print("params:", {k: round(v, 3) for k, v in result.params.items()})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
