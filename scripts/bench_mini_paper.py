"""The paper in miniature: scripted data → BC, IQL, CP-BC, CP-IQL × seeds → online eval → report.

`experiment=mini_paper` (conf/experiment/mini_paper.yaml): noisy scripted-expert episodes on the
32 train tasks of the smallscale Box split (split seed 0), every agent evaluated on those tasks and
on the 32 held-out Box tasks (zero-shot). Each stage goes through the same `run_<cmd>` function as
the CLI and skips what is already finished, so a run cut short resumes where it stopped. Prints the
report's table of train and zero-shot success and the compute each stage used (wall seconds and
this process's CPU seconds, children included).

    .venv/bin/python scripts/bench_mini_paper.py --out /tmp/mini_paper
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time
from collections.abc import Callable
from datetime import date
from functools import partial
from pathlib import Path

from compo_offline.collect import run_collect
from compo_offline.config import compose
from compo_offline.evaluate import run_eval
from compo_offline.report import markdown_table, run_report
from compo_offline.runs import CHECKPOINT, run_dir
from compo_offline.train import resolve_split, run_train


def cpu_seconds() -> float:
    """User + system CPU of this process and its finished children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def timed(stage: str, work: Callable[[], object], log: list[tuple[str, float, float]]) -> None:
    wall, cpu = time.perf_counter(), cpu_seconds()
    work()
    log.append((stage, time.perf_counter() - wall, cpu_seconds() - cpu))
    print(f"done {stage}: {log[-1][1]:.0f} s wall, {log[-1][2]:.0f} s CPU", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="data/ and runs/ go below this")
    parser.add_argument("--algos", nargs="+", default=["bc", "iql", "cp_bc", "cp_iql"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--rows", type=int, default=10_000, help="scripted rows per train task")
    parser.add_argument("--updates", type=int, default=10_000)
    parser.add_argument("--batch-per-task", type=int, default=32)
    parser.add_argument("--episodes", type=int, default=2, help="evaluation episodes per task")
    parser.add_argument("--workers", type=int, default=2, help="env processes (collect, eval)")
    args = parser.parse_args()

    shared = [
        "experiment=mini_paper",
        f"data.root={args.out / 'data'}",
        f"paths.runs={args.out / 'runs'}",
        f"algo.steps={args.updates}",
    ]
    print(f"# bench_mini_paper  {date.today()}  {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs  load average {os.getloadavg()[0]:.1f} at the start")  # fmt: skip
    log: list[tuple[str, float, float]] = []

    split = resolve_split(compose("train", shared))
    tasks = ",".join(t.name for t in split.train)
    collect_cfg = compose(
        "collect",
        [
            *shared,
            f"tasks=[{tasks}]",
            f"transitions_per_task={args.rows}",
            f"workers={args.workers}",
        ],
    )
    stage = f"collect {len(split.train)} tasks × {args.rows} rows"
    timed(stage, partial(run_collect, collect_cfg), log)

    for seed in args.seeds:
        for algo in args.algos:
            overrides = [*shared, f"algo={algo}", f"seed={seed}"]
            cfg = compose("train", [*overrides, f"train.batch_per_task={args.batch_per_task}"])
            resume = (run_dir(cfg) / CHECKPOINT).exists()
            timed(f"train {algo} seed {seed}", partial(run_train, cfg, resume=resume), log)
            eval_cfg = compose(
                "eval", [*overrides, f"episodes={args.episodes}", f"eval.workers={args.workers}"]
            )
            timed(f"eval {algo} seed {seed}", partial(run_eval, eval_cfg), log)

    result = run_report(compose("report", [f"runs={args.out / 'runs'}"]))
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end; report in {result.out}\n")
    print(markdown_table(result.rows))
    print("\n| stage | wall s | CPU s |\n|---|---:|---:|")
    for stage, wall, cpu in log:
        print(f"| {stage} | {wall:.0f} | {cpu:.0f} |")
    print(f"| total | {sum(w for _, w, _ in log):.0f} | {sum(c for _, _, c in log):.0f} |")
    if result.missing:
        print("\nmissing:\n" + "\n".join(result.missing))


if __name__ == "__main__":
    main()
