"""Steps/s with one torch thread per usable CPU against one thread, idle and beside a busy core.

What: the full step `compo train` runs (`train.update_step`: a `TensorSampler` batch, then
`agent.update`; the data and agents of `scripts/bench_train.py`) of BC and IQL at batch 8,192,
and the SAC update of `compo collect --dataset warmstart` (a batch of 100 from its replay
buffer), timed with

- one thread (the anchor of every ratio): `threads=1`; SAC's default;
- per CPU: `threads=null` for train and the PPO update, i.e. `compo_offline.threads`: one thread
  per CPU this process may use, idle OpenMP threads sleep (`OMP_WAIT_POLICY=PASSIVE`);
- old default: torch's own thread count with libgomp's default spin-then-sleep wait, what
  `train.threads=null` meant before (torch is imported before compo_offline, so no policy is set),

under two loads, in the same run: `idle` (nothing started by this script) and `busy` (a Python
busy loop pinned to the first usable CPU with `os.sched_setaffinity`, as another job sharing the
node). Each case runs in a fresh interpreter, because OpenMP reads its wait policy once, when
torch loads. The cases of one round run back to back, so they see the same background load; the
figure per case is the median over `--rounds` of each run's median step time.

Targets (issue 18), for BC and IQL: per CPU (the default) ≥ 0.8× one thread when busy, and
≥ 1.3× one thread when idle on 2 usable CPUs.

Usage: .venv/bin/python scripts/bench_threads.py [--algos bc iql sac] [--batch 8192]
           [--seconds 5] [--rounds 3] [--loads idle busy] [--json FILE]
The table goes to stdout, progress to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from datetime import date
from pathlib import Path
from typing import Any

CASES = ("one", "per_cpu", "old")
CASE_NAMES = {
    "one": "one thread (anchor)",
    "per_cpu": "one per usable CPU",
    "old": "old default (torch's, spin)",
}
DEFAULTS = {"bc": "per_cpu", "iql": "per_cpu", "sac": "one"}  # what threads=null runs
TARGETS = {"busy": 0.8, "idle": 1.3}  # per CPU / one thread, BC and IQL (idle: 2 usable CPUs)
RESULT_MARK = "BENCH_THREADS_RESULT "


def child(spec: dict[str, Any]) -> None:
    """Time one case in this fresh interpreter; print its result as one JSON line."""
    old = spec["case"] == "old"
    if old:
        import torch  # libgomp reads the wait policy now, before compo_offline can set one
    before = os.environ.get("OMP_WAIT_POLICY")
    import compo_offline  # noqa: F401  (sets OMP_WAIT_POLICY unless the user did)

    policy = before if old else os.environ.get("OMP_WAIT_POLICY")  # what libgomp read

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_train
    import torch

    from compo_offline.threads import use_threads

    if spec["case"] != "old":
        use_threads(1 if spec["case"] == "one" else None)
    torch.manual_seed(spec["seed"])
    step = sac_step(spec) if spec["algo"] == "sac" else offline_step(spec, bench_train)
    timing = bench_train.Timing(warmup=2, min_steps=5, seconds=spec["seconds"])
    result: dict[str, Any] = {
        **bench_train.measure(step, timing),
        "threads": torch.get_num_threads(),
        "wait_policy": policy or "unset (libgomp: spin, then sleep)",
    }
    print(RESULT_MARK + json.dumps(result), flush=True)


def offline_step(spec: dict[str, Any], bench_train: Any) -> Callable[[], object]:
    """One `compo train` step of BC or IQL on bench_train's synthetic data."""
    import torch

    from compo_offline.algos import build_algorithm
    from compo_offline.config import compose
    from compo_offline.data import Sampler, TensorSampler
    from compo_offline.tasks import ACTION_DIM, OBS_DIM, observation_layout
    from compo_offline.train import update_step

    layout = observation_layout(True)
    tasks = bench_train.balanced_tasks(spec["tasks"], spec["seed"])
    task_ids = bench_train.np.asarray([layout.encode_task(t) for t in tasks], "float32")
    arrays = bench_train.synthetic_arrays(
        spec["seed"], task_ids, layout.task_id_slice.start, spec["rows_per_task"]
    )
    replay = bench_train.build_replay(arrays, tasks)
    cpu = torch.device("cpu")
    cfg = compose("train", [f"algo={spec['algo']}"])
    agent = build_algorithm(cfg, OBS_DIM, ACTION_DIM, cpu)
    batches = TensorSampler(Sampler(replay, batch_size=spec["batch"], seed=spec["seed"]), cpu)
    return lambda: update_step(agent, batches)


def sac_step(spec: dict[str, Any]) -> Callable[[], object]:
    """One SAC update as warmstart collection runs it: its batch from a filled replay buffer."""
    import numpy as np

    from compo_offline.behaviour.sac import SAC, ReplayBuffer
    from compo_offline.config import compose
    from compo_offline.tasks import ACTION_DIM, OBS_DIM

    cfg = compose("collect", ["dataset=warmstart", "behaviour=sac"]).behaviour
    rng = np.random.default_rng(spec["seed"])
    buffer = ReplayBuffer(OBS_DIM, ACTION_DIM, capacity=10_000)
    for _ in range(buffer.capacity):
        obs, next_obs = rng.standard_normal((2, OBS_DIM), dtype=np.float32)
        buffer.add(obs, rng.uniform(-1, 1, ACTION_DIM).astype(np.float32), 0.5, next_obs, False)
    agent = SAC(cfg, OBS_DIM, ACTION_DIM, "cpu", spec["seed"])
    return lambda: agent.update(buffer.sample(cfg.batch_size, rng, agent.device))


def run_case(spec: dict[str, Any]) -> dict[str, Any]:
    """One case in a fresh interpreter; the old default gets no OMP_WAIT_POLICY from us."""
    env = dict(os.environ)
    if spec["case"] == "old":
        env.pop("OMP_WAIT_POLICY", None)
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    for line in out.stdout.splitlines():
        if line.startswith(RESULT_MARK):
            result: dict[str, Any] = json.loads(line[len(RESULT_MARK) :])
            return result
    raise SystemExit(f"case {spec} failed (exit {out.returncode}):\n{out.stderr}")


@contextmanager
def busy_core(load: str) -> Iterator[int | None]:
    """For `busy`, a Python busy loop pinned to the first usable CPU (its number); else None."""
    if load != "busy":
        yield None
        return
    cpu = min(os.sched_getaffinity(0))
    loop = f"import os\nos.sched_setaffinity(0, {{{cpu}}})\nwhile True:\n    pass\n"
    process = subprocess.Popen([sys.executable, "-c", loop])
    try:
        yield cpu
    finally:
        process.terminate()
        process.wait()


def uptime_load() -> str:
    """The 1, 5 and 15 minute load averages."""
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def report(args: argparse.Namespace, results: dict[str, list[dict[str, Any]]], info: Any) -> None:
    """Print the header and one Markdown table (steps/s and × one thread, per load)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_train import machine, rate

    from compo_offline.threads import usable_cpus

    cpus = usable_cpus()
    print(f"# bench_threads  {date.today()}  {machine()}; {cpus} usable CPUs")
    print(
        f"# python {platform.python_version()}; BC/IQL data: {args.tasks} tasks × "
        f"{args.rows_per_task:,} rows; {args.rounds} round(s) of ≥ {args.seconds:g} s per case"
    )
    print(f"# load average (1, 5, 15 min): at start {info['start']}; at end {info['end']}")
    print()
    print(
        "| load | algo | batch | threads= | torch threads | wait policy | steps/s | "
        "× one thread | target |"
    )
    print("|---|---|---:|---|---:|---|---:|---:|---|")
    for load in args.loads:
        for algo in args.algos:

            def median_rate(case: str, load: str = load, algo: str = algo) -> float:
                runs = results[f"{load}/{algo}/{case}"]
                return 1.0 / statistics.median(r["median_s"] for r in runs)

            anchor = median_rate("one")
            for case in CASES:
                first = results[f"{load}/{algo}/{case}"][0]
                ratio = median_rate(case) / anchor
                target = "—"
                if algo != "sac" and case == "per_cpu" and (load == "busy" or cpus == 2):
                    need = TARGETS[load]
                    target = f"≥ {need}×: {'met' if ratio >= need else 'MISSED'}"
                default = " (default)" if DEFAULTS[algo] == case else ""
                print(
                    f"| {load} | {algo} | {batch(algo, args)} | {CASE_NAMES[case]}{default} | "
                    f"{first['threads']} | {first['wait_policy']} | {rate(median_rate(case))} | "
                    f"{ratio:.2f}× | {target} |"
                )
    print()
    print("# busy: a Python busy loop pinned to the first usable CPU for the whole load's cases")


def batch(algo: str, args: argparse.Namespace) -> str:
    """The batch size of an algorithm's step (SAC's is its config's, 100)."""
    return "100" if algo == "sac" else f"{args.batch:,}"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--algos", nargs="+", choices=tuple(DEFAULTS), default=list(DEFAULTS))
    parser.add_argument("--batch", type=int, default=8192, help="of BC and IQL")
    parser.add_argument("--seconds", type=float, default=5.0, help="least timed seconds a case")
    parser.add_argument("--rounds", type=int, default=3, help="runs of every case per load")
    parser.add_argument("--loads", nargs="+", choices=("idle", "busy"), default=["idle", "busy"])
    parser.add_argument("--tasks", type=int, default=32)
    parser.add_argument("--rows-per-task", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the raw results here")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # JSON spec of one case
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    """Run every case under every load (rounds interleaved), then print the table."""
    args = parse_args(argv)
    if args.child:
        child(json.loads(args.child))
        return
    info = {"start": uptime_load()}
    results: dict[str, list[dict[str, Any]]] = {}
    for load in args.loads:
        with busy_core(load) as cpu:
            if cpu is not None:
                print(f"# busy loop pinned to CPU {cpu}", file=sys.stderr)
            for _ in range(args.rounds):
                for algo in args.algos:
                    for case in CASES:
                        spec = {
                            "case": case,
                            "algo": algo,
                            "batch": args.batch,
                            "seconds": args.seconds,
                            "tasks": args.tasks,
                            "rows_per_task": args.rows_per_task,
                            "seed": args.seed,
                        }
                        result = run_case(spec)
                        results.setdefault(f"{load}/{algo}/{case}", []).append(result)
                        print(
                            f"# {load} {algo} {case}: {result['steps_per_s']:.3g} steps/s "
                            f"({result['threads']} threads; load {uptime_load()})",
                            file=sys.stderr,
                            flush=True,
                        )
    info["end"] = uptime_load()
    report(args, results, info)
    if args.json:
        args.json.write_text(json.dumps({"results": results, "load": info}, indent=2))


if __name__ == "__main__":
    main()
