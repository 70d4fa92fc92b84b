"""heli_torch.data: the LeRobot dataset contract, checked through lerobot's own reader and writer.

Ground truth: the values we wrote (rounded to float32, the storage type), datasets
written directly with ``LeRobotDataset`` (not our writer), LeRobot reading ours, and the
closed-form golden datasets of tests/golden (regenerate: tests/golden/regenerate.py).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from heli_torch.data import (
    DatasetError,
    Demos,
    load_demos,
    read_ground_truth,
    truth_paths,
    write_dataset,
    write_ground_truth,
    write_trajectory,
)
from heli_torch.data import schema
from heli_torch.data.quiet import import_lerobot, quiet
from heli_torch.state import ACCEL_NAMES, CONTROL_NAMES, STATE_NAMES

D = torch.float64
GOLDEN = Path(__file__).parent / "golden"


def _regen():
    spec = importlib.util.spec_from_file_location("golden_regenerate", GOLDEN / "regenerate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _f32(x) -> torch.Tensor:
    """What float32 storage gives back, as float64."""
    return torch.as_tensor(x).to(torch.float32).to(D)


def _episode(gen, n, task, rotor=True):
    s = torch.randn(n, 13, generator=gen, dtype=D)
    q = torch.randn(n, 4, generator=gen, dtype=D)
    s[:, 6:10] = q / q.norm(dim=1, keepdim=True)
    ep = dict(state=s, action=torch.rand(n, 4, generator=gen, dtype=D) * 2 - 1, task=task)
    if rotor:
        ep["rotor_speed"] = 150 + 10 * torch.rand(n, generator=gen, dtype=D)
    return ep


def _write_direct(root, fps, episodes, features=None, extra=None):
    """Write with LeRobotDataset itself (not heli_torch's writer). ``extra``: key -> (names, per-episode arrays)."""
    LeRobotDataset = import_lerobot()
    feats = features if features is not None else schema.features(
        with_rotor_speed="rotor_speed" in episodes[0], extra={k: v[0] for k, v in (extra or {}).items()}
    )  # fmt: skip
    with quiet():
        ds = LeRobotDataset.create("someone/else", fps=fps, features=feats, root=root, use_videos=False)
        for k, ep in enumerate(episodes):
            for i in range(len(ep["state"])):
                frame = {"task": ep["tasks"][i] if "tasks" in ep else ep["task"]}
                if schema.STATE_KEY in feats:
                    frame[schema.STATE_KEY] = np.asarray(ep["state"][i], dtype=np.float32)
                if schema.ACTION_KEY in feats:
                    frame[schema.ACTION_KEY] = np.asarray(ep["action"][i], dtype=np.float32)
                if "rotor_speed" in ep:
                    frame[schema.ROTOR_KEY] = np.asarray([ep["rotor_speed"][i]], dtype=np.float32)
                for key, (_, arrays) in (extra or {}).items():
                    frame[key] = np.asarray(arrays[k][i], dtype=np.float32)
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
    return Path(root)


def _edit_parquet(src: Path, dst: Path, edit) -> Path:
    """Copy dataset ``src`` to ``dst`` and rewrite its frame table with ``edit(columns: dict of numpy) -> None``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    shutil.copytree(src, dst)
    (path,) = sorted((dst / "data").glob("*/*.parquet"))
    table = pq.read_table(path)
    cols = {}
    for name in table.column_names:
        col = table[name].combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            cols[name] = col.flatten().to_numpy().reshape(len(col), col.type.list_size).copy()
        else:
            cols[name] = col.to_numpy().copy()
    edit(cols)
    arrays = []
    for name in table.column_names:
        typ = table.schema.field(name).type
        v = cols[name]
        if pa.types.is_fixed_size_list(typ):
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), typ.value_type), typ.list_size).cast(typ))
        else:
            arrays.append(pa.array(v, typ))
    pq.write_table(pa.Table.from_arrays(arrays, schema=table.schema), path)
    return dst


def _row(cols, episode, frame):
    return int(np.flatnonzero((cols["episode_index"] == episode) & (cols["frame_index"] == frame))[0])


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def ref_episodes():
    gen = torch.Generator().manual_seed(0)
    return [_episode(gen, n, task) for n, task in [(7, "loop"), (12, "flip"), (5, "loop")]]


@pytest.fixture(scope="module")
def ours(tmp_path_factory, ref_episodes):
    return write_dataset(tmp_path_factory.mktemp("ours") / "demos", ref_episodes, fps=50)


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    """A good 3 x 6-frame dataset written directly with LeRobotDataset, the base of the bad-input cases."""
    gen = torch.Generator().manual_seed(1)
    eps = [_episode(gen, 6, "hover", rotor=False) for _ in range(3)]
    return _write_direct(tmp_path_factory.mktemp("direct") / "ds", 50, eps)


@pytest.fixture
def fresh(tmp_path):
    return tmp_path / "bad"


# --------------------------------------------------------------------------- round trips


def test_round_trip_values(ours, ref_episodes):
    d = load_demos(ours)
    assert isinstance(d, Demos) and len(d) == 3
    assert d.state.shape == (3, 12, 13) and d.action.shape == (3, 12, 4) and d.rotor_speed.shape == (3, 12)
    assert d.state.dtype == D and d.lengths.tolist() == [7, 12, 5]
    assert d.tasks == ["loop", "flip", "loop"] and d.episode_index == [0, 1, 2]
    assert d.fps == 50.0 and math.isclose(d.dt, 0.02) and d.root == ours
    for k, ref in enumerate(ref_episodes):
        n = len(ref["state"])
        assert torch.equal(d.state[k, :n], _f32(ref["state"]))
        assert torch.equal(d.action[k, :n], _f32(ref["action"]))
        assert torch.equal(d.rotor_speed[k, :n], _f32(ref["rotor_speed"]))
        assert torch.equal(d.mask[k], torch.arange(12) < n)
        # timestamps i / fps as LeRobot stores them (float32); padding continues at dt
        assert torch.allclose(d.timestamps[k], torch.arange(12, dtype=D) / 50, atol=1e-6)
        # padding repeats the last real frame (unit quaternions, no NaN)
        assert torch.equal(d.state[k, n:], d.state[k, n - 1].expand(12 - n, 13))
        ep = d.episode(k)
        assert torch.equal(ep["state"], d.state[k, :n]) and ep["task"] == ref["task"]
    assert d.extra == {}


@pytest.mark.parametrize("episodes", [[1], [2, 0]])
def test_episode_selection_and_float32(ours, ref_episodes, episodes):
    d = load_demos(ours, episodes=episodes, dtype=torch.float32)
    assert d.episode_index == episodes and len(d) == len(episodes)
    assert d.state.dtype == torch.float32 and d.timestamps.dtype == torch.float32 and d.lengths.dtype == torch.long
    for k, e in enumerate(episodes):
        n = len(ref_episodes[e]["state"])
        assert d.lengths[k] == n
        assert torch.equal(d.state[k, :n], ref_episodes[e]["state"].float())
    with pytest.raises(DatasetError, match=r"no episode\(s\) \[7\]"):
        load_demos(ours, episodes=[0, 7])


def test_demos_to_and_episode_rewrite(ours, tmp_path):
    d = load_demos(ours)
    d32 = d.to(torch.float32)
    assert d32.state.dtype == torch.float32 and d32.rotor_speed.dtype == torch.float32
    assert d32.mask.dtype == torch.bool and d32.lengths.dtype == torch.long
    assert d.to(device=d.state.device).state.device == d.state.device
    # Demos.episode output (here float32) is write_dataset input: a rewrite loads identically
    root = write_dataset(tmp_path / "again", [d32.episode(k) for k in range(len(d))], fps=int(d.fps))
    d2 = load_demos(root)
    for name in ("state", "action", "rotor_speed", "lengths", "mask", "timestamps"):
        assert torch.equal(getattr(d2, name), getattr(d, name)), name
    assert d2.tasks == d.tasks


def test_ours_loads_in_lerobot_unchanged(ours, ref_episodes):
    LeRobotDataset = import_lerobot()
    with quiet():
        ds = LeRobotDataset("heli_torch/demos", root=ours)
        assert ds.fps == 50 and ds.num_episodes == 3 and ds.num_frames == 24
        for key, names in [(schema.STATE_KEY, STATE_NAMES), (schema.ACTION_KEY, CONTROL_NAMES), (schema.ROTOR_KEY, ("rotor_speed",))]:
            assert ds.features[key]["names"] == list(names) and tuple(ds.features[key]["shape"]) == (len(names),)
            assert ds.features[key]["dtype"] == "float32"
        assert ds.meta.robot_type == "heli_torch_sim"
        assert sorted(ds.meta.tasks.index) == ["flip", "loop"]
        assert list(ds.meta.episodes["length"]) == [7, 12, 5]
        start = 7  # episode 1, frame 4 through LeRobot's own per-frame access
        item = ds[start + 4]
    assert item["episode_index"].item() == 1 and item["frame_index"].item() == 4 and item["task"] == "flip"
    assert math.isclose(item["timestamp"].item(), 4 / 50, rel_tol=1e-6)
    assert torch.equal(item[schema.STATE_KEY], ref_episodes[1]["state"][4].float())
    assert torch.equal(item[schema.ACTION_KEY], ref_episodes[1]["action"][4].float())
    assert math.isclose(item[schema.ROTOR_KEY].item(), float(ref_episodes[1]["rotor_speed"][4].float()))


@pytest.mark.parametrize("fps", [30, 100])
def test_foreign_dataset_loads(tmp_path, fps):
    """Written with LeRobotDataset directly: other fps, uneven lengths, no rotor speed, an unknown feature."""
    gen = torch.Generator().manual_seed(fps)
    eps = [_episode(gen, n, f"m{n}", rotor=False) for n in (4, 9, 2)]
    temps = [torch.randn(len(e["state"]), 2, generator=gen, dtype=D) for e in eps]
    root = _write_direct(tmp_path / "foreign", fps, eps, extra={"observation.temperature": (["t_a", "t_b"], temps)})
    d = load_demos(root, repo_id="someone/else")
    assert d.fps == fps and math.isclose(d.dt, 1 / fps) and d.rotor_speed is None
    assert d.lengths.tolist() == [4, 9, 2] and d.tasks == ["m4", "m9", "m2"]
    assert d.extra_names == {"observation.temperature": ["t_a", "t_b"]}
    assert d.extra["observation.temperature"].shape == (3, 9, 2)
    for k, e in enumerate(eps):
        n = len(e["state"])
        assert torch.equal(d.state[k, :n], _f32(e["state"]))
        assert torch.equal(d.action[k, :n], _f32(e["action"]))
        assert torch.equal(d.extra["observation.temperature"][k, :n], _f32(temps[k]))
        assert torch.allclose(d.timestamps[k, :n], torch.arange(n, dtype=D) / fps, atol=1e-6)
    assert load_demos(root, extra=False).extra == {}


def test_write_trajectory(tmp_path, ref_episodes):
    ref = ref_episodes[1]
    T = len(ref["state"])
    state14 = torch.cat([ref["state"], ref["rotor_speed"][:, None]], 1)
    bias = torch.randn(T, 6, generator=torch.Generator().manual_seed(3), dtype=D)
    root = write_trajectory(tmp_path / "learned", state14, ref["action"], 50, extra={"observation.bias": (bias, ACCEL_NAMES)})
    d = load_demos(root)
    assert len(d) == 1 and d.tasks == ["learned"] and d.lengths.tolist() == [T]
    assert torch.equal(d.state[0], _f32(ref["state"])) and torch.equal(d.rotor_speed[0], _f32(ref["rotor_speed"]))
    assert torch.equal(d.extra["observation.bias"][0], _f32(bias))
    assert d.extra_names["observation.bias"] == list(ACCEL_NAMES)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"]["observation.bias"] == {"dtype": "float32", "shape": [6], "names": list(ACCEL_NAMES)}
    # unnamed extras get indexed names
    root2 = write_trajectory(tmp_path / "learned2", ref["state"], ref["action"], 25, extra={"observation.x": bias[:, :2]})
    assert load_demos(root2).extra_names["observation.x"] == ["observation.x[0]", "observation.x[1]"]


# --------------------------------------------------------------------------- bad datasets (reader)


def _raises(root, *fragments, **kw):
    with pytest.raises(DatasetError) as info:
        load_demos(root, **kw)
    msg = str(info.value)
    assert str(root) in msg, msg
    for f in fragments:
        assert f in msg, msg
    return info.value


def test_bad_missing_feature(fresh):
    gen = torch.Generator().manual_seed(4)
    feats = {schema.STATE_KEY: schema.features()[schema.STATE_KEY]}  # no action
    root = _write_direct(fresh, 50, [_episode(gen, 3, "x", rotor=False)], features=feats)
    _raises(root, "missing feature 'action'", "(4,)")


def test_bad_shape(fresh):
    gen = torch.Generator().manual_seed(5)
    feats = schema.features()
    feats[schema.STATE_KEY] = {"dtype": "float32", "shape": (12,), "names": list(STATE_NAMES[:12])}
    ep = _episode(gen, 3, "x", rotor=False)
    ep["state"] = ep["state"][:, :12]
    root = _write_direct(fresh, 50, [ep], features=feats)
    _raises(root, "'observation.state' has shape (12,)", "expected (13,)")


def test_bad_nan_frame(direct, fresh):
    root = _edit_parquet(direct, fresh, lambda c: c[schema.STATE_KEY].__setitem__((_row(c, 2, 3), 4), np.nan))
    e = _raises(root, "episode 2, frame 3", "observation.state has NaN in vel_e")
    assert (e.episode, e.frame) == (2, 3)


def test_bad_inf_frame(direct, fresh):
    root = _edit_parquet(direct, fresh, lambda c: c[schema.ACTION_KEY].__setitem__((_row(c, 1, 5), 3), -np.inf))
    _raises(root, "episode 1, frame 5", "action has inf in collective")


@pytest.mark.parametrize("scale, bad", [(1.01, True), (1 + 5e-4, False)])
def test_bad_quaternion_norm(direct, fresh, scale, bad):
    def edit(c):
        r = _row(c, 1, 4)
        c[schema.STATE_KEY][r, 6:10] *= scale

    root = _edit_parquet(direct, fresh, edit)
    if bad:
        _raises(root, "episode 1, frame 4", "quaternion", "norm 1.01", "unit")
    else:  # within the 1e-3 tolerance: loads, value as stored
        d = load_demos(root)
        assert abs(d.state[1, 4, 6:10].norm().item() - scale) < 1e-6


def test_bad_timestamps_not_increasing(direct, fresh):
    def edit(c):
        r = _row(c, 1, 2)
        c["timestamp"][r], c["timestamp"][r + 1] = c["timestamp"][r + 1], c["timestamp"][r]

    _raises(_edit_parquet(direct, fresh, edit), "episode 1, frame 3", "strictly increasing")


def test_bad_timestamps_vs_fps(direct, fresh):
    def edit(c):
        ep0 = c["episode_index"] == 0
        c["timestamp"][ep0] *= 2  # recorded at 25 fps, labelled 50

    _raises(_edit_parquet(direct, fresh, edit), "episode 0, frame 1", "inconsistent with fps 50")


def test_bad_frame_index(direct, fresh):
    def edit(c):
        c["frame_index"][_row(c, 2, 4)] = 3  # a duplicate frame 3, frame 4 missing

    _raises(_edit_parquet(direct, fresh, edit), "episode 2, frame 4", "frame_index is 3")


def test_bad_one_frame_episode(fresh):
    gen = torch.Generator().manual_seed(6)
    eps = [_episode(gen, n, "x", rotor=False) for n in (3, 1, 3)]
    _raises(_write_direct(fresh, 50, eps), "episode 1, frame 0", "at least 2")


def test_bad_several_tasks_in_episode(fresh):
    gen = torch.Generator().manual_seed(7)
    ep = _episode(gen, 4, "x", rotor=False)
    ep["tasks"] = ["a", "a", "b", "b"]
    _raises(_write_direct(fresh, 50, [ep]), "episode 0", "expected one task")


def test_bad_root(tmp_path):
    _raises(tmp_path / "nowhere", "does not exist")
    assert not (tmp_path / "nowhere").exists()  # LeRobotDataset would have created it
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("hello")
    _raises(junk, "is not a LeRobot dataset", "meta/info.json")


# --------------------------------------------------------------------------- writer contract


def _siblings(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir())


@pytest.mark.parametrize(
    "break_it, fragment",
    [
        (lambda eps: eps[1]["state"].__setitem__((3, 0), float("nan")), "episode 1, frame 3: observation.state has NaN in pos_n"),
        (lambda eps: eps[2]["state"][:, 6:10].mul_(1.1), "episode 2, frame 0: observation.state quaternion"),
        (lambda eps: eps[0].__setitem__("action", eps[0]["action"][:, :3]), "episode 0: action has shape (7, 3)"),
        (lambda eps: eps[1].__setitem__("state", eps[1]["state"][:1]), "episode 1: has 1 frames"),
        (lambda eps: eps[2].pop("rotor_speed"), "episode 2: rotor_speed given for some episodes only"),
    ],
)
def test_writer_validates_before_writing(tmp_path, ref_episodes, break_it, fragment):
    eps = [{k: (v.clone() if torch.is_tensor(v) else v) for k, v in e.items()} for e in ref_episodes]
    break_it(eps)
    root = tmp_path / "out"
    with pytest.raises(DatasetError) as info:
        write_dataset(root, eps)
    assert fragment in str(info.value) and str(root) in str(info.value)
    assert _siblings(tmp_path) == []  # nothing written, not even a temporary directory


def test_writer_existing_root_and_atomic_overwrite(tmp_path, ref_episodes, monkeypatch):
    root = write_dataset(tmp_path / "out", ref_episodes[:1])
    with pytest.raises(FileExistsError, match=str(root)):
        write_dataset(root, ref_episodes)
    LeRobotDataset = import_lerobot()
    calls = {"n": 0}
    original = LeRobotDataset.save_episode

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("disk full")
        return original(self, *a, **k)

    monkeypatch.setattr(LeRobotDataset, "save_episode", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        write_dataset(root, ref_episodes, overwrite=True)
    monkeypatch.undo()
    assert _siblings(tmp_path) == ["out"] and load_demos(root).lengths.tolist() == [7]  # old one intact
    write_dataset(root, ref_episodes, overwrite=True)
    assert _siblings(tmp_path) == ["out"] and load_demos(root).lengths.tolist() == [7, 12, 5]


def test_writer_bad_arguments(tmp_path, ref_episodes):
    with pytest.raises(ValueError, match="fps"):
        write_dataset(tmp_path / "a", ref_episodes, fps=49.5)
    with pytest.raises(ValueError, match="unknown keys"):
        write_dataset(tmp_path / "a", [{**ref_episodes[0], "rotor": 1}])
    with pytest.raises(DatasetError, match="task"):
        write_dataset(tmp_path / "a", [{**ref_episodes[0], "task": ""}])
    assert _siblings(tmp_path) == []


# --------------------------------------------------------------------------- silence


def test_read_and_write_print_nothing(tmp_path, ref_episodes, capfd, caplog):
    """With a stderr handler on the root logger (a user's basicConfig), our calls stay silent."""
    import datasets

    LeRobotDataset = import_lerobot()
    handler = logging.StreamHandler(sys.stderr)
    logging.getLogger().addHandler(handler)
    lerobot_level = logging.getLogger("lerobot").level
    bars_off = datasets.are_progress_bars_disabled()
    try:
        caplog.set_level(logging.DEBUG, logger="heli_torch")
        capfd.readouterr()
        root = write_dataset(tmp_path / "quiet", ref_episodes)
        load_demos(root)
        write_trajectory(tmp_path / "quiet_traj", ref_episodes[0]["state"], ref_episodes[0]["action"], 50)
        out, err = capfd.readouterr()
        assert out == "" and err == ""
        assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []
        # state restored, and the capture can see lerobot's noise when it is not silenced
        assert logging.getLogger("lerobot").level == lerobot_level
        assert datasets.are_progress_bars_disabled() == bars_off
        LeRobotDataset("heli_torch/demos", root=root)
        out, err = capfd.readouterr()
        assert "torchcodec" in out + err
    finally:
        logging.getLogger().removeHandler(handler)


def test_import_is_light():
    code = "import sys, heli_torch.data; assert 'lerobot' not in sys.modules and 'datasets' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --------------------------------------------------------------------------- ground-truth sidecar


def test_ground_truth_round_trip(tmp_path):
    root = tmp_path / "demos"
    gen = torch.Generator().manual_seed(8)
    tensors = {"tau": torch.randn(3, 10, generator=gen, dtype=D), "effects": np.arange(4, dtype=np.int64),
               "x32": torch.randn(2, generator=gen).float()}  # fmt: skip
    meta = {"seed": 8, "effects": ["ground"], "nested": {"a": 1.5}}
    st_path, json_path = write_ground_truth(root, tensors, meta)
    assert (st_path, json_path) == truth_paths(root)
    assert st_path.name == "demos" + schema.TRUTH_TENSORS_SUFFIX and json_path.name == "demos" + schema.TRUTH_JSON_SUFFIX
    got, got_meta = read_ground_truth(root)
    assert got_meta == meta and set(got) == set(tensors)
    assert torch.equal(got["tau"], tensors["tau"]) and got["effects"].dtype == torch.int64
    assert torch.equal(got["effects"], torch.arange(4)) and got["x32"].dtype == torch.float32
    with pytest.raises(FileExistsError, match="truth"):
        write_ground_truth(root, tensors, meta)
    write_ground_truth(root, {"tau": tensors["tau"][:1]}, {"v": 2}, overwrite=True)
    got, got_meta = read_ground_truth(root)
    assert set(got) == {"tau"} and got_meta == {"v": 2}
    with pytest.raises(ValueError, match="meta"):
        write_ground_truth(tmp_path / "other", tensors, {"bad": object()})
    with pytest.raises(FileNotFoundError, match="other"):
        read_ground_truth(tmp_path / "other")


# --------------------------------------------------------------------------- golden files


def test_golden_demos_load_to_closed_form():
    g = _regen()
    d = load_demos(g.DEMOS)
    assert d.fps == g.FPS and d.lengths.tolist() == list(g.LENGTHS) and d.tasks == list(g.TASKS)
    for k, ep in enumerate(g.golden_episodes()):
        n = g.LENGTHS[k]
        assert torch.equal(d.state[k, :n], _f32(ep["state"]))
        assert torch.equal(d.action[k, :n], _f32(ep["action"]))
        assert torch.equal(d.rotor_speed[k, :n], _f32(ep["rotor_speed"]))
    tensors, meta = read_ground_truth(g.DEMOS)
    ref_t, ref_meta = g.golden_truth()
    assert meta == ref_meta and all(torch.equal(tensors[k], v) for k, v in ref_t.items())
    t = load_demos(g.TRAJECTORY)
    ref = g.golden_trajectory()
    bias, names = ref["extra"]["observation.bias"]
    assert torch.equal(t.state[0], _f32(ref["state"])) and torch.equal(t.extra["observation.bias"][0], _f32(bias))
    assert t.extra_names["observation.bias"] == list(names) and t.tasks == ["learned"]


def test_writer_still_writes_the_golden_format(tmp_path):
    """Today's writer reproduces the golden frame table and metadata (format drift shows here)."""
    import pyarrow.parquet as pq

    g = _regen()
    root = write_dataset(tmp_path / "demos_v1", g.golden_episodes(), fps=g.FPS)
    for sub in ("data", "meta/episodes"):
        assert sorted(p.relative_to(root / sub) for p in (root / sub).rglob("*.parquet")) == sorted(
            p.relative_to(g.DEMOS / sub) for p in (g.DEMOS / sub).rglob("*.parquet")
        )
    (new,), (old,) = sorted((root / "data").rglob("*.parquet")), sorted((g.DEMOS / "data").rglob("*.parquet"))
    assert pq.read_table(new).equals(pq.read_table(old))
    info_new = json.loads((root / "meta" / "info.json").read_text())
    info_old = json.loads((g.DEMOS / "meta" / "info.json").read_text())
    assert info_new == info_old
