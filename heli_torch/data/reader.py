"""Read a demo dataset (LeRobot v3, any writer) into padded, batched tensors.

``load_demos`` opens the dataset with ``LeRobotDataset(repo_id, root=root)`` offline,
takes the frame table of its ``hf_dataset`` in bulk (no per-frame ``__getitem__``),
groups rows by ``episode_index``, sorts them by ``frame_index``, runs the schema checks
of :mod:`heli_torch.data.validate` and pads the K episodes to the longest one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .quiet import import_lerobot, quiet
from .schema import (
    ACTION_KEY,
    DEFAULT_REPO_ID,
    LEROBOT_DEFAULT_KEYS,
    ROTOR_KEY,
    STATE_KEY,
    TIMESTAMP_TOL_S,
)
from .validate import EXPECTED_FEATURES, DatasetError, check_features, check_frames

__all__ = ["Demos", "load_demos"]

_NUMERIC = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool")


@dataclass
class Demos:
    """K demonstrations padded to the longest, N_max frames.

    Padded frames (``mask`` False) repeat the episode's last frame, so quaternions stay
    unit and nothing downstream sees NaN; their timestamps continue at ``dt`` spacing.

    Attributes:
        state: (K, N_max, 13) pos NED m, vel NED m/s, quaternion body->NED (w,x,y,z), rates rad/s.
        action: (K, N_max, 4) controls in [-1, 1]; action[t] held from frame t to t+1.
        rotor_speed: (K, N_max) rad/s, or None when the dataset has no rotor speed.
        lengths: (K,) long, frames per episode.
        mask: (K, N_max) bool, True on real frames.
        timestamps: (K, N_max) s, as stored.
        fps: frames per second.
        tasks: K task strings (the maneuver of each demonstration).
        episode_index: K episode indices in the dataset.
        root: the dataset root, or None.
        extra: further numeric features of the dataset, key -> (K, N_max, k).
        extra_names: key -> the k value names of each extra feature.
    """

    state: Tensor
    action: Tensor
    rotor_speed: Tensor | None
    lengths: Tensor
    mask: Tensor
    timestamps: Tensor
    fps: float
    tasks: list[str]
    episode_index: list[int]
    root: Path | None = None
    extra: dict[str, Tensor] = field(default_factory=dict)
    extra_names: dict[str, list[str]] = field(default_factory=dict)

    @property
    def dt(self) -> float:
        """Sample period 1 / fps (s)."""
        return 1.0 / self.fps

    def __len__(self) -> int:
        return len(self.tasks)

    def select(self, indices) -> "Demos":
        """The demos at ``indices`` (positions in this batch, in that order), padded to the
        longest of them."""
        idx = [int(i) for i in indices]
        if not idx or any(not 0 <= i < len(self) for i in idx):
            raise ValueError(f"Demos.select: indices must be a non-empty list in 0..{len(self) - 1}, got {idx}")
        t = torch.as_tensor(idx, device=self.lengths.device)
        n = int(self.lengths[t].max())
        pick = lambda x: None if x is None else x[t][:, :n]  # noqa: E731
        return Demos(
            state=pick(self.state), action=pick(self.action), rotor_speed=pick(self.rotor_speed), lengths=self.lengths[t],
            mask=pick(self.mask), timestamps=pick(self.timestamps), fps=self.fps, tasks=[self.tasks[i] for i in idx],
            episode_index=[self.episode_index[i] for i in idx], root=self.root,
            extra={k: v[t][:, :n] for k, v in self.extra.items()}, extra_names=dict(self.extra_names),
        )  # fmt: skip

    def episode(self, k: int) -> dict:
        """Unpadded episode ``k``: dict(state (N,13), action (N,4), timestamps (N,), task,
        episode_index[, rotor_speed (N,)][, extra {key: (N,k)}]), accepted by ``write_dataset``."""
        if not -len(self) <= k < len(self):
            raise IndexError(f"k: expected an episode position in [0, {len(self)}), got {k}")
        n = int(self.lengths[k])
        out = {
            "state": self.state[k, :n],
            "action": self.action[k, :n],
            "timestamps": self.timestamps[k, :n],
            "task": self.tasks[k],
            "episode_index": self.episode_index[k],
        }
        if self.rotor_speed is not None:
            out["rotor_speed"] = self.rotor_speed[k, :n]
        if self.extra:
            out["extra"] = {key: v[k, :n] for key, v in self.extra.items()}
        return out

    def to(self, device: torch.device | str | torch.dtype | None = None, dtype: torch.dtype | None = None) -> "Demos":
        """A copy on ``device`` with floating tensors cast to ``dtype`` (``to(torch.float32)`` works too)."""
        if isinstance(device, torch.dtype):
            device, dtype = None, device

        def move(x):
            if not isinstance(x, Tensor):
                return x
            return x.to(device=device, dtype=dtype if (dtype is not None and x.is_floating_point()) else None)

        changes = {f.name: move(getattr(self, f.name)) for f in fields(self) if f.name not in ("extra",)}
        changes["extra"] = {k: move(v) for k, v in self.extra.items()}
        return replace(self, **changes)


def load_demos(
    root: str | Path,
    repo_id: str | None = None,
    episodes: list[int] | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    *,
    tolerance_s: float = TIMESTAMP_TOL_S,
    extra: bool = True,
) -> Demos:
    """Load and check a demo dataset written by anyone who followed the schema.

    Args:
        root: dataset directory (holding ``meta/info.json``).
        repo_id: LeRobot repo id; only a label here (nothing is downloaded).
        episodes: episode indices to load, in this order; None loads all, sorted.
        dtype, device: of the returned floating tensors.
        tolerance_s: slack on ``t_i - t_0 - i / fps`` (s).
        extra: also load numeric features the schema does not know into ``Demos.extra``.

    Returns:
        :class:`Demos`.

    Raises:
        DatasetError: root missing or not a LeRobot dataset, schema violations (missing
            feature, wrong shape, NaN/inf, non-unit quaternion, one-frame episode,
            timestamps non-increasing or inconsistent with fps), unknown episodes.
    """
    root = Path(root).expanduser()
    info = _read_info(root)
    features = info["features"]
    has_rotor = check_features(root, features)
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or not fps > 0:
        raise DatasetError(root, f"meta/info.json fps is {fps!r}; expected a positive number")
    total = int(info.get("total_episodes", 0))
    if episodes is not None:
        episodes = [int(e) for e in episodes]
        if len(set(episodes)) != len(episodes) or not episodes:
            raise ValueError(f"episodes: expected distinct episode indices, got {episodes}")
        missing = [e for e in episodes if not 0 <= e < total]
        if missing:
            raise DatasetError(root, f"has no episode(s) {missing}; expected indices in [0, {total})")
    extra_keys = [] if not extra else [
        k for k, f in features.items()
        if k not in EXPECTED_FEATURES and k not in LEROBOT_DEFAULT_KEYS
        and f.get("dtype") in _NUMERIC and len(f.get("shape") or ()) <= 1
    ]  # fmt: skip

    LeRobotDataset = import_lerobot()
    with quiet():
        try:
            ds = LeRobotDataset(repo_id or DEFAULT_REPO_ID, root=root, episodes=episodes)
            table = ds.hf_dataset.with_format("arrow")[:]
            meta_lengths = dict(zip(ds.meta.episodes["episode_index"], ds.meta.episodes["length"], strict=True))
            task_of_index = {int(i): str(t) for t, i in ds.meta.tasks["task_index"].items()}
        except DatasetError:
            raise
        except Exception as exc:  # lerobot's own failures, reported with the root
            raise DatasetError(root, f"LeRobot could not open it ({type(exc).__name__}: {exc})") from exc

    for key in ("episode_index", "frame_index", "timestamp", "task_index"):
        if key not in table.column_names:
            raise DatasetError(root, f"frame table has no '{key}' column; expected LeRobot's default columns")
    ep = table["episode_index"].to_numpy()
    fi = table["frame_index"].to_numpy()
    order = np.lexsort((fi, ep))
    ep, fi = ep[order], fi[order]
    ts = table["timestamp"].to_numpy()[order]
    task_idx = table["task_index"].to_numpy()[order]
    cols = {STATE_KEY: _matrix(root, table, STATE_KEY, EXPECTED_FEATURES[STATE_KEY][0], ep, order)}
    cols[ACTION_KEY] = _matrix(root, table, ACTION_KEY, EXPECTED_FEATURES[ACTION_KEY][0], ep, order)
    if has_rotor:
        cols[ROTOR_KEY] = _matrix(root, table, ROTOR_KEY, 1, ep, order)
    check_frames(root, ep, fi, cols, ts, fps, tolerance_s)

    present, starts, counts = np.unique(ep, return_index=True, return_counts=True)
    wanted = episodes if episodes is not None else [int(e) for e in present]
    where = {int(e): i for i, e in enumerate(present)}
    tasks = []
    for e in wanted:
        if e not in where:
            raise DatasetError(root, "has no frames in the data files", e)
        i = where[e]
        if int(meta_lengths.get(e, counts[i])) != counts[i]:
            raise DatasetError(root, f"meta/episodes says {meta_lengths[e]} frames; the data files hold {counts[i]}", e)
        ti = np.unique(task_idx[starts[i] : starts[i] + counts[i]])
        if ti.size != 1 or int(ti[0]) not in task_of_index:
            raise DatasetError(root, f"has task indices {ti.tolist()}; expected one task listed in meta/tasks", e)
        tasks.append(task_of_index[int(ti[0])])

    # Gather (K, N_max) row indices; padding repeats each episode's last row.
    sel = np.array([where[e] for e in wanted])
    lengths = counts[sel]
    n_max = int(lengths.max())
    j = np.arange(n_max)[None, :]
    rows = starts[sel][:, None] + np.minimum(j, lengths[:, None] - 1)
    beyond = np.maximum(j - (lengths[:, None] - 1), 0)

    def gather(a: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(a[rows]))

    timestamps = gather(ts.astype(np.float64)) + torch.from_numpy(beyond / fps)
    extras, extra_names = {}, {}
    for key in extra_keys:
        width = int((features[key].get("shape") or (1,))[0])
        extras[key] = gather(_matrix(root, table, key, width, ep, order))
        names = features[key].get("names")
        extra_names[key] = list(names) if isinstance(names, (list, tuple)) and len(names) == width else [
            f"{key}[{i}]" for i in range(width)
        ]  # fmt: skip
    demos = Demos(
        state=gather(cols[STATE_KEY]),
        action=gather(cols[ACTION_KEY]),
        rotor_speed=gather(cols[ROTOR_KEY][:, 0]) if has_rotor else None,
        lengths=torch.from_numpy(lengths.astype(np.int64)),
        mask=torch.from_numpy(j < lengths[:, None]),
        timestamps=timestamps,
        fps=float(fps),
        tasks=tasks,
        episode_index=[int(e) for e in wanted],
        root=root,
        extra=extras,
        extra_names=extra_names,
    )
    return demos.to(device=device, dtype=dtype)


def _read_info(root: Path) -> dict:
    """``meta/info.json`` of a LeRobot dataset at ``root``, checked before lerobot is imported."""
    if not root.exists():
        raise DatasetError(root, "does not exist; expected a LeRobot dataset directory")
    info_path = root / "meta" / "info.json"
    if not root.is_dir() or not info_path.is_file():
        raise DatasetError(root, "is not a LeRobot dataset; expected a directory with meta/info.json")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(root, f"meta/info.json is unreadable ({exc}); expected LeRobot metadata JSON") from exc
    if not isinstance(info, dict) or "features" not in info:
        raise DatasetError(root, "meta/info.json has no 'features'; expected LeRobot metadata")
    if not any((root / "data").glob("*/*.parquet")):
        raise DatasetError(root, "has no data/*/*.parquet files; expected LeRobot frame data")
    return info


def _matrix(root: Path, table, key: str, width: int, ep_sorted: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Column ``key`` of the frame table as (R, width), rows in ``order``; bad row lengths raise."""
    import pyarrow as pa

    if key not in table.column_names:
        raise DatasetError(root, f"frame table has no '{key}' column; expected it from meta/info.json features")
    col = table[key].combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        if col.type.list_size != width:
            raise DatasetError(root, f"'{key}' rows have {col.type.list_size} values; expected {width}")
        values = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
    elif pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        n = np.diff(col.offsets.to_numpy())[order]
        bad = np.flatnonzero(n != width)
        if bad.size:
            r = bad[0]
            frame = int(r - np.searchsorted(ep_sorted, ep_sorted[r]))
            raise DatasetError(root, f"'{key}' has {n[r]} values; expected {width}", int(ep_sorted[r]), frame)
        values = col.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
        return values[order]
    elif width == 1:  # LeRobot stores shape (1,) features as scalars
        values = col.to_numpy(zero_copy_only=False).reshape(-1, 1)
    else:
        raise DatasetError(root, f"'{key}' column has type {col.type}; expected lists of {width} values")
    return values[order]
