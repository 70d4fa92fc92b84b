#!/usr/bin/env python
"""Autorotation: engine off, glide, flare and touchdown, flown by receding-horizon DDP.

    .venv/bin/python benchmarks/bench_autorotation.py [--data outputs/bench_demos]
        [--out outputs/bench_autorotation] [--n-demos 10] [--seed 1] [--flight-seed 0]
        [--rotor-weight 0] [--fit-rows rotor+thrust] [--rotor-scale all] [--alignment-drift estimate]

Steps (every input is a recording; the ground-truth sidecar scores only):

1. 10 human-like autorotation demos in the full-effects simulator (``DIR/autorotation``)
   and 6 identification flights of the same maneuver with an excited collective
   (``DIR/autorotation_sysid``, stick noise 0.15 on the collective), both reused when
   present;
2. the demos that end in a hard ground contact are left out, detected from the
   recordings (:func:`heli_torch.workflows.autorotation.crash_free_episodes`);
3. ``train.py`` on the others (``dataset.episodes=[...]``, ``learning.alignment_drift=estimate``:
   see ``--alignment-drift``);
4. :func:`heli_torch.workflows.autorotation.run_autorotation`: the 14-D model's rotor
   row and heave row identified on the identification flights' engine-off frames, the
   rotor-speed reference from the aligned demos, and four flights from the engine cut:
   14-D local models along the trajectory (regularised toward that model), 13-D local
   models, the single identified 14-D model (the same survey form, ``s = (Omega/Omega_0)^2``
   scaling every control term; ``--rotor-scale thrust``: the thrust only),
   and the 13-D crude model.

Prints touchdown sink rate, rotor speed at touchdown, crashes, for the demos and each
controller; writes ``<out>/autorotation_seed<S>.{md,json}`` and the flights in
``<out>/fly/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def collective_sensitivity(root: Path, n_demos: int = 4, every: int = 10) -> dict:
    """Ground truth (the simulator and the demos' sidecar; diagnosis only): the true
    ``dOmegadot/du_4`` (rad/s^2 per unit collective, central difference +-0.05, inflow
    and flapping in equilibrium with the action) at the true states of the first
    ``n_demos`` demos after their engine cut, median over the glide (above 10 m) and
    over the flare (below 5 m, airborne)."""
    import torch

    from heli_torch.data import load_demos, read_ground_truth
    from heli_torch.sim.simulator import HeliSim
    from heli_torch.workflows.autorotation import engine_cut_frames

    d = load_demos(root, dtype=torch.float64)
    tr, _ = read_ground_truth(root)
    cut = engine_cut_frames(d.rotor_speed.double(), d.lengths, d.fps)
    sim = HeliSim(batch_size=1)
    sim.engine_on = False
    glide, flare = [], []
    for k in range(min(n_demos, len(d))):
        xs, om = tr["true_state"][k].double(), tr["true_rotor_speed"][k].double()
        for i in range(max(0, int(cut[k])), int(d.lengths[k]), every):
            alt = float(-xs[i, 2])
            if alt < 0.5:
                break
            o = []
            for du in (-0.05, 0.05):
                u = d.action[k, i].clone()
                u[3] += du
                sim.reset(xs[i][None], rotor_speed=float(om[i]), action=u[None])
                o.append(float(sim.true_accel(with_rotor=True)[0, 6]))
            (glide if alt > 10 else flare if alt < 5 else []).append((o[1] - o[0]) / 0.1)
    med = lambda v: float(torch.tensor(v).median()) if v else float("nan")  # noqa: E731
    return {"glide": med(glide), "flare": med(flare), "n_glide": len(glide), "n_flare": len(flare)}


def main() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_paper import _run as _sh  # the project's commands as subprocesses, logged

    from heli_torch.data import load_demos
    from heli_torch.workflows.autorotation import crash_free_episodes, run_autorotation

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT / "outputs" / "bench_demos")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_autorotation")
    ap.add_argument("--n-demos", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1, help="seed of the demos")
    ap.add_argument("--flight-seed", type=int, default=0, help="seed of the flights (wind, sensor noise)")
    ap.add_argument("--rotor-weight", type=float, default=0.0, help="cost per (rad/s)^2 of rotor-speed error")
    ap.add_argument("--rotor-scale", default="all", choices=("all", "thrust"),
                    help="the single 14-D model: s scales every control term (survey eq. 12) or the thrust only")
    ap.add_argument("--fit-rows", default="rotor+thrust", choices=("rotor", "rotor+thrust"),
                    help="rows of the 14-D model from the engine-off identification flights")
    ap.add_argument("--alignment-drift", default="estimate", choices=("centered", "tracking", "estimate", "none"),
                    help="train.py's learning.alignment_drift. The default here is the paper's view (estimate), not "
                         "train.py's default (tracking). In the steady glide only the altitude tells time: with the "
                         "centered view the pilots' altitude errors read as timing and the 14-D local controller "
                         "crashes in 3 of 3 flight seeds; at train.py's default it lands (0.71-0.96 m/s), with estimate "
                         "softer (0.26-0.41 m/s; README \"Autorotation\")")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    demos, sysid = a.data / "autorotation", a.data / "autorotation_sysid"
    if not (demos / "meta" / "info.json").exists():
        _sh(["-m", "heli_torch.workflows.make_demos", "maneuver=autorotation", f"n_demos={a.n_demos}", f"root={demos}", f"seed={a.seed}"],
            a.out / "make_demos.log")  # fmt: skip
    if not (sysid / "meta" / "info.json").exists():
        _sh(["-m", "heli_torch.workflows.make_demos", "maneuver=autorotation", "n_demos=6", f"root={sysid}", f"seed={a.seed + 1}",
             "pilot.stick_noise=[0.05,0.05,0.03,0.15]"], a.out / "make_sysid.log")  # fmt: skip
    d = load_demos(demos)
    keep = crash_free_episodes(d.state.double(), d.lengths)
    print(f"demos: {len(d)}, crash-free by their recordings: {keep}")
    learned = a.out / f"learned_{a.alignment_drift}"
    if not (learned / "summary.json").exists():
        _sh(["train.py", f"dataset.root={demos}", "dataset.episodes=[" + ",".join(str(d.episode_index[k]) for k in keep) + "]",
             f"out_dir={learned}", "progress=false", "resume=true", f"learning.alignment_drift={a.alignment_drift}"],
            a.out / f"train_{a.alignment_drift}.log")  # fmt: skip
    r = run_autorotation({"learned": str(learned), "out_dir": str(a.out / "fly"), "overwrite": True, "seed": a.flight_seed,
                          "control": {"dt": 0.05, "horizon": 40}, "identification": str(sysid), "rotor_scale": a.rotor_scale,
                          "rotor_fit_rows": a.fit_rows, "rotor_weight": a.rotor_weight})  # fmt: skip
    lines = ["| controller | crashed | touchdown sink (m/s) | rotor speed at touchdown (rad/s) | RMS pos vs target (m) |", "|---|---|---|---|---|"]
    dem = r["rows"].get("demos")
    if dem:
        ok = [t for t, c in zip(dem["touchdowns"], dem["crashed"]) if not c and t["touched_down"]]
        sink = [t["vertical_speed_m_s"] for t in ok]
        om = [t["rotor_speed_rad_s"] for t in ok]
        lines.append(f"| (a) human demos | {sum(dem['crashed'])}/{len(dem['crashed'])} | {min(sink):.2f}-{max(sink):.2f} (not crashed) | "
                     f"{min(om):.0f}-{max(om):.0f} | - |")  # fmt: skip
    labels = {"rotor_local": "14-D local models (rotor-speed row) along the trajectory",
              "local_13d": "13-D local models (no rotor speed)",
              "rotor_model": "14-D single identified model" + (" (thrust scaled by (Omega/Omega_0)^2)" if a.rotor_scale == "thrust" else ""),
              "crude_13d": "13-D crude model (no rotor speed)"}  # fmt: skip
    for key, label in labels.items():
        row = r["rows"][key]
        td = row["touchdown"]
        f = lambda v, s="{:.2f}": "-" if v is None else s.format(v)  # noqa: E731
        lines.append(f"| {label} | {'yes' if row['crashed'] else 'no'} | {f(td['vertical_speed_m_s'])} | {f(td['rotor_speed_rad_s'], '{:.0f}')} | "
                     f"{row['vs_target']['rms_pos_m']:.2f} |")  # fmt: skip
    md = "\n".join(lines)
    print(md)
    (a.out / f"autorotation_seed{a.flight_seed}.md").write_text(md + "\n")
    print(f"rotor model (identification flights): {r['rotor_params']}")
    sens = collective_sensitivity(demos)
    r["true_collective_sensitivity"] = sens
    r["alignment_drift"] = a.alignment_drift
    (a.out / f"autorotation_seed{a.flight_seed}.json").write_text(json.dumps(r, indent=1, default=str) + "\n")
    print(f"true dOmegadot/du4 along the demos (simulator, ground truth): glide {sens['glide']:+.1f}, flare {sens['flare']:+.1f} "
          f"(rad/s^2 per unit collective; medians of {sens['n_glide']} / {sens['n_flare']} points); "
          f"identified E_5 {r['rotor_params']['E_5']:+.1f}; local E_5 glide {r['local_E_5']['glide']:+.1f}, flare {r['local_E_5']['flare']:+.1f}")


if __name__ == "__main__":
    main()
