"""Training on a selection larger than RAM: 64 tasks × 1M rows through the memory-mapped cache.

Step 1, `generate`: writes `--tasks` × `--rows` synthetic rows with the project's writer (gzip
HDF5 in the published layout, 500-step episodes, a fifth ending early on a terminal). The rows
look like CompoSuite's: the obstacle and goal poses and the one-hot task ids are constant within
an episode, everything else moves on a smooth random walk (gzip stores them in about 0.6 of
their raw size). Resumable: a finished task is skipped, an unfinished one continues after its
last complete episode (each episode is drawn from its own seed).

Step 2, `measure`: each case in a fresh process, the same run:

- anchor, `ram`: the first `--small` tasks loaded into RAM (float16 observations, no cache);
- `mmap-small`: the same tasks through the memory-mapped cache (it fits in the page cache);
- `mmap-large`: all the tasks through the cache (float16: the cache itself may fit in the page
  cache of an idle machine; float32 with `--large-obs-dtype float32`: it cannot).

A cache built by an earlier run is first dropped from the page cache (as after a reboot). Each
case records the load (or convert) time, how much of the cache is in the page cache, peak RSS
(VmHWM) and anonymous memory (RssAnon), the sampling ms per batch (the train batch, then the
paper's #tasks × 256 rows) with the major page faults and bytes read, and full `compo train`
steps/s (`TensorSampler` batches, `agent.update`) at `--batch` rows, against the anchor as
ratios. Last, the cache's pages are dropped again and sampling is timed once more: what each
batch costs when other memory use has pushed the cache out (page-cache pressure).

Step 3, `clean`: removes the data and the caches.

Usage: nice python scripts/bench_large_data.py generate --data /work/large [--tasks 64]
           [--rows 1000000]
       python scripts/bench_large_data.py measure --data /work/large [--small 8] [--algo iql]
       python scripts/bench_large_data.py clean --data /work/large
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
from bench_data import memory  # this folder is first on sys.path when a script runs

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
            sys.exit(
                f"stopped before {name}: {free / 2**30:.1f} GiB free, keeping "
                f"{keep_free / 2**30:.0f} GiB"
            )
        start = time.perf_counter()
        generate_task(root, name, rows, seed=i)
        print(
            f"{i + 1}/{len(tasks)} {name}: {time.perf_counter() - start:.0f} s",
            file=sys.stderr,
            flush=True,
        )


# --- measuring: each case in a fresh process ---------------------------------------------------


def counters() -> dict[str, float]:
    """Major page faults and bytes read from storage by this process; memory-stall seconds of the
    whole machine (PSI `some`, the time some task waited for memory)."""
    with open("/proc/self/stat", encoding="ascii") as f:
        majflt = int(f.read().rsplit(")", 1)[1].split()[9])
    with open("/proc/self/io", encoding="ascii") as f:
        io = dict(line.split(": ") for line in f.read().splitlines())
    with open("/proc/pressure/memory", encoding="ascii") as f:
        some = dict(kv.split("=") for kv in f.readline().split()[1:])
    return {
        "majflt": majflt,
        "read_bytes": int(io["read_bytes"]),
        "stall_s": int(some["total"]) / 1e6,
    }


def delta(before: dict[str, float]) -> dict[str, float]:
    """`counters()` now minus `before`."""
    return {key: value - before[key] for key, value in counters().items()}


def cache_files(replay: Any) -> list[str]:
    """The memory-mapped `.npy` files behind `replay` (none for a replay in RAM)."""
    arrays = [
        getattr(replay, k)
        for k in (
            "observations",
            "actions",
            "rewards",
            "terminals",
            "timeouts",
            "successes",
            "task_index",
            "valid",
        )
    ]
    return [a.filename for a in arrays if getattr(a, "filename", None)]


def resident(files: list[str]) -> tuple[int, int]:
    """Bytes of `files` in the page cache (util-linux `fincore`) and their total size."""
    if not files:
        return 0, 0
    done = subprocess.run(
        ["fincore", "--bytes", "--noheadings", "--raw", "-o", "RES,SIZE", *files],
        capture_output=True,
        text=True,
        check=True,
    )
    pairs = [tuple(map(int, line.split())) for line in done.stdout.splitlines()]
    return sum(p[0] for p in pairs), sum(p[1] for p in pairs)


def evict(files: list[str]) -> None:
    """Drop these files' clean pages from the page cache (no other file is touched)."""
    for name in files:
        fd = os.open(name, os.O_RDONLY)
        try:
            os.fdatasync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def time_sampling(sampler: Any, batches: int) -> dict[str, float]:
    """Median, mean and slowest ms per batch over `batches` batches, with the counters' growth."""
    before, times = counters(), []
    for _ in range(batches):
        start = time.perf_counter()
        sampler.sample()
        times.append(time.perf_counter() - start)
    return {
        "median_ms": statistics.median(times) * 1000,
        "mean_ms": statistics.fmean(times) * 1000,
        "max_ms": max(times) * 1000,
        **delta(before),
    }


def measure_case(spec: dict[str, Any]) -> dict[str, Any]:
    """One case, in this (fresh) process: load, sample, train (see the module docstring)."""
    import torch

    from compo_offline.algos import TensorBatch, build_algorithm
    from compo_offline.config import compose
    from compo_offline.data import Sampler, load_tasks
    from compo_offline.data.sampler import TensorSampler
    from compo_offline.tasks import ACTION_DIM, OBS_DIM

    torch.set_num_threads(1)
    tasks = selection(spec["tasks"])
    baseline = memory()["VmRSS"]
    with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
        f.write("5")  # VmHWM restarts from here
    cache = Path(spec["cache"]) if spec["cache"] else None
    known = sorted(cache.glob("*/*.npy")) if cache else []
    evict([str(p) for p in known])  # a cache built earlier starts out of memory, as after a reboot
    before, start = counters(), time.perf_counter()
    replay = load_tasks(
        spec["root"], DATASET, tasks, obs_dtype=spec["obs_dtype"], cache_dir=spec["cache"]
    )
    out: dict[str, Any] = {"load_s": time.perf_counter() - start, "load": delta(before)}
    out["after_load"] = {k: v - baseline for k, v in memory().items() if k != "RssFile"}
    files = cache_files(replay)
    out["converted"] = bool(files) and Path(files[0]) not in known
    out["resident_after_load"] = resident(files)
    out["data_bytes"] = replay.nbytes
    paper = Sampler(replay, seed=1, reuse=True)  # the paper's batch: #tasks × 256
    sampler = Sampler(replay, batch_size=spec["batch"], seed=2, reuse=True)
    sampling = {"after load": time_sampling(sampler, spec["batches"])}
    sampling["paper batch"] = time_sampling(paper, spec["batches"])
    out["paper_batch"] = paper.batch_size
    out["sampling"] = sampling
    cfg = compose("train", [f"algo={spec['algo']}"])
    torch.manual_seed(0)
    agent = build_algorithm(cfg, OBS_DIM, ACTION_DIM, torch.device("cpu"))
    tensors = TensorSampler(Sampler(replay, batch_size=spec["batch"], seed=3))
    for _ in range(2):  # warm-up
        agent.update(TensorBatch(**tensors.sample()))
    before, start = counters(), time.perf_counter()
    for _ in range(spec["steps"]):
        agent.update(TensorBatch(**tensors.sample()))
    seconds = time.perf_counter() - start
    out["train"] = {"steps_per_s": spec["steps"] / seconds, **delta(before)}
    if files:  # pages pushed out (by other memory use): each first touch reads the disk again
        evict(files)  # only pages not mapped by this process, i.e. those not touched yet
        sampling["evicted"] = time_sampling(sampler, spec["batches"])
    end = memory()
    out["end"] = {k: v - baseline for k, v in end.items() if k != "RssFile"}
    out["end"]["RssFile"] = end["RssFile"]
    out["resident_at_end"] = resident(files)
    return out


CASES = ("ram", "mmap-small", "mmap-large")


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """Run the cases one after another, each in a fresh interpreter; watch for the OOM killer."""
    results: dict[str, Any] = {}
    for case in args.cases:
        spec = {
            "root": str(args.data / "data"),
            "tasks": args.tasks if case == "mmap-large" else args.small,
            "obs_dtype": args.large_obs_dtype if case == "mmap-large" else "float16",
            "cache": None if case == "ram" else str(args.data / "cache"),
            "batch": args.batch,
            "batches": args.sample_batches,
            "algo": args.algo,
            "steps": args.steps,
        }
        done = subprocess.run(
            [
                sys.executable,
                __file__,
                "child",
                "--data",
                str(args.data),
                "--spec",
                json.dumps(spec),
            ],
            capture_output=True,
            text=True,
        )
        if done.returncode:  # -9: killed, by the OOM killer when dmesg says so
            sys.exit(f"{case}: exit {done.returncode}\n{done.stderr[-3000:]}")
        results[case] = {**json.loads(done.stdout.strip().splitlines()[-1]), "spec": spec}
        print(f"# {case}: {json.dumps(results[case])}", file=sys.stderr, flush=True)
    return results


def report(results: dict[str, Any], args: argparse.Namespace) -> None:
    """Print the two markdown tables of BENCHMARKS.md, ratios against the in-RAM anchor."""
    anchor = results["ram"]
    gib = 2**30
    ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / gib
    print(
        f"# bench_large_data  {date.today()}  {platform.processor() or platform.machine()}  "
        f"{os.cpu_count()} CPUs  {ram:.1f} GiB RAM  algo {args.algo}, batch {args.batch:,}, "
        "1 thread"
    )
    print(
        "| case | tasks | obs | data GiB | load s | cache in page cache after load, at end "
        "| peak RSS growth: load, end | anonymous at end |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for case, r in results.items():
        spec, end = r["spec"], r["end"]
        load = f"{r['load_s']:.0f}" + (" (converted)" if r.get("converted") else "")
        cached = "—"
        if r["resident_at_end"][1]:
            size = r["resident_at_end"][1] / gib
            cached = (
                f"{r['resident_after_load'][0] / gib:.1f}, "
                f"{r['resident_at_end'][0] / gib:.1f} of {size:.1f} GiB"
            )
        print(
            f"| {case} | {spec['tasks']} | {spec['obs_dtype']} | {r['data_bytes'] / gib:.2f} | "
            f"{load} | {cached} | {r['after_load']['VmHWM'] / gib:.2f}, "
            f"{end['VmHWM'] / gib:.2f} GiB | {end['RssAnon'] / gib:.2f} GiB |"
        )
    print()
    n = args.sample_batches
    print(
        f"| case | sampling ms / {args.batch:,} after load (× anchor) | major faults, MiB read "
        f"per batch | paper batch (#tasks × 256): ms | train steps/s (× anchor) | major faults "
        f"/ train step | after evicting the cache: ms, major faults, MiB read per batch |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    base_ms = anchor["sampling"]["after load"]["median_ms"]
    base_rate = anchor["train"]["steps_per_s"]
    for case, r in results.items():
        s, t = r["sampling"], r["train"]
        first, cold = s["after load"], s.get("evicted")
        cold_cell = (
            f"{cold['median_ms']:.0f} (mean {cold['mean_ms']:.0f}), "
            f"{cold['majflt'] / n:,.0f}, {cold['read_bytes'] / n / 2**20:,.1f}"
            if cold
            else "— (in RAM)"
        )
        print(
            f"| {case} | {first['median_ms']:.1f} ({base_ms / first['median_ms']:.2f}×) | "
            f"{first['majflt'] / n:,.0f}, {first['read_bytes'] / n / 2**20:,.1f} | "
            f"{s['paper batch']['median_ms']:.1f} ({r['paper_batch']:,}) | "
            f"{t['steps_per_s']:.3g} ({t['steps_per_s'] / base_rate:.2f}×) | "
            f"{t['majflt'] / args.steps:,.0f} | {cold_cell} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("step", choices=("generate", "measure", "clean", "child"))
    parser.add_argument("--data", type=Path, required=True, help="folder for data and caches")
    parser.add_argument("--tasks", type=int, default=64)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--keep-free-gib", type=float, default=15.0)
    parser.add_argument("--small", type=int, default=8, help="tasks of the in-RAM anchor")
    parser.add_argument("--large-obs-dtype", choices=("float16", "float32"), default="float16")
    parser.add_argument("--batch", type=int, default=8192)
    parser.add_argument("--sample-batches", type=int, default=50)
    parser.add_argument("--algo", default="iql")
    parser.add_argument("--steps", type=int, default=30, help="timed train steps a case")
    parser.add_argument("--json", type=Path, help="also write the raw results here")
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument("--spec", help=argparse.SUPPRESS)  # a case, for `child`
    args = parser.parse_args()
    if args.step == "generate":
        keep = int(args.keep_free_gib * 2**30)
        generate(args.data / "data", selection(args.tasks), args.rows, keep)
    elif args.step == "child":
        print(json.dumps(measure_case(json.loads(args.spec))))
    elif args.step == "measure":
        results = measure(args)
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
        report(results, args)
    elif args.step == "clean":
        shutil.rmtree(args.data)


if __name__ == "__main__":
    main()
