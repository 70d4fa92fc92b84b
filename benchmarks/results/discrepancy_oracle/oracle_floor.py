"""Oracle floor of the 1 s ratio: the simulator's own crude parameters plus the concealed
effect's term at its true value (what the simulator implements), on the benchmark's
held-out rollouts and regime mask. Scoring only; the truth is read from the scenario.

    .venv/bin/python benchmarks/results/discrepancy_oracle/oracle_floor.py gyro_bias recording_latency quadratic_drag --seeds 0 1 2
"""
import argparse, json, sys
from pathlib import Path

import torch

torch.set_num_threads(1)
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from heli_torch.discrepancy import discover
from heli_torch.discrepancy.augmented import AugmentedModel
from heli_torch.discrepancy.discover import _contribution_frames, regime_mask
from heli_torch.discrepancy.evaluate import prediction_rmse
from heli_torch.workflows.scenarios import SIM_EFFECT, make_recordings, scenario_config


def truth_terms(effect, cfg, dt):
    """(crude params, [term]) of the simulator with ``effect`` in the augmented model's form."""
    base = dict(cfg.base)
    over = SIM_EFFECT[effect][1]
    if effect == "quadratic_drag":
        for k in ("A_x", "A_y", "A_z"):
            base[k] = 0.0
        kd = [0.5 * cfg.rotor.air_density * a / cfg.mass for a in cfg.quadratic_drag.drag_area]
        return base, [{"effect": effect, "eta": None, "coefs": kd}]
    if effect == "gyro_bias":
        return base, [{"effect": effect, "eta": None, "coefs": list(over["rate_bias"])}]
    if effect == "recording_latency":
        return base, [{"effect": effect, "eta": over["frames"] * dt, "coefs": [1.0]}]
    raise ValueError(f"no oracle form for {effect}")


ap = argparse.ArgumentParser()
ap.add_argument("effects", nargs="+")
ap.add_argument("--seeds", type=int, nargs="+", default=[0])
ap.add_argument("--out", default=str(Path(__file__).with_name("oracle_floor.json")))
a = ap.parse_args()
rows = []
for effect in a.effects:
    cfg = scenario_config((effect,))
    for seed in a.seeds:
        rec = make_recordings(effect, seed=seed, episodes=4, duration_s=20.0, low_hover=2, flights="excitation")
        r = discover(rec.states, rec.actions, rec.dt, rec.lengths, holdout=0.25)
        f = next((f for f in r.findings if f["effect"] == effect), None)
        if f is None:
            print(json.dumps({"effect": effect, "seed": seed, "found": [g["effect"] for g in r.findings]}))
            continue
        ax = f["affected_axis"]
        te = torch.tensor(r.test)
        x, u, ls = rec.states[te], rec.actions[te], rec.lengths[te]
        base, terms = truth_terms(effect, cfg, rec.dt)
        oracle = AugmentedModel(base, terms, r.augmented.consts)
        i = [n for n, _ in r.selection.terms].index(effect)
        cf = (_contribution_frames(r.augmented, i, x, u, rec.dt) / r.design.sigma).norm(dim=-1)
        mask = regime_mask(cf, ls, int(round(1.0 / rec.dt)))
        res = prediction_rmse(oracle, x, u, rec.dt, ls, 1.0, masks={"m": mask})
        b, g, o = f["fit_in_regime"]["baseline"][ax], f["fit_in_regime"]["augmented"][ax], res["in_mask"]["m"][ax]
        row = {"effect": effect, "seed": seed, "axis": ax, "baseline": b, "augmented": g, "oracle": o,
               "ratio": g / b, "oracle_ratio": o / b}
        print(json.dumps(row), flush=True)
        rows.append(row)
Path(a.out).write_text(json.dumps(rows, indent=1))
