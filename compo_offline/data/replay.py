"""Load many tasks into one replay for training: contiguous arrays, no per-transition objects.

The observations are stored once; the next observation of row `i` is row `i + 1` (a terminal
row points at itself: its target never bootstraps). `valid` lists the rows whose transition is
usable (all but the last row of each truncated episode). Memory: the arrays themselves, plus 5
bytes a row for the task index and `valid`; rows are read straight into place.

For data larger than RAM, `cache_dir` converts the selection once into uncompressed `.npy`
files (written block by block after a free-disk check) and memory-maps them: the kernel pages
rows in and out, so resident memory stays well below the data size. The maps are marked for
random access (no read-ahead: a batch's rows are scattered, and read-ahead around each missing
row would read megabytes to use a few hundred bytes); a cache that fits in the memory available
is first read through once, sequentially, so that sampling then finds every row in memory.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import shutil
from abc import ABC, abstractmethod
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from compo_offline.data.checks import RowChecks, meta_problems
from compo_offline.data.format import (
    DTYPES,
    STORED_KEYS,
    DatasetError,
    row_shape,
    success_flags,
    valid_mask,
)
from compo_offline.data.layout import canonical_dataset, find_task_file
from compo_offline.data.npy import NpyStream
from compo_offline.data.reader import FileProblem, Flags, TaskFile
from compo_offline.io import make_folder
from compo_offline.tasks import Task, parse_tasks

OBS_DTYPES: Final = ("float32", "float16")
CACHE_FORMAT: Final = 1
MANIFEST: Final = "manifest.json"
FREE_DISK_RESERVE: Final = 1 << 30  # never fill a disk beyond this many free bytes
_BLOCK_KEYS: Final = ("observations", "actions")  # read in blocks; the rest whole, per task
_INDEX_KEYS: Final = ("task_index", "valid")


@dataclass(frozen=True, eq=False)
class Replay:
    """The rows of several tasks, concatenated in task order.

    `task_index[i]` is the position in `tasks` of row `i`; rows of task `t` are
    `offsets[t]:offsets[t + 1]`, its valid rows `valid[valid_offsets[t]:valid_offsets[t + 1]]`.
    """

    observations: np.ndarray  # (N, OBS_DIM) float32, or float16 when asked
    actions: np.ndarray  # (N, ACTION_DIM) float32
    rewards: np.ndarray  # (N,) float32
    terminals: np.ndarray  # (N,) bool
    timeouts: np.ndarray  # (N,) bool, cleared where terminal
    successes: np.ndarray  # (N,) bool (reward 1 where a file stores no successes)
    task_index: np.ndarray  # (N,) uint8: a replay holds each of the 256 tasks at most once
    valid: np.ndarray  # (M,) sorted rows whose transition is usable, int32 (int64 when large)
    tasks: tuple[Task, ...]
    datasets: tuple[str, ...]  # the dataset each task was read from
    offsets: np.ndarray  # (T + 1,) int64
    valid_offsets: np.ndarray  # (T + 1,) int64

    @property
    def rows(self) -> int:
        """Number of rows N."""
        return len(self.rewards)

    @property
    def data_nbytes(self) -> int:
        """Bytes of the stored keys (observations to successes) at their loaded dtypes."""
        return sum(getattr(self, key).nbytes for key in STORED_KEYS)

    @property
    def nbytes(self) -> int:
        """Bytes of every per-row array, the task index and `valid` included."""
        return self.data_nbytes + self.task_index.nbytes + self.valid.nbytes

    def next_rows(self, rows: np.ndarray) -> np.ndarray:
        """Row of the next observation of each of `rows` (valid rows only; terminals: itself)."""
        return rows + 1 - self.terminals[rows]


@dataclass(frozen=True)
class Source:
    """Where the rows of one task come from."""

    dataset: str
    task: Task
    path: Path


def sources_for(
    root: str | os.PathLike[str],
    dataset: str,
    tasks: Iterable[Task | str],
    expert_tasks: Iterable[Task | str] = (),
    expert_dataset: str = "expert",
) -> list[Source]:
    """The file of each task: `expert_tasks` from `expert_dataset`, the others from `dataset`."""
    chosen = parse_tasks(tasks)
    experts = set(parse_tasks(expert_tasks))
    if not chosen:
        raise DatasetError("no tasks given; name at least one, e.g. IIWA_Box_None_PickPlace")
    repeated = sorted({t.name for t in chosen if chosen.count(t) > 1})
    if repeated:
        raise DatasetError(f"tasks given more than once: {', '.join(repeated)}")
    stray = sorted(t.name for t in experts - set(chosen))
    if stray:
        raise DatasetError(
            f"expert tasks must be among the tasks; these are not: {', '.join(stray)}"
        )
    out = []
    for task in chosen:
        name = canonical_dataset(expert_dataset if task in experts else dataset)
        out.append(Source(name, task, find_task_file(root, name, task)))
    return out


def _read_flags(file: TaskFile, source: Source) -> tuple[RowChecks, Flags]:
    checks = RowChecks(file.path, source.task)
    flags = file.flags(checks)
    checks.raise_errors()
    return checks, flags


def _scan(sources: Sequence[Source]) -> tuple[np.ndarray, np.ndarray]:
    """Rows and valid rows of each source (reads the flags), checking every file first.

    The values are checked as they are loaded; meta.json's row count and sha256 here.
    """
    rows, valid = [], []
    for source in sources:
        with TaskFile(source.path) as file:
            _, flags = _read_flags(file, source)
            problems = meta_problems(source.path, file.rows)
            if problems:
                raise FileProblem(*problems)
            rows.append(file.rows)
            valid.append(int(valid_mask(flags.terminals, flags.ends).sum()))
    return np.asarray(rows, dtype=np.int64), np.asarray(valid, dtype=np.int64)


def _layout(rows: int, valid: int, obs_dtype: str) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of every array of a replay."""
    dtypes = {**{k: np.dtype(d) for k, d in DTYPES.items()}, "observations": np.dtype(obs_dtype)}
    shapes = {key: ((rows, *row_shape(key)), dtypes[key]) for key in STORED_KEYS}
    shapes["task_index"] = ((rows,), np.dtype(np.uint8))
    shapes["valid"] = ((valid,), np.dtype(np.int32 if rows < 2**31 else np.int64))
    return shapes


class _Sink(ABC):
    """Where loaded rows go, key by key in row order: `claim(n)` a place, fill it, `commit()`."""

    @abstractmethod
    def claim(self, key: str, n: int) -> np.ndarray:
        """A writable array for the next `n` rows of `key`."""

    @abstractmethod
    def commit(self, key: str) -> None:
        """The claimed rows of `key` are filled."""

    def put(self, key: str, values: np.ndarray) -> None:
        """Append already-computed values."""
        self.claim(key, len(values))[...] = values
        self.commit(key)


class _MemorySink(_Sink):
    """Fills preallocated arrays in place (the reader writes straight into them)."""

    def __init__(self, shapes: dict[str, tuple[tuple[int, ...], np.dtype]]) -> None:
        # np.empty leaves pages untouched until written: nothing is resident twice.
        self.arrays = {key: np.empty(shape, dtype) for key, (shape, dtype) in shapes.items()}
        self._pos = dict.fromkeys(shapes, 0)
        self._claimed = dict.fromkeys(shapes, 0)

    def claim(self, key: str, n: int) -> np.ndarray:
        self._claimed[key] = n
        return self.arrays[key][self._pos[key] : self._pos[key] + n]

    def commit(self, key: str) -> None:
        self._pos[key] += self._claimed[key]


class _FileSink(_Sink):
    """Streams each key into a `.npy` file through a small reused buffer."""

    def __init__(self, folder: Path, shapes: dict[str, tuple[tuple[int, ...], np.dtype]]) -> None:
        self._files = {key: open(folder / f"{key}.npy", "wb") for key in shapes}  # noqa: SIM115
        self.streams = {
            key: NpyStream(self._files[key], dtype, shape) for key, (shape, dtype) in shapes.items()
        }
        self._buffers: dict[str, np.ndarray] = {}
        self._claimed = dict.fromkeys(shapes, 0)

    def claim(self, key: str, n: int) -> np.ndarray:
        stream = self.streams[key]
        buffer = self._buffers.get(key)
        if buffer is None or len(buffer) < n:
            buffer = self._buffers[key] = np.empty((n, *stream.shape[1:]), stream.dtype)
        self._claimed[key] = n
        return buffer[:n]

    def commit(self, key: str) -> None:
        self.streams[key].write(self._buffers[key][: self._claimed[key]])

    def finish(self) -> None:
        """Check that every array got all its rows."""
        for stream in self.streams.values():
            stream.finish()

    def close(self) -> None:
        """Close the files."""
        for file in self._files.values():
            file.close()


def _fill(sources: Sequence[Source], sink: _Sink, rows: np.ndarray, progress: bool) -> None:
    """Read every source into `sink`, in order; `progress` shows tasks done and rows/s."""
    from tqdm import tqdm

    bar = tqdm(total=int(rows.sum()), unit="row", unit_scale=True, desc="loading",
               disable=not progress, dynamic_ncols=True)  # fmt: skip
    with bar:
        offset = 0
        for t, source in enumerate(sources):
            bar.set_postfix_str(f"task {t + 1}/{len(sources)}")
            with TaskFile(source.path) as file:
                checks, flags = _read_flags(file, source)
                for key in _BLOCK_KEYS:
                    for part in file.ranges(key):
                        out = sink.claim(key, part.stop - part.start)
                        file.read(key, part, out)
                        checks.values(key, part.start, out)
                        sink.commit(key)
                rewards = np.empty(file.rows, np.float32)
                file.read("rewards", slice(0, file.rows), rewards)
                checks.values("rewards", 0, rewards)
                checks.raise_errors()
            sink.put("rewards", rewards)
            sink.put("terminals", flags.terminals)
            sink.put("timeouts", flags.timeouts)
            sink.put("successes", success_flags(rewards, flags.successes))
            sink.put("task_index", np.full(file.rows, t, dtype=np.uint8))
            valid = np.flatnonzero(valid_mask(flags.terminals, flags.ends))
            valid += offset
            sink.put("valid", valid)
            offset += file.rows
            bar.update(file.rows)


def load_tasks(
    root: str | os.PathLike[str],
    dataset: str,
    tasks: Iterable[Task | str],
    *,
    expert_tasks: Iterable[Task | str] = (),
    expert_dataset: str = "expert",
    obs_dtype: str = "float32",
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> Replay:
    """Load `tasks` of `dataset` under `root` into one Replay.

    Tasks in `expert_tasks` (the compositional mix: a split's `expert` list) are read from
    `expert_dataset` instead. `obs_dtype="float16"` halves the observations' memory. With
    `cache_dir`, the selection is converted once into uncompressed `.npy` files there and
    memory-mapped, for data larger than RAM. `progress` shows a bar (tasks, rows/s) on stderr.
    """
    if obs_dtype not in OBS_DTYPES:
        raise DatasetError(f"obs_dtype {obs_dtype!r}; valid: {', '.join(OBS_DTYPES)}")
    sources = sources_for(root, dataset, tasks, expert_tasks, expert_dataset)
    if cache_dir is not None:
        return _cached(sources, Path(cache_dir), obs_dtype, progress)
    rows, valid = _scan(sources)
    shapes = _layout(int(rows.sum()), int(valid.sum()), obs_dtype)
    _check_memory(shapes)
    sink = _MemorySink(shapes)
    _fill(sources, sink, rows, progress)
    return _replay(sink.arrays, sources, rows, valid)


def _replay(
    arrays: dict[str, np.ndarray], sources: Sequence[Source], rows: np.ndarray, valid: np.ndarray
) -> Replay:
    return Replay(
        **arrays,
        tasks=tuple(s.task for s in sources),
        datasets=tuple(s.dataset for s in sources),
        offsets=np.concatenate(([0], np.cumsum(rows))),
        valid_offsets=np.concatenate(([0], np.cumsum(valid))),
    )


def _nbytes(shapes: dict[str, tuple[tuple[int, ...], np.dtype]]) -> int:
    return sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in shapes.values())


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB"


def available_memory() -> int | None:
    """Bytes of memory available to new allocations now (Linux `MemAvailable`), else None."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None


def _check_memory(shapes: dict[str, tuple[tuple[int, ...], np.dtype]]) -> None:
    """Refuse a load that cannot fit in the memory available now, rather than swap or be killed."""
    needed, available = _nbytes(shapes), available_memory()
    if available is not None and needed > available:
        raise DatasetError(
            f"the selection needs {_gib(needed)} of memory, {_gib(available)} is available; "
            "load it through a memory-mapped cache (cache_dir=...) or with obs_dtype=float16"
        )


def _cache_key(sources: Sequence[Source], obs_dtype: str) -> str:
    described = []
    for s in sources:
        stat = s.path.stat()
        described.append(
            [s.dataset, s.task.name, str(s.path.resolve()), stat.st_size, stat.st_mtime_ns]
        )
    text = json.dumps({"format": CACHE_FORMAT, "obs_dtype": obs_dtype, "sources": described})
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _cached(sources: Sequence[Source], cache_dir: Path, obs_dtype: str, progress: bool) -> Replay:
    make_folder(cache_dir, "the cache folder (cache_dir)")
    folder = cache_dir / _cache_key(sources, obs_dtype)
    if not (folder / MANIFEST).is_file():
        _build_cache(sources, folder, obs_dtype, progress)
    manifest = json.loads((folder / MANIFEST).read_text())
    paths = [folder / f"{key}.npy" for key in (*STORED_KEYS, *_INDEX_KEYS)]
    _warm(paths)
    arrays = {path.stem: np.load(path, mmap_mode="r") for path in paths}
    for array in arrays.values():
        array._mmap.madvise(mmap.MADV_RANDOM)
    return _replay(arrays, sources, np.asarray(manifest["rows"]), np.asarray(manifest["valid"]))


WARM_BLOCK: Final = 16 << 20


def _warm(paths: Sequence[Path]) -> None:
    """Read `paths` once, in order, when they fit in the memory available now (page cache)."""
    available = available_memory()
    if available is None or sum(p.stat().st_size for p in paths) > available:
        return
    buffer = bytearray(WARM_BLOCK)
    for path in paths:
        with open(path, "rb", buffering=0) as f:
            while f.readinto(buffer):
                pass


def _build_cache(sources: Sequence[Source], folder: Path, obs_dtype: str, progress: bool) -> None:
    rows, valid = _scan(sources)
    shapes = _layout(int(rows.sum()), int(valid.sum()), obs_dtype)
    folder.parent.mkdir(parents=True, exist_ok=True)
    needed, free = _nbytes(shapes), shutil.disk_usage(folder.parent).free
    if needed + FREE_DISK_RESERVE > free:
        raise DatasetError(
            f"not enough free disk for the cache in {folder.parent}: it needs {_gib(needed)} "
            f"(and {_gib(FREE_DISK_RESERVE)} left free), {_gib(free)} is free"
        )
    partial = folder.with_name(f".{folder.name}.{os.getpid()}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    try:
        sink = _FileSink(partial, shapes)
        try:
            _fill(sources, sink, rows, progress)
            sink.finish()
        finally:
            sink.close()
        manifest = {
            "format": CACHE_FORMAT,
            "obs_dtype": obs_dtype,
            "tasks": [s.task.name for s in sources],
            "datasets": [s.dataset for s in sources],
            "files": [str(s.path) for s in sources],
            "rows": rows.tolist(),
            "valid": valid.tolist(),
        }
        (partial / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        try:
            partial.rename(folder)
        except OSError:
            if not (folder / MANIFEST).is_file():  # not another process's finished cache
                raise
    finally:
        shutil.rmtree(partial, ignore_errors=True)
