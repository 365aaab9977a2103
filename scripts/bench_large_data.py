"""Training on a selection larger than RAM: 64 tasks × 1M rows through the memory-mapped cache.

Step 1, `generate`: writes `--tasks` × `--rows` synthetic rows with the project's writer (gzip
HDF5 in the published layout, 500-step episodes, a fifth ending early on a terminal). The rows
look like CompoSuite's: the obstacle and goal poses and the one-hot task ids are constant within
an episode, everything else moves on a smooth random walk (so gzip compresses them about as much
as real data). Resumable: a finished task is skipped, an unfinished one continues after its
last complete episode (each episode is drawn from its own seed).

Step 2, `measure`: each case in a fresh process, the same run:

- anchor, `ram`: the first `--small` tasks loaded into RAM (float16 observations, no cache);
- `mmap-small`: the same tasks through the memory-mapped cache (it fits in the page cache);
- `mmap-large`: all the tasks through the cache (float16: the cache itself may fit in the page
  cache of an idle machine; float32 with `--large-obs-dtype float32`: it cannot).

Each records the load (or convert) time, peak RSS (VmHWM) and anonymous memory (RssAnon) after
loading and after training, the sampling ms per batch (the paper's #tasks × 256 rows, and the
train batch), the major page faults while sampling, and full `compo train` steps/s (sample,
tensors, update) of an agent at `--batch` rows, against the anchor as ratios.

Step 3, `clean`: removes the data and the caches.

Usage: nice python scripts/bench_large_data.py generate --data /work/large [--tasks 64]
           [--rows 1000000]
       python scripts/bench_large_data.py measure --data /work/large [--small 8] [--algo iql]
       python scripts/bench_large_data.py clean --data /work/large
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

DATASET = "expert"
HORIZON = 500


def selection(count: int) -> list[str]:
    """`count` tasks whose every prefix uses the elements of each axis about equally often.

    Greedy over the 256 in product order: each next task is the first whose elements are the
    least used so far (so the small selection, a prefix, is as mixed as the large one).
    """
    from compo_offline.tasks import AXES, all_tasks

    left, chosen = all_tasks(), []
    used = {axis: dict.fromkeys(elements, 0) for axis, elements in AXES.items()}
    for _ in range(count):
        task = min(left, key=lambda t: sorted((used[a][getattr(t, a)] for a in AXES), reverse=True))
        left.remove(task)
        chosen.append(task.name)
        for axis in AXES:
            used[axis][getattr(task, axis)] += 1
    return chosen


def _episode(
    rng: np.random.Generator, steps: int, ids: np.ndarray, id_columns: np.ndarray
) -> dict[str, np.ndarray]:
    """One CompoSuite-like episode of `steps` rows (see the module docstring)."""
    from compo_offline.tasks import ACTION_DIM, OBS_DIM, observation_layout

    layout = observation_layout(True)
    constant = np.zeros(OBS_DIM, bool)
    for name in ("obstacle_pos", "obstacle_quat", "goal_pos", "goal_quat"):
        constant[layout.fields[name]] = True
    constant[id_columns] = True
    start = rng.normal(0.0, 0.3, OBS_DIM).astype(np.float32)
    walk = rng.normal(0.0, 0.01, (steps, OBS_DIM)).astype(np.float32)
    walk[:, constant] = 0.0
    observations = start + np.cumsum(walk, axis=0, dtype=np.float32)
    observations[:, id_columns] = ids
    terminal = steps < HORIZON
    ends = np.zeros(steps, bool)
    ends[-1] = True
    rewards = np.clip(rng.normal(0.3, 0.1, steps), 0.0, 1.0).astype(np.float32)
    actions = np.clip(rng.normal(0.0, 0.5, (steps, ACTION_DIM)), -1.0, 1.0).astype(np.float32)
    return {
        "observations": observations,
        "actions": actions,
        "rewards": rewards,
        "terminals": ends if terminal else np.zeros(steps, bool),
        "timeouts": np.zeros(steps, bool) if terminal else ends,
        "successes": np.zeros(steps, bool),
    }


def generate_task(root: Path, name: str, rows: int, seed: int) -> None:
    """Write (or finish) one task of `rows` rows; episode k is drawn from seed (seed, k)."""
    from compo_offline.data import DatasetWriter
    from compo_offline.tasks import ONE_HOT_KEYS, Task, observation_layout

    task, layout = Task.parse(name), observation_layout(True)
    if (root / DATASET / name / "data.hdf5").is_file():
        return
    ids = np.asarray(layout.encode_task(task), np.float32)
    columns = np.array(
        [i for axis in ONE_HOT_KEYS for i in range(layout.dim)[layout.one_hot_slice(axis)]]
    )
    policy = {"kind": "synthetic-large", "seed": seed}
    config = {"rows": rows}
    with DatasetWriter(root, DATASET, task, policy=policy, config=config, durable=False) as writer:
        while writer.rows < rows:
            rng = np.random.default_rng((seed, writer.episodes))
            steps = min(HORIZON, rows - writer.rows)
            if rng.random() < 0.2 and steps > 1:  # some episodes end early, on a terminal step
                steps = int(rng.integers(1, steps))
            writer.add_episode(**_episode(rng, steps, ids, columns))
        writer.finish()


def generate(root: Path, tasks: list[str], rows: int, keep_free: int) -> None:
    """Write the tasks `root` does not hold yet, one at a time, stopping before the disk fills."""
    root.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(tasks):
        free = shutil.disk_usage(root).free
        if free < keep_free:
            sys.exit(f"stopped before {name}: {free / 2**30:.1f} GiB free, keeping "
                     f"{keep_free / 2**30:.0f} GiB")  # fmt: skip
        start = time.perf_counter()
        generate_task(root, name, rows, seed=i)
        print(f"{i + 1}/{len(tasks)} {name}: {time.perf_counter() - start:.0f} s",
              file=sys.stderr, flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("step", choices=("generate", "measure", "clean"))
    parser.add_argument("--data", type=Path, required=True, help="folder for data and caches")
    parser.add_argument("--tasks", type=int, default=64)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--keep-free-gib", type=float, default=15.0)
    args = parser.parse_args()
    if args.step == "generate":
        keep = int(args.keep_free_gib * 2**30)
        generate(args.data / "data", selection(args.tasks), args.rows, keep)
    elif args.step == "clean":
        shutil.rmtree(args.data)


if __name__ == "__main__":
    main()
