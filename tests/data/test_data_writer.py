"""The episode writer: field-by-field round trips, meta.json, and resuming after a real kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from synthetic_data import CONFIG, KEYS, POLICY, concat, episode, episodes, write_task
from write_until_killed import STEPS

from compo_offline.data import DatasetError, DatasetWriter, load_tasks, task_dir
from compo_offline.data.writer import PARTIAL, PROGRESS, _row_bytes, package_versions
from compo_offline.errors import UserError
from compo_offline.io import sha256_file
from compo_offline.tasks import Task

TASK = Task.parse("Kinova3_Dumbbell_ObjectDoor_Trashcan")
CHILD = Path(__file__).with_name("write_until_killed.py")


def _stored(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {key: f[key][()] for key in KEYS}


@pytest.mark.parametrize("compression", ["gzip", None])
def test_round_trip_field_by_field(tmp_path: Path, compression: str | None) -> None:
    rows = write_task(tmp_path, "expert", TASK, 6, compression=compression)
    path = task_dir(tmp_path, "expert", TASK) / "data.hdf5"
    stored = _stored(path)
    for key in KEYS:
        assert stored[key].shape == rows[key].shape, key
        np.testing.assert_array_equal(stored[key], rows[key], err_msg=key)
    assert stored["observations"].dtype == np.float32 and stored["terminals"].dtype == np.uint8
    with h5py.File(path, "r") as f:
        assert f["observations"].compression == compression
    replay = load_tasks(tmp_path, "expert", [TASK])
    for key in KEYS:
        np.testing.assert_array_equal(getattr(replay, key), rows[key], err_msg=key)


def test_meta_json_describes_the_file(tmp_path: Path) -> None:
    parts = episodes(TASK, 6)
    rows = write_task(tmp_path, "med-replay-subs", TASK, 6)
    folder = tmp_path / "medium-replay-subsampled" / TASK.name
    meta = json.loads((folder / "meta.json").read_text())
    returns = [float(p["rewards"].astype(np.float64).sum()) for p in parts]
    assert sorted(os.listdir(folder)) == ["data.hdf5", "meta.json"]
    assert meta["task"] == TASK.name and meta["dataset"] == "medium-replay-subsampled"
    assert meta["rows"] == len(rows["rewards"]) and meta["episodes"] == 6
    assert meta["success_rate"] == pytest.approx(np.mean([p["successes"].any() for p in parts]))
    assert meta["return_mean"] == pytest.approx(np.mean(returns))
    assert meta["return_std"] == pytest.approx(np.std(returns))
    assert (meta["return_min"], meta["return_max"]) == pytest.approx((min(returns), max(returns)))
    assert meta["policy"] == POLICY and meta["config"] == CONFIG
    assert meta["versions"] == package_versions()
    assert set(meta["versions"]) >= {"robosuite", "mujoco", "compo-offline"}
    assert meta["sha256"] == sha256_file(folder / "data.hdf5")


def test_timeout_is_cleared_where_terminal(tmp_path: Path) -> None:
    part = episode(TASK, 1)
    part["timeouts"][-1] = True  # both flags on the last row
    with DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG) as writer:
        writer.add_episode(**part)
        path = writer.finish()
    stored = _stored(path)
    assert stored["terminals"][-1] == 1 and stored["timeouts"][-1] == 0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda p: p.update(actions=p["actions"][:, :7]),
            r"actions: shape \(\d+, 7\), expected \(\d+, 8\)",
        ),
        (lambda p: p["rewards"].__setitem__(0, np.nan), "rewards: values must be finite"),
        (lambda p: p["timeouts"].__setitem__(-1, False), "ends with its last row"),
        (lambda p: p["terminals"].__setitem__(0, True), "ends with its last row"),
    ],
)
def test_a_malformed_episode_is_refused_and_nothing_is_committed(
    tmp_path: Path, change: object, message: str
) -> None:
    part = episode(TASK, 0)  # even seed: truncated
    change(part)  # type: ignore[operator]
    with DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG) as writer:
        with pytest.raises(ValueError, match=message):
            writer.add_episode(**part)
        assert (writer.rows, writer.episodes) == (0, 0)


def test_a_complete_task_is_not_overwritten(tmp_path: Path) -> None:
    write_task(tmp_path, "expert", TASK, 2)
    with pytest.raises(DatasetError, match=r"data.hdf5 is already complete; delete it"):
        DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG)


def test_resume_needs_the_same_policy(tmp_path: Path) -> None:
    DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG).close()
    with pytest.raises(DatasetError, match=r"was started with another policy \(\{\"kind\""):
        DatasetWriter(tmp_path, "expert", TASK, policy={"kind": "other"}, config=CONFIG)


def test_resume_cuts_a_torn_episode_and_a_stale_assembly(tmp_path: Path) -> None:
    parts = episodes(TASK, 5)
    with DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG) as writer:
        for part in parts[:2]:
            writer.add_episode(**part)
    partial = task_dir(tmp_path, "expert", TASK) / PARTIAL
    with open(partial / "observations.raw", "ab") as f:
        f.write(b"\x01" * 1000)  # half an episode, as a kill mid-append leaves it
    (partial / "data.hdf5").write_bytes(b"half an HDF5 file")  # a kill during finish()
    (partial.parent / "meta.json").write_text("{}")
    with DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG) as writer:
        assert writer.episodes == 2
        for part in parts[writer.episodes :]:
            writer.add_episode(**part)
        path = writer.finish()
    stored = _stored(path)
    for key, value in concat(parts).items():
        np.testing.assert_array_equal(stored[key], value, err_msg=key)
    assert json.loads((path.parent / "meta.json").read_text())["episodes"] == 5


def _kill_inside_an_episode(child: subprocess.Popen[str], folder: Path, episodes: int) -> int:
    """Kill `child` once it has started writing episode `episodes`; return that number."""
    assert child.stdout is not None
    for line in child.stdout:
        if int(line) >= episodes:
            break
    else:
        raise AssertionError(f"the writer child exited early: {child.wait()}")
    started = int(line)
    raw = folder / PARTIAL / "observations.raw"
    committed = started * STEPS * _row_bytes("observations")
    deadline = time.monotonic() + 60
    while raw.stat().st_size <= committed and time.monotonic() < deadline:
        pass  # the episode's first bytes are out: kill before its commit, usually
    child.send_signal(signal.SIGKILL)
    child.wait()
    return started


def test_a_killed_writer_leaves_no_complete_file_and_resumes(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    folder = task_dir(tmp_path, "expert", TASK)
    for round_ in range(2):  # kill twice: a resumed writer can be killed too
        child = subprocess.Popen(
            [sys.executable, str(CHILD), str(tmp_path), TASK.name],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        try:
            started = _kill_inside_an_episode(child, folder, 3 * (round_ + 1))
        finally:
            child.kill()
            child.wait()
        assert not (folder / "data.hdf5").exists() and not (folder / "meta.json").exists()
        committed = json.loads((folder / PARTIAL / PROGRESS).read_text())
        assert committed["episodes"] >= started  # usually == started: the kill tore an episode
        assert committed["rows"] == committed["episodes"] * STEPS
    with DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG) as writer:
        assert (writer.episodes, writer.rows) == (committed["episodes"], committed["rows"])
        total = writer.episodes + 2
        for seed in range(writer.episodes, total):
            writer.add_episode(**episode(TASK, seed, steps=STEPS))
        path = writer.finish()
    stored = _stored(path)
    expected = concat([episode(TASK, seed, steps=STEPS) for seed in range(total)])
    for key, value in expected.items():
        np.testing.assert_array_equal(stored[key], value, err_msg=key)
    assert sorted(os.listdir(path.parent)) == ["data.hdf5", "meta.json"]


def test_a_second_writer_of_one_task_is_refused_naming_the_first(tmp_path: Path) -> None:
    task = Task.parse("IIWA_Box_None_Push")
    first = DatasetWriter(tmp_path, "expert", task, policy=POLICY, config=CONFIG)
    with pytest.raises(UserError, match=rf"task folder of {task} .* in use .*pid {os.getpid()}"):
        DatasetWriter(tmp_path, "expert", task, policy=POLICY, config=CONFIG, fresh=True)
    first.add_episode(**episode(task, seed=1))
    first.finish()  # releases the folder
    with pytest.raises(DatasetError, match="already complete"):
        DatasetWriter(tmp_path, "expert", task, policy=POLICY, config=CONFIG)
