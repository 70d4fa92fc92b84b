"""The demo dataset schema (a LeRobot v3 dataset), shared by readers and writers.

Features (one frame per recorded sample, one episode per demonstration, task = the
maneuver name):

* ``observation.state``: float32 [13], names :data:`heli_torch.state.STATE_NAMES`
  (position NED m, velocity NED m/s, quaternion body->NED scalar first, body rates rad/s)
* ``action``: float32 [4], names :data:`heli_torch.state.CONTROL_NAMES`, in [-1, 1];
  ``action[t]`` is held from frame t to frame t+1
* ``observation.rotor_speed`` (optional): float32 [1], rad/s

Ground truth of simulated datasets (intended trajectory, true time warps, effects
switched on) lives in a sidecar next to the dataset root, ``<root>.truth.json`` and
``<root>.truth.safetensors``; learning code never reads it.
"""

from __future__ import annotations

from ..state import CONTROL_NAMES, STATE_NAMES

STATE_KEY = "observation.state"
ACTION_KEY = "action"
ROTOR_KEY = "observation.rotor_speed"
ROTOR_NAMES = ("rotor_speed",)

DEFAULT_REPO_ID = "heli_torch/demos"
DEFAULT_FPS = 50

TRUTH_JSON_SUFFIX = ".truth.json"
TRUTH_TENSORS_SUFFIX = ".truth.safetensors"

# Columns LeRobot adds to every frame itself (never user features).
LEROBOT_DEFAULT_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# Reader/writer checks: |‖q‖ - 1| of the stored (float32) quaternion, and the slack on
# timestamp_i - timestamp_0 - i / fps (LeRobot's own default ``tolerance_s``).
QUAT_NORM_TOL = 1e-3
TIMESTAMP_TOL_S = 1e-4


def features(with_rotor_speed: bool = False, extra: dict[str, list[str]] | None = None) -> dict:
    """LeRobot ``features`` dict of the schema (for ``LeRobotDataset.create``).

    ``extra`` maps further float32 feature keys to their value names (e.g.
    ``{"observation.bias": list(ACCEL_NAMES)}``); readers ignore keys they do not know.
    """
    f = {
        STATE_KEY: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": (len(CONTROL_NAMES),), "names": list(CONTROL_NAMES)},
    }
    if with_rotor_speed:
        f[ROTOR_KEY] = {"dtype": "float32", "shape": (1,), "names": list(ROTOR_NAMES)}
    for key, names in (extra or {}).items():
        f[key] = {"dtype": "float32", "shape": (len(names),), "names": list(names)}
    return f
