"""Corrupted inputs: the exact problem lines of `verify`, and the errors of loading and the CLI."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from synthetic_data import concat, episode, episodes, write_h5, write_task
from typer.testing import CliRunner

from compo_offline.cli import app
from compo_offline.data import DatasetError, load_tasks, verify_path
from compo_offline.tasks import Task, UnknownNameError

TASK = Task.parse("IIWA_Box_None_Push")
OTHER = Task.parse("Panda_Hollowbox_GoalWall_PickPlace")
ROWS = concat(episodes(TASK, 4))
N = len(ROWS["rewards"])
EPISODES = 4
MISSING = (
    "missing; a data file holds observations, actions, rewards, terminals, timeouts "
    "(successes and next_observations optional)"
)


def _file(root: Path, task: Task | str = TASK) -> Path:
    return root / "expert" / str(task) / "data.hdf5"


def _write(root: Path, **changes: np.ndarray | None) -> Path:
    """The good rows with some keys replaced (None: removed)."""
    rows = {k: v for k, v in {**ROWS, **changes}.items() if v is not None}
    return write_h5(_file(root), rows)


def _set(key: str, index: object, value: float, dtype: type | None = None) -> np.ndarray:
    array = ROWS[key].astype(dtype or ROWS[key].dtype)
    array[index] = value
    return array


def _truncated(root: Path) -> tuple[Path, str]:
    path = _write(root)
    size = path.stat().st_size
    path.write_bytes(path.read_bytes()[: size // 2])
    return (
        path,
        f"unreadable HDF5 file: truncated file: eof = {size // 2}, sblock->base_addr = 0, stored_eof = {size}",
    )


def _empty(root: Path) -> tuple[Path, str]:
    path = _write(root)
    path.write_bytes(b"")
    return path, "empty file (0 bytes); expected an HDF5 file"


def _not_hdf5(root: Path) -> tuple[Path, str]:
    path = _write(root)
    path.write_text("observations,actions\n")
    return path, "not an HDF5 file"


def _dangling_link(root: Path) -> tuple[Path, str]:
    path = _file(root)
    path.parent.mkdir(parents=True)
    path.symlink_to("gone.hdf5")
    return path, "cannot read (a symlink to gone.hdf5): No such file or directory"


def _link_loop(root: Path) -> tuple[Path, str]:
    path = _file(root)
    path.parent.mkdir(parents=True)
    path.symlink_to("loop.hdf5")
    (path.parent / "loop.hdf5").symlink_to("data.hdf5")
    return path, "cannot read (a symlink to loop.hdf5): Too many levels of symbolic links"


def _folder(root: Path) -> tuple[Path, str]:
    path = _file(root)
    path.mkdir(parents=True)
    return path, "is a folder; expected an HDF5 file"


# name -> (build the file, the expected message after "error: FILE: ", loading fails too)
ERRORS: dict[str, tuple[Callable[[Path], tuple[Path, str]], bool]] = {
    "missing key": (lambda r: (_write(r, actions=None), f"actions: {MISSING}"), True),
    "wrong shape": (
        lambda r: (
            _write(r, observations=ROWS["observations"][:, :90]),
            f"observations: shape ({N}, 90); expected (N, 93)",
        ),
        True,
    ),
    "row counts disagree": (
        lambda r: (
            _write(r, actions=ROWS["actions"][:-1]),
            f"actions: has {N - 1} rows, observations has {N}",
        ),
        True,
    ),
    "NaN observation": (
        lambda r: (
            _write(r, observations=_set("observations", (7, 3), np.nan)),
            "observations: row 7: value nan is not finite",
        ),
        True,
    ),
    "NaN rewards": (
        lambda r: (
            _write(r, rewards=_set("rewards", [3, 9], np.nan)),
            "rewards: row 3: value nan is not finite (2 rows)",
        ),
        True,
    ),
    "flag value 2": (
        lambda r: (
            _write(r, terminals=_set("terminals", 5, 2, np.uint8)),
            "terminals: row 5: flag value 2 is not 0 or 1",
        ),
        True,
    ),
    "last row not an end": (
        lambda r: (
            _write(r, terminals=_set("terminals", -1, 0), timeouts=_set("timeouts", -1, 0)),
            f"terminals: row {N - 1}: the last row is not an episode end (neither terminal nor timeout)",
        ),
        True,
    ),
    "truncated file": (_truncated, True),
    "empty file": (_empty, True),
    "not HDF5": (_not_hdf5, True),
    "dangling symlink": (_dangling_link, False),
    "symlink loop": (_link_loop, False),
    "folder named data.hdf5": (_folder, False),
    "another task's data": (
        lambda r: (
            write_h5(_file(r, OTHER), ROWS),
            f"observations: row 0: one-hot task ids say {TASK}, the folder says {OTHER} ({N} rows)",
        ),
        True,
    ),
    "wrong task name": (
        lambda r: (
            write_h5(_file(r, "IIWA_Box_None_Pushh"), ROWS),
            "folder name 'IIWA_Box_None_Pushh' is not a task: unknown objective 'Pushh'; valid: PickPlace, Push, Shelf, Trashcan (did you mean 'Push'?)",
        ),
        False,
    ),
    "next_observations disagree": (
        lambda r: (
            _write(r, next_observations=ROWS["observations"]),
            "next_observations: row 0: differs from the next row's observation inside an episode "
            f"(loading uses the next row) ({N - EPISODES} rows)",
        ),
        False,
    ),
}


@pytest.mark.parametrize("case", ERRORS)
def test_each_error_gives_one_line_and_exit_1(tmp_path: Path, runner: CliRunner, case: str) -> None:
    build, _ = ERRORS[case]
    path, message = build(tmp_path)
    expected = f"error: {path}: {message}"
    assert [p.line() for p in verify_path(tmp_path).problems] == [expected]
    result = runner.invoke(app, ["data", "verify", str(tmp_path)])
    assert result.exit_code == 1
    assert result.output.splitlines() == [expected, "checked 1 files: 1 errors, 0 warnings"]


@pytest.mark.parametrize("case", [c for c, (_, loads_fail) in ERRORS.items() if loads_fail])
def test_loading_a_broken_file_names_the_problem(
    tmp_path: Path, runner: CliRunner, case: str
) -> None:
    path, message = ERRORS[case][0](tmp_path)
    task = OTHER if case == "another task's data" else TASK
    with pytest.raises(DatasetError) as err:
        load_tasks(tmp_path, "expert", [task])
    assert str(err.value).startswith(f"{path}: {message}")
    result = runner.invoke(
        app,
        [
            "data",
            "export",
            str(tmp_path),
            "--dataset",
            "expert",
            "--format",
            "npz",
            "--out",
            str(tmp_path / "x.npz"),
        ],
    )
    assert result.exit_code == 2
    assert result.output.splitlines() == [f"error: {err.value}"]
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize(
    "case", ["missing key", "NaN rewards", "flag value 2", "truncated file", "empty file"]
)
def test_info_refuses_what_it_reads_broken(tmp_path: Path, runner: CliRunner, case: str) -> None:
    path, message = ERRORS[case][0](tmp_path)
    result = runner.invoke(app, ["data", "info", str(tmp_path)])
    assert result.exit_code == 2
    assert result.output.startswith(f"error: {path}: {message}") and result.output.count("\n") == 1


def test_a_wrong_task_name_is_a_user_error(tmp_path: Path, runner: CliRunner) -> None:
    write_h5(_file(tmp_path), ROWS)
    with pytest.raises(UnknownNameError, match=r"unknown objective 'Pushh'.*did you mean 'Push'"):
        load_tasks(tmp_path, "expert", ["IIWA_Box_None_Pushh"])
    args = ["data", "export", str(tmp_path), "--dataset", "expert", "--format", "npz"]
    result = runner.invoke(
        app, [*args, "--out", str(tmp_path / "x.npz"), "tasks=[IIWA_Box_None_Pushh]"]
    )
    assert result.exit_code == 2
    assert result.output == (
        "error: unknown objective 'Pushh'; valid: PickPlace, Push, Shelf, Trashcan (did you mean 'Push'?)\n"
    )


def test_a_changed_file_fails_its_meta_checksum(tmp_path: Path) -> None:
    write_task(tmp_path, "expert", TASK, 3)
    path = _file(tmp_path)
    assert verify_path(tmp_path).problems == []
    with h5py.File(path, "r+") as f:
        f["rewards"][0] = 0.5
    assert [p.line() for p in verify_path(tmp_path).problems] == [
        f"error: {path}: sha256 checksum does not match meta.json (the file changed)"
    ]


# name -> (rows changed, the expected message after "warning: FILE: ")
LONG = episode(TASK, 2, steps=501)
WARNINGS = {
    "long episode": (
        concat([*episodes(TASK, 2), LONG]),
        f"timeouts: row {len(concat(episodes(TASK, 2))['rewards'])}: episode of 501 steps (starting here) is longer than the horizon of 500",
    ),
    "action outside [-1, 1]": (
        dict(ROWS, actions=_set("actions", (2, 1), 1.5)),
        "actions: row 2: value 1.5 is outside [-1, 1]",
    ),
    "reward outside [0, 1]": (
        dict(ROWS, rewards=_set("rewards", 4, -0.25)),
        "rewards: row 4: value -0.25 is outside [0, 1]",
    ),
}


@pytest.mark.parametrize("case", WARNINGS)
def test_warnings_pass_unless_strict(tmp_path: Path, runner: CliRunner, case: str) -> None:
    rows, message = WARNINGS[case]
    path = write_h5(_file(tmp_path), rows)
    result = runner.invoke(app, ["data", "verify", str(tmp_path)])
    assert result.exit_code == 0
    assert result.output.splitlines() == [
        f"warning: {path}: {message}",
        "checked 1 files: 0 errors, 1 warnings",
    ]
    result = runner.invoke(app, ["data", "verify", str(path), "--strict"])
    assert result.exit_code == 1
    assert result.output.splitlines() == [
        f"error: {path}: {message}",
        "checked 1 files: 1 errors, 0 warnings",
    ]
    load_tasks(tmp_path, "expert", [TASK])  # warnings never stop loading


def test_expect_rows(tmp_path: Path, runner: CliRunner) -> None:
    path = _write(tmp_path)
    result = runner.invoke(app, ["data", "verify", str(tmp_path), "--expect-rows", str(N)])
    assert (result.exit_code, result.output) == (0, "checked 1 files: 0 errors, 0 warnings\n")
    result = runner.invoke(app, ["data", "verify", str(tmp_path), "--expect-rows", "1000000"])
    assert result.exit_code == 0
    assert (
        result.output.splitlines()[0]
        == f"warning: {path}: observations: {N} rows, expected 1000000"
    )
    result = runner.invoke(
        app, ["data", "verify", str(tmp_path), "--expect-rows", "1000000", "--strict"]
    )
    assert result.exit_code == 1


def test_every_file_below_a_root_is_checked(tmp_path: Path, runner: CliRunner) -> None:
    write_task(tmp_path, "expert", TASK, 2)
    write_task(tmp_path, "medium", OTHER, 2)
    without_actions = {k: v for k, v in ROWS.items() if k != "actions"}
    broken = write_h5(tmp_path / "medium" / TASK.name / "data.hdf5", without_actions)
    result = verify_path(tmp_path)
    assert len(result.files) == 3
    assert [p.line() for p in result.problems] == [f"error: {broken}: actions: {MISSING}"]


def test_a_missing_path_is_a_user_error(tmp_path: Path, runner: CliRunner) -> None:
    result = runner.invoke(app, ["data", "verify", str(tmp_path / "nowhere")])
    assert (result.exit_code, result.output) == (
        2,
        f"error: {tmp_path / 'nowhere'} does not exist; give a dataset root, folder or data file\n",
    )
    result = runner.invoke(app, ["data", "info", str(tmp_path)])
    assert (result.exit_code, result.output) == (
        2,
        f"error: no data.hdf5 below {tmp_path}; expected <root>/<dataset>/<Task>/data.hdf5\n",
    )


@pytest.mark.parametrize("change", ["a value", "meta.json's row count"])
def test_loading_refuses_a_file_that_contradicts_its_meta_json(
    tmp_path: Path, runner: CliRunner, change: str
) -> None:
    import json

    write_task(tmp_path, "expert", TASK, 3)
    path = _file(tmp_path)
    if change == "a value":
        with h5py.File(path, "r+") as f:
            f["rewards"][0] = 0.5
        message = f"{path}: sha256 checksum does not match meta.json (the file changed)"
    else:
        meta = json.loads((path.parent / "meta.json").read_text())
        rows = meta["rows"]
        (path.parent / "meta.json").write_text(json.dumps({**meta, "rows": rows + 1}))
        message = f"{path.parent / 'meta.json'}: says {rows + 1} rows, the file has {rows}"
    with pytest.raises(DatasetError, match=re.escape(message)):
        load_tasks(tmp_path, "expert", [TASK])
    args = ["data", "export", str(tmp_path), "--dataset", "expert", "--format", "npz", "--out",
            str(tmp_path / "x.npz")]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and result.output == f"error: {message}\n"
    info = runner.invoke(app, ["data", "info", str(tmp_path)])
    if change == "a value":  # info reads no checksum (README)
        assert info.exit_code == 0, info.output
    else:
        assert info.exit_code == 2 and info.output == f"error: {message}\n"
