"""`compo data verify`: check every data file at a path and report one line per problem.

Errors: unreadable, empty or non-HDF5 file; missing keys; shapes or row counts that disagree;
non-finite values; flags other than 0/1; a last row that is not an episode end; one-hot task
ids that contradict the task folder; a folder name that is not a task; `next_observations`
that differ from the next row; a `meta.json` whose checksum or row count does not match.
Warnings (errors with `strict`): episodes longer than the horizon, actions outside [-1, 1],
rewards outside [0, 1], a row count other than the expected one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from compo_offline.data.checks import RowChecks, meta_problems
from compo_offline.data.format import Problem, row_shape
from compo_offline.data.layout import DataFile, discover
from compo_offline.data.reader import FileProblem, TaskFile
from compo_offline.tasks import HORIZON


@dataclass(frozen=True)
class Verification:
    """The files checked and the problems found, in file order."""

    files: list[Path]
    problems: list[Problem]

    @property
    def errors(self) -> list[Problem]:
        """The problems that fail the check."""
        return [p for p in self.problems if not p.warning]

    @property
    def warnings(self) -> list[Problem]:
        """The problems that are only reported."""
        return [p for p in self.problems if p.warning]

    def summary(self) -> str:
        """One closing line: files checked, errors, warnings."""
        return (
            f"checked {len(self.files)} files: {len(self.errors)} errors, "
            f"{len(self.warnings)} warnings"
        )


def verify_path(
    path: str | os.PathLike[str],
    *,
    expect_rows: int | None = None,
    strict: bool = False,
    horizon: int = HORIZON,
) -> Verification:
    """Check the data file at `path`, or every one below it (see `layout.discover`)."""
    files = discover(path)
    problems = [p for f in files for p in verify_file(f, expect_rows=expect_rows, horizon=horizon)]
    if strict:
        problems = [replace(p, warning=False) for p in problems]
    return Verification([f.path for f in files], problems)


def verify_file(
    file: DataFile, *, expect_rows: int | None = None, horizon: int = HORIZON
) -> list[Problem]:
    """Every problem of one data file."""
    problems = [Problem(file.path, file.task_error)] if file.task_error else []
    try:
        with TaskFile(file.path) as data:
            checks = RowChecks(file.path, file.task, horizon)
            flags = data.flags(checks)
            _check_values(data, checks, flags.ends)
            problems += checks.problems()
            rows = data.rows
    except FileProblem as err:
        return problems + err.problems
    if expect_rows is not None and rows != expect_rows:
        problems.append(
            Problem(file.path, f"{rows} rows, expected {expect_rows}", "observations", None, True)
        )
    return problems + meta_problems(file.path, rows)


_NEXT_MESSAGE = (
    "differs from the next row's observation inside an episode (loading uses the next row)"
)


def _read_float(data: TaskFile, key: str, part: slice) -> np.ndarray:
    block = np.empty((part.stop - part.start, *row_shape(key)), dtype=np.float64)
    data.read(key, part, block)
    return block


def _same_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.isclose(a, b, rtol=1e-5, atol=1e-6).reshape(len(a), -1).all(axis=1)


def _check_values(data: TaskFile, checks: RowChecks, ends: np.ndarray) -> None:
    for key in ("actions", "rewards"):
        for part in data.ranges(key):
            checks.values(key, part.start, _read_float(data, key, part))
    has_next = data.has("next_observations")
    carried: np.ndarray | None = None  # stored next observation of the previous block's last row
    for part in data.ranges("observations"):
        observations = _read_float(data, "observations", part)
        checks.values("observations", part.start, observations)
        if not has_next:
            continue
        following = _read_float(data, "next_observations", part)
        checks.values("next_observations", part.start, following)
        # Row i's stored next observation must be row i + 1 wherever its episode goes on.
        if carried is not None and not _same_rows(carried[None], observations[:1])[0]:
            checks.note("next_observations", "next", np.array([0]), part.start - 1, _NEXT_MESSAGE)
        inside = ~ends[part][:-1]
        wrong = np.flatnonzero(inside & ~_same_rows(following[:-1], observations[1:]))
        if len(wrong):
            checks.note("next_observations", "next", wrong, part.start, _NEXT_MESSAGE)
        carried = None if ends[part.stop - 1] else following[-1]
