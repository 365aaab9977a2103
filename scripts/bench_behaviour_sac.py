"""Learning check of the behaviour SAC: InvertedPendulum-v5 reaches a last-10 mean return ≥ 950.

Runs `compo_offline.behaviour.sac.train_sac` with the Spinning Up defaults of `conf/behaviour/
sac.yaml` (only `steps` changed) for each seed and prints a Markdown table. Needs Gymnasium's
MuJoCo envs (`gymnasium[mujoco]`, i.e. mujoco and imageio).

    .venv/bin/python scripts/bench_behaviour_sac.py --steps 50000 --seeds 0 1 2 --jobs 2
"""

from __future__ import annotations

import argparse
import datetime
import multiprocessing
import platform
import sys
import time
from typing import Any

THRESHOLD = 950.0
WINDOW = 10  # episodes in the running mean


def run_seed(seed: int, steps: int, start_steps: int | None) -> dict[str, Any]:
    """Train one seed; its last-10 mean and the env step where the running mean first crossed."""
    import gymnasium
    import numpy as np
    import torch

    from compo_offline.behaviour.sac import train_sac
    from compo_offline.config import compose

    torch.set_num_threads(1)  # one core per seed, as the collectors run
    cfg = compose("collect", ["behaviour=sac", f"behaviour.steps={steps}"]).behaviour
    if start_steps is not None:
        cfg.start_steps = start_steps
    env = gymnasium.make("InvertedPendulum-v5")
    began = time.perf_counter()
    episode = {"steps": 0, "return": 0.0}

    def log_episodes(*transition: Any) -> None:
        # Episode returns on stderr as they come, so a run cut short still reports something.
        episode["steps"] += 1
        episode["return"] += transition[2]
        if transition[3] or transition[4]:
            print(
                f"seed {seed} step {episode['steps']} return {episode['return']:.0f}",
                file=sys.stderr,
                flush=True,
            )
            episode["return"] = 0.0

    run = train_sac(env, cfg, seed=seed, on_transition=log_episodes, progress=False)
    wall = time.perf_counter() - began
    returns = np.asarray(run.episode_returns)
    crossed = None
    for i in range(WINDOW, len(returns) + 1):
        if returns[i - WINDOW : i].mean() >= THRESHOLD:
            crossed = run.episode_ends[i - 1]
            break
    last = float(returns[-WINDOW:].mean()) if len(returns) else float("nan")
    return {
        "seed": seed,
        "steps": steps,
        "last": last,
        "crossed": crossed,
        "wall": wall,
        "start": cfg.start_steps,
    }


def _run_seed_args(args: tuple[int, int, int | None]) -> dict[str, Any]:
    return run_seed(*args)


def main() -> None:
    """Parse arguments, train the seeds (in parallel processes), print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=1, help="seeds trained at once")
    parser.add_argument("--start-steps", type=int, default=None, help="override start_steps")
    args = parser.parse_args()
    jobs = [(s, args.steps, args.start_steps) for s in args.seeds]
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        rows = []
        for row in pool.imap_unordered(_run_seed_args, jobs):
            print(f"done: {row}", file=sys.stderr, flush=True)  # partial results if cut short
            rows.append(row)
    rows.sort(key=lambda r: r["seed"])

    print(f"command: {' '.join([sys.executable, *sys.argv])}")
    print(f"machine: {platform.node()}, {platform.processor() or platform.machine()}, CPU")
    print(f"date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC")
    print(f"start_steps: {rows[0]['start']}; others Spinning Up defaults (conf/behaviour/sac.yaml)")
    print()
    print("| seed | steps | last-10 mean return | first step ≥ 950 (last-10 mean) | wall (s) |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        crossed = "never" if r["crossed"] is None else str(r["crossed"])
        print(f"| {r['seed']} | {r['steps']} | {r['last']:.1f} | {crossed} | {r['wall']:.0f} |")
    passed = all(r["last"] >= THRESHOLD for r in rows)
    print()
    print(f"pass (every seed's last-10 mean ≥ {THRESHOLD:.0f}): {passed}")


if __name__ == "__main__":
    main()
