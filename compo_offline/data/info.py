"""`compo data info`: tasks, rows, episodes, success rate and returns of each dataset at a path.

Reads only the flags and rewards of each file and checks those, and the row count of meta.json;
`verify` checks everything.
"""

from __future__ import annotations

import operator
import os
from dataclasses import dataclass
from functools import reduce
from pathlib import Path

import numpy as np

from compo_offline.data.checks import RowChecks, meta_problems
from compo_offline.data.format import EpisodeStats, success_flags
from compo_offline.data.layout import DataFile, discover
from compo_offline.data.reader import FileProblem, TaskFile


@dataclass(frozen=True)
class TaskInfo:
    """Figures of one data file."""

    path: Path
    dataset: str
    name: str  # the task folder's name
    rows: int
    stats: EpisodeStats


@dataclass(frozen=True)
class DatasetInfo:
    """Figures of one dataset: its files and their totals."""

    dataset: str
    tasks: tuple[TaskInfo, ...]

    @property
    def rows(self) -> int:
        """Rows over all tasks."""
        return sum(t.rows for t in self.tasks)

    @property
    def stats(self) -> EpisodeStats:
        """Episode statistics over all tasks (every episode weighs the same)."""
        return reduce(operator.add, (t.stats for t in self.tasks))


def task_info(file: DataFile) -> TaskInfo:
    """Read the figures of one data file."""
    with TaskFile(file.path) as data:
        checks = RowChecks(file.path, file.task)
        flags = data.flags(checks)
        rewards = np.empty(data.rows, np.float32)
        data.read("rewards", slice(0, data.rows), rewards)
        checks.values("rewards", 0, rewards)
        checks.raise_errors()
        problems = meta_problems(file.path, data.rows, checksum=False)  # a checksum reads all
        if problems:
            raise FileProblem(*problems)
        success = success_flags(rewards, flags.successes)
        return TaskInfo(
            file.path,
            file.dataset,
            file.folder,
            data.rows,
            EpisodeStats.of(rewards, flags.ends, success),
        )


def run_data_info(path: str | os.PathLike[str]) -> list[DatasetInfo]:
    """The figures of every dataset found at `path` (a root, a dataset folder or one file)."""
    by_dataset: dict[str, list[TaskInfo]] = {}
    for file in discover(path):
        by_dataset.setdefault(file.dataset, []).append(task_info(file))
    return [DatasetInfo(name, tuple(tasks)) for name, tasks in sorted(by_dataset.items())]


def format_info(datasets: list[DatasetInfo], per_task: bool = False) -> list[str]:
    """The table `compo data info` prints: one line per dataset (and per task when asked)."""
    header = f"{'dataset':<38} {'tasks':>5} {'rows':>13} {'episodes':>9} {'success':>8}  returns"
    lines = [header]

    def row(label: str, tasks: str, rows: int, stats: EpisodeStats) -> str:
        returns = (
            f"{stats.return_mean:.2f} ± {stats.return_std:.2f} "
            f"[{stats.return_min:.2f}, {stats.return_max:.2f}]"
        )
        return (
            f"{label:<38} {tasks:>5} {rows:>13,} {stats.episodes:>9,} "
            f"{stats.success_rate:>8.1%}  {returns}"
        )

    for info in datasets:
        lines.append(row(info.dataset, str(len(info.tasks)), info.rows, info.stats))
        if per_task:
            lines += [row(f"  {t.name}", "", t.rows, t.stats) for t in info.tasks]
    return lines
