"""Seeded synthetic episodes with the right one-hot task ids, and hand-written HDF5 variants.

Imported by the data tests and by the writer child process of the kill test.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from compo_offline.data import DatasetWriter
from compo_offline.tasks import ACTION_DIM, OBS_DIM, ONE_HOT_KEYS, Task, observation_layout

POLICY = {"kind": "synthetic", "seed": 0}
CONFIG = {"steps": 20}
KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "successes")
# Two training tasks and one zero-shot task of the run-level tests (train, eval, sweeps).
RUN_TASKS = [
    Task.parse(n)
    for n in (
        "IIWA_Box_None_Push",
        "Jaco_Plate_GoalWall_Shelf",
        "Panda_Hollowbox_ObjectWall_Trashcan",
    )
]


def id_columns() -> np.ndarray:
    """Columns of the 16 one-hot task ids in the observation."""
    layout = observation_layout(True)
    columns = range(layout.dim)
    return np.array([i for axis in ONE_HOT_KEYS for i in columns[layout.one_hot_slice(axis)]])


def episode(task: Task, seed: int, steps: int | None = None) -> dict[str, np.ndarray]:
    """One episode of `task`: 5-30 steps (or `steps`), ending terminal or truncated by seed."""
    rng = np.random.default_rng(seed)
    steps = int(rng.integers(5, 31)) if steps is None else steps
    observations = rng.normal(size=(steps, OBS_DIM)).astype(np.float32)
    observations[:, id_columns()] = observations_ids(task)
    terminals = np.zeros(steps, dtype=bool)
    timeouts = np.zeros(steps, dtype=bool)
    (terminals if seed % 2 else timeouts)[-1] = True
    rewards = rng.uniform(0, 0.9, steps).astype(np.float32)
    successes = np.zeros(steps, dtype=bool)
    if seed % 3 == 0:
        rewards[-1], successes[-1] = 1.0, True
    return {
        "observations": observations,
        "actions": rng.uniform(-1, 1, (steps, ACTION_DIM)).astype(np.float32),
        "rewards": rewards,
        "terminals": terminals,
        "timeouts": timeouts,
        "successes": successes,
    }


def observations_ids(task: Task) -> np.ndarray:
    """The 16 one-hot id values of `task`."""
    return np.asarray(observation_layout(True).encode_task(task), dtype=np.float32)


def episodes(task: Task, count: int, first_seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Episodes with seeds first_seed, first_seed + 1, ..."""
    return [episode(task, first_seed + k) for k in range(count)]


def concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The rows of several episodes, key by key."""
    return {key: np.concatenate([p[key] for p in parts]) for key in KEYS}


def write_task(
    root: Path, dataset: str, task: Task, count: int, first_seed: int = 0, **kwargs: Any
) -> dict[str, np.ndarray]:
    """Write `count` episodes of `task` with the DatasetWriter; return their rows."""
    parts = episodes(task, count, first_seed)
    with DatasetWriter(root, dataset, task, policy=POLICY, config=CONFIG, **kwargs) as writer:
        for part in parts:
            writer.add_episode(**part)
        writer.finish()
    return concat(parts)


def write_h5(path: Path, arrays: dict[str, np.ndarray], **options: Any) -> Path:
    """Write `arrays` as-is into an HDF5 file at `path` (`options` go to create_dataset)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value, **options)
    return path
