"""`compo data export`: write tasks of a dataset as a D4RL-style `.npz` or a Minari dataset.

Both hold the same transitions: the replay's valid rows. No next observation is stored with the
published data, so a truncated episode's last row (whose next observation is unknown) is left
out, as D4RL's `qlearning_dataset` does.

- npz: `observations`, `actions`, `next_observations`, `rewards`, `terminals`, `timeouts`,
  `successes`, `task_index` (one row per transition), `tasks` and `datasets` (one entry per
  task), written member by member in blocks. A terminal row's `next_observations` repeats its
  observation. `timeouts` marks the last exported row of each truncated episode (the one before
  the dropped row), so every episode ends in `terminals | timeouts`, as d3rlpy's `MDPDataset`
  needs.
- Minari (`composuite/<dataset>-v0` below `out`, the `MINARI_DATASETS_PATH` to load it from):
  one episode per stored episode. An export of one task records its Gymnasium id as the env spec,
  so `recover_environment()` (and d3rlpy's `get_minari`) builds it; tasks are different
  environments, so a multi-task export has no env spec and its description says so. Minari
  wants each episode's final observation: for a truncated episode it is the observation of the
  dropped last row (exact), for a terminated one it is unknown and the last observation is
  repeated (a terminal transition never bootstraps).
  `infos["success"]` holds the success flag of each step, after a False for the reset.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import warnings
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from compo_offline.data.format import DatasetError, episode_ends
from compo_offline.data.layout import canonical_dataset, discover, select
from compo_offline.data.npy import NpyStream
from compo_offline.data.replay import Replay, load_tasks
from compo_offline.io import check_free_space, make_folder, write_errors_reported
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task

FORMATS: Final = ("minari", "npz")
MINARI_NAMESPACE: Final = "composuite"
_BLOCK_ROWS: Final = 1 << 16


def run_data_export(
    root: str | os.PathLike[str],
    dataset: str,
    tasks: Sequence[Task | str] | None,
    fmt: str,
    out: str | os.PathLike[str],
    *,
    progress: bool = True,
) -> Path:
    """Export `tasks` (default: every task found) of `dataset` under `root`; return the output.

    `progress` shows a bar while the tasks load (tasks, rows/s) on stderr.
    """
    if fmt not in FORMATS:
        raise DatasetError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
    name = canonical_dataset(dataset)
    if tasks is None:
        tasks = [f.task for f in select(discover(root), name) if f.task is not None]
        if not tasks:
            raise DatasetError(f"no {name} data under {root}")
    dataset_id = f"{MINARI_NAMESPACE}/{name}-v0"
    if fmt == "minari":
        _minari_target(Path(out), dataset_id)  # refuse before minutes of loading
    replay = load_tasks(root, name, tasks, progress=progress)
    # HDF5 (Minari) may crash on a full disk rather than raise: check first (uncompressed bound)
    needed = replay.data_nbytes + (replay.observations.nbytes if fmt == "npz" else 0)
    check_free_space(out, needed, f"the {fmt} export of {replay.rows:,} rows")
    with write_errors_reported(out):
        if fmt == "npz":
            return export_npz(replay, Path(out))
        return export_minari(replay, Path(out), dataset_id)


def truncated_ends(replay: Replay, rows: np.ndarray) -> np.ndarray:
    """Of the valid `rows`, those that end a truncated episode: the next row is not exported."""
    following = np.append(rows[1:], -1)
    return ~np.asarray(replay.terminals[rows], dtype=bool) & (following != rows + 1)


def export_npz(replay: Replay, out: Path) -> Path:
    """Write the valid transitions of `replay` to `out` (.npz), through a temporary name."""
    rows = np.asarray(replay.valid)
    columns: dict[str, tuple[np.ndarray, np.ndarray, type]] = {
        "observations": (replay.observations, rows, np.float32),
        "actions": (replay.actions, rows, np.float32),
        "next_observations": (replay.observations, replay.next_rows(rows), np.float32),
        "rewards": (replay.rewards, rows, np.float32),
        "terminals": (replay.terminals, rows, np.bool_),
        "timeouts": (truncated_ends(replay, rows), np.arange(len(rows)), np.bool_),
        "successes": (replay.successes, rows, np.bool_),
        "task_index": (replay.task_index, rows, replay.task_index.dtype.type),
    }
    make_folder(out.parent, "the export folder")
    partial = out.with_name(f".{out.name}.{os.getpid()}.partial")
    try:
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
            for key, (values, index, dtype) in columns.items():
                with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                    stream = NpyStream(member, dtype, (len(index), *values.shape[1:]))
                    for start in range(0, len(index), _BLOCK_ROWS):
                        stream.write(values[index[start : start + _BLOCK_ROWS]])
                    stream.finish()
            for key, names in (
                ("tasks", [t.name for t in replay.tasks]),
                ("datasets", list(replay.datasets)),
            ):
                with archive.open(f"{key}.npy", "w") as member:
                    np.lib.format.write_array(member, np.array(names))
        os.replace(partial, out)
    finally:
        partial.unlink(missing_ok=True)
    return out


def _episodes(replay: Replay) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """(task, episode starts, episode stops) of each task of `replay`."""
    for t in range(len(replay.tasks)):
        first, last = int(replay.offsets[t]), int(replay.offsets[t + 1])
        ends = episode_ends(
            np.asarray(replay.terminals[first:last]), np.asarray(replay.timeouts[first:last])
        )
        stops = first + np.flatnonzero(ends) + 1
        yield t, np.concatenate(([first], stops[:-1])), stops


def _episode_buffers(replay: Replay, starts: np.ndarray, stops: np.ndarray) -> list[Any]:
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for start, end in zip(starts.tolist(), stops.tolist(), strict=True):
        terminated = bool(replay.terminals[end - 1])
        stop = end if terminated else end - 1  # a truncated last row has no next observation
        if stop == start:
            continue
        # Rows start..end-1 hold the observations; a terminated episode repeats its last one.
        observations = np.asarray(replay.observations[start:end], dtype=np.float32)
        if terminated:
            observations = np.concatenate([observations, observations[-1:]])
        truncations = np.zeros(stop - start, dtype=bool)
        truncations[-1] = not terminated
        buffers.append(
            EpisodeBuffer(
                observations=observations,
                actions=np.asarray(replay.actions[start:stop]),
                rewards=np.asarray(replay.rewards[start:stop]),
                terminations=np.asarray(replay.terminals[start:stop]),
                truncations=truncations,
                infos={"success": np.concatenate([[False], replay.successes[start:stop]])},
            )
        )
    return buffers


@contextlib.contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    """Point Minari at `path` (it reads MINARI_DATASETS_PATH) and restore the setting after."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def _minari_target(out: Path, dataset_id: str) -> Path:
    """Where `dataset_id` goes below `out`; an existing dataset there is an error."""
    target = out.absolute() / dataset_id
    if target.exists():
        raise DatasetError(f"{target} exists; remove it or export to another --out")
    return target


def export_minari(replay: Replay, out: Path, dataset_id: str) -> Path:
    """Write `replay` as the Minari dataset `dataset_id` below the datasets root `out`."""
    import gymnasium as gym
    import minari

    # Minari 0.5.3 sizes a dataset from a relative root wrongly (a doubled path): use absolute.
    out = out.absolute()
    target = _minari_target(out, dataset_id)
    partial = out / f".export-{os.getpid()}.partial"
    make_folder(out, "the Minari datasets folder")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    spaces = {
        "observation_space": gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
        "action_space": gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
    }
    env_spec = None
    if len(replay.tasks) == 1:
        from compo_offline.registration import env_id

        env_spec = gym.spec(env_id(replay.tasks[0]))
        recovery = f"The env spec is {env_spec.id}."
    else:
        recovery = (
            "No env spec: each task is its own environment (compo/<Task>-v0); export one task "
            "to get a recoverable environment."
        )
    description = (
        f"CompoSuite {', '.join(sorted(set(replay.datasets)))} data of "
        f"{len(replay.tasks)} tasks: {', '.join(t.name for t in replay.tasks)}. Truncated "
        "episodes lack their last stored step (its next observation is unknown); terminated "
        f"episodes repeat their last observation as the final one. {recovery}"
    )
    try:
        with _minari_root(partial), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=UserWarning, module="minari")
            exported = None
            for _, starts, stops in _episodes(replay):
                buffers = _episode_buffers(replay, starts, stops)
                if exported is None:
                    exported = minari.create_dataset_from_buffers(
                        dataset_id,
                        buffers,
                        env=env_spec,  # Minari builds it once to check it
                        algorithm_name="compo-offline export",
                        author="compo-offline",
                        description=description,
                        **spaces,
                    )
                else:
                    exported.update_dataset_from_buffer(buffers)
        namespace = target.parent
        namespace.mkdir(parents=True, exist_ok=True)
        for item in (partial / dataset_id).parent.iterdir():
            if item.name == target.name or not (namespace / item.name).exists():
                item.rename(namespace / item.name)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return target
