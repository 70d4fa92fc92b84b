"""model.learn=true (issue 13) against least squares and the default model, on the same demos.

    .venv/bin/python benchmarks/bench_model_learning.py --sim DIR [--foreign ../shared/foreign/racetrack] --out DIR [--from-default 25]

For each dataset the first K-1 demos are learned from and the last is held out. Three
crude models, each then used by train.py on those K-1 demos:

* ``identify``: least squares on the K-1 demos (heli_torch.dynamics.identify, the fit
  ``python -m heli_torch.identify`` runs);
* ``default``: conf/identified/sim_crude.json (identified on 20 min of excitation
  flights of the project's full simulator), used as given;
* ``learn``: model.learn=true: the crude model learned from the K-1 demos by maximum
  likelihood, each demo a flight with its recorded controls (EM / ECME through the
  extended smoother, heli_torch.inference.model_learning), started from the
  least-squares fit on them (whatever model.params selects), then the trajectory with it;
  with each sensor channel's error an AR(1) process learned with the rest
  (``learning.model_sensor_colour=true``, the default);
* ``learn_white``: the same with white sensor noise (``model_sensor_colour=false``);
* ``truth`` (``--sim`` only): the simulator's own parameters, the exact model;
* ``residual``: model.learn=true model.residual=H: the same, with a neural residual on
  the crude accelerations learned with the crude parameters (heli_torch.dynamics.residual).

``--sim-full DIR`` (demos of the full simulator, its effects on; no parameter truth) also
flies the target learned with the identified model in the simulator with each model in
turn and with the paper's local models (eval.py; :func:`flight`).

Printed per model: the parameters' error against the truth (``--sim`` demos flown with
every extra effect off, so the simulator is the crude model with its ``base``
parameters: RMS over the 18 parameters of ``(th - th*) / max(|th*|, 1)``, and weighted by
least squares' covariance, :func:`_weighted_error`), the held-out
1 s open-loop prediction error on the last demo, the learned trajectory's RMS error
against the intended one (sidecar / racetrack.truth.npz; after the best time alignment,
as bench_trajectory.py), and train.py's learning time. One process, models side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from heli_torch.data import load_demos, read_ground_truth  # noqa: E402
from heli_torch.dynamics.crude import PARAM_NAMES  # noqa: E402
from heli_torch.dynamics.identify import fit_and_score  # noqa: E402
from heli_torch.geometry import quat_normalize  # noqa: E402
from heli_torch.metrics import aligned_error  # noqa: E402
from heli_torch.workflows.train import DEFAULT_PARAMS, _prediction, load_dynamics, run_train  # noqa: E402


def _param_error(p: dict, truth: dict) -> float:
    return math.sqrt(sum(((p[k] - truth[k]) / max(abs(truth[k]), 1.0)) ** 2 for k in PARAM_NAMES) / len(PARAM_NAMES))


def _weighted_error(p: dict, truth: dict, ident) -> float:
    """``sqrt(e^T C^+ e / P)``, ``e = th - th*``, C least squares' own covariance of its
    estimate on the same demos (``IdentificationResult.cov``): each parameter counted by
    how well the demos determine it (about 1 for an estimator as accurate as least
    squares; the RMS of :func:`_param_error` is dominated by parameters the demos hardly
    excite, e.g. E_y, the p r coefficient, in flips)."""
    names = list(ident.params)
    e = torch.tensor([p[k] - truth[k] for k in names], dtype=torch.float64)
    ci = torch.linalg.pinv(ident.cov.double())
    return float((e @ ci @ e / len(names)).sqrt())


def _case(root: Path, foreign: bool):
    demos = load_demos(root)
    if foreign:
        truth = np.load(str(root).rstrip("/") + ".truth.npz")
        intended = torch.as_tensor(truth["gt_state"], dtype=torch.float64).clone()
        intended[:, 6:10] = quat_normalize(intended[:, 6:10])
        return demos, intended, None
    from heli_torch.sim.config import SimConfig

    tens, _ = read_ground_truth(root)
    return demos, tens["intended_state"].double(), dict(SimConfig().base)


def run_case(name: str, root: Path, out: Path, foreign: bool, iters: int, only=("identify", "default", "learn"),
             residual: int = 16, param_truth: bool = True) -> list[dict]:  # fmt: skip
    demos, intended, truth = _case(root, foreign)
    truth = truth if param_truth else None
    K = len(demos)
    train_eps = list(range(K - 1))
    tr = demos.select(train_eps)
    held = demos.select([K - 1])
    out.mkdir(parents=True, exist_ok=True)
    res, _ = fit_and_score(tr.state, tr.action, tr.dt, tr.lengths, holdout=0.0)
    ident = out / "identify.json"
    ident.write_text(json.dumps({"params": res.params}))
    rows = []
    variants = [("identify", ident, False, 0), ("default", DEFAULT_PARAMS, False, 0), ("learn", DEFAULT_PARAMS, True, 0),
                ("learn_white", DEFAULT_PARAMS, True, 0), ("residual", DEFAULT_PARAMS, True, residual)]  # fmt: skip
    if truth is not None:  # the exact model (the quiet simulator is the crude model at its base parameters)
        exact = out / "truth.json"
        exact.write_text(json.dumps({"params": {k: float(truth[k]) for k in PARAM_NAMES}}))
        variants.insert(0, ("truth", exact, False, 0))
    for label, params, learn, hidden in variants:
        if label not in only:
            continue
        od = out / label
        cfg = {"dataset": {"root": str(root), "episodes": train_eps}, "out_dir": str(od), "overwrite": True,
               "model": {"params": str(params), "learn": learn, "residual": hidden}, "priors": "auto",
               "learning": {"max_iters": iters, "model_sensor_colour": label != "learn_white"},
               "local_models": {} if label == "identify" else None, "tensorboard": False, "progress": False}  # fmt: skip
        t0 = time.perf_counter()
        summary = run_train(cfg)
        wall = time.perf_counter() - t0
        p = summary["model"]["learned"]["params"] if learn else load_dynamics({"params": str(params)}, torch.float64).params
        model = load_dynamics({"params": str(od / "model.json")} if learn else {"params": str(params)}, torch.float64)
        pred = _prediction(model, held.state, held.action, held.dt, held.lengths)
        traj = load_demos(od / "trajectory")
        x = traj.state[0, : int(traj.lengths[0])].double()
        n = intended.shape[0]
        from heli_torch.metrics import resample

        e = aligned_error(resample(x, n) if abs(x.shape[0] - n) > 1 else x, intended)
        row = {"case": name, "model": label, "param_err": None if truth is None else _param_error(p, truth),
               "param_err_weighted": None if truth is None else _weighted_error(p, truth, res),
               "pred_pos_m": pred["pos_m"], "pred_vel_m_s": pred["vel_m_s"], "pred_att_deg": pred["att_deg"],
               "traj_pos_m": e["rms_pos"], "traj_vel_m_s": e["rms_vel"], "traj_att_deg": e["rms_att_deg"],
               "learn_s": summary["timings_s"]["learn"], "model_s": summary["timings_s"].get("model"), "wall_s": wall,
               "objective": summary["model"].get("learned", {}).get("objective"), "params": p}  # fmt: skip
        rows.append(row)
        if label == "identify" and (od / "local_models.json").exists():
            lp = local_model_prediction(od, held)
            rows.append({"case": name, "model": "local models (identify)", "pred_pos_m": lp["pos_m"], "pred_vel_m_s": lp["vel_m_s"],
                         "pred_att_deg": lp["att_deg"]})  # fmt: skip
            print(f"{name:10s} local models (along the identify target): 1s pred pos {lp['pos_m']:.2f} m vel {lp['vel_m_s']:.2f} m/s "
                  f"att {lp['att_deg']:.1f} deg ({lp['n_rollouts']} rollouts)", flush=True)
        pe = "-" if row["param_err"] is None else f"{row['param_err']:.3f} (weighted {row['param_err_weighted']:.2f})"
        print(f"{name:10s} {label:9s} param_err {pe:>6s}  1s pred pos {pred['pos_m']:.2f} m vel {pred['vel_m_s']:.2f} m/s att {pred['att_deg']:.1f} deg"
              f"  traj pos {e['rms_pos']:.3f} m vel {e['rms_vel']:.3f} m/s att {e['rms_att_deg']:.2f} deg  learn {row['learn_s']:.0f} s"
              + ("" if row["model_s"] is None else f" (model {row['model_s']:.0f} s, L {row['objective']['initial']:.3f} -> {row['objective']['learned']:.3f})"), flush=True)
    return rows


def local_model_prediction(learned: Path, held, horizon_s: float = 1.0) -> dict:
    """The 1 s open-loop prediction of the paper's local models (``learned/local_models``,
    time-indexed along the learned trajectory) on the held-out demo. Local models need the
    demo's time on the learned trajectory: the demo is aligned to it by the best time
    alignment of its states (:func:`heli_torch.metrics.aligned_error`, position and
    attitude), and the rollout from frame ``f`` uses the local model of the hidden step
    aligned to each frame it passes (``theta[tau(f + j)]``), as the refits read the
    training demos' alignment."""
    from heli_torch.dynamics import TimeVaryingCrudeModel
    from heli_torch.dynamics.prediction import multistep_prediction_error
    from heli_torch.models.local import load_local_models

    lm = load_local_models(learned / "local_models")
    traj = load_demos(learned / "trajectory")
    xl = traj.state[0, : int(traj.lengths[0])].double()
    n = int(held.lengths[0])
    x, u = held.state[0, :n].double(), held.action[0, :n].double()
    tau = aligned_error(xl, x)["tau"].double()  # (n,) in the resampled learned trajectory's frames
    M = 2 * (n - 1) + 1
    hidden = (tau * (xl.shape[0] - 1) / (M - 1)).round().long().clamp(0, lm.theta.shape[0] - 1)
    per_frame = TimeVaryingCrudeModel(lm.theta[hidden].contiguous())  # theta of each demo frame
    return multistep_prediction_error(per_frame, x[None], u[None], held.dt, horizon_s, time_indexed=True)


def flight(name: str, out: Path, labels: list[str], seed: int = 0) -> list[dict]:
    """The loop closed in flight (eval.py, receding-horizon DDP at 20 Hz, 2 s horizon, in
    the project's simulator with every effect on): one target, the trajectory learned with
    the identified model, flown by the controller with each model in turn (row "crude"
    with ``model.params``), and with the paper's local models fitted along it (row
    "local", regularised toward the identified model). Same seed: the same gusts and
    sensor noise."""
    from heli_torch.workflows.evaluate import run_eval

    target = out / "identify"
    rows = []
    for label in labels:
        model_file = {"identify": out / "identify.json", "default": DEFAULT_PARAMS}.get(label, out / label / "model.json")
        compare = ["crude", "local"] if label == "identify" else ["crude"]
        m = run_eval({"learned": str(target), "out_dir": str(out / f"flight_{label}"), "overwrite": True, "compare": compare,
                      "refits": 0, "seed": seed, "threads": 1, "model": {"params": str(model_file)}})  # fmt: skip
        for r in compare:
            v = m["rows"][r]
            lab = "local models" if r == "local" else label
            row = {"case": name, "flight": lab, "rms_pos_vs_target_m": v["vs_target"]["rms_pos_m"],
                   "rms_att_vs_target_deg": v["vs_target"]["rms_att_deg"], "rms_pos_vs_intended_m": v.get("vs_intended", {}).get("rms_pos_m"),
                   "crashed": v["crashed"], "median_resolve_s": v["timing_s"]["median_resolve"]}  # fmt: skip
            rows.append(row)
            print(f"{name:10s} flight {lab:13s} vs target {row['rms_pos_vs_target_m']:.3f} m / {row['rms_att_vs_target_deg']:.2f} deg, "
                  f"vs intended {row['rms_pos_vs_intended_m']:.3f} m, crashed {row['crashed']}, re-solve {row['median_resolve_s'] * 1e3:.0f} ms", flush=True)
    return rows


def from_default(name: str, root: Path, foreign: bool, em_iters: int) -> dict:
    """The model learning alone (no trajectory), started from the default model instead of
    least squares, ``em_iters`` EM iterations: where the demos' likelihood leads from far
    away (the old trajectory-level objective stopped at parameter error 0.45 from there)."""
    from heli_torch.dynamics import CrudeModel
    from heli_torch.inference.model_learning import fit_model_to_demos

    demos, _, truth = _case(root, foreign)
    K = len(demos)
    tr, held = demos.select(list(range(K - 1))), demos.select([K - 1])
    model = CrudeModel(load_dynamics({"params": str(DEFAULT_PARAMS)}, torch.float64).params, learnable=True)
    t0 = time.perf_counter()
    fit = fit_model_to_demos(model, tr.state, tr.action, tr.lengths, tr.dt, iterations=em_iters)
    wall = time.perf_counter() - t0
    p = fit.params
    pred = _prediction(CrudeModel(p), held.state, held.action, held.dt, held.lengths)
    row = {"case": name, "model": f"learn-from-default-{em_iters}", "param_err": None if truth is None else _param_error(p, truth),
           "pred_pos_m": pred["pos_m"], "pred_vel_m_s": pred["vel_m_s"], "pred_att_deg": pred["att_deg"], "model_s": wall,
           "log_likelihood": fit.log_likelihood, "params": p}  # fmt: skip
    pe = "-" if row["param_err"] is None else f"{row['param_err']:.3f}"
    print(f"{name:10s} from default, {em_iters} EM iterations: param_err {pe}  1s pred pos {pred['pos_m']:.3f} m vel {pred['vel_m_s']:.3f} m/s "
          f"att {pred['att_deg']:.2f} deg  L {fit.log_likelihood[0]:.3f} -> {fit.log_likelihood[-1]:.3f}  {wall:.0f} s", flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim", type=Path, help="demos flown with every extra effect off (make_demos sim.<effect>.enabled=false)")
    ap.add_argument("--foreign", type=Path, default=None)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sim-full", type=Path, default=None, help="demos of the full simulator (every effect on): no parameter truth; "
                    "adds the flights (eval.py) with every model and the local models")  # fmt: skip
    ap.add_argument("--only", default="truth,identify,default,learn,residual",
                    help="of truth (the exact parameters; --sim only), identify, default, learn, learn_white "
                         "(model.learn with learning.model_sensor_colour=false), residual")  # fmt: skip
    ap.add_argument("--residual", type=int, default=16, help="hidden units of the learned neural residual (model.residual)")
    ap.add_argument("--from-default", type=int, default=0, help="also learn the model alone from the default, this many EM iterations")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    if args.sim is not None:
        rows += run_case("sim-quiet", args.sim, args.out / "sim", False, args.iters, args.only.split(","), args.residual)
        if args.from_default:
            rows.append(from_default("sim-quiet", args.sim, False, args.from_default))
    if args.sim_full is not None:
        only = args.only.split(",")
        rows += run_case("sim-full", args.sim_full, args.out / "sim_full", False, args.iters, only, args.residual, param_truth=False)
        rows += flight("sim-full", args.out / "sim_full", [m for m in ("identify", "default", "learn", "residual") if m in only])
    if args.foreign is not None:
        rows += run_case("racetrack", args.foreign, args.out / "racetrack", True, args.iters, args.only.split(","), args.residual)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
