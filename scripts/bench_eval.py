"""Online evaluation speed: tasks × episodes per second of `compo eval`'s rollout path.

N tasks × E episodes of `horizon` steps under a trained-size actor with random weights (BC's
MLP 256-256, CP-BC's compositional actor), deterministic, torch on one thread:
- ours: `rollout_episodes` (one `VectorEnv`, one batched policy call per step) with 1 and 2
  worker processes; rollout-only time is measured on a pool built beforehand (`rollout_window`,
  the loop `rollout_episodes` runs), end-to-end time includes spawning and building the envs;
- anchor: a serial loop over the tasks stepping one env at a time in this process with one
  policy call per step, as the paper's code did (build time counted in end-to-end only).

Usage: python scripts/bench_eval.py [--tasks N] [--episodes E] [--horizon H] [--algos bc cp_bc]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from datetime import date

import numpy as np
import torch

from compo_offline.algos import build_algorithm
from compo_offline.config import compose
from compo_offline.envs import VectorEnv, make
from compo_offline.evaluate import rollout_episodes, rollout_window
from compo_offline.runs import Policy
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task, all_tasks


def serial(policy: Policy, tasks: list[Task], episodes: int, horizon: int) -> tuple[float, float]:
    """The anchor: (build s, rollout s) of one env at a time, the protocol by hand."""
    build = rollout = 0.0
    for task in tasks:
        start = time.perf_counter()
        env = make(task, horizon=horizon)
        build += time.perf_counter() - start
        start = time.perf_counter()
        for k in range(episodes):
            obs, _ = env.reset(seed=k)
            for _ in range(horizon):
                obs, _, terminated, _, _ = env.step(policy.act(obs))
                if terminated:
                    obs, _ = env.reset()
        rollout += time.perf_counter() - start
        env.close()
    return build, rollout


def pooled(
    policy: Policy, tasks: list[Task], episodes: int, horizon: int, workers: int
) -> tuple[float, float]:
    """Ours: (end-to-end s through rollout_episodes, rollout-only s on a built pool)."""
    start = time.perf_counter()
    for _ in rollout_episodes(lambda _: policy.act, tasks, episodes=episodes, seed=0,
                              horizon=horizon, workers=workers):  # fmt: skip
        pass
    end_to_end = time.perf_counter() - start
    with VectorEnv(tasks, num_workers=workers, env_kwargs={"horizon": horizon}) as pool:
        rollout_window(policy.act, pool, seed=[0] * len(tasks), horizon=5)  # warm-up (numba)
        start = time.perf_counter()
        for k in range(episodes):
            rollout_window(policy.act, pool, seed=[k] * len(tasks), horizon=horizon)
        rollout = time.perf_counter() - start
    return end_to_end, rollout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=500)
    parser.add_argument("--algos", nargs="+", default=["bc", "cp_bc"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    cpu = torch.device("cpu")
    tasks = all_tasks()[:: len(all_tasks()) // args.tasks][: args.tasks]
    n = len(tasks) * args.episodes
    print(f"# bench_eval  {date.today()}  {platform.machine()}  {os.cpu_count()} cores  "
          f"python {platform.python_version()}  {len(tasks)} tasks × {args.episodes} episode(s) "
          f"× {args.horizon} steps")  # fmt: skip
    print("| actor | path | rollout s | episodes/s | × anchor | end to end s | episodes/s "
          "| × anchor |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for algo in args.algos:
        torch.manual_seed(0)
        agent = build_algorithm(compose("train", [f"algo={algo}"]), OBS_DIM, ACTION_DIM, cpu)
        policy = Policy(agent, cpu)
        policy.act(np.zeros((len(tasks), OBS_DIM), np.float32))  # warm-up
        build, rollout = serial(policy, tasks, args.episodes, args.horizon)
        anchor = {"rollout": n / rollout, "total": n / (build + rollout)}
        rows = [("anchor: serial, one env at a time", build + rollout, rollout)]
        for workers in (1, 2):
            total, pool_rollout = pooled(policy, tasks, args.episodes, args.horizon, workers)
            rows.append((f"ours: VectorEnv, {workers} worker(s)", total, pool_rollout))
        for name, total, rollout_s in rows:
            print(f"| {algo} | {name} | {rollout_s:.2f} | {n / rollout_s:.2f} | "
                  f"{n / rollout_s / anchor['rollout']:.2f} | {total:.2f} | {n / total:.2f} | "
                  f"{n / total / anchor['total']:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
