#!/usr/bin/env python
"""Benchmark of concealed effects: does discovery name what the simulation leaves out?

One case = an effect spec (one effect, ``none``, a pair or triple ``a+b+c``, variants
``name@variant``: :mod:`heli_torch.workflows.scenarios`), the kind of flights
(``flights=excitation``: closed-loop identification flights + low hovers; ``missions``:
foreign-kind missions with a low hover, legs, climbs, turns), the simulation to diagnose
(``mode=identify``: the crude model identified on the same recordings; ``sim``: the
simulator's crude form, fixed; ``env``: ``HeliTorch-v0`` with every effect off, a
simulator replayed through the gymnasium API) and a seed; or ``foreign=NAME``, a
recording pack of ``/work/shared/foreign`` (an independent helicopter; ``mode=file``
with the crude model identified on its ``ident/`` pack, or ``identify``). Then

* ours: :func:`heli_torch.discrepancy.discover` (block-CV stepwise selection with the
  backward re-test, Wald tests);
* the peer, in the same process on the same residual design and library: PySINDy's
  STLSQ (sequentially thresholded least squares, the SINDy-with-control regression)
  on the baseline + candidate columns; an effect is "found" when its group's fitted
  contribution explains at least ``min_gain`` of the baseline residual on its rows.

Each case writes ``results_dir/<case>.json``; ``summarise=true`` prints the table.
A Hydra multirun scales it out (joblib locally, any launcher plugin on a cluster)::

    python benchmarks/bench_discrepancy.py -m effect=translational_lift,none seed=0,1,2 \\
        hydra/launcher=joblib hydra.launcher.n_jobs=1
    python benchmarks/bench_discrepancy.py -m effect=rotor_speed_droop@lag,mass_change@ramp flights=missions seed=0,1
    python benchmarks/bench_discrepancy.py -m effect=wind,none mode=env seed=0,1
    python benchmarks/bench_discrepancy.py -m foreign=none,wind,translational_lift,ground_effect mode=file,identify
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
FOREIGN = Path("/work/shared/foreign")


def sindy_peer(design, threshold: float, min_gain: float) -> list[dict]:
    """PySINDy STLSQ on the weighted design (baseline + every candidate column); returns
    the effects found, largest contribution first."""
    import numpy as np
    import pysindy as ps
    import torch

    from heli_torch.discrepancy.select import _rows_of, fit_columns

    w = 1.0 / design.sigma
    v = design.valid
    cols = design.columns(list(design.blocks), full=True)  # every candidate column (ours holds some at 0 by sign)
    X = (design.X[..., cols] * w[:, None])[v].reshape(-1, len(cols)).numpy()
    y = (design.Y * w)[v].reshape(-1).numpy()
    live = np.linalg.norm(X, axis=0) > 0  # columns with data (a ramp that starts after the flight ends has none)
    opt = ps.STLSQ(threshold=threshold, alpha=1e-3, normalize_columns=True)
    opt.fit(X[:, live], y[:, None])
    coef = dict.fromkeys(cols, 0.0)
    coef.update(zip(np.asarray(cols)[live].tolist(), np.asarray(opt.coef_).reshape(-1)))
    _, r_base = fit_columns(design, design.columns([]))
    base = (r_base * w)[v]
    found = {}
    for (name, eta), (s0, J) in design.blocks.items():
        c = np.array([coef[s0 + j] for j in range(J)])
        if not np.any(c != 0):
            continue
        rows = _rows_of(name)
        contrib = (design.X[..., s0 : s0 + J] * w[:, None])[v] @ torch.as_tensor(c)
        frac = float((contrib[:, rows] ** 2).sum() / (base[:, rows] ** 2).sum().clamp(min=1e-300))
        if frac >= min_gain:
            found[name] = max(found.get(name, 0.0), frac)
    return [{"effect": k, "fraction": v_} for k, v_ in sorted(found.items(), key=lambda kv: -kv[1])]


def case_name(cfg: dict) -> str:
    if cfg.get("foreign"):
        return f"foreign-{cfg['foreign']}_{cfg['mode']}"
    return f"{cfg['effect']}_{cfg['mode']}_{cfg['flights']}_{int(cfg['seed'])}"


def _truth(effect: str) -> list[str]:
    from heli_torch.workflows.scenarios import parse_effects

    return [n for n, _ in parse_effects(effect)]


def _recordings(cfg: dict):
    """``(states, actions, lengths, dt, truth, seconds)`` of the case."""
    t0 = time.time()
    if cfg.get("foreign"):
        from heli_torch.data import load_demos

        name = str(cfg["foreign"])
        d = load_demos(FOREIGN / name)
        truth = [] if name == "none" else [name]
        return d.state, d.action, d.lengths, d.dt, truth, time.time() - t0
    from heli_torch.workflows.scenarios import make_recordings

    quick, missions = bool(cfg["quick"]), cfg["flights"] == "missions"
    if missions:
        K, dur = 3, 80.0 if quick else 116.0
    else:
        K, dur = (4, 20.0) if quick else (6, 30.0)
    rec = make_recordings(cfg["effect"], seed=int(cfg["seed"]), episodes=K, duration_s=dur, low_hover=2, flights=cfg["flights"])
    return rec.states, rec.actions, rec.lengths, rec.dt, _truth(cfg["effect"]), time.time() - t0


def run_case(cfg: dict) -> dict:
    import torch

    from heli_torch.discrepancy import SelectionOptions, discover

    torch.set_num_threads(int(cfg.get("threads") or 1))
    states, actions, lengths, dt, truth, t_rec = _recordings(cfg)
    mode = str(cfg["mode"])
    kw = {}
    if mode == "sim":
        from heli_torch.sim import SimConfig

        kw["baseline_params"] = dict(SimConfig().base)
    elif mode == "file":
        from heli_torch.data import load_demos
        from heli_torch.dynamics.identify import identify

        ident = load_demos(FOREIGN / "ident")
        kw["baseline_params"] = identify(ident.state, ident.action, ident.dt, ident.lengths).params
    elif mode == "env":
        from heli_torch.sim import SimConfig

        kw["env"] = {"id": "HeliTorch-v0", "kwargs": {"config": SimConfig.all_off(physics_hz=100.0).to_dict(), "dt": float(dt)}}
    elif mode != "identify":
        raise ValueError(f"mode must be identify, sim, file or env; got {mode!r}")
    opts = SelectionOptions()
    t0 = time.time()
    d = discover(states, actions, dt, lengths, holdout=0.25, options=opts, **kw)
    t_ours = time.time() - t0
    found = [f["effect"] for f in d.findings]
    t1 = time.time()
    peer = sindy_peer(d.candidates_design, float(cfg["sindy_threshold"]), opts.min_gain)  # every candidate
    t_peer = time.time() - t1
    improvement = {}
    for f in d.findings:
        if f["effect"] in truth and "fit_in_regime" in f:
            a = f["affected_axis"]
            b, g = f["fit_in_regime"]["baseline"][a], f["fit_in_regime"]["augmented"][a]
            improvement[f["effect"]] = {"axis": a, "baseline": b, "augmented": g, "ratio": g / b if b > 0 else None}
    return {
        "case": case_name(cfg), "effect": cfg.get("effect") if not cfg.get("foreign") else f"foreign:{cfg['foreign']}",
        "mode": mode, "flights": "foreign" if cfg.get("foreign") else cfg["flights"], "seed": int(cfg["seed"]),
        "truth": truth, "quick": bool(cfg["quick"]), "found": found,
        "findings": [{k: f.get(k) for k in ("effect", "variance_explained", "cv_gain", "coefficients", "hyper", "where",
                                            "held_at_zero", "indistinguishable_from")} for f in d.findings],
        "sindy_found": [p["effect"] for p in peer], "sindy": peer, "improvement": improvement,
        "fit": d.fit, "history": d.selection.history, "seconds": {"recordings": t_rec, "ours": t_ours, "sindy": t_peer},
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
        by.setdefault((r["effect"], r.get("mode", "identify"), r.get("flights", "excitation")), []).append(r)
    lines = ["| case | simulation | flights | seeds | ours: right, nothing wrong | ours: any wrong | PySINDy: right, nothing wrong | "
             "1 s RMS ratio on affected axis (median, worst) | halved (ratio <= 0.5) | seconds/case |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    tot = {"ours": 0, "peer": 0, "n": 0}

    def order(k):
        e, m, f = k
        return (e.startswith("foreign"), e == "none", e.count("+"), m, f, e)

    for key in sorted(by, key=order):
        eff, mode, flights = key
        rs = by[key]
        o = [_score(r["found"], r["truth"]) for r in rs]
        p = [_score(r["sindy_found"], r["truth"]) for r in rs]
        n = len(rs)
        ok, bad, pk = sum(s["correct"] for s in o), sum(s["false"] for s in o), sum(s["correct"] for s in p)
        tot["ours"] += ok
        tot["peer"] += pk
        tot["n"] += n
        ratios = sorted(v["ratio"] for r in rs for v in r["improvement"].values() if v.get("ratio") is not None)
        med = f"{ratios[len(ratios) // 2]:.2f}, {ratios[-1]:.2f}" if ratios else "-"
        halved = f"{sum(x <= 0.5 for x in ratios)}/{len(ratios)}" if ratios else "-"
        sec = sum(r["seconds"]["recordings"] + r["seconds"]["ours"] for r in rs) / n
        label = "null (no effect)" if eff == "none" else eff
        lines.append(f"| {label} | {mode} | {flights} | {n} | {ok}/{n} | {bad}/{n} | {pk}/{n} | {med} | {halved} | {sec:.0f} |")
    lines.append(f"| **all** | | | {tot['n']} | {tot['ours']}/{tot['n']} | | {tot['peer']}/{tot['n']} | | | |")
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
    (out / f"{res['case']}.json").write_text(json.dumps(res, indent=1, default=float))
    sc = _score(res["found"], res["truth"])
    print(f"{res['case']}: ours {res['found']} ({'ok' if sc['correct'] else 'WRONG'}), PySINDy {res['sindy_found']}, "
          f"improvement {res['improvement']}, seconds {res['seconds']}")  # fmt: skip


if __name__ == "__main__":
    main()
