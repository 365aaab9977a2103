"""Write one task's dataset episode by episode, so that collection can be killed and resumed.

An h5py file killed mid-write is often unreadable, so episodes never go into HDF5 directly.
Each episode is appended to one raw file per key in `<Task>/data.hdf5.partial/`, flushed (and
fsynced), and only then is the committed row count recorded in `progress.json` (written by
atomic rename). A kill leaves at most a torn episode past that count, which a resumed writer
cuts off: collection continues after the last complete episode.

`finish()` assembles the HDF5 file inside the partial folder, writes `meta.json` beside where
`data.hdf5` goes, then renames the file into place: that rename is the commit point, so no
`data.hdf5` exists until it is complete (a `meta.json` without it is ignored and rewritten).
"""

from __future__ import annotations

import importlib.metadata
import io
import json
import os
import shutil
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType
from typing import Any, Final

import h5py
import numpy as np

from compo_offline.data.format import (
    DATA_FILE,
    DTYPES,
    META_FILE,
    STORED_KEYS,
    DatasetError,
    EpisodeStats,
    row_shape,
)
from compo_offline.data.layout import canonical_dataset, task_dir
from compo_offline.io import (
    FolderLock,
    atomic_write_text,
    check_free_space,
    sha256_file,
    write_errors_reported,
)
from compo_offline.procs import parent_alive
from compo_offline.tasks import Task

WRITER_FORMAT: Final = 1
PARTIAL: Final = DATA_FILE + ".partial"
PROGRESS: Final = "progress.json"
COMPRESSIONS: Final = ("gzip", None)
GZIP_LEVEL: Final = 4
CHUNK_BYTES: Final = 1 << 20  # HDF5 chunk size: h5py's default chunk cache holds one
_COPY_ROWS: Final = 1 << 16
_STORED_DTYPES: Final = {
    key: np.uint8 if DTYPES[key] is np.bool_ else DTYPES[key] for key in DTYPES
}
VERSIONED: Final = ("compo-offline", "robosuite", "mujoco", "numpy", "h5py")


def package_versions() -> dict[str, str | None]:
    """Installed versions of the packages a dataset depends on (None if not installed)."""
    versions: dict[str, str | None] = {}
    for name in VERSIONED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _row_bytes(key: str) -> int:
    return np.dtype(_STORED_DTYPES[key]).itemsize * int(np.prod(row_shape(key), dtype=np.int64))


def _plain(value: Mapping[str, Any]) -> dict[str, Any]:
    """A JSON round trip: what progress.json and meta.json store, compared on resume."""
    plain: dict[str, Any] = json.loads(json.dumps(dict(value), sort_keys=True, default=str))
    return plain


class DatasetWriter:
    """Streams whole episodes of one task into `<root>/<dataset>/<Task>/data.hdf5`.

    Opening an unfinished task resumes it: `episodes` and `rows` say what is already committed,
    and the policy and config must be the ones it was started with. `fresh=True` discards the
    unfinished part instead (for collectors that cannot continue where they stopped).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        dataset: str,
        task: Task | str,
        *,
        policy: Mapping[str, Any],
        config: Mapping[str, Any],
        compression: str | None = "gzip",
        durable: bool = True,
        fresh: bool = False,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise DatasetError(f"compression {compression!r}; valid: gzip, None")
        self.task = Task.parse(task)
        self.dataset = canonical_dataset(dataset)
        self.folder = task_dir(root, self.dataset, self.task)
        self.path = self.folder / DATA_FILE
        self.durable = durable
        self._partial = self.folder / PARTIAL
        self._setup = {
            "format": WRITER_FORMAT,
            "task": self.task.name,
            "dataset": self.dataset,
            "compression": compression,
            "policy": _plain(policy),
            "config": _plain(config),
        }
        self._files: dict[str, io.FileIO] = {}
        # one writer per task folder: a second one would interleave its rows with ours
        self._lock = FolderLock(self.folder, f"the task folder of {self.task} ({self.dataset})")
        try:
            if self.path.exists():
                shutil.rmtree(self._partial, ignore_errors=True)  # left by a kill after the commit
                self._lock.release(remove=True)
                raise DatasetError(f"{self.path} is already complete; delete it to collect again")
            resume = self._has_progress() and not fresh  # fresh: discard an unfinished partial
            self.rows, self.episodes = self._resume() if resume else self._start()
            # unbuffered: nothing is left in a buffer to land after a failed episode is cut
            self._files = {
                key: open(self._raw(key), "ab", buffering=0)  # noqa: SIM115 (closed by close())
                for key in STORED_KEYS
            }
        except BaseException:
            self.close()
            raise

    def _raw(self, key: str) -> Path:
        return self._partial / f"{key}.raw"

    def _has_progress(self) -> bool:
        return (self._partial / PROGRESS).is_file()

    def _start(self) -> tuple[int, int]:
        shutil.rmtree(self._partial, ignore_errors=True)  # nothing committed, or fresh=True
        self._partial.mkdir(parents=True)
        for key in STORED_KEYS:
            self._raw(key).touch()
        self._commit(0, 0)
        return 0, 0

    def _resume(self) -> tuple[int, int]:
        progress = json.loads((self._partial / PROGRESS).read_text())
        for field in self._setup:
            if progress.get(field) != self._setup[field]:
                raise DatasetError(
                    f"{self._partial} was started with another {field} "
                    f"({json.dumps(progress.get(field))}); resume with the same one or delete it"
                )
        rows = int(progress["rows"])
        for key in STORED_KEYS:
            raw, size = self._raw(key), rows * _row_bytes(key)
            if not raw.is_file() or raw.stat().st_size < size:
                raise DatasetError(
                    f"{raw} holds fewer than the {rows} committed rows; delete {self._partial} "
                    "to start the task over"
                )
            os.truncate(raw, size)  # drop a torn episode
        return rows, int(progress["episodes"])

    def _commit(self, rows: int, episodes: int) -> None:
        progress = {**self._setup, "rows": rows, "episodes": episodes}
        atomic_write_text(self._partial / PROGRESS, json.dumps(progress, indent=1) + "\n")

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the raw files and release the folder (an unfinished task stays resumable)."""
        self._close_raw()
        self._lock.release()

    def _close_raw(self) -> None:
        for f in self._files.values():
            f.close()

    def add_episode(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminals: np.ndarray,
        timeouts: np.ndarray,
        successes: np.ndarray,
    ) -> None:
        """Append one whole episode; its last row, and only it, is a terminal or a timeout."""
        given = {
            "observations": observations,
            "actions": actions,
            "rewards": rewards,
            "terminals": terminals,
            "timeouts": timeouts,
            "successes": successes,
        }
        steps = len(rewards)
        arrays: dict[str, np.ndarray] = {}
        for key, value in given.items():
            array = np.asarray(value)
            if steps == 0 or array.shape != (steps, *row_shape(key)):
                raise ValueError(f"{key}: shape {array.shape}, expected {(steps, *row_shape(key))}")
            if DTYPES[key] is np.bool_:
                if not np.isin(array, (0, 1)).all():
                    raise ValueError(f"{key}: flags must be 0 or 1")
            elif not np.isfinite(array).all():
                raise ValueError(f"{key}: values must be finite")
            arrays[key] = array.astype(_STORED_DTYPES[key])
        ends = (arrays["terminals"] | arrays["timeouts"]).astype(bool)
        if not ends[-1] or ends[:-1].any():
            raise ValueError("an episode ends with its last row, which is a terminal or a timeout")
        arrays["timeouts"] &= 1 - arrays["terminals"]  # the published convention
        try:
            with write_errors_reported(self._partial):
                for key, array in arrays.items():
                    f = self._files[key]
                    data = memoryview(array.tobytes())
                    while data:  # unbuffered: a write may take only part of it
                        data = data[f.write(data) or 0 :]
                    if self.durable:
                        os.fsync(f.fileno())
        except BaseException:
            for key in STORED_KEYS:  # drop the torn episode: the partial stays resumable
                os.truncate(self._raw(key), self.rows * _row_bytes(key))
            raise
        self.rows += steps
        self.episodes += 1
        self._commit(self.rows, self.episodes)

    def truncate(self, rows: int, episodes: int) -> None:
        """Go back to an earlier commit: keep the first `episodes` episodes, `rows` rows.

        For a collector that checkpoints its own state: rows written after its last checkpoint
        are dropped on resume, so that they are not recorded twice.
        """
        if not (0 <= rows <= self.rows and 0 <= episodes <= self.episodes):
            raise ValueError(
                f"cannot truncate {self.path} to {rows} rows / {episodes} episodes: "
                f"it holds {self.rows} / {self.episodes}"
            )
        for key, f in self._files.items():
            f.flush()
            os.truncate(self._raw(key), rows * _row_bytes(key))
        self.rows, self.episodes = rows, episodes
        self._commit(rows, episodes)

    def _read_raw(self, key: str, start: int, stop: int) -> np.ndarray:
        shape = row_shape(key)
        count = (stop - start) * int(np.prod(shape, dtype=np.int64))
        values: np.ndarray = np.fromfile(
            self._raw(key), _STORED_DTYPES[key], count=count, offset=start * _row_bytes(key)
        )
        return values.reshape(stop - start, *shape)

    def _assemble(self, assembled: Path) -> None:
        """Write the committed rows into one HDF5 file at `assembled`."""
        gzip = self._setup["compression"] == "gzip"
        with h5py.File(assembled, "w") as f:
            f.attrs["task"] = self.task.name
            f.attrs["dataset"] = self.dataset
            for key in STORED_KEYS:
                chunk_rows = min(self.rows, max(1, CHUNK_BYTES // _row_bytes(key)))
                ds = f.create_dataset(
                    key,
                    shape=(self.rows, *row_shape(key)),
                    dtype=_STORED_DTYPES[key],
                    chunks=(chunk_rows, *row_shape(key)),
                    compression="gzip" if gzip else None,
                    compression_opts=GZIP_LEVEL if gzip else None,
                    shuffle=gzip,
                    track_times=False,
                )
                for start in range(0, self.rows, _COPY_ROWS):
                    stop = min(start + _COPY_ROWS, self.rows)
                    ds[start:stop] = self._read_raw(key, start, stop)

    def discard(self) -> None:
        """Delete the unfinished part and release the folder (for a collection that restarts)."""
        self.close()
        shutil.rmtree(self._partial, ignore_errors=True)

    def finish(self) -> Path:
        """Assemble `data.hdf5` and `meta.json`, rename into place and return the file's path."""
        if not self.episodes:
            raise ValueError(f"no episodes were written for {self.task}")
        self._close_raw()
        assembled = self._partial / DATA_FILE
        # HDF5 may crash on a full disk rather than raise: check before (uncompressed bound)
        raw_bytes = self.rows * sum(_row_bytes(key) for key in STORED_KEYS)
        check_free_space(self.folder, raw_bytes, f"{self.path} ({self.rows:,} rows)")
        try:
            with write_errors_reported(self.path):
                self._assemble(assembled)
        except BaseException:
            assembled.unlink(missing_ok=True)
            raise
        terminals, timeouts, successes = (
            self._read_raw(k, 0, self.rows).astype(bool)
            for k in ("terminals", "timeouts", "successes")
        )
        stats = EpisodeStats.of(
            self._read_raw("rewards", 0, self.rows), terminals | timeouts, successes
        )
        meta = {
            "format": WRITER_FORMAT,
            "task": self.task.name,
            "dataset": self.dataset,
            "rows": self.rows,
            **stats.to_dict(),
            "policy": self._setup["policy"],
            "config": self._setup["config"],
            "compression": self._setup["compression"],
            "versions": package_versions(),
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "sha256": sha256_file(assembled),
        }
        if not parent_alive():  # a worker whose collection was killed commits nothing
            raise DatasetError(f"the collection of {self.path} was stopped; not committed")
        atomic_write_text(self.folder / META_FILE, json.dumps(meta, indent=2) + "\n")
        os.replace(assembled, self.path)  # the commit point
        shutil.rmtree(self._partial)
        self._lock.release(remove=True)  # the folder holds data.hdf5 and meta.json only
        return self.path
