"""Write demo datasets (and learned trajectories) with LeRobot's own writer.

Every episode is checked first (the reader's checks, :mod:`heli_torch.data.validate`),
before anything touches the disk. The dataset is then written with
``LeRobotDataset.create(..., use_videos=False)`` / ``add_frame`` / ``save_episode`` /
``finalize`` into a hidden sibling directory and renamed into place when complete, so a
failure leaves no partial dataset; an existing root is replaced only with
``overwrite=True``, and only after the new dataset is complete.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..state import CONTROL_DIM, STATE_DIM
from . import schema
from .quiet import import_lerobot, quiet
from .schema import ACTION_KEY, DEFAULT_FPS, DEFAULT_REPO_ID, ROTOR_KEY, STATE_KEY
from .validate import DatasetError, check_frames

__all__ = ["write_dataset", "write_trajectory"]

_EPISODE_KEYS = {"state", "action", "rotor_speed", "task", "extra"}
_IGNORED_KEYS = {"timestamps", "episode_index"}  # from Demos.episode(); the writer sets both


def write_dataset(
    root: str | Path,
    episodes: list[dict],
    fps: int = DEFAULT_FPS,
    repo_id: str = DEFAULT_REPO_ID,
    overwrite: bool = False,
    robot_type: str = "heli_torch_sim",
    *,
    extra_names: dict[str, Sequence[str]] | None = None,
) -> Path:
    """Write demonstrations as a LeRobot v3 dataset (no video) at ``root``.

    Episode k becomes ``episode_index`` k with frames stamped ``timestamp = i / fps``.

    Args:
        root: dataset directory to create.
        episodes: K dicts with ``state`` (N,13), ``action`` (N,4), optional
            ``rotor_speed`` (N,) rad/s (all episodes or none), ``task`` (str, the
            maneuver), optional ``extra`` {key: (N,k)} further float32 features (same keys
            in every episode; names from ``extra_names``, else ``key[i]``). Arrays or
            tensors, any float dtype/device; ``timestamps`` / ``episode_index`` keys
            (as in ``Demos.episode``) are ignored.
        fps: frames per second (positive integer, as LeRobot stores it).
        repo_id, robot_type: LeRobot metadata labels.
        overwrite: replace an existing ``root``.
        extra_names: value names of the ``extra`` features.

    Returns:
        ``root`` as an absolute Path.

    Raises:
        FileExistsError: ``root`` exists and ``overwrite`` is False.
        DatasetError: an episode breaks the schema (nothing is written).
        ValueError: bad arguments.
    """
    root = Path(root).expanduser().absolute()
    fps = _check_fps(fps)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists (pass overwrite=True to replace it)")
    prepared, has_rotor, names = _prepare(root, episodes, extra_names)
    features = schema.features(with_rotor_speed=has_rotor, extra=names)

    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        LeRobotDataset = import_lerobot()
        with quiet():
            ds = LeRobotDataset.create(
                repo_id, fps=fps, features=features, root=tmp, robot_type=robot_type, use_videos=False
            )
            try:
                for ep in prepared:
                    task = ep.pop("task")
                    for i in range(len(ep[STATE_KEY])):
                        frame = {key: values[i] for key, values in ep.items()}
                        frame["task"] = task
                        ds.add_frame(frame)
                    ds.save_episode()
            finally:
                ds.finalize()
        _move_into_place(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


def write_trajectory(
    root: str | Path,
    state,
    action,
    fps: int,
    extra: dict | None = None,
    task: str = "learned",
    overwrite: bool = False,
    *,
    rotor_speed=None,
    repo_id: str = "heli_torch/learned",
    robot_type: str = "heli_torch_learned",
) -> Path:
    """Write one trajectory (e.g. the learned target z_t of EM) as a one-episode dataset.

    Same ``observation.state`` / ``action`` features as the demos, plus float32 extras.

    Args:
        state: (T, 13), or (T, 14) with rotor speed Omega (rad/s) last.
        action: (T, 4).
        fps: frames per second.
        extra: {key: (T, k) values, or ((T, k) values, names)}, e.g.
            ``{"observation.bias": (beta, ACCEL_NAMES)}`` for the bias beta_t.
        task: episode task string.
        rotor_speed: (T,) rad/s, when ``state`` is 13-D.

    Returns:
        ``root`` as an absolute Path.
    """
    st = _as_array(state, "state")
    if st.ndim == 2 and st.shape[1] == STATE_DIM + 1:
        if rotor_speed is not None:
            raise ValueError("rotor_speed: given twice (state is 14-D and rotor_speed is set)")
        st, rotor_speed = st[:, :STATE_DIM], st[:, STATE_DIM]
    values, names = {}, {}
    for key, v in (extra or {}).items():
        if isinstance(v, tuple) and len(v) == 2:
            values[key], names[key] = v[0], list(v[1])
        else:
            values[key] = v
    ep = {"state": st, "action": action, "task": task}
    if rotor_speed is not None:
        ep["rotor_speed"] = rotor_speed
    if values:
        ep["extra"] = values
    return write_dataset(root, [ep], fps, repo_id, overwrite, robot_type, extra_names=names)


def _check_fps(fps) -> int:
    numeric = isinstance(fps, (int, float, np.integer, np.floating)) and not isinstance(fps, bool)
    if not numeric or not fps > 0 or fps != int(fps):
        raise ValueError(f"fps: expected a positive integer (LeRobot stores fps as int), got {fps!r}")
    return int(fps)


def _as_array(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array or tensor, got {type(x).__name__}") from exc


def _prepare(root: Path, episodes, extra_names) -> tuple[list[dict], bool, dict[str, list[str]]]:
    """Episodes as float32 LeRobot frame columns, checked like the reader checks them."""
    if not isinstance(episodes, (list, tuple)) or not episodes:
        raise ValueError(f"episodes: expected a non-empty list of dicts, got {type(episodes).__name__}")
    has_rotor = "rotor_speed" in episodes[0] and episodes[0]["rotor_speed"] is not None
    extra_keys = sorted((episodes[0].get("extra") or {}).keys())
    names = {}
    for key in extra_keys:
        if key in schema.LEROBOT_DEFAULT_KEYS or key in (STATE_KEY, ACTION_KEY, ROTOR_KEY) or "/" in key:
            raise ValueError(f"extra: key {key!r} is reserved or contains '/'; expected a new feature name")
    prepared = []
    for k, ep in enumerate(episodes):
        if not isinstance(ep, dict):
            raise ValueError(f"episodes[{k}]: expected a dict, got {type(ep).__name__}")
        unknown = set(ep) - _EPISODE_KEYS - _IGNORED_KEYS
        if unknown:
            raise ValueError(f"episodes[{k}]: unknown keys {sorted(unknown)}; expected {sorted(_EPISODE_KEYS)}")
        task = ep.get("task")
        if not isinstance(task, str) or not task:
            raise DatasetError(root, f"task is {task!r}; expected a non-empty string", k)
        st = _as_array(ep.get("state"), f"episodes[{k}]['state']")
        n = st.shape[0] if st.ndim >= 1 else 0
        if n < 2:
            raise DatasetError(root, f"has {n} frames; expected at least 2 (one transition)", k)
        cols = {STATE_KEY: _shaped(root, k, "state", st, (n, STATE_DIM))}
        cols[ACTION_KEY] = _shaped(root, k, "action", _as_array(ep.get("action"), "action"), (n, CONTROL_DIM))
        rotor = ep.get("rotor_speed")
        if (rotor is not None) != has_rotor:
            raise DatasetError(root, "rotor_speed given for some episodes only; expected all or none", k)
        if has_rotor:
            r = _as_array(rotor, "rotor_speed")
            cols[ROTOR_KEY] = _shaped(root, k, "rotor_speed", r.reshape(-1, 1) if r.ndim == 1 else r, (n, 1))
        ex = ep.get("extra") or {}
        if sorted(ex) != extra_keys:
            raise DatasetError(root, f"extra keys {sorted(ex)}; expected {extra_keys} as in episode 0", k)
        for key in extra_keys:
            v = _as_array(ex[key], f"extra[{key!r}]")
            v = v.reshape(-1, 1) if v.ndim == 1 else v
            width = v.shape[1] if v.ndim == 2 else -1
            cols[key] = _shaped(root, k, key, v, (n, max(width, 1)))
            given = list((extra_names or {}).get(key) or [f"{key}[{i}]" for i in range(width)])
            if len(given) != width:
                raise ValueError(f"extra_names[{key!r}]: {len(given)} names for {width} values")
            names[key] = given
        prepared.append({**cols, "task": task})
    ep_index = np.concatenate([np.full(len(p[STATE_KEY]), k) for k, p in enumerate(prepared)])
    frame_index = np.concatenate([np.arange(len(p[STATE_KEY])) for p in prepared])
    keys = [key for key in (STATE_KEY, ACTION_KEY, ROTOR_KEY, *extra_keys) if key in prepared[0]]
    checked = {key: np.concatenate([p[key] for p in prepared]) for key in keys}
    check_frames(root, ep_index, frame_index, checked)  # timestamps are i / fps by construction
    return prepared, has_rotor, names


def _shaped(root: Path, k: int, name: str, x: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if x.shape != shape:
        raise DatasetError(
            root, f"{name} has shape {tuple(x.shape)}; expected (N, {shape[1]}) with N = {shape[0]} frames", k
        )
    return np.ascontiguousarray(x, dtype=np.float32)  # float32 storage, checked as stored


def _move_into_place(tmp: Path, root: Path) -> None:
    """Rename the complete dataset ``tmp`` to ``root``; an old ``root`` goes only afterwards."""
    if not root.exists():
        os.replace(tmp, root)
        return
    old = root.parent / f".{root.name}.old-{uuid.uuid4().hex[:8]}"
    os.replace(root, old)
    try:
        os.replace(tmp, root)
    except BaseException:
        os.replace(old, root)
        raise
    if old.is_dir() and not old.is_symlink():
        shutil.rmtree(old, ignore_errors=True)
    else:
        old.unlink()
