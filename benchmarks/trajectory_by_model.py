#!/usr/bin/env python
"""The learned trajectory's error with each crude model train.py can use (issue 13's
"no worse than with the default model"), on one demo set of ``bench_trajectory.py``:

* ``default``: ``model.params=conf/identified/sim_crude.json``;
* ``identify-on-demos``: ``model.params=auto`` (least squares on the demos, or the
  default where it predicts the held-out demos better: the last field says which);
* ``learn``: ``model.params=auto model.learn=true`` (with its guard, the default
  ``learning.model_select=prediction``).

Printed per model: RMS position (m), velocity (m/s), attitude (deg) against the intended
trajectory after the best time alignment (``heli_torch.metrics.aligned_error`` on the
saved trajectory resampled to the truth's frames), and the model train.py chose.

    .venv/bin/python benchmarks/trajectory_by_model.py hard racetrack [--data outputs/bench_demos]
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from heli_torch.data import load_demos, read_ground_truth  # noqa: E402
from heli_torch.metrics import aligned_error, resample  # noqa: E402
from heli_torch.workflows.train import DEFAULT_PARAMS, run_train  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("family")
    ap.add_argument("maneuver")
    ap.add_argument("--data", default=str(ROOT / "outputs" / "bench_demos"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    root = Path(args.data) / args.family / args.maneuver
    intended = read_ground_truth(root)[0]["intended_state"].double()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, model in (("default", {"params": str(DEFAULT_PARAMS)}), ("identify-on-demos", {"params": "auto"}),
                             ("learn", {"params": "auto", "learn": True})):  # fmt: skip
            od = Path(tmp) / label
            s = run_train({"dataset": {"root": str(root)}, "out_dir": str(od), "overwrite": True, "model": model,
                           "tensorboard": False, "local_models": None, "progress": False})  # fmt: skip
            traj = load_demos(od / "trajectory")
            x = traj.state[0, : int(traj.lengths[0])].double()
            n = intended.shape[0]
            e = aligned_error(resample(x, n) if abs(x.shape[0] - n) > 1 else x, intended)
            out[label] = (round(e["rms_pos"], 4), round(e["rms_vel"], 3), round(e["rms_att_deg"], 2), s["model"]["chosen"])
    print(args.family, args.maneuver, json.dumps(out))


if __name__ == "__main__":
    main()
