"""Load time, peak memory and batch sampling time of the dataset store, beside d3rlpy 2.8.1.

Writes `--tasks` × `--rows` synthetic rows once (the project's writer: gzip HDF5 in the
published layout, 500-step episodes), then measures each case in a fresh process:

- ours: `load_tasks` into RAM (float32, and float16 observations), converting to the
  memory-mapped cache, and loading from it; peak RSS growth over the process's baseline after
  imports, while loading and while sampling, against the raw bytes of the loaded arrays;
  `Sampler` time per batch of 1024, 8192 and 57344 (= 224 tasks × 256) transitions.
- anchor, d3rlpy 2.8.1 (`--d3rlpy-python`, an interpreter with d3rlpy installed; "skipped"
  without it): the same files read into arrays as the paper's training script does, an
  `MDPDataset` built from them, and `sample_transition_batch` at the same batch sizes.

Usage: python scripts/bench_data.py [--tasks 8] [--rows 1000000] [--data DIR]
           [--d3rlpy-python /tmp/d3venv/bin/python]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import date
from pathlib import Path
from typing import Any

BATCHES = (1024, 8192, 57344)
DATASET = "expert"
ANCHOR = "anchor: d3rlpy 2.8.1"  # the named anchor; other d3rlpy versions are shown beside it


def memory() -> dict[str, int]:
    """Current and peak resident memory of this process, in bytes (Linux /proc)."""
    fields = {}
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile"):
                fields[key] = int(value.split()[0]) * 1024
    return fields


def reset_peak() -> None:
    """Restart VmHWM from the current RSS, so the peak counts from here."""
    with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
        f.write("5")


def _write_task(root: str, name: str, rows: int, seed: int) -> None:
    import numpy as np

    from compo_offline.data import DatasetWriter
    from compo_offline.tasks import (
        ACTION_DIM,
        HORIZON,
        OBS_DIM,
        ONE_HOT_KEYS,
        Task,
        observation_layout,
    )

    task, layout = Task.parse(name), observation_layout(True)
    ids = np.asarray(layout.encode_task(task), np.float32)
    columns = [i for axis in ONE_HOT_KEYS for i in range(layout.dim)[layout.one_hot_slice(axis)]]
    rng = np.random.default_rng(seed)
    policy = {"kind": "synthetic", "seed": seed}
    writer = DatasetWriter(root, DATASET, task, policy=policy, config={}, durable=False)
    while writer.rows < rows:
        steps = min(HORIZON, rows - writer.rows)
        terminal = rng.random() < 0.2  # some episodes end early, on a terminal step
        if terminal and steps > 1:
            steps = int(rng.integers(1, steps))
        walk = rng.normal(0.0, 0.01, (steps, OBS_DIM)).astype(np.float32)
        observations = np.cumsum(walk, axis=0, dtype=np.float32)
        observations[:, columns] = ids
        ends = np.zeros(steps, bool)
        ends[-1] = True
        writer.add_episode(
            observations,
            rng.uniform(-1, 1, (steps, ACTION_DIM)).astype(np.float32),
            rng.uniform(0, 1, steps).astype(np.float32),
            ends if terminal else np.zeros(steps, bool),
            np.zeros(steps, bool) if terminal else ends,
            np.zeros(steps, bool),
        )
    writer.finish()


def ensure_data(root: Path, tasks: list[str], rows: int) -> None:
    """Write the synthetic tasks that `root` does not hold yet (two processes)."""
    missing = [t for t in tasks if not (root / DATASET / t / "data.hdf5").is_file()]
    with ProcessPoolExecutor(2) as pool:
        jobs = [pool.submit(_write_task, str(root), t, rows, i) for i, t in enumerate(missing)]
        for job in jobs:
            job.result()


def _median_ms(sample: Any, repeats: int) -> float:
    sample()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        sample()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1000


def measure_ours(root: str, tasks: list[str], case: str, cache: str) -> dict[str, Any]:
    """Run one case of ours in this (fresh) process."""
    from compo_offline.data import Sampler, load_tasks

    baseline = memory()["VmRSS"]
    reset_peak()
    options: dict[str, Any] = {"obs_dtype": "float16" if case == "ram-float16" else "float32"}
    if case.startswith("cache"):
        options["cache_dir"] = cache
    start = time.perf_counter()
    replay = load_tasks(root, DATASET, tasks, **options)
    load_s = time.perf_counter() - start
    after_load = memory()
    sampling: dict[str, dict[str, float]] = {"fresh": {}, "reuse": {}}
    for mode, arrays in sampling.items():
        for size in BATCHES:
            sampler = Sampler(replay, batch_size=size, seed=0, reuse=mode == "reuse")
            arrays[str(size)] = _median_ms(sampler.sample, 20)
    paper = Sampler(replay, seed=1)  # the paper's batch: #tasks × 256
    for _ in range(200):
        paper.sample()
    end = memory()
    return {
        "load_s": load_s,
        "raw": replay.data_nbytes,
        "load_peak": after_load["VmHWM"] - baseline,
        "peak": end["VmHWM"] - baseline,
        "anon": end["RssAnon"] - baseline,
        "sample_ms": sampling,
    }


# Runs in a d3rlpy interpreter (no compo_offline there): read as the paper's script does, build
# an MDPDataset, and sample as the version does (2.x: sample_transition_batch; 1.x: the
# RandomIterator of fit() over the list of Transition objects fit() builds).
D3RLPY_CHILD = r"""
import json, statistics, sys, time
import h5py, numpy as np
import d3rlpy

def memory():
    out = {}
    for line in open("/proc/self/status"):
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon"):
            out[key] = int(value.split()[0]) * 1024
    return out

files, batches = json.loads(sys.argv[1]), json.loads(sys.argv[2])
baseline = memory()["VmRSS"]
open("/proc/self/clear_refs", "w").write("5")
start = time.perf_counter()
sizes = []
for path in files:
    with h5py.File(path, "r") as f:
        sizes.append(len(f["rewards"]))
n = sum(sizes)
observations = np.empty((n, 93), np.float32)
actions = np.empty((n, 8), np.float32)
rewards = np.empty(n, np.float32)
terminals = np.empty(n, np.float32)
timeouts = np.empty(n, np.float32)
arrays = dict(observations=observations, actions=actions, rewards=rewards,
              terminals=terminals, timeouts=timeouts)
row = 0
for path, size in zip(files, sizes):
    with h5py.File(path, "r") as f:
        for key, out in arrays.items():
            out[row:row + size] = f[key][()].reshape(out[row:row + size].shape)
    row += size
timeouts[terminals == 1] = 0
if d3rlpy.__version__.startswith("1."):  # the paper's d3rlpy: fit() walks Transition objects
    from d3rlpy.iterators import RandomIterator
    dataset = d3rlpy.dataset.MDPDataset(observations, actions, rewards, terminals, timeouts)
    transitions = []
    for episode in dataset.episodes:
        transitions += episode.transitions
    def sampler(size):
        return RandomIterator(transitions, n_steps_per_epoch=10**9, batch_size=size).__next__
else:
    dataset = d3rlpy.dataset.MDPDataset(observations, actions, rewards, terminals, timeouts)
    def sampler(size):
        return lambda: dataset.sample_transition_batch(size)
load_s = time.perf_counter() - start
after_load = memory()
sampling = {}
for size in map(str, batches):
    sample = sampler(int(size))
    sample()
    times = []
    for _ in range(5 if int(size) <= 8192 else 3):
        t = time.perf_counter()
        sample()
        times.append(time.perf_counter() - t)
    sampling[size] = statistics.median(times) * 1000
end = memory()
print(json.dumps({
    "load_s": load_s,
    "load_peak": after_load["VmHWM"] - baseline,
    "peak": end["VmHWM"] - baseline,
    "anon": end["RssAnon"] - baseline,
    "sample_ms": {"fresh": sampling},
    "version": d3rlpy.__version__,
}))
"""


def _run_json(args: list[str]) -> dict[str, Any]:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    done = subprocess.run(args, capture_output=True, text=True, check=True, env=env)
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=8)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--data", type=Path, help="keep the synthetic data here (reused)")
    parser.add_argument(
        "--d3rlpy-python",
        action="append",
        default=[],
        help="an interpreter with d3rlpy installed (2.8.1: the anchor; 1.1.1: the paper's); "
        "may be given more than once",
    )
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)  # ROOT TASKS CASE CACHE
    args = parser.parse_args()
    if args.child:
        root, tasks, case, cache = args.child
        print(json.dumps(measure_ours(root, json.loads(tasks), case, cache)))
        return

    from compo_offline.tasks import all_tasks

    tasks = [t.name for t in all_tasks()[:: 256 // args.tasks][: args.tasks]]
    with tempfile.TemporaryDirectory(dir=args.data.parent if args.data else None) as scratch:
        root = args.data or Path(scratch) / "data"
        cache = Path(scratch) / "cache"
        start = time.perf_counter()
        ensure_data(root, tasks, args.rows)
        print(f"# data: {root} ({time.perf_counter() - start:.0f} s to write)", file=sys.stderr)
        results: dict[str, dict[str, Any] | None] = {}
        for case in ("ram-float32", "ram-float16", "cache-build", "cache-mmap"):
            child = [sys.executable, __file__, "--child", str(root), json.dumps(tasks), case]
            results[f"ours: {case}"] = _run_json([*child, str(cache)])
        files = [str(root / DATASET / t / "data.hdf5") for t in tasks]
        results[ANCHOR] = None  # "skipped" unless measured
        for python in args.d3rlpy_python:
            anchor = _run_json([python, "-c", D3RLPY_CHILD, json.dumps(files), json.dumps(BATCHES)])
            results[f"anchor: d3rlpy {anchor['version']}"] = anchor
    report(results, args.tasks, args.rows)


def report(results: dict[str, dict[str, Any] | None], tasks: int, rows: int) -> None:
    """Print the two markdown tables of BENCHMARKS.md: memory and load time, sampling time."""
    raw = next(r for r in results.values() if r)["raw"]
    anchor = results[ANCHOR]  # sampling ratios are against it
    print(f"# bench_data  {date.today()}  {platform.processor() or platform.machine()}  "
          f"python {platform.python_version()}  {tasks} tasks × {rows:,} rows, "
          f"raw arrays {raw / 2**30:.2f} GiB (float32 observations)")  # fmt: skip
    print("| case | load s | peak RSS growth, load | + sampling | × raw | anonymous at end |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, r in results.items():
        if r is None:
            print(f"| {name} | skipped: no --d3rlpy-python with it given | | | | |")
            continue
        gib = {k: f"{r[k] / 2**30:.2f} GiB" for k in ("load_peak", "peak", "anon")}
        print(f"| {name} | {r['load_s']:.1f} | {gib['load_peak']} | {gib['peak']} | "
              f"{r['peak'] / raw:.2f} | {gib['anon']} |")  # fmt: skip
    print()
    print("| sampling, ms per batch | " + " | ".join(f"{b:,}" for b in BATCHES) + " |")
    print("|---|" + "---:|" * len(BATCHES))
    for name, r in results.items():
        for mode, times in (r or {}).get("sample_ms", {}).items():
            cells = []
            for b in map(str, BATCHES):
                ratio = anchor["sample_ms"]["fresh"][b] / times[b] if anchor else None
                shown = (
                    f" ({ratio:.{0 if ratio >= 10 else 1}f}× faster)"
                    if ratio and r is not anchor
                    else ""
                )
                cells.append(f"{times[b]:.2f}{shown}")
            label = f"{name}, {mode} arrays" if name.startswith("ours") else name
            print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
