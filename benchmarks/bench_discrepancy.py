#!/usr/bin/env python
"""Benchmark of concealed effects: does discovery name the physics the simulator hides?

One case = one effect (or ``none``, or a pair ``a+b``) and one seed: simulator recordings
with that effect on (:mod:`heli_torch.discrepancy.scenarios`: closed-loop flights, sensor
noise, gusts), the baseline crude model identified on those same recordings (it absorbs
the effect's average), then

* ours: :func:`heli_torch.discrepancy.discover` (block-CV forward selection, Wald tests);
* the peer, in the same process on the same residual design and library: PySINDy's
  STLSQ (sequentially thresholded least squares, the SINDy-with-control regression)
  on the crude + candidate columns; an effect is "found" when its group's fitted
  contribution explains at least ``min_gain`` of the baseline residual on its axes.

Each case writes ``results_dir/<effect>_<seed>.json``; ``summarise=true`` prints the
table (identification accuracy, false findings on null cases, pairs, fit improvement,
PySINDy accuracy). A Hydra multirun scales it out (joblib locally, any Hydra launcher
plugin on a cluster)::

    python benchmarks/bench_discrepancy.py -m effect=translational_lift,ground_effect,none seed=0,1,2 \\
        hydra/launcher=joblib hydra.launcher.n_jobs=2
    python benchmarks/bench_discrepancy.py summarise=true
"""

import json
import os
import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HELI_TORCH_ROOT", str(ROOT))


def sindy_peer(design, threshold: float, min_gain: float) -> list[dict]:
    """PySINDy STLSQ on the weighted design (crude + every candidate column); returns
    the effects found, largest contribution first."""
    import numpy as np
    import pysindy as ps
    import torch

    from heli_torch.discrepancy.select import _rows_of, fit_columns

    w = 1.0 / design.sigma
    v = design.valid
    X = (design.X * w[:, None])[v].reshape(-1, design.X.shape[-1]).numpy()
    y = (design.Y * w)[v].reshape(-1).numpy()
    opt = ps.STLSQ(threshold=threshold, alpha=1e-3, normalize_columns=True)
    opt.fit(X, y[:, None])
    coef = np.asarray(opt.coef_).reshape(-1)
    _, r_base = fit_columns(design, design.columns([]))
    base = (r_base * w)[v]
    found = {}
    for (name, eta), (s0, J) in design.blocks.items():
        c = coef[s0 : s0 + J]
        if not np.any(c != 0):
            continue
        rows = _rows_of(name)
        contrib = (design.X[..., s0 : s0 + J] * w[:, None])[v] @ torch.as_tensor(c)
        frac = float((contrib[:, rows] ** 2).sum() / (base[:, rows] ** 2).sum())
        if frac >= min_gain:
            found[name] = max(found.get(name, 0.0), frac)
    return [{"effect": k, "fraction": v_} for k, v_ in sorted(found.items(), key=lambda kv: -kv[1])]


def run_case(cfg: dict) -> dict:
    import torch

    from heli_torch.discrepancy import SelectionOptions, discover
    from heli_torch.workflows.scenarios import make_recordings

    torch.set_num_threads(int(cfg.get("threads") or 1))
    effect, seed = str(cfg["effect"]), int(cfg["seed"])
    truth = [] if effect == "none" else effect.split("+")
    quick = bool(cfg["quick"])
    t0 = time.time()
    rec = make_recordings(truth, seed=seed, episodes=4 if quick else 6, duration_s=20.0 if quick else 30.0, low_hover=2)
    t_rec = time.time() - t0
    opts = SelectionOptions()
    d = discover(rec.states, rec.actions, rec.dt, rec.lengths, holdout=0.25, options=opts)
    t_ours = time.time() - t0 - t_rec
    found = [f["effect"] for f in d.findings]
    t1 = time.time()
    peer = sindy_peer(d.design, float(cfg["sindy_threshold"]), opts.min_gain)
    t_peer = time.time() - t1
    improvement = {}
    for f in d.findings:
        if f["effect"] in truth and "fit_in_regime" in f:
            a = f["affected_axis"]
            b, g = f["fit_in_regime"]["baseline"][a], f["fit_in_regime"]["augmented"][a]
            improvement[f["effect"]] = {"axis": a, "baseline": b, "augmented": g, "ratio": g / b if b > 0 else None}
    return {
        "effect": effect, "seed": seed, "truth": truth, "quick": quick, "found": found,
        "findings": [{k: f[k] for k in ("effect", "variance_explained", "coefficients", "hyper")} for f in d.findings],
        "sindy_found": [p["effect"] for p in peer], "sindy": peer, "improvement": improvement,
        "fit": d.fit, "seconds": {"recordings": t_rec, "ours": t_ours, "sindy": t_peer},
    }  # fmt: skip


def _score(found: list, truth: list) -> dict:
    if not truth:
        return {"correct": not found, "false": len(found) > 0}
    if len(truth) == 1:
        return {"correct": bool(found) and found[0] == truth[0] and set(found) <= set(truth),
                "first": bool(found) and found[0] == truth[0], "false": bool(set(found) - set(truth))}  # fmt: skip
    return {"correct": set(truth) <= set(found) and set(found) <= set(truth), "both": set(truth) <= set(found),
            "false": bool(set(found) - set(truth))}  # fmt: skip


def summarise(results_dir: Path) -> str:
    rows = [json.loads(p.read_text()) for p in sorted(results_dir.glob("*.json"))]
    if not rows:
        return f"no results in {results_dir}"
    by = {}
    for r in rows:
        by.setdefault(r["effect"], []).append(r)
    lines = ["| case | seeds | ours: right first, no wrong | ours: any wrong | PySINDy: right first, no wrong | "
             "1 s RMS ratio on affected axis (median) | seconds/case |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    tot = {"ours": 0, "peer": 0, "n": 0}
    for eff in sorted(by, key=lambda e: (e == "none", "+" in e, e)):
        rs = by[eff]
        o = [_score(r["found"], r["truth"]) for r in rs]
        p = [_score(r["sindy_found"], r["truth"]) for r in rs]
        n = len(rs)
        ok, bad, pk = sum(s["correct"] for s in o), sum(s["false"] for s in o), sum(s["correct"] for s in p)
        tot["ours"] += ok
        tot["peer"] += pk
        tot["n"] += n
        ratios = sorted(v["ratio"] for r in rs for v in r["improvement"].values() if v.get("ratio") is not None)
        med = f"{ratios[len(ratios) // 2]:.2f}" if ratios else "-"
        sec = sum(r["seconds"]["recordings"] + r["seconds"]["ours"] for r in rs) / n
        label = "null (no effect)" if eff == "none" else eff
        lines.append(f"| {label} | {n} | {ok}/{n} | {bad}/{n} | {pk}/{n} | {med} | {sec:.0f} |")
    lines.append(f"| **all** | {tot['n']} | {tot['ours']}/{tot['n']} | | {tot['peer']}/{tot['n']} | | |")
    return "\n".join(lines)


@hydra.main(config_path=str(ROOT / "conf"), config_name="bench_discrepancy", version_base=None)
def main(cfg: DictConfig) -> None:
    d = OmegaConf.to_container(cfg, resolve=True)
    out = Path(d["results_dir"]).expanduser()
    if d["summarise"]:
        print(summarise(out))
        return
    res = run_case(d)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{res['effect']}_{res['seed']}.json").write_text(json.dumps(res, indent=1, default=float))
    sc = _score(res["found"], res["truth"])
    print(f"{res['effect']} seed {res['seed']}: ours {res['found']} ({'ok' if sc['correct'] else 'WRONG'}), "
          f"PySINDy {res['sindy_found']}, improvement {res['improvement']}, seconds {res['seconds']}")  # fmt: skip


if __name__ == "__main__":
    main()
