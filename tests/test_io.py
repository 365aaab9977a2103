"""Atomic writes: a reader sees the old file or the new one, never a half-written one."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from compo_offline.io import atomic_write_text


def test_writes_and_replaces(tmp_path: Path) -> None:
    previous = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "sub" / "a.json", "one")
    finally:
        os.umask(previous)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644  # the umask's mode, not mkstemp's 0600
    assert path.read_text() == "one"
    atomic_write_text(path, "two")
    assert path.read_text() == "two"
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = atomic_write_text(tmp_path / "a.json", "old")

    def interrupted(src: str, dst: str) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_a_folder_lock_refuses_a_second_holder_and_names_the_first(tmp_path: Path) -> None:
    from compo_offline.io import FolderInUse, FolderLock

    with (
        FolderLock(tmp_path / "run", "run directory"),
        pytest.raises(FolderInUse, match=rf"run directory .*run is in use .*pid {os.getpid()}"),
    ):
        FolderLock(tmp_path / "run", "run directory")
    FolderLock(tmp_path / "run", "run directory").release()  # free again once released
