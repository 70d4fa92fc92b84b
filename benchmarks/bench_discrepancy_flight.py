#!/usr/bin/env python
"""The loop closed in flight: does the model discovery writes fly the "real helicopter"
better than the crude model?

Per effect (and seed): the scenario world with that effect concealed
(:func:`heli_torch.workflows.scenarios.scenario_env`: the crude model + the effect +
sensor noise + gusts) stands in for the real helicopter. Identification flights in it
are recorded, :func:`heli_torch.discrepancy.discover` runs on them (the crude model
identified on the same recordings is the baseline), and both models are saved: the
identified crude model and the augmented model (crude + the discovered terms). Then
``eval.py`` (:func:`heli_torch.workflows.evaluate.run_eval`) flies one target, a flip
learned by ``train.py`` (its defaults: 5 demos in the default simulator), in the world
with each model in turn (``model.params=...``, rows (b) hand target and (c) learned
target, same seed: the same gusts and sensor noise). Reported: RMS position error
against the target of each row, crude vs augmented. Results:
``benchmarks/results/discrepancy_flight/<effect>_<seed>.json``::

    python benchmarks/bench_discrepancy_flight.py --effects wind cg_offset cyclic_cross_coupling --seeds 0
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HELI_TORCH_ROOT", str(ROOT))
OUT = HERE / "results" / "discrepancy_flight"


def _target(work: Path) -> Path:
    """A learned flip (train.py with its defaults), made once."""
    from heli_torch.workflows.train import load_prior_sets, run_train

    learned = work / "learned_flip"
    if not (learned / "trajectory" / "meta" / "info.json").exists():
        run_train({"dataset": {"root": None, "maneuver": "flip", "n_demos": 5, "seed": 0}, "out_dir": str(learned),
                   "model": {"params": str(ROOT / "conf" / "identified" / "sim_crude.json")}, "priors": "auto",
                   "priors_library": load_prior_sets(ROOT / "conf" / "prior_sets"), "learning": {"max_iters": 10},
                   "local_models": {"sigma_s": 1.0, "ridge": 300.0}, "tensorboard": False, "progress": False, "resume": True})  # fmt: skip
    return learned


def run(effect: str, seed: int, work: Path, rows: list[str]) -> dict:
    import torch

    from heli_torch.discrepancy import discover
    from heli_torch.workflows.common import write_json
    from heli_torch.workflows.evaluate import run_eval
    from heli_torch.workflows.scenarios import make_recordings

    torch.set_num_threads(1)
    t0 = time.time()
    rec = make_recordings(effect, seed=seed, episodes=4, duration_s=20.0, low_hover=2)
    d = discover(rec.states, rec.actions, rec.dt, rec.lengths, holdout=0.25)
    found = [f["effect"] for f in d.findings]
    t_disc = time.time() - t0
    case = work / f"{effect}_{seed}"
    case.mkdir(parents=True, exist_ok=True)
    crude_path = write_json(case / "crude_params.json", d.baseline.params)
    aug_path = d.augmented.save(case / "augmented_model.json")
    learned = _target(work)
    res = {"effect": effect, "seed": seed, "found": found, "seconds": {"discovery": t_disc}, "rows": {}}
    for label, path in (("crude", crude_path), ("augmented", aug_path)):
        t1 = time.time()
        cfg = {"learned": str(learned), "out_dir": str(case / f"eval_{label}"), "overwrite": True, "compare": rows, "refits": 0,
               "seed": seed, "threads": 1, "model": {"params": str(path)},
               "env": {"id": "HeliScenario-v0", "entry_point": "heli_torch.workflows.scenarios:scenario_env",
                       "kwargs": {"effects": [effect]}},
               "control": {"dt": 0.05, "horizon": 40, "iters_per_step": 1}}  # fmt: skip
        m = run_eval(cfg)
        res["rows"][label] = {r: {"rms_pos_m": m["rows"][r]["vs_target"]["rms_pos_m"], "rms_att_deg": m["rows"][r]["vs_target"]["rms_att_deg"],
                                  "crashed": m["rows"][r]["crashed"]} for r in m["rows"]}  # fmt: skip
        res["seconds"][f"eval_{label}"] = time.time() - t1
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{effect}_{seed}.json").write_text(json.dumps(res, indent=1, default=float))
    return res


def table(results: list[dict]) -> str:
    lines = ["| concealed effect | seed | discovered | row | RMS pos vs target, crude model (m) | augmented model (m) | ratio |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in results:
        if "skipped" in r:
            lines.append(f"| {r['effect']} | {r['seed']} | {', '.join(r['found'])} | - | {r['skipped']} | | |")
            continue
        for row in r["rows"]["crude"]:
            c, a = r["rows"]["crude"][row], r["rows"]["augmented"][row]
            cr = " (crashed)" if c["crashed"] else ""
            ar = " (crashed)" if a["crashed"] else ""
            lines.append(f"| {r['effect']} | {r['seed']} | {', '.join(r['found']) or '-'} | {row} | {c['rms_pos_m']:.3f}{cr} | "
                         f"{a['rms_pos_m']:.3f}{ar} | {a['rms_pos_m'] / c['rms_pos_m']:.2f} |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--effects", nargs="+", default=["wind", "cg_offset", "cyclic_cross_coupling"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--rows", nargs="+", default=["hand", "crude"])
    ap.add_argument("--work", default=str(ROOT / "outputs" / "bench_discrepancy_flight"))
    ap.add_argument("--summarise", action="store_true", help="print the table of the saved results")
    a = ap.parse_args()
    if a.summarise:
        print(table([json.loads(p.read_text()) for p in sorted(OUT.glob("*.json"))]))
        return
    work = Path(a.work)
    results = [run(e, s, work, a.rows) for e in a.effects for s in a.seeds]
    print(table(results))


if __name__ == "__main__":
    main()
