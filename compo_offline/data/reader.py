"""Open a task's `data.hdf5`, check its keys and shapes, and read it block by block.

Rows are read with `read_direct` straight into the caller's arrays (HDF5 converts float64 or
float16 on the way), in blocks of whole chunks (`ranges`), so reading never holds a second copy
of a key and each gzip chunk is decompressed once.
"""

from __future__ import annotations

import math
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Final

import h5py
import numpy as np

from compo_offline.data.checks import RowChecks
from compo_offline.data.format import (
    FLAG_KEYS,
    OPTIONAL_KEYS,
    REQUIRED_KEYS,
    WIDTHS,
    DatasetError,
    Problem,
)

BLOCK_BYTES: Final = 16 << 20  # rows read per call: about this many bytes


class FileProblem(DatasetError):
    """A data file that cannot be read as asked; carries the Problem records that say why."""

    def __init__(self, *problems: Problem) -> None:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        super().__init__(problems[0].describe() + more)
        self.problems = list(problems)


def _h5_reason(err: OSError) -> str:
    """The useful part of an h5py OSError, on one line."""
    text = " ".join(str(err).split())
    found = re.search(r"\(([^()]*)\)\s*$", text)
    return found[1] if found else text


def open_hdf5(path: Path) -> h5py.File:
    """Open a data file for reading, or raise FileProblem naming why it is not usable."""
    try:
        info = path.stat()
    except OSError as err:
        link = f" (a symlink to {os.readlink(path)})" if path.is_symlink() else ""
        raise FileProblem(Problem(path, f"cannot read{link}: {err.strerror}")) from None
    if stat.S_ISDIR(info.st_mode):
        raise FileProblem(Problem(path, "is a folder; expected an HDF5 file"))
    size = info.st_size
    if size == 0:
        raise FileProblem(Problem(path, "empty file (0 bytes); expected an HDF5 file"))
    if not h5py.is_hdf5(path):
        raise FileProblem(Problem(path, "not an HDF5 file"))
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise FileProblem(Problem(path, f"unreadable HDF5 file: {_h5_reason(err)}")) from None


def _expected(key: str) -> str:
    return f"(N, {WIDTHS[key]})" if key in WIDTHS else "(N,) or (N, 1)"


def structure_problems(file: h5py.File, path: Path) -> tuple[int, list[Problem]]:
    """The row count (of the first usable key) and every key, dtype, shape or row-count problem."""
    problems: list[Problem] = []
    rows, counted = -1, ""
    for key in (*REQUIRED_KEYS, *OPTIONAL_KEYS):
        if key not in file:
            if key in REQUIRED_KEYS:
                problems.append(
                    Problem(
                        path,
                        f"missing; a data file holds {', '.join(REQUIRED_KEYS)} "
                        f"({' and '.join(OPTIONAL_KEYS)} optional)",
                        key,
                    )
                )
            continue
        node = file[key]
        if not isinstance(node, h5py.Dataset):
            problems.append(Problem(path, "is a group, not an array", key))
            continue
        if node.dtype.kind not in "biuf":
            problems.append(Problem(path, f"dtype {node.dtype} is not numeric", key))
            continue
        shape = node.shape
        width_ok = (
            len(shape) == 2 and shape[1] == WIDTHS[key]
            if key in WIDTHS
            else len(shape) == 1 or (len(shape) == 2 and shape[1] == 1)
        )
        if not width_ok:
            problems.append(Problem(path, f"shape {shape}; expected {_expected(key)}", key))
            continue
        if rows < 0:
            rows, counted = shape[0], key
        elif shape[0] != rows:
            problems.append(Problem(path, f"has {shape[0]} rows, {counted} has {rows}", key))
    if rows == 0:
        problems.append(Problem(path, "has no rows", counted))
    return rows, problems


@dataclass(frozen=True)
class Flags:
    """The episode flags of one file as bool arrays; timeouts are cleared where terminal."""

    terminals: np.ndarray
    timeouts: np.ndarray
    successes: np.ndarray | None
    ends: np.ndarray  # episode-end rows (see format.episode_ends)


class TaskFile:
    """An open data file whose keys and shapes have been checked."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._staging: dict[str, np.ndarray] = {}  # conversion buffers, one block each
        self._file = open_hdf5(path)
        try:
            self.rows, problems = structure_problems(self._file, path)
        except OSError as err:
            self._file.close()
            raise FileProblem(Problem(path, f"unreadable HDF5 file: {_h5_reason(err)}")) from None
        if problems:
            self._file.close()
            raise FileProblem(*problems)

    def __enter__(self) -> TaskFile:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the HDF5 file."""
        self._file.close()

    def has(self, key: str) -> bool:
        """Whether the file holds the optional `key`."""
        return key in self._file

    def _dataset(self, key: str) -> h5py.Dataset:
        node = self._file[key]
        assert isinstance(node, h5py.Dataset)
        return node

    def read(self, key: str, rows: slice, out: np.ndarray) -> None:
        """Read `rows` of `key` into `out`, of any numeric dtype."""
        ds = self._dataset(key)
        shaped = out.reshape((len(out), *ds.shape[1:]))
        try:
            if out.dtype == ds.dtype or "f" not in out.dtype.kind + ds.dtype.kind:
                ds.read_direct(shaped, rows)
            else:  # numpy casts floats faster than HDF5's conversion (float32 -> 16: by 1.3x)
                staged = self._staging.get(key)
                if staged is None or len(staged) < len(out):
                    staged = self._staging[key] = np.empty(shaped.shape, ds.dtype)
                ds.read_direct(staged[: len(out)], rows)
                shaped[...] = staged[: len(out)]
        except OSError as err:
            raise FileProblem(
                Problem(self.path, f"unreadable: {_h5_reason(err)}", key, rows.start)
            ) from None

    def flags(self, checks: RowChecks) -> Flags:
        """Read and check the flags (`checks` records values other than 0/1, episode ends)."""
        raw: dict[str, np.ndarray] = {}
        for key in FLAG_KEYS:
            if self.has(key):
                ds = self._dataset(key)
                raw[key] = np.empty(self.rows, dtype=ds.dtype)
                self.read(key, slice(0, self.rows), raw[key])
        terminals = checks.flag("terminals", raw["terminals"])
        timeouts = checks.flag("timeouts", raw["timeouts"]) & ~terminals
        successes = checks.flag("successes", raw["successes"]) if "successes" in raw else None
        ends = checks.episodes(terminals, timeouts)
        return Flags(terminals, timeouts, successes, ends)

    def ranges(self, key: str) -> list[slice]:
        """Row ranges covering the file, of about BLOCK_BYTES of `key` and whole chunks each."""
        ds = self._dataset(key)
        step = max(1, BLOCK_BYTES // (ds.dtype.itemsize * math.prod(ds.shape[1:])))
        if ds.chunks:
            step = max(ds.chunks[0], step // ds.chunks[0] * ds.chunks[0])
        return [slice(a, min(a + step, self.rows)) for a in range(0, self.rows, step)]
