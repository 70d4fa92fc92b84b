"""Rewrite the golden datasets of tests/test_data.py with the current heli_torch writer.

Run from the repository root:

    .venv/bin/python tests/golden/regenerate.py

It rewrites, next to this file:

* ``demos_v1/``: a LeRobot v3 dataset, 2 episodes (5 and 3 frames), fps 50, with rotor
  speed, written by ``heli_torch.data.write_dataset``;
* ``demos_v1.truth.safetensors`` + ``demos_v1.truth.json``: its ground-truth sidecar;
* ``trajectory_v1/``: a one-episode ``write_trajectory`` dataset with an
  ``observation.bias`` extra feature.

The values are closed-form functions of (episode, frame) defined here, so the tests
compare what they load against these functions, not against the files themselves.
Regenerate only on a deliberate format change (a new lerobot format version, a schema
change), and say so in the commit: the golden files are what makes format drift visible.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
DEMOS = HERE / "demos_v1"
TRAJECTORY = HERE / "trajectory_v1"
FPS = 50
LENGTHS = (5, 3)
TASKS = ("hover", "flip")
BIAS_NAMES = ("acc_u", "acc_v", "acc_w", "acc_p", "acc_q", "acc_r")


def golden_state(k: int, n: int) -> torch.Tensor:
    """(n, 13) float64: pos/vel/rates affine in the frame i, quaternion a rotation of 0.1*(i+k) about an axis."""
    i = torch.arange(n, dtype=torch.float64)[:, None]
    j = torch.arange(13, dtype=torch.float64)[None, :]
    x = 0.25 * i + 0.5 * j - 2.0 * k
    angle = 0.1 * (i[:, 0] + k)
    axis = torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64) / 3.0
    x[:, 6] = torch.cos(angle / 2)
    x[:, 7:10] = torch.sin(angle / 2)[:, None] * axis
    return x


def golden_action(k: int, n: int) -> torch.Tensor:
    """(n, 4) float64 in [-1, 1]."""
    i = torch.arange(n, dtype=torch.float64)[:, None]
    c = torch.arange(4, dtype=torch.float64)[None, :]
    return torch.sin(0.3 * i + c + k)


def golden_rotor_speed(k: int, n: int) -> torch.Tensor:
    """(n,) rad/s."""
    return 150.0 + 0.5 * torch.arange(n, dtype=torch.float64) + 10.0 * k


def golden_episodes() -> list[dict]:
    return [
        dict(state=golden_state(k, n), action=golden_action(k, n), rotor_speed=golden_rotor_speed(k, n), task=TASKS[k])
        for k, n in enumerate(LENGTHS)
    ]


def golden_truth() -> tuple[dict, dict]:
    tau = torch.stack([torch.linspace(0, 4, 5, dtype=torch.float64), torch.tensor([0.0, 2.0, 4.0, 4.0, 4.0], dtype=torch.float64)])
    return {"tau": tau, "effects": torch.tensor([1, 0, 1], dtype=torch.int64)}, {"seed": 7, "effects": ["ground", "none", "gust"], "units": {"tau": "frames"}}


def golden_trajectory() -> dict:
    n = 4
    bias = torch.outer(torch.arange(n, dtype=torch.float64), torch.linspace(-1, 1, 6, dtype=torch.float64))
    return dict(state=golden_state(0, n), action=golden_action(0, n), extra={"observation.bias": (bias, BIAS_NAMES)}, task="learned")


def main() -> None:
    sys.path.insert(0, str(HERE.parents[1]))
    from heli_torch.data import write_dataset, write_ground_truth, write_trajectory

    write_dataset(DEMOS, golden_episodes(), fps=FPS, overwrite=True)
    tensors, meta = golden_truth()
    write_ground_truth(DEMOS, tensors, meta, overwrite=True)
    t = golden_trajectory()
    write_trajectory(TRAJECTORY, t["state"], t["action"], FPS, extra=t["extra"], task=t["task"], overwrite=True)
    print(f"wrote {DEMOS}, its truth sidecar and {TRAJECTORY}")


if __name__ == "__main__":
    main()
