"""Time heli_torch.data on a 5-episode x 500-frame dataset, beside plain lerobot.

    .venv/bin/python benchmarks/bench_data.py [--episodes 5] [--frames 500]

Peers, in the same process:
* write: ``write_dataset`` (validation + LeRobot add_frame/save_episode + atomic rename)
  vs the bare LeRobot loop (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode``);
* read: ``load_demos`` (bulk columns, checks, padding) vs iterating ``LeRobotDataset.__getitem__``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's heli_torch, not another checkout's install

from heli_torch.data import load_demos, schema, write_dataset
from heli_torch.data.quiet import import_lerobot, quiet


def _episodes(k: int, n: int) -> list[dict]:
    gen = torch.Generator().manual_seed(0)
    eps = []
    for e in range(k):
        s = torch.randn(n, 13, generator=gen, dtype=torch.float64)
        q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
        s[:, 6:10] = q / q.norm(dim=1, keepdim=True)
        eps.append(dict(state=s, action=torch.rand(n, 4, generator=gen, dtype=torch.float64) * 2 - 1,
                        rotor_speed=150 + torch.rand(n, generator=gen, dtype=torch.float64), task=f"m{e % 2}"))  # fmt: skip
    return eps


def _lerobot_write(root: Path, eps: list[dict], fps: int) -> None:
    LeRobotDataset = import_lerobot()
    with quiet():
        ds = LeRobotDataset.create("bench/raw", fps=fps, features=schema.features(True), root=root, use_videos=False)
        for ep in eps:
            s, a, r = (np.asarray(ep[k], dtype=np.float32) for k in ("state", "action", "rotor_speed"))
            for i in range(len(s)):
                ds.add_frame({schema.STATE_KEY: s[i], schema.ACTION_KEY: a[i], schema.ROTOR_KEY: r[i : i + 1], "task": ep["task"]})
            ds.save_episode()
        ds.finalize()


def _lerobot_read(root: Path) -> int:
    LeRobotDataset = import_lerobot()
    with quiet():
        ds = LeRobotDataset("bench/raw", root=root)
        return sum(int(ds[i]["frame_index"]) >= 0 for i in range(len(ds)))


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--frames", type=int, default=500)
    args = p.parse_args()
    eps = _episodes(args.episodes, args.frames)
    t_import = _time(import_lerobot)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t_raw_w = _time(lambda: _lerobot_write(tmp / "raw", eps, 50))
        t_ours_w = _time(lambda: write_dataset(tmp / "ours", eps, fps=50))
        t_ours_r_cold = _time(lambda: load_demos(tmp / "ours"))
        t_ours_r = _time(lambda: load_demos(tmp / "ours"))
        t_raw_r = _time(lambda: _lerobot_read(tmp / "raw"))
    print(f"{args.episodes} episodes x {args.frames} frames; lerobot import {t_import:.2f} s (once per process)")
    print(f"write  heli_torch {t_ours_w:.3f} s   lerobot loop {t_raw_w:.3f} s   ratio {t_ours_w / t_raw_w:.2f}")
    print(f"read   heli_torch {t_ours_r:.3f} s (first {t_ours_r_cold:.3f} s, builds the datasets cache)   "
          f"lerobot __getitem__ loop {t_raw_r:.3f} s   ratio {t_ours_r / t_raw_r:.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
