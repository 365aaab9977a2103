"""Writes that fail: a full disk, injected (OSError ENOSPC or too little free space), and output
folders that cannot be written. One line each, no temporary left.

Collection (the writer), training (checkpoints) and both exports.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from compo_offline import io
from compo_offline.behaviour.recording import check_free_disk
from compo_offline.cli import app
from compo_offline.data import DatasetWriter
from compo_offline.data.writer import PARTIAL, _row_bytes
from compo_offline.io import DiskFull
from tests.data.synthetic_data import CONFIG, POLICY, RUN_TASKS, episode, write_task

TASK = RUN_TASKS[0]


def _no_space(*_: object, **__: object) -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


def _one_error_line(output: str, start: str) -> None:
    assert output.startswith(f"error: {start}") and output.count("\n") == 1, output
    assert "Traceback" not in output


def test_a_full_disk_mid_episode_keeps_the_committed_episodes(tmp_path: Path) -> None:
    writer = DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG)
    first = episode(TASK, seed=1)
    writer.add_episode(**first)

    class FullFile:
        def __init__(self, file):
            self.file = file

        def write(self, data):
            self.file.write(bytes(data)[:7])  # a torn write, then the disk is full
            _no_space()

        def fileno(self):
            return self.file.fileno()

        def close(self):
            self.file.close()

    writer._files["actions"] = FullFile(writer._files["actions"])
    with pytest.raises(DiskFull, match=r"^no space left on device writing .*; [\d.]+ [MG]B free$"):
        writer.add_episode(**episode(TASK, seed=2))
    writer.close()
    rows = len(first["rewards"])
    for raw in (writer.folder / PARTIAL).glob("*.raw"):
        assert raw.stat().st_size == rows * _row_bytes(raw.stem)
    resumed = DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG)
    assert (resumed.rows, resumed.episodes) == (rows, 1)
    resumed.close()


def test_a_full_disk_while_assembling_leaves_no_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writer = DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG)
    writer.add_episode(**episode(TASK, seed=1))
    monkeypatch.setattr(h5py.Dataset, "__setitem__", _no_space)
    with pytest.raises(DiskFull, match=r"no space left on device writing .*data\.hdf5"):
        writer.finish()
    assert not writer.path.exists() and not (writer.folder / PARTIAL / "data.hdf5").exists()


def test_too_little_space_to_assemble_is_refused_before_hdf5_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writer = DatasetWriter(tmp_path, "expert", TASK, policy=POLICY, config=CONFIG)
    writer.add_episode(**episode(TASK, seed=1, steps=10))
    monkeypatch.setattr(io, "free_bytes", lambda _: 1000)
    with pytest.raises(DiskFull, match=r"not enough free disk .*10 rows\) need about 0.0 MB"):
        writer.finish()
    assert not (writer.folder / PARTIAL / "data.hdf5").exists()


def test_the_collection_pre_check_prints_megabytes_for_small_sizes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(io, "free_bytes", lambda _: 1_000_000)
    with pytest.raises(DiskFull, match=r"3,000 rows need about 1.2 MB, 1.0 MB is free$"):
        check_free_disk(tmp_path, 3000)


def test_a_full_disk_in_training_is_one_line_and_leaves_no_temporary(
    data_root: Path, split_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def half_then_full(fd: int, data: bytes) -> None:
        with open(fd, "wb") as f:
            f.write(bytes(data[: len(data) // 2]))
        _no_space()

    monkeypatch.setattr(io, "_write_fd", half_then_full)
    args = ["train", f"data.root={data_root}", f"paths.runs={tmp_path}", f"split={split_file}",
            "train.steps=4", "train.batch_per_task=8", "train.checkpoint_every=2"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    _one_error_line(result.output, "no space left on device writing")
    run = tmp_path / "expert" / "custom-three" / "bc" / "seed_0"
    assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("fmt", ["npz", "minari"])
def test_a_full_disk_in_an_export_is_one_line_and_leaves_no_partial(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fmt: str
) -> None:
    write_task(tmp_path / "data", "expert", TASK, 3)
    if fmt == "npz":
        from compo_offline.data.npy import NpyStream

        monkeypatch.setattr(NpyStream, "write", _no_space)
        out = tmp_path / "out" / "x.npz"
    else:
        import minari

        monkeypatch.setattr(minari, "create_dataset_from_buffers", _no_space)
        out = tmp_path / "out"
    args = ["data", "export", str(tmp_path / "data"), "--dataset", "expert", "--format", fmt,
            "--out", str(out)]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    _one_error_line(result.output, "no space left on device writing")
    assert not [p for p in (tmp_path / "out").rglob("*") if "partial" in p.name]


def _unwritable(tmp_path: Path, kind: str) -> Path:
    """A folder that cannot be written: below a regular file, or read-only (not as root)."""
    if kind == "below a file":
        (tmp_path / "blocker").write_text("")
        return tmp_path / "blocker" / "out"
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    folder = tmp_path / "read-only"
    folder.mkdir(mode=0o500)
    return folder


@pytest.mark.parametrize("kind", ["below a file", "read-only"])
@pytest.mark.parametrize("command", ["npz", "minari", "train"])
def test_an_output_folder_that_cannot_be_written_is_one_line(
    data_root: Path, split_file: Path, tmp_path: Path, kind: str, command: str
) -> None:
    out = _unwritable(tmp_path, kind)
    if command == "train":
        args = ["train", f"data.root={data_root}", f"paths.runs={out}", f"split={split_file}",
                "train.steps=2", "train.batch_per_task=8"]  # fmt: skip
    else:
        target = out / "x.npz" if command == "npz" else out
        args = ["data", "export", str(data_root), "--dataset", "expert", "--format", command,
                "--out", str(target)]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    _one_error_line(result.output, "cannot write ")
