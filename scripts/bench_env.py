"""Environment speed: env.step against the physics floor, reset time, memory per env process.

For each robot × objective (object Box, no obstacle) on one core: env steps/s, mean reset time,
and the ratio of env.step (control, observation and reward included) to 25 bare `mujoco.mj_step`
calls replayed from the same states on the same compiled model — the physics floor, the anchor.
Memory: RSS of a fresh process after imports, after building one env, and after 500 steps.

Usage: python scripts/bench_env.py [--steps N] [--resets N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import date

import numpy as np

ROBOTS = ("IIWA", "Jaco", "Kinova3", "Panda")
OBJECTIVES = ("PickPlace", "Push", "Shelf", "Trashcan")


def rss_mb() -> float:
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


def measure(task: str, steps: int, resets: int) -> dict[str, float]:
    import mujoco

    from compo_offline.envs import make

    env = make(task)
    env.reset(seed=0)
    for _ in range(20):  # warm-up (the first step compiles the control loop)
        env.step(np.zeros(8))
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 8))

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    states = np.zeros((steps, mujoco.mj_stateSize(env.model, spec)))
    env.reset(seed=1)
    step_time = 0.0
    for i, action in enumerate(actions):
        mujoco.mj_getState(env.model, env.data, states[i], spec)
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        step_time += time.perf_counter() - start
        if terminated or truncated:
            env.reset()

    floor = 0.0  # 25 mj_step from each visited state, with that step's first controls held
    for state in states:
        mujoco.mj_setState(env.model, env.data, state, spec)
        start = time.perf_counter()
        for _ in range(25):
            mujoco.mj_step(env.model, env.data)
        floor += time.perf_counter() - start

    start = time.perf_counter()
    for seed in range(resets):
        env.reset(seed=seed)
    reset_time = (time.perf_counter() - start) / resets
    return {
        "steps_per_s": steps / step_time,
        "ratio": step_time / floor,
        "reset_ms": reset_time * 1e3,
    }


def memory_probe() -> dict[str, float]:
    """Run in a child process: RSS after imports, after one env, after 500 steps."""
    import compo_offline.envs.composuite  # noqa: F401  (imports mujoco, robosuite, numba)
    from compo_offline.envs import make

    after_imports = rss_mb()
    env = make("Panda_Hollowbox_ObjectWall_Trashcan")
    env.reset(seed=0)
    after_build = rss_mb()
    for _ in range(500):
        env.step(np.zeros(8))
    return {"imports_mb": after_imports, "env_built_mb": after_build, "after_steps_mb": rss_mb()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--resets", type=int, default=50)
    parser.add_argument("--memory-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_probe:
        print(json.dumps(memory_probe()))
        return
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    print(f"# bench_env  {date.today()}  {platform.machine()}  python {platform.python_version()}  "
          f"one core, {args.steps} steps per task, {args.resets} resets")  # fmt: skip
    print("| task | env steps/s | step / physics floor | reset ms |")
    print("|---|---:|---:|---:|")
    ratios = []
    for robot in ROBOTS:
        for objective in OBJECTIVES:
            task = f"{robot}_Box_None_{objective}"
            r = measure(task, args.steps, args.resets)
            ratios.append(r["ratio"])
            print(f"| {task} | {r['steps_per_s']:.0f} | {r['ratio']:.2f} | {r['reset_ms']:.2f} |")
    print(f"\nstep / floor: min {min(ratios):.2f}, max {max(ratios):.2f}")
    probe = subprocess.run(
        [sys.executable, __file__, "--memory-probe"], capture_output=True, text=True, check=True
    )
    memory = json.loads(probe.stdout.strip().splitlines()[-1])
    print(
        f"memory (RSS) of one env process: {memory['imports_mb']:.0f} MB after imports, "
        f"{memory['env_built_mb']:.0f} MB with one env built, {memory['after_steps_mb']:.0f} MB "
        "after 500 steps"
    )


if __name__ == "__main__":
    main()
