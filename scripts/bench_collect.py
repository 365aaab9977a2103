"""Behaviour data at CompoSuite scale: a 4-task PPO learning curve and collection throughput.

curve: multi-task PPO (the compositional actor-critic, `conf/behaviour/ppo.yaml` settings) on
Panda_Box_None_{PickPlace,Push,Shelf,Trashcan} for ~200k env steps, through `PPORun` exactly as
`compo collect` runs it. Anchor: the per-task mean dense return of uniform random actions over
the same 500-step episodes. Writes a PNG of per-task return per epoch with the random level.

throughput: `compo collect --dataset expert` collection from one snapshot (stochastic actions,
writer with fsync per episode) in env steps/s with workers=1 and workers=2 over 4 tasks, next to
the bare env.step rate of the same tasks in one process (the anchor).

speed: the PPO run's whole-run env steps/s (`PPORun.train`, the curve's settings, each run in a
fresh process) of this checkout, with `behaviour.envs_per_task` 1 and `--envs-per-task`, against
the same run of an older checkout (`--anchor-tree`, e.g. a `git worktree` of the commit to beat),
and the bare `env.step` rate of the same pool (random actions, same tasks and workers).

    .venv/bin/python scripts/bench_collect.py curve --steps 200000 --png docs/ppo_4task_curve.png
    .venv/bin/python scripts/bench_collect.py throughput --rows 5000
    .venv/bin/python scripts/bench_collect.py speed --steps 48000 --anchor-tree ../main-cb93ec0

update: where one PPO update's time goes (`MultiTaskPPO.update`, the curve's settings, all 128
policy and 128 value iterations) on one epoch's rows of the 4 tasks (their reset observations
with Gaussian noise on every entry but the task one-hots: the update's cost depends on the rows'
number and tasks, not their values), by torch profiler op: batched matmuls, tanh forward and
backward, the grouping's gathers, and the rest. Then the anchor of the run's 0.5x-bare target:
the same number of bare `env.step`s through a pool of the 4 tasks (random actions), and the
most of the bare rate a whole run could reach with its rollout at that rate and an update of
only its matmuls, of its matmuls and tanh, or of all it took.

    .venv/bin/python scripts/bench_collect.py update --threads 2

learning: plots a PPO run's per-task mean return and success (its window) against env steps,
from the run's `task_metrics.csv`, with the medium and expert targets, and prints when each task
first reached each target.

    .venv/bin/python scripts/bench_collect.py learning --run RUN --png docs/ppo_learning_curve.png
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from compo_offline.collect import run_collect
from compo_offline.config import compose
from compo_offline.envs import make
from compo_offline.tasks import Task

TASKS = [f"Panda_Box_None_{objective}" for objective in ("PickPlace", "Push", "Shelf", "Trashcan")]


def random_returns(episodes: int, seed: int = 0) -> dict[str, float]:
    """Mean 500-step return per task under uniform random actions."""
    out = {}
    for name in TASKS:
        env = make(Task.parse(name))
        env.action_space.seed(seed)
        totals = []
        for k in range(episodes):
            env.reset(seed=seed + k)
            total, done = 0.0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                total += float(reward)
                done = terminated or truncated
            totals.append(total)
        out[name] = float(np.mean(totals))
        env.close()
    return out


def per_task_returns(run: Path, epochs: int) -> dict[str, list[float]]:
    """Each task's mean training-episode return per epoch, read from its replay file."""
    import h5py

    from compo_offline.behaviour.ppo_run import replay_file

    out: dict[str, list[float]] = {}
    for name in TASKS:
        with h5py.File(replay_file(run, Task.parse(name))) as f:
            rewards = f["rewards"][:]
            ends = np.flatnonzero(f["terminals"][:].astype(bool) | f["timeouts"][:].astype(bool))
        starts = np.concatenate(([0], ends[:-1] + 1))
        returns = [float(rewards[a : b + 1].sum()) for a, b in zip(starts, ends, strict=True)]
        per_epoch = max(1, len(returns) // epochs)
        out[name] = [
            float(np.mean(returns[i : i + per_epoch])) for i in range(0, len(returns), per_epoch)
        ]
    return out


def curve(args: argparse.Namespace) -> None:
    import torch

    from compo_offline.behaviour.ppo_run import PPORun

    torch.set_num_threads(args.threads)
    root = Path(tempfile.mkdtemp(prefix="bench-ppo-"))
    cfg = compose(
        "collect",
        [
            "dataset=expert",
            f"tasks=[{','.join(TASKS)}]",
            f"paths.runs={root}",
            f"behaviour.steps={args.steps}",
            "behaviour.success_targets.medium=2.0",  # unreachable: the replay keeps every episode
            f"workers={args.workers}",
            f"seed={args.seed}",
        ],
    )
    start = time.perf_counter()
    run = PPORun(cfg, [Task.parse(t) for t in TASKS])
    run.train(progress=True)
    seconds = time.perf_counter() - start
    with (run.dir / "metrics.csv").open() as f:
        metrics = list(csv.DictReader(f))
    returns = per_task_returns(run.dir, len(metrics))
    baseline = random_returns(args.random_episodes)
    print(f"# {datetime.date.today()} {platform.processor() or platform.machine()}, "
          f"{args.steps} steps, {len(metrics)} epochs, {seconds:.0f} s")  # fmt: skip
    print("| task | random | PPO first epoch | PPO last 3 epochs | ratio to random |")
    print("|---|---|---|---|---|")
    for name in TASKS:
        first, last = returns[name][0], float(np.mean(returns[name][-3:]))
        print(f"| {name} | {baseline[name]:.2f} | {first:.2f} | {last:.2f} | "
              f"{last / baseline[name]:.2f}x |")  # fmt: skip
    print(json.dumps({"returns": returns, "random": baseline}))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, name in enumerate(TASKS):
        steps = np.arange(1, len(returns[name]) + 1) * args.steps / len(returns[name])
        ax.plot(steps, returns[name], color=f"C{i}", label=name.split("_")[-1])
        ax.axhline(baseline[name], color=f"C{i}", linestyle=":", linewidth=1)
    ax.set_xlabel("env steps (all 4 tasks)")
    ax.set_ylabel("mean episode return (dense)")
    ax.set_title("Multi-task PPO, Panda / Box / None; dotted: uniform random actions")
    ax.legend()
    fig.tight_layout()
    Path(args.png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png, dpi=100)
    print(f"wrote {args.png}")


def throughput(args: argparse.Namespace) -> None:
    root = Path(tempfile.mkdtemp(prefix="bench-collect-"))
    base = [f"tasks=[{','.join(TASKS)}]", f"paths.runs={root / 'runs'}", "behaviour.steps=2000",
            "behaviour.train_pi_iters=1", "behaviour.train_v_iters=1"]  # fmt: skip
    # a PPO run to collect from (its quality does not matter for the rate)
    run_collect(compose("collect", ["dataset=medium", f"data.root={root / 'warm'}", *base,
                                    "transitions_per_task=1"]), progress=False)  # fmt: skip
    env = make(Task.parse(TASKS[0]))
    env.reset(seed=0)
    env.step(env.action_space.sample())  # numba compile outside the timing
    start = time.perf_counter()
    steps = 0
    for name in TASKS:
        env = make(Task.parse(name))
        env.reset(seed=0)
        for _ in range(args.rows):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            steps += 1
            if terminated or truncated:
                env.reset()
    anchor = steps / (time.perf_counter() - start)
    print(f"# {datetime.date.today()} {platform.processor() or platform.machine()}, "
          f"{len(TASKS)} tasks x {args.rows} rows")  # fmt: skip
    print("| what | env steps/s | ratio to bare env.step |")
    print("|---|---|---|")
    print(f"| bare env.step, one process (anchor) | {anchor:.0f} | 1.00x |")
    for workers in (1, 2):
        overrides = ["dataset=expert", f"data.root={root / f'w{workers}'}", *base,
                     f"transitions_per_task={args.rows}", f"workers={workers}"]  # fmt: skip
        start = time.perf_counter()
        run_collect(compose("collect", overrides), progress=False)
        rate = len(TASKS) * args.rows / (time.perf_counter() - start)
        print(f"| collect expert, workers={workers} | {rate:.0f} | {rate / anchor:.2f}x |")


# Runs one PPO training in the checkout on sys.path and prints its wall time (spawn-safe).
RUN_PPO = """
import json, sys, time
from compo_offline.behaviour.ppo_run import PPORun
from compo_offline.config import compose
from compo_offline.tasks import Task

if __name__ == "__main__":
    cfg = compose("collect", json.loads(sys.argv[1]))
    run = PPORun(cfg, [Task.parse(t) for t in cfg.tasks])
    start = time.perf_counter()
    run.train(progress=False)
    print(json.dumps({"seconds": time.perf_counter() - start, "steps": run.steps}))
"""


def timed_run(tree: Path, overrides: list[str]) -> dict[str, float]:
    """Wall time and env steps of one PPO run of the checkout `tree`, in a fresh interpreter."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, "-c", RUN_PPO, json.dumps(overrides)],
        cwd=tree, env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    if out.returncode:
        raise SystemExit(f"the PPO run in {tree} failed:\n{out.stderr[-3000:]}")
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def bare_rate(tasks: list[str], workers: int, steps: int) -> float:
    """env.step rate (steps/s, all envs together) of a pool of `tasks`, random actions."""
    from compo_offline.envs import VectorEnv

    with VectorEnv(tasks, num_workers=workers) as pool:
        pool.reset(seed=0)
        rng = np.random.default_rng(0)
        shape = (pool.num_envs, *pool.single_action_space.shape)
        pool.step(rng.uniform(-1, 1, shape))  # numba compile outside the timing
        start = time.perf_counter()
        for _ in range(steps // pool.num_envs):
            pool.step(rng.uniform(-1, 1, shape))
        return (steps // pool.num_envs) * pool.num_envs / (time.perf_counter() - start)


def speed(args: argparse.Namespace) -> None:
    root = Path(tempfile.mkdtemp(prefix="bench-ppo-speed-"))
    here = Path(__file__).resolve().parent.parent
    base = ["dataset=expert", f"tasks=[{','.join(TASKS)}]", f"behaviour.steps={args.steps}",
            "behaviour.success_targets.medium=2.0", f"workers={args.workers}",
            "seed=0"]  # fmt: skip
    runs: list[tuple[str, Path, list[str], int]] = []
    if args.anchor_tree:
        runs.append(("anchor: " + args.anchor_label, Path(args.anchor_tree).resolve(), [], 1))
    runs.append(("this checkout", here, ["behaviour.envs_per_task=1"], 1))
    if args.envs_per_task > 1:
        k = args.envs_per_task
        runs.append(
            (f"this checkout, envs_per_task={k}", here, [f"behaviour.envs_per_task={k}"], k)
        )
    print(f"# {datetime.date.today()} {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, {args.steps} steps, workers={args.workers}")  # fmt: skip
    print("| run | wall s | env steps/s | × anchor | × bare env.step (same pool) |")
    print("|---|---:|---:|---:|---:|")
    anchor = None
    for i, (label, tree, extra, k) in enumerate(runs):
        result = timed_run(tree, [*base, f"paths.runs={root / f'run{i}'}", *extra])
        rate = result["steps"] / result["seconds"]
        anchor = anchor or rate
        bare = bare_rate([t for t in TASKS for _ in range(k)], args.workers, args.bare_steps)
        print(f"| {label} | {result['seconds']:.0f} | {rate:.0f} | {rate / anchor:.2f} | "
              f"{rate / bare:.2f} (bare {bare:.0f}) |", flush=True)  # fmt: skip


# torch ops of an update by kind: the dense matmuls, the activation, the grouping's gathers
MATMUL = "matmul (bmm, baddbmm, mm, addmm)"
TANH = "tanh and its backward"
UPDATE_OP_KINDS = {
    MATMUL: ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm"),
    TANH: ("aten::tanh", "aten::tanh_backward"),
    "grouping (cat, index_select, index_add)": (
        "aten::cat",
        "aten::index_select",
        "aten::index_add",
    ),
}


def update(args: argparse.Namespace) -> None:
    import torch
    from torch.profiler import ProfilerActivity, profile

    from compo_offline.behaviour.ppo import MultiTaskPPO, PPOBuffer
    from compo_offline.tasks import ACTION_DIM, observation_layout

    torch.set_num_threads(args.threads)
    cfg = compose("collect", ["dataset=expert", f"tasks=[{','.join(TASKS)}]"])
    behaviour = cfg.behaviour
    behaviour.target_kl = float("inf")  # every policy iteration, as the learning run does
    layout = observation_layout(True)
    ids = np.zeros(layout.dim, dtype=bool)
    for axis in ("object", "robot", "obstacle", "objective"):
        ids[layout.one_hot_slice(axis)] = True
    rng = np.random.default_rng(0)
    rows = behaviour.steps_per_epoch // len(TASKS)
    blocks = []
    for name in TASKS:
        env = make(name)
        reset, _ = env.reset(seed=0)
        env.close()
        block = np.repeat(reset[None], rows, axis=0)
        block[:, ~ids] += rng.normal(0.0, 0.1, (rows, int((~ids).sum())))
        blocks.append(block)
    obs = torch.tensor(np.concatenate(blocks), dtype=torch.float32)
    n = len(obs)
    agent = MultiTaskPPO(behaviour, behaviour.network, layout.dim, ACTION_DIM)
    buffer = PPOBuffer(
        obs,
        torch.randn(n, ACTION_DIM),
        torch.randn(n) - 5.0,
        torch.randn(n),
        torch.randn(n),
        torch.arange(len(TASKS)).repeat_interleave(rows),
        len(TASKS),
    )
    agent.update(buffer)  # warm-up: allocations, first-call dispatch
    start = time.perf_counter()
    agent.update(buffer)
    wall = time.perf_counter() - start
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        agent.update(buffer)
    self_s = {e.key: e.self_cpu_time_total / 1e6 for e in prof.key_averages()}
    total = sum(self_s.values())
    print(f"# {datetime.date.today()} {platform.processor() or platform.machine()}, "
          f"{n} rows, {args.threads} threads: update {wall:.2f} s wall, "
          f"{total:.2f} s of op time profiled")  # fmt: skip
    print("| ops | s | share |")
    print("|---|---:|---:|")
    counted = 0.0
    for kind, names in UPDATE_OP_KINDS.items():
        seconds = sum(self_s.get(name, 0.0) for name in names)
        counted += seconds
        print(f"| {kind} | {seconds:.2f} | {seconds / total:.0%} |")
    print(f"| everything else | {total - counted:.2f} | {(total - counted) / total:.0%} |")
    # The anchor of the 0.5x-bare target: one epoch's steps through the same pool, random
    # actions. The update cannot overlap the rollout (on-policy), so even a rollout at that
    # rate and an update of only some of its ops leave the run at bare_s / (bare_s + ops_s).
    matmul_s = sum(self_s.get(name, 0.0) for name in UPDATE_OP_KINDS[MATMUL])
    tanh_s = sum(self_s.get(name, 0.0) for name in UPDATE_OP_KINDS[TANH])
    for _ in range(args.bare_repeats):
        bare_s = n / bare_rate(TASKS, args.workers, n)
        bounds = [bare_s / (bare_s + ops_s) for ops_s in (matmul_s, matmul_s + tanh_s, wall)]
        print(f"bare env.step, {n} steps in {args.workers} workers: {bare_s:.2f} s; a run at most "
              "{:.2f} x bare with only the matmuls, {:.2f} x with the matmuls and tanh, "
              "{:.2f} x with this update".format(*bounds))  # fmt: skip


def learning(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(args.run)
    with (run / "task_metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    progress = json.loads((run / "progress.json").read_text())
    with (run / "metrics.csv").open() as f:
        seconds = sum(float(r["seconds"]) for r in csv.DictReader(f))
    names = list(dict.fromkeys(r["task"] for r in rows))
    fig, (ret_ax, ok_ax) = plt.subplots(1, 2, figsize=(11, 4))
    for i, name in enumerate(names):
        mine = [r for r in rows if r["task"] == name]
        steps = [int(r["steps"]) for r in mine]
        ret_ax.plot(steps, [float(r["mean_return"]) for r in mine], color=f"C{i}", label=name)
        ok_ax.plot(steps, [float(r["success"]) for r in mine], color=f"C{i}", label=name)
    for name, target in progress["success_targets"].items():
        ok_ax.axhline(target, color="grey", linestyle=":", linewidth=1)
        ok_ax.text(0, target, f" {name}", va="bottom", fontsize=8, color="grey")
    ret_ax.set_xlabel("env steps (all tasks)")
    ret_ax.set_ylabel("mean episode return of the epoch (dense)")
    ok_ax.set_xlabel("env steps (all tasks)")
    ok_ax.set_ylabel(f"success over the last {progress['success_window']} episodes")
    ok_ax.set_ylim(-0.02, 1.02)
    ret_ax.legend(fontsize=8)
    fig.suptitle(f"{args.title} ({progress['steps']:,} steps, {seconds / 3600:.1f} h of epochs)")
    fig.tight_layout()
    Path(args.png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png, dpi=100)
    print(f"{progress['steps']:,} steps, {progress['epochs_done']} epochs, {seconds:.0f} s")
    for name, state in progress["tasks"].items():
        print(f"{name}: success {state['success']}, targets {state['targets']}")
    print(f"wrote {args.png}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="bench")  # none: both, with their defaults
    c = sub.add_parser("curve")
    c.add_argument("--steps", type=int, default=200_000)
    c.add_argument("--workers", type=int, default=2)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--threads", type=int, default=1, help="torch threads of the PPO update")
    c.add_argument("--random-episodes", type=int, default=10)
    c.add_argument("--png", default="docs/ppo_4task_curve.png")
    s = sub.add_parser("speed")
    s.add_argument("--steps", type=int, default=48_000)
    s.add_argument("--workers", type=int, default=2)
    s.add_argument("--envs-per-task", type=int, default=4)
    s.add_argument("--anchor-tree", help="an older checkout to time the same run with")
    s.add_argument("--anchor-label", default="cb93ec0")
    s.add_argument("--bare-steps", type=int, default=8000)
    lr = sub.add_parser("learning")
    lr.add_argument("--run", required=True, help="a PPO run directory")
    lr.add_argument("--png", default="docs/ppo_learning_curve.png")
    lr.add_argument("--title", default="Multi-task PPO learning run")
    u = sub.add_parser("update")
    u.add_argument("--threads", type=int, default=2, help="torch threads of the update")
    u.add_argument("--workers", type=int, default=2, help="env workers of the bare anchor")
    u.add_argument("--bare-repeats", type=int, default=3)
    t = sub.add_parser("throughput")
    t.add_argument("--rows", type=int, default=5000)
    args = parser.parse_args()
    if args.bench is None:
        throughput(parser.parse_args(["throughput"]))
        curve(parser.parse_args(["curve"]))
    else:
        benches = {
            "curve": curve,
            "throughput": throughput,
            "speed": speed,
            "learning": learning,
            "update": update,
        }
        benches[args.bench](args)


if __name__ == "__main__":
    main()
