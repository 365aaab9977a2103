"""Training steps/s with the default torch threads against one thread, idle and beside a busy core.

What: the full step `compo train` runs (`Sampler.sample()` + `_to_tensors` + `agent.update`, the
data and agents of `scripts/bench_train.py`) of BC and IQL at batch 8,192, timed with

- one thread: `train.threads=1`, the anchor of every ratio;
- default: `train.threads=null`, i.e. `compo_offline.threads` (one thread per CPU this process
  may use, idle OpenMP threads sleep: `OMP_WAIT_POLICY=PASSIVE`);
- old default: torch's own thread count with libgomp's default spin-then-sleep wait, what
  `train.threads=null` meant before (torch is imported before compo_offline, so no policy is set),

under two loads, in the same run: `idle` (nothing started by this script) and `busy` (a Python
busy loop pinned to the first usable CPU with `os.sched_setaffinity`, as another job sharing the
node). Each case runs in a fresh interpreter, because OpenMP reads its wait policy once, when
torch loads. Cases of one round run back to back, so they see the same background load; the
figure per case is the median over `--rounds` of each run's median step time.

Targets (issue 18): default ≥ 0.8× one thread when busy; ≥ 1.3× one thread when idle on 2 cores.

Usage: .venv/bin/python scripts/bench_threads.py [--algos bc iql] [--batch 8192] [--seconds 5]
           [--rounds 3] [--loads idle busy] [--json FILE]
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
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import date
from pathlib import Path
from typing import Any

CASES = ("one", "default", "old")
CASE_NAMES = {
    "one": "one thread (anchor)",
    "default": "default (ours)",
    "old": "old default (torch, spin)",
}
TARGETS = {"busy": 0.8, "idle": 1.3}  # default / one thread (idle: on 2 usable CPUs)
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

    from compo_offline.algos import build_algorithm
    from compo_offline.config import compose
    from compo_offline.data import Sampler
    from compo_offline.tasks import observation_layout
    from compo_offline.threads import use_threads
    from compo_offline.train import _to_tensors

    if spec["case"] != "old":
        use_threads(1 if spec["case"] == "one" else None)
    layout = observation_layout(True)
    tasks = bench_train.balanced_tasks(spec["tasks"], spec["seed"])
    task_ids = bench_train.np.asarray([layout.encode_task(t) for t in tasks], "float32")
    arrays = bench_train.synthetic_arrays(
        spec["seed"], task_ids, layout.task_id_slice.start, spec["rows_per_task"]
    )
    replay = bench_train.build_replay(arrays, tasks)
    cpu = torch.device("cpu")
    torch.manual_seed(spec["seed"])
    agent = build_algorithm(compose("train", [f"algo={spec['algo']}"]), 93, 8, cpu)
    sampler = Sampler(replay, batch_size=spec["batch"], seed=spec["seed"], reuse=True)

    def step() -> None:
        agent.update(_to_tensors(sampler.sample(), cpu))

    timing = bench_train.Timing(warmup=2, min_steps=5, seconds=spec["seconds"])
    result = bench_train.measure(step, timing)
    result |= {
        "threads": torch.get_num_threads(),
        "wait_policy": policy or "unset (libgomp: spin, then sleep)",
    }
    print(RESULT_MARK + json.dumps(result), flush=True)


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
        f"# python {platform.python_version()}; batch {args.batch:,}, {args.tasks} tasks × "
        f"{args.rows_per_task:,} rows, {args.rounds} round(s) of ≥ {args.seconds:g} s per case"
    )
    print(f"# load average (1, 5, 15 min): at start {info['start']}; at end {info['end']}")
    print()
    print("| load | algo | case | threads | wait policy | steps/s | × one thread | target |")
    print("|---|---|---|---:|---|---:|---:|---|")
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
                if case == "default" and (load == "busy" or cpus == 2):
                    need = TARGETS[load]
                    target = f"≥ {need}×: {'met' if ratio >= need else 'MISSED'}"
                print(
                    f"| {load} | {algo} | {CASE_NAMES[case]} | {first['threads']} | "
                    f"{first['wait_policy']} | {rate(median_rate(case))} | {ratio:.2f}× | "
                    f"{target} |"
                )
    print()
    print("# busy: a Python busy loop pinned to the first usable CPU for the whole load's cases")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--algos", nargs="+", choices=("bc", "iql"), default=["bc", "iql"])
    parser.add_argument("--batch", type=int, default=8192)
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
