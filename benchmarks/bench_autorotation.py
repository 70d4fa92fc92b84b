#!/usr/bin/env python
"""Autorotation: engine off, glide, flare and touchdown, flown by receding-horizon DDP.

    .venv/bin/python benchmarks/bench_autorotation.py [--data outputs/bench_demos]
        [--out outputs/bench_autorotation] [--n-demos 10] [--seed 1]

Steps (every input is a recording; the ground-truth sidecar scores only):

1. 10 human-like autorotation demos in the full-effects simulator (``DIR/autorotation``)
   and 6 identification flights of the same maneuver with an excited collective
   (``DIR/autorotation_sysid``, stick noise 0.15 on the collective), both reused when
   present;
2. the demos that end in a hard ground contact are left out, detected from the
   recordings (:func:`heli_torch.workflows.autorotation.crash_free_episodes`);
3. ``train.py`` on the others (``dataset.episodes=[...]``);
4. :func:`heli_torch.workflows.autorotation.run_autorotation`: the rotor-speed model
   identified on the identification flights' engine-off frames, the rotor-speed
   reference from the aligned demos, the flight from the engine cut with the 14-D model
   (thrust scaled by ``(Omega/Omega_0)^2``, ``rotor_scale=thrust``; and the survey's
   scaling of every control term, ``rotor_scale=all``) and with the 13-D crude model.

Prints touchdown sink rate, rotor speed at touchdown, crashes, for the demos and each
controller; writes ``<out>/autorotation.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_paper import _run as _sh  # the project's commands as subprocesses, logged

    from heli_torch.data import load_demos
    from heli_torch.workflows.autorotation import crash_free_episodes, run_autorotation

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT / "outputs" / "bench_demos")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_autorotation")
    ap.add_argument("--n-demos", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    demos, sysid = a.data / "autorotation", a.data / "autorotation_sysid"
    if not (demos / "meta" / "info.json").exists():
        _sh(["-m", "heli_torch.data.make_demos", "maneuver=autorotation", f"n_demos={a.n_demos}", f"root={demos}", f"seed={a.seed}"],
            a.out / "make_demos.log")  # fmt: skip
    if not (sysid / "meta" / "info.json").exists():
        _sh(["-m", "heli_torch.data.make_demos", "maneuver=autorotation", "n_demos=6", f"root={sysid}", f"seed={a.seed + 1}",
             "pilot.stick_noise=[0.05,0.05,0.03,0.15]"], a.out / "make_sysid.log")  # fmt: skip
    d = load_demos(demos)
    keep = crash_free_episodes(d.state.double(), d.lengths)
    print(f"demos: {len(d)}, crash-free by their recordings: {keep}")
    learned = a.out / "learned"
    if not (learned / "summary.json").exists():
        _sh(["train.py", f"dataset.root={demos}", "dataset.episodes=[" + ",".join(str(d.episode_index[k]) for k in keep) + "]",
             f"out_dir={learned}", "progress=false", "resume=true"], a.out / "train.log")  # fmt: skip
    results = {}
    for scale in ("thrust", "all"):
        r = run_autorotation({"learned": str(learned), "out_dir": str(a.out / f"fly_{scale}"), "overwrite": True, "seed": 0,
                              "control": {"dt": 0.05, "horizon": 40}, "identification": str(sysid), "rotor_scale": scale})  # fmt: skip
        results[scale] = r
    lines = ["| controller | crashed | touchdown sink (m/s) | rotor speed at touchdown (rad/s) | RMS pos vs target (m) |", "|---|---|---|---|---|"]
    dem = results["thrust"]["rows"].get("demos")
    if dem:
        ok = [t for t, c in zip(dem["touchdowns"], dem["crashed"]) if not c and t["touched_down"]]
        sink = [t["vertical_speed_m_s"] for t in ok]
        om = [t["rotor_speed_rad_s"] for t in ok]
        lines.append(f"| (a) human demos | {sum(dem['crashed'])}/{len(dem['crashed'])} | {min(sink):.2f}-{max(sink):.2f} (not crashed) | "
                     f"{min(om):.0f}-{max(om):.0f} | - |")  # fmt: skip
    for label, key, scale in (("13-D crude model (no rotor speed)", "crude_13d", "thrust"),
                              ("14-D rotor model, thrust scaled by (Omega/Omega_0)^2", "rotor_model", "thrust"),
                              ("14-D rotor model, every control term scaled (survey eq. 12)", "rotor_model", "all")):  # fmt: skip
        r = results[scale]["rows"][key]
        td = r["touchdown"]
        f = lambda v, s="{:.2f}": "-" if v is None else s.format(v)  # noqa: E731
        lines.append(f"| {label} | {'yes' if r['crashed'] else 'no'} | {f(td['vertical_speed_m_s'])} | {f(td['rotor_speed_rad_s'], '{:.0f}')} | "
                     f"{r['vs_target']['rms_pos_m']:.2f} |")  # fmt: skip
    md = "\n".join(lines)
    print(md)
    (a.out / "autorotation.md").write_text(md + "\n")
    (a.out / "autorotation.json").write_text(json.dumps({k: {kk: vv for kk, vv in v.items()} for k, v in results.items()}, indent=1, default=str) + "\n")
    print(f"rotor model (identification flights): {results['thrust']['rotor_params']}")


if __name__ == "__main__":
    main()
