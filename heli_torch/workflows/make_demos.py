"""Fly human-like demonstrations in the simulator and write them as a LeRobot dataset.

Thin glue: :func:`heli_torch.sim.fly.fly` with ``n_demos`` :class:`~heli_torch.sim.pilot.HumanPilot`
s, :func:`heli_torch.sim.fly.intended_trajectory`, then
:func:`heli_torch.data.io.write_dataset` (the measured demos) and
:func:`heli_torch.data.io.write_ground_truth` (the sidecar: intended trajectory, each
demo's true time warp and true states, the world and the pilots; never read by learning).

Command line (key=value overrides, composed with Hydra from ``conf/make_demos.yaml``)::

    python -m heli_torch.workflows.make_demos maneuver=flip n_demos=5 root=DIR seed=0 \\
        [fps=50] [overwrite=false] [sim.wind.enabled=false] ...

Errors print one line and exit with status 2.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Mapping

__all__ = ["make_demos", "main"]


def _pilot_seed(seed: int, k: int) -> int:
    return 1000 * int(seed) + int(k)


def make_demos(
    maneuver: str,
    n_demos: int,
    root: str | Path,
    seed: int = 0,
    fps: int = 50,
    overwrite: bool = False,
    sim: Mapping[str, Any] | None = None,
    pilot: Mapping[str, Any] | None = None,
) -> dict:
    """Fly and write ``n_demos`` demos of ``maneuver`` into the dataset ``root``.

    Args:
        maneuver: a name of :data:`heli_torch.sim.maneuvers.MANEUVERS`.
        n_demos: number of demonstrations (one HumanPilot each, seeds ``1000 seed + k``).
        root: dataset directory (LeRobot v3); the sidecar goes next to it.
        seed: the simulator's seed (wind, sensor noise) and the pilots' base seed.
        fps: recording rate (Hz).
        overwrite: replace an existing dataset and sidecar.
        sim: :meth:`SimConfig.from_dict` overrides (default: every effect on).
        pilot: :class:`~heli_torch.sim.pilot.HumanPilot` keyword overrides, e.g.
            ``{"stick_noise": [0.03, 0.03, 0.03, 0.12]}`` for identification flights
            with an excited collective.

    Returns:
        a summary dict (root, lengths, crashed, rms_m per demo vs the intended trajectory).

    Raises:
        ValueError: bad arguments (unknown maneuver, n_demos < 1, bad sim keys).
        FileExistsError: ``root`` exists and ``overwrite`` is False.
    """
    import torch

    from ..sim.config import SimConfig
    from ..sim.fly import fly, intended_trajectory, position_rms, quiet_config
    from ..sim.maneuvers import get_maneuver
    from ..sim.pilot import HumanPilot
    from ..data.io import write_dataset, write_ground_truth

    if int(n_demos) < 1:
        raise ValueError(f"n_demos must be >= 1, got {n_demos}")
    if int(fps) < 1:
        raise ValueError(f"fps must be a positive integer, got {fps}")
    m = get_maneuver(str(maneuver))
    cfg = SimConfig.from_dict(dict(sim or {}))
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists (pass overwrite=true to replace it)")
    import inspect

    pkw = {k: v for k, v in dict(pilot or {}).items() if v is not None}
    allowed = set(inspect.signature(HumanPilot).parameters) - {"seed"}
    if set(pkw) - allowed:
        raise ValueError(f"pilot: unknown key(s) {sorted(set(pkw) - allowed)}; expected among {sorted(allowed)}")
    pkw = {k: tuple(v) if isinstance(v, list) else v for k, v in pkw.items()}
    pilots = [HumanPilot(seed=_pilot_seed(seed, k), **pkw) for k in range(int(n_demos))]
    result = fly(m, pilots, cfg, fps=fps, seed=int(seed))
    intended = intended_trajectory(m, cfg, fps=fps)
    rms = position_rms(result, intended)
    episodes = []
    for b in range(len(pilots)):
        ep = result.episode(b)
        episodes.append(
            {
                "state": ep["state"].to(torch.float32).numpy(),
                "action": ep["action"].to(torch.float32).numpy(),
                "rotor_speed": ep["rotor_speed"].to(torch.float32).numpy(),
                "task": m.name,
            }
        )
    write_dataset(root, episodes, fps=int(fps), overwrite=overwrite)
    tensors = {
        "intended_state": intended.states,
        "intended_action": intended.actions,
        "intended_rotor_speed": intended.rotor_speed,
        "intended_time": intended.times,
        "time_warp": result.time_warp,
        "lengths": result.lengths,
        "true_state": result.true_states,
        "true_rotor_speed": result.true_rotor_speed,
    }
    meta = {
        "maneuver": m.metadata(),
        "fps": int(fps),
        "seed": int(seed),
        "n_demos": int(n_demos),
        "units": {"state": "NED m, m/s, quat body->NED (w,x,y,z), rad/s", "time_warp": "s (nominal maneuver time)"},
        "tensors": {
            "intended_*": "PerfectPilot flight with wind and sensor noise off (frames at s = t)",
            "time_warp": "(K, N) nominal maneuver time flown at each frame; valid up to lengths[k]",
            "true_state": "(K, N, 13) true states of the demos (the dataset holds the measured ones)",
        },
        "sim_config": cfg.to_dict(),
        "effects_on": list(cfg.enabled_effects()) + (["sensors"] if cfg.sensors.enabled else []),
        "intended_sim_config": quiet_config(cfg).to_dict(),
        "pilots": result.pilots,
        "crashed": [bool(c) for c in result.crashed],
        "rms_vs_intended_m": [float(v) for v in rms],
        "intended_crashed": bool(intended.crashed),
    }
    write_ground_truth(root, tensors, meta, overwrite=overwrite)
    return {
        "root": str(root),
        "lengths": [int(v) for v in result.lengths],
        "crashed": meta["crashed"],
        "rms_m": meta["rms_vs_intended_m"],
    }


def _parse(argv: list[str]) -> dict:
    """Compose ``conf/make_demos.yaml`` with the key=value overrides (Hydra)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    for a in argv:
        if "=" not in a:
            raise ValueError(f"argument {a!r}: expected key=value (e.g. maneuver=flip n_demos=5 root=DIR)")
    conf_dir = Path(__file__).resolve().parents[2] / "conf"
    with initialize_config_dir(config_dir=str(conf_dir), version_base=None):
        cfg = compose(config_name="make_demos", overrides=list(argv))
    return OmegaConf.to_container(cfg, resolve=True)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg = _parse(argv)
        if cfg.get("root") in (None, ""):
            raise ValueError("root: required (root=DIR, the dataset directory)")
        summary = make_demos(
            maneuver=cfg["maneuver"],
            n_demos=int(cfg["n_demos"]),
            root=cfg["root"],
            seed=int(cfg["seed"]),
            fps=int(cfg["fps"]),
            overwrite=bool(cfg["overwrite"]),
            sim=cfg.get("sim") or {},
            pilot=cfg.get("pilot") or {},
        )
    except Exception as exc:  # noqa: BLE001 - the command prints one line, no traceback
        msg = str(exc).strip().splitlines()
        print(f"make_demos: error: {type(exc).__name__}: {msg[0] if msg else ''}", file=sys.stderr)
        return 2
    rms = ", ".join(f"{v:.2f}" for v in summary["rms_m"])
    print(
        f"make_demos: wrote {len(summary['lengths'])} '{cfg['maneuver']}' demos to {summary['root']} "
        f"(frames {summary['lengths']}, crashed {sum(summary['crashed'])}, RMS vs intended [{rms}] m)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
