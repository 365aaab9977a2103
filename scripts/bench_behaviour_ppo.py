"""Learning check of `compo_offline.behaviour.ppo`: single-task PPO on InvertedPendulum-v5.

Pass: the mean return of the last 10 episodes reaches 950 within 300k env steps, for seeds 0, 1, 2.
Settings are Spinning Up's usual ones for this reference task (4000 steps per epoch, 80 policy and
80 value iterations, pi_lr 3e-4, vf_lr 1e-3, target_kl 0.01), MLP (64, 64) tanh actor and critic,
and the fixed log-std of spec §7.2 at -1.6: std 0.2 in the [-1, 1] scale the policy sees is
std 0.6 in the env's [-3, 3] forces, the std Spinning Up starts from (log-std -0.5 in raw units).
A fixed -0.5 in the [-1, 1] scale (std 1.8 in forces) was too noisy: last-10 returns 85-323 at
208k steps.

    .venv/bin/python scripts/bench_behaviour_ppo.py --seeds 0 1 2 --steps 300000
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import time
from typing import Any

import gymnasium
import numpy as np
import torch

from compo_offline.behaviour.ppo import MultiTaskPPO, train_epochs
from compo_offline.behaviour.recording import Recorder
from compo_offline.config import MLPNetworkConfig, PPOConfig
from compo_offline.envs.vector import VectorEnv
from compo_offline.tasks import all_tasks

TARGET = 950.0


def inverted_pendulum(task: Any, **kwargs: Any) -> gymnasium.Env:
    """InvertedPendulum-v5 with actions rescaled to [-1, 1] (`task` only names the pool slot)."""
    env = gymnasium.make("InvertedPendulum-v5", **kwargs)
    return gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)


def run_seed(seed: int, steps: int, log_std: float) -> dict[str, Any]:
    """Train one seed; the last-10 mean return and the first step it reached the target."""
    torch.set_num_threads(1)
    cfg = PPOConfig(
        steps=steps,
        steps_per_epoch=4000,
        pi_lr=3e-4,
        vf_lr=1e-3,
        train_pi_iters=80,
        train_v_iters=80,
        target_kl=0.01,
        log_std_init=log_std,
        gripper_log_std=log_std,  # the only action dim is the last one
    )
    net = MLPNetworkConfig(hidden_sizes=[64, 64], activation="tanh")
    returns: list[float] = []
    first_hit: list[int] = []
    steps_done = {"n": 0}

    def on_episode(episode: dict[str, np.ndarray]) -> None:
        steps_done["n"] += len(episode["rewards"])  # steps of finished episodes
        returns.append(float(episode["rewards"].sum()))
        if not first_hit and len(returns) >= 10 and np.mean(returns[-10:]) >= TARGET:
            first_hit.append(steps_done["n"])

    start = time.perf_counter()
    recorder = Recorder(on_episode)
    with VectorEnv([all_tasks()[0].name], num_workers=1, env_fn=inverted_pendulum) as pool:
        agent = MultiTaskPPO(cfg, net, 4, 1, "cpu", seed=seed)
        epochs = train_epochs(pool, agent, 4000, task_ids=[0], seed=seed, recorders=[recorder])
        for epoch in epochs:
            last10 = np.mean(returns[-10:]) if returns else float("nan")
            hit = first_hit[0] if first_hit else None
            done = (epoch.index + 1) * 4000
            print(
                f"seed {seed} steps {done} last-10 {last10:.1f} first ≥ {TARGET:g}: {hit} "
                f"({time.perf_counter() - start:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
            if done >= steps:
                break
    return {
        "seed": seed,
        "steps": steps_done["n"],
        "last10": float(np.mean(returns[-10:])) if returns else float("nan"),
        "first": first_hit[0] if first_hit else None,
        "seconds": time.perf_counter() - start,
    }


def main() -> None:
    """Run the seeds and print the Markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--log-std", type=float, default=-1.6, help="fixed log-std, [-1, 1] scale")
    args = parser.parse_args()
    rows = [run_seed(seed, args.steps, args.log_std) for seed in args.seeds]
    print(f"command: {' '.join([sys.executable, *sys.argv])}")
    print(
        f"machine: {platform.node()} {platform.processor() or platform.machine()}, torch 1 thread"
    )
    print(f"date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC\n")
    print("| seed | steps | last-10 mean return | first step ≥ 950 | wall time (s) |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        first = "—" if r["first"] is None else str(r["first"])
        print(f"| {r['seed']} | {r['steps']} | {r['last10']:.1f} | {first} | {r['seconds']:.0f} |")
    passed = all(r["first"] is not None for r in rows)
    print(f"\n{'PASS' if passed else 'FAIL'}: last-10 mean ≥ {TARGET:g} within {args.steps} steps")


if __name__ == "__main__":
    main()
