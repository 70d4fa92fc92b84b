#!/usr/bin/env python
"""The paper's comparison (section 6), side by side on the same maneuvers.

    .venv/bin/python benchmarks/bench_paper.py [--maneuvers flip,roll,tictoc,loop,airshow]
        [--refits 2] [--data outputs/bench_demos] [--out outputs/bench_paper] [--seed 0]

For each maneuver, with the project's own commands (subprocesses, so exactly what a user
runs): 5 human-like demos flown in the full-effects simulator (``DIR/<maneuver>``, reused
when present: the same demos as ``bench_trajectory.py``), ``train.py`` on them (the
maneuver's prior knowledge from conf/prior_sets, local models), then ``eval.py`` with
every row of the comparison: (a) the demos, (b) the hand-specified target (the maneuver
program) with the crude model, (c) the learned trajectory with the crude model, (d) with
the local models, (e) after ``--refits`` rounds of refitting the local models with the
controller's own flights. All flights: simulator with every effect, wind and sensor
noise on, the same seed for every row. Errors against the intended trajectory come from
the demos' ground-truth sidecar (scoring only).

Prints the table and writes ``<out>/paper_comparison.json`` and ``.md``; a maneuver whose
``eval`` output exists is not flown again (delete it to rerun).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _run(args: list[str], log: Path) -> float:
    t0 = time.perf_counter()
    with open(log, "w") as f:
        r = subprocess.run([sys.executable, *args], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                           env={**os.environ, "HELI_TORCH_ROOT": str(ROOT)})  # fmt: skip
    if r.returncode:
        raise SystemExit(f"{' '.join(args)} failed (rc {r.returncode}); see {log}")
    return time.perf_counter() - t0


def main() -> None:
    from heli_torch.workflows.evaluate import format_table

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maneuvers", default="flip,roll,tictoc,loop,airshow")
    ap.add_argument("--refits", type=int, default=2)
    ap.add_argument("--data", type=Path, default=ROOT / "outputs" / "bench_demos")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-demos", type=int, default=5)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    table, timings = {}, {}
    for m in [s.strip() for s in a.maneuvers.split(",") if s.strip()]:
        demos = a.data / m
        work = a.out / m
        work.mkdir(parents=True, exist_ok=True)
        tm = {}
        if not (demos / "meta" / "info.json").exists():
            tm["make_demos_s"] = _run(["-m", "heli_torch.workflows.make_demos", f"maneuver={m}", f"n_demos={a.n_demos}",
                                       f"root={demos}", f"seed={a.seed}"], work / "make_demos.log")  # fmt: skip
        if not (work / "learned" / "summary.json").exists():
            tm["train_s"] = _run(["train.py", f"dataset.root={demos}", f"out_dir={work / 'learned'}", "progress=false",
                                  "resume=true"], work / "train.log")  # fmt: skip
        if not (work / "eval" / "metrics.json").exists():
            tm["eval_s"] = _run(["eval.py", f"learned={work / 'learned'}", f"out_dir={work / 'eval'}", "overwrite=true",
                                 f"refits={a.refits}", f"seed={a.seed}"], work / "eval.log")  # fmt: skip
        metrics = json.loads((work / "eval" / "metrics.json").read_text())
        table[m] = metrics["rows"]
        timings[m] = tm
        print(f"{m}: done {tm}", flush=True)
        print(format_table({m: metrics["rows"]}), flush=True)
    md = format_table(table)
    (a.out / "paper_comparison.md").write_text(md + "\n")
    (a.out / "paper_comparison.json").write_text(json.dumps({"rows": table, "timings_s": timings, "args": {k: str(v) for k, v in vars(a).items()}}, indent=1) + "\n")
    print(md)
    print(f"written: {a.out / 'paper_comparison.md'}, {a.out / 'paper_comparison.json'}")


if __name__ == "__main__":
    main()
