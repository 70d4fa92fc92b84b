"""The checks every demo dataset passes, shared by the reader and the writer.

LeRobot itself accepts NaN frames, non-unit quaternions, one-frame episodes and
timestamps that disagree with ``fps``; learning from multiple demonstrations cannot, so
heli_torch checks them here and raises :class:`DatasetError` naming the dataset root,
the episode, the frame and what was expected.

Frame checks, in order (the first offending frame is reported):

1. every episode has at least 2 frames (one transition: ``action[t]`` is held from
   frame t to t+1);
2. ``frame_index`` runs 0..N-1 within each episode (no duplicates, no gaps);
3. every value of the known features (and ``timestamp``) is finite;
4. the attitude quaternion of ``observation.state`` has ``| ||q|| - 1 | <= QUAT_NORM_TOL``;
5. timestamps increase strictly, and ``|t_i - t_0 - i / fps| <= tolerance_s`` (plus a
   few float32 ulps of ``t_i``, the storage precision).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..state import CONTROL_NAMES, QUAT, STATE_NAMES
from .schema import (
    ACTION_KEY,
    QUAT_NORM_TOL,
    ROTOR_KEY,
    ROTOR_NAMES,
    STATE_KEY,
    TIMESTAMP_TOL_S,
)

__all__ = ["DatasetError", "check_features", "check_frames", "EXPECTED_FEATURES"]

# key -> (width, names); the rotor speed is optional.
EXPECTED_FEATURES = {
    STATE_KEY: (len(STATE_NAMES), list(STATE_NAMES)),
    ACTION_KEY: (len(CONTROL_NAMES), list(CONTROL_NAMES)),
    ROTOR_KEY: (1, list(ROTOR_NAMES)),
}
_REQUIRED = (STATE_KEY, ACTION_KEY)
_FLOAT_DTYPES = ("float32", "float64")


class DatasetError(ValueError):
    """A dataset (or episodes about to be written) that breaks the heli_torch schema.

    Attributes ``root``, ``episode`` and ``frame`` locate the problem (``None`` where it
    concerns the whole dataset or the whole episode).
    """

    def __init__(self, root: str | Path | None, message: str, episode: int | None = None, frame: int | None = None):
        self.root = root
        self.episode = episode
        self.frame = frame
        where = f"dataset {root}" if root is not None else "dataset"
        if episode is not None:
            where += f": episode {episode}"
            if frame is not None:
                where += f", frame {frame}"
        super().__init__(f"{where}: {message}")


def check_features(root: str | Path | None, features: dict) -> bool:
    """Check a LeRobot ``features`` dict against the schema; return whether rotor speed is present.

    Raises:
        DatasetError: a required feature is missing, or a known feature has a dtype other
            than float32/float64, a shape other than ``(width,)`` or names other than the
            schema's (their order is the meaning of each column).
    """
    if not isinstance(features, dict):
        raise DatasetError(root, f"meta/info.json 'features' is {type(features).__name__}; expected a dict")
    for key, (width, names) in EXPECTED_FEATURES.items():
        if key not in features:
            if key in _REQUIRED:
                raise DatasetError(
                    root, f"missing feature '{key}' (expected float32 shape ({width},) named {names}); "
                    f"features present: {sorted(features)}"
                )
            continue
        f = features[key]
        dtype, shape, got_names = f.get("dtype"), tuple(f.get("shape") or ()), f.get("names")
        if dtype not in _FLOAT_DTYPES:
            raise DatasetError(root, f"feature '{key}' has dtype {dtype!r}; expected one of {_FLOAT_DTYPES}")
        if shape != (width,):
            raise DatasetError(root, f"feature '{key}' has shape {shape}; expected ({width},) named {names}")
        if got_names is not None and list(got_names) != names:
            raise DatasetError(root, f"feature '{key}' has names {got_names}; expected {names}")
    return ROTOR_KEY in features


def check_frames(
    root: str | Path | None,
    episode_index: np.ndarray,
    frame_index: np.ndarray,
    columns: dict[str, np.ndarray],
    timestamps: np.ndarray | None = None,
    fps: float | None = None,
    tolerance_s: float = TIMESTAMP_TOL_S,
) -> None:
    """Run the frame checks (module docstring) on rows sorted by (episode, frame).

    Args:
        episode_index: (R,) int, non-decreasing.
        frame_index: (R,) int, the stored frame index of each row.
        columns: key -> (R, k) float values as stored; ``STATE_KEY`` gets the quaternion check.
        timestamps: (R,) s, or None to skip the timestamp checks (the writer stamps
            frames itself).
        fps: frames per second, needed with ``timestamps``.
        tolerance_s: slack on ``t_i - t_0 - i / fps`` (s).

    Raises:
        DatasetError naming the first offending episode and frame.
    """
    ep = np.asarray(episode_index)
    R = ep.shape[0]
    new = np.ones(R, dtype=bool)
    new[1:] = ep[1:] != ep[:-1]
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, R))
    position = np.arange(R) - np.repeat(starts, counts)  # expected frame index of each row

    short = np.flatnonzero(counts < 2)
    if short.size:
        k = short[0]
        raise DatasetError(
            root, f"has {counts[k]} frame; expected at least 2 (one transition: action[t] "
            "is held from frame t to t+1)", int(ep[starts[k]]), 0
        )

    bad = np.flatnonzero(np.asarray(frame_index) != position)
    if bad.size:
        r = bad[0]
        raise DatasetError(
            root, f"frame_index is {int(frame_index[r])}; expected {int(position[r])} "
            "(frame indices 0..N-1 without duplicates or gaps)", int(ep[r]), int(position[r])
        )

    named = dict(columns)
    if timestamps is not None:
        named["timestamp"] = np.asarray(timestamps)[:, None]
    for key, values in named.items():
        finite = np.isfinite(values)
        bad = np.flatnonzero(~finite.all(axis=1))
        if bad.size:
            r = bad[0]
            col = int(np.flatnonzero(~finite[r])[0])
            what = "NaN" if np.isnan(values[r, col]) else "inf"
            names = EXPECTED_FEATURES.get(key, (0, None))[1]
            label = names[col] if names and col < len(names) else f"[{col}]"
            raise DatasetError(
                root, f"{key} has {what} in {label}; expected finite values", int(ep[r]), int(position[r])
            )

    if STATE_KEY in columns:
        norm = np.linalg.norm(np.asarray(columns[STATE_KEY][:, QUAT], dtype=np.float64), axis=1)
        bad = np.flatnonzero(np.abs(norm - 1.0) > QUAT_NORM_TOL)
        if bad.size:
            r = bad[0]
            raise DatasetError(
                root, f"{STATE_KEY} quaternion (quat_w, quat_x, quat_y, quat_z) has norm {norm[r]:.6g}; "
                f"expected a unit quaternion (|norm - 1| <= {QUAT_NORM_TOL:g})", int(ep[r]), int(position[r])
            )

    if timestamps is not None:
        if fps is None or not fps > 0:
            raise ValueError(f"fps: expected a positive number with timestamps, got {fps!r}")
        t = np.asarray(timestamps, dtype=np.float64)
        step = np.diff(t)
        bad = np.flatnonzero((step <= 0) & ~new[1:]) + 1
        if bad.size:
            r = bad[0]
            raise DatasetError(
                root, f"timestamp {t[r]:.6g} s is not after the previous frame's {t[r - 1]:.6g} s; "
                "expected strictly increasing timestamps", int(ep[r]), int(position[r])
            )
        t0 = np.repeat(t[starts], counts)
        expected = t0 + position / fps
        slack = tolerance_s + 4 * np.finfo(np.float32).eps * np.abs(t)  # float32 storage
        bad = np.flatnonzero(np.abs(t - expected) > slack)
        if bad.size:
            r = bad[0]
            raise DatasetError(
                root, f"timestamp {t[r]:.6g} s is inconsistent with fps {fps:g}: expected "
                f"{expected[r]:.6g} s (first timestamp + frame / fps, within {tolerance_s:g} s)",
                int(ep[r]), int(position[r])
            )
