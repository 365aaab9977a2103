"""Success of the scripted expert over the 256 tasks, and its rollout speed beside bare env.step.

Each (task, env seed) is one 500-step window through `VectorEnv` (2 workers), success as in
`compo eval`: reward 1 at some step of the window, Push's lift termination ending the episode
(a window stops early once every env in it has succeeded or ended).
Results are appended to a JSONL file as each pool finishes, and pairs already there are
skipped, so an interrupted run resumes. The summary prints the success rate per element
(robot, object, obstacle, objective), every task below 90 %, and writes a per-element figure.

Speed: on 8 of the tasks, evenly spaced (every 32nd of the 256), windows under the expert (its
`act` in this process, as in evaluation) against windows of uniform random actions in the same
pool (the anchor: bare `env.step` of the same tasks in the same workers), three of each,
alternating; the medians are printed.

Usage: python scripts/bench_scripted.py [--seeds 10] [--tasks NAME_OR_ELEMENT ...]
    [--results runs/bench_scripted.jsonl] [--figure docs/scripted_success.png] [--summary-only]
`--tasks` takes task names and elements: elements of one axis add up, axes intersect
(`--tasks Box Plate GoalWall` = Box or Plate tasks with the GoalWall).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import defaultdict
from collections.abc import Callable
from datetime import date
from pathlib import Path

import numpy as np

from compo_offline.behaviour.scripted import ScriptedExpert
from compo_offline.envs import VectorEnv
from compo_offline.evaluate import rollout_window
from compo_offline.tasks import ACTION_DIM, AXES, ELEMENT_AXIS, HORIZON, Task, all_tasks

TARGET = 0.9


def select_tasks(names: list[str] | None) -> list[Task]:
    """The tasks named, or those with the named elements (one axis adds up, axes intersect)."""
    if not names:
        return all_tasks()
    chosen = [Task.parse(n) for n in names if n not in ELEMENT_AXIS]
    by_axis: dict[str, set[str]] = defaultdict(set)
    for n in names:
        if n in ELEMENT_AXIS:
            by_axis[ELEMENT_AXIS[n]].add(n)
    if by_axis:
        chosen += [
            t for t in all_tasks() if all(getattr(t, axis) in els for axis, els in by_axis.items())
        ]
    return sorted(set(chosen))


def read_results(path: Path) -> dict[tuple[str, int], bool]:
    """(task, seed) → success of the windows already recorded."""
    if not path.is_file():
        return {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {(r["task"], r["seed"]): r["success"] for r in rows}


def success_window(
    act: Callable[[np.ndarray], np.ndarray], pool: VectorEnv, seed: int
) -> np.ndarray:
    """Success of each env in one window seeded `seed`: reward 1 before its episode ends.

    As `rollout_window(..., reset_on_terminate=False)`, but the window stops as soon as every
    env has succeeded or ended (what follows cannot change the result).
    """
    obs, _ = pool.reset(seed=[seed] * pool.num_envs)
    successes = np.zeros(pool.num_envs, dtype=bool)
    alive = np.ones(pool.num_envs, dtype=bool)
    for _ in range(HORIZON):
        obs, rewards, terminated, truncated, _ = pool.step(act(obs))
        successes |= alive & (rewards == 1.0)
        alive &= ~(terminated | truncated)
        if not (alive & ~successes).any():
            break
    return successes


def run_pool(tasks: list[Task], seeds: list[int], workers: int, results: Path) -> None:
    """Every seed of `tasks` in one pool; appends one JSON line per (task, seed)."""
    expert = ScriptedExpert(tasks)
    with VectorEnv(tasks, num_workers=workers) as pool:
        for seed in seeds:
            successes = success_window(expert.act, pool, seed)
            with results.open("a") as f:
                for task, success in zip(tasks, successes, strict=True):
                    f.write(json.dumps({"task": task.name, "seed": seed, "success": bool(success)}))
                    f.write("\n")


def speed(tasks: list[Task], workers: int, repeats: int = 3) -> tuple[float, float]:
    """Steps per second of a window, the median of `repeats`: (expert in the loop, random
    actions), same pool. The two alternate, so that a slower stretch of a shared machine
    (one window's rate moved 2× within minutes) falls on both."""
    expert = ScriptedExpert(tasks)
    rng = np.random.default_rng(0)
    random_act = lambda obs: rng.uniform(-1, 1, (len(obs), ACTION_DIM))  # noqa: E731
    rates: dict[str, list[float]] = {"expert": [], "random": []}
    with VectorEnv(tasks, num_workers=workers) as pool:
        rollout_window(expert.act, pool, seed=0, horizon=5)  # warm-up: numba, kinematic models
        for _ in range(repeats):
            for name, act in (("expert", expert.act), ("random", random_act)):
                start = time.perf_counter()
                rollout_window(act, pool, seed=0, horizon=HORIZON)
                rates[name].append(len(tasks) * HORIZON / (time.perf_counter() - start))
    return float(np.median(rates["expert"])), float(np.median(rates["random"]))


def summarize(done: dict[tuple[str, int], bool], tasks: list[Task]) -> dict[str, float]:
    """Prints the per-element table and the tasks below target; returns element → rate."""
    names = {t.name for t in tasks}
    per_task: dict[str, list[bool]] = defaultdict(list)
    for (name, _), success in done.items():
        if name in names:
            per_task[name].append(success)
    rates: dict[str, float] = {}
    print(f"{'element':<12} {'tasks':>5} {'windows':>7} {'success':>8}")
    for axis, elements in AXES.items():
        for element in elements:
            runs = [s for n, v in per_task.items() if element in Task.parse(n) for s in v]
            if runs:
                rates[element] = float(np.mean(runs))
                n_tasks = sum(element in Task.parse(n) for n in per_task)
                print(f"{element:<12} {n_tasks:>5} {len(runs):>7} {rates[element]:>8.1%}")
        print(f"{'':-<35} {axis}")
    low = sorted((float(np.mean(v)), n) for n, v in per_task.items() if np.mean(v) < TARGET)
    good = len(per_task) - len(low)
    print(f"tasks at >= {TARGET:.0%}: {good} of {len(per_task)}; below:")
    for rate, name in low:
        print(f"  {name:<40} {rate:6.1%}")
    return rates


def figure(rates: dict[str, float], path: Path) -> None:
    """A bar chart of the success rate per element, one panel per axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(12, 3), sharey=True)
    for ax, (axis, elements) in zip(axes, AXES.items(), strict=True):
        shown = [e for e in elements if e in rates]
        ax.bar(shown, [rates[e] for e in shown], color="tab:blue")
        ax.axhline(TARGET, color="tab:red", lw=1, ls="--")
        ax.set_title(axis)
        ax.set_ylim(0, 1)
        ax.tick_params(axis="x", rotation=30)
    axes[0].set_ylabel("success rate")
    fig.suptitle("Scripted expert: success per element (500-step windows)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    fig.savefig(partial, format="png", dpi=120)
    plt.close(fig)
    partial.replace(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--tasks", nargs="*")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--pool-size", type=int, default=16, help="tasks per VectorEnv")
    parser.add_argument("--results", type=Path, default=Path("runs/bench_scripted.jsonl"))
    parser.add_argument("--figure", type=Path, default=Path("docs/scripted_success.png"))
    parser.add_argument("--no-speed", action="store_true")
    parser.add_argument(
        "--summary-only", action="store_true", help="summarize the results file, run nothing"
    )
    args = parser.parse_args()
    tasks = select_tasks(args.tasks)
    seeds = list(range(args.seeds))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    print(
        f"{len(tasks)} tasks x {len(seeds)} seeds · {platform.processor() or platform.machine()},"
        f" {os.cpu_count()} cores · {date.today()}",
        flush=True,
    )
    if not (args.no_speed or args.summary_only):
        sample = tasks[:: max(1, len(tasks) // 8)][:8]
        expert_rate, random_rate = speed(sample, args.workers)
        print(
            f"rollout steps/s over {len(sample)} tasks: expert {expert_rate:.0f}, "
            f"random actions (anchor) {random_rate:.0f}, ratio {expert_rate / random_rate:.2f}",
            flush=True,
        )
    start = time.perf_counter()
    # pools of the tasks with windows still to run only: a recorded task is not run again
    done = read_results(args.results)
    pending = [t for t in tasks if any((t.name, s) not in done for s in seeds)]
    for lo in range(0, 0 if args.summary_only else len(pending), args.pool_size):
        chunk = pending[lo : lo + args.pool_size]
        todo = [s for s in seeds if any((t.name, s) not in done for t in chunk)]
        run_pool(chunk, todo, args.workers, args.results)
        print(f"  {lo + len(chunk)}/{len(pending)} tasks to run, "
              f"{time.perf_counter() - start:.0f} s", flush=True)  # fmt: skip
    done = read_results(args.results)
    done = {k: v for k, v in done.items() if k[1] in seeds}
    rates = summarize(done, tasks)
    figure(rates, args.figure)
    print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
