"""Dataset names and where a task's file lies: the written layout and the published variants.

Written: `<root>/<dataset>/<Robot>_<Object>_<Obstacle>_<Objective>/data.hdf5` with the canonical
dataset names. Read as well: the per-robot archives
`<root>/<dataset>-<robot lower>-offline-comp-data/<Task>/data.hdf5`, the folder spelling
`<Task>.hdf5/data.hdf5` of the paper's code, and the other spellings of a dataset's folder
(`medium-replay` and `med-replay-subs` of `medium-replay-subsampled`; the table is
`compo_offline.datasets`). `random` (2023 release) and `warmstart` (2024 release) are different
datasets.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from compo_offline import datasets
from compo_offline.data.format import DATA_FILE, DatasetError
from compo_offline.tasks import ROBOTS, Task, UnknownNameError

DATASETS: Final = tuple(d.folder for d in datasets.DATASETS)  # the canonical folder names
ARCHIVE_SUFFIX: Final = "-offline-comp-data"
_TASK_FOLDER_SUFFIX: Final = ".hdf5"


def canonical_dataset(name: str) -> str:
    """The canonical folder name of a dataset name, folder or alias."""
    return _dataset(name).folder


def _dataset(name: str) -> datasets.Dataset:
    found = datasets.find_dataset(name)
    if found is None:
        others = [(s, d.folder) for d in datasets.DATASETS for s in datasets.spellings(d)[1:]]
        aliases = ", ".join(f"{spelling} (= {folder})" for spelling, folder in others)
        raise DatasetError(f"unknown dataset {name!r}; valid: {', '.join(DATASETS)}, {aliases}")
    return found


def task_dir(root: str | os.PathLike[str], dataset: str, task: Task) -> Path:
    """The folder a writer fills for `task`: `<root>/<dataset>/<Task>/`."""
    return Path(root) / canonical_dataset(dataset) / task.name


def candidate_files(root: str | os.PathLike[str], dataset: str, task: Task) -> list[Path]:
    """Every path under which `task` of `dataset` may be stored, the written layout first."""
    base = Path(root)
    files = []
    for spelling in datasets.spellings(_dataset(dataset)):
        for folder in (spelling, f"{spelling}-{task.robot.lower()}{ARCHIVE_SUFFIX}"):
            for name in (task.name, task.name + _TASK_FOLDER_SUFFIX):
                files.append(base / folder / name / DATA_FILE)
    return files


def find_task_file(root: str | os.PathLike[str], dataset: str, task: Task) -> Path:
    """The one file holding `task` of `dataset` under `root`, in any readable layout."""
    found = [p for p in candidate_files(root, dataset, task) if p.is_file()]
    if not found:
        expected = task_dir(root, dataset, task) / DATA_FILE
        raise DatasetError(
            f"no {canonical_dataset(dataset)} data for task {task} under {root}: expected "
            f"{expected} (or the per-robot archive layout "
            f"<root>/<dataset>-<robot>{ARCHIVE_SUFFIX}/<Task>/{DATA_FILE})"
        )
    if len(found) > 1:
        raise DatasetError(
            f"task {task} of dataset {canonical_dataset(dataset)} is stored more than once: "
            f"{', '.join(map(str, found))}; keep one"
        )
    return found[0]


def dataset_of_folder(name: str) -> str | None:
    """The canonical dataset a folder name stands for (plain or per-robot archive), else None."""
    if name.endswith(ARCHIVE_SUFFIX):
        spelling, _, robot = name[: -len(ARCHIVE_SUFFIX)].rpartition("-")
        if robot not in {r.lower() for r in ROBOTS}:
            return None
        name = spelling
    try:
        return canonical_dataset(name)
    except DatasetError:
        return None


@dataclass(frozen=True)
class DataFile:
    """A `data.hdf5` found by `discover`, with what its folder names say about it."""

    path: Path
    dataset: str  # canonical name, or the raw folder name if it is not a known dataset
    folder: str  # the task folder's name, `.hdf5` suffix removed
    task: Task | None  # None when `folder` is not a task name
    task_error: str | None = None  # why `folder` is not a task name


def describe_folder(path: Path) -> DataFile:
    """Read the dataset and task of a data file from its two parent folders' names."""
    resolved = path.parent.resolve() / path.name  # the link's folder names it, not its target's
    folder = resolved.parent.name.removesuffix(_TASK_FOLDER_SUFFIX)
    parent = resolved.parent.parent.name
    try:
        task: Task | None = Task.parse(folder)
        error = None
    except UnknownNameError as err:
        task, error = None, f"folder name {resolved.parent.name!r} is not a task: {err}"
    return DataFile(path, dataset_of_folder(parent) or parent, folder, task, error)


def discover(path: str | os.PathLike[str]) -> list[DataFile]:
    """The data files at `path`: the file itself, or every `data.hdf5` up to three levels below.

    `path` may be a data file, a task folder, a dataset folder or a root of dataset folders.
    """
    base = Path(path)
    if base.is_file():
        return [describe_folder(base)]
    if not base.is_dir():
        raise DatasetError(f"{base} does not exist; give a dataset root, folder or data file")
    folders = [base, *base.glob("*/"), *base.glob("*/*/")]
    # every entry named data.hdf5, broken links and folders too (glob skips broken links):
    # the checks report them
    files = sorted({f / DATA_FILE for f in folders if os.path.lexists(f / DATA_FILE)})
    if not files:
        raise DatasetError(
            f"no {DATA_FILE} below {base}; expected <root>/<dataset>/<Task>/{DATA_FILE}"
        )
    return [describe_folder(p) for p in files]


def select(files: Iterable[DataFile], dataset: str) -> list[DataFile]:
    """The files of one dataset (any spelling), in task order."""
    wanted = canonical_dataset(dataset)
    return sorted(
        (f for f in files if f.dataset == wanted and f.task is not None), key=lambda f: f.folder
    )
