"""What sharing the compositional routing saves: CP-BC and CP-IQL updates with and without it.

A CP-IQL update calls its compositional networks eight times (two target critics, the value on
the next observations, two critics, the value twice, the actor), CP-BC once; each call routes the
batch again (per axis: argmax of the one-hot block, counts, a sort, one host sync for the padded
width). `shared_routing(batch.observations, batch.next_observations)` around `agent.update`
routes the batch once. Measured with one torch thread, fp32, in the same run, the two cases
alternating round by round (so background load hits both alike): the anchor is the update as the
algorithms run it today (routing per call); beside it the same update inside `shared_routing`,
and the routing of one batch alone (`Routes.of`). A step is `agent.update` on a fixed batch of
`--tasks` tasks' rows (random observations with their one-hot ids): the update only, sampling
and tensor copies are the same in both cases and left out.

Usage: python scripts/bench_routing.py [--batches 1024 8192] [--algos cp_bc cp_iql]
           [--tasks 32] [--rounds 5] [--seconds 2]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from contextlib import nullcontext
from datetime import date
from typing import Any

import torch


def batch_of(tasks: int, size: int, seed: int) -> Any:
    """A TensorBatch of `size` rows of `tasks` tasks (the next observations: the same tasks)."""
    from compo_offline.algos import TensorBatch
    from compo_offline.tasks import ACTION_DIM, OBS_DIM, all_tasks, observation_layout

    layout, generator = observation_layout(True), torch.Generator().manual_seed(seed)
    chosen = all_tasks()[:: 256 // tasks][:tasks]
    ids = torch.tensor([layout.encode_task(t) for t in chosen])
    picks = torch.randint(tasks, (size,), generator=generator)
    obs = torch.randn(size, OBS_DIM, generator=generator)
    obs[:, layout.task_id_slice] = ids[picks]
    next_obs = obs + 0.01 * torch.randn(size, OBS_DIM, generator=generator)
    next_obs[:, layout.task_id_slice] = ids[picks]
    return TensorBatch(
        observations=obs,
        actions=torch.rand(size, ACTION_DIM, generator=generator) * 2 - 1,
        rewards=torch.rand(size, 1, generator=generator),
        next_observations=next_obs,
        terminals=(torch.rand(size, 1, generator=generator) < 0.01).float(),
    )


def seconds_per_call(call: Callable[[], object], seconds: float) -> float:
    """Median seconds of `call` over at least `seconds` (and 3 calls), after one warm-up."""
    call()
    times: list[float] = []
    while len(times) < 3 or sum(times) < seconds:
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(algo: str, size: int, args: argparse.Namespace) -> dict[str, float]:
    """Median update seconds per case (the median over rounds of each round's median)."""
    from compo_offline.algos import build_algorithm
    from compo_offline.config import compose
    from compo_offline.networks.compositional import Routes, shared_routing
    from compo_offline.tasks import ACTION_DIM, OBS_DIM, observation_layout

    cfg = compose("train", [f"algo={algo}"])
    batch = batch_of(args.tasks, size, args.seed)
    agents = {}
    for case in ("per call", "shared"):
        torch.manual_seed(args.seed)
        agents[case] = build_algorithm(cfg, OBS_DIM, ACTION_DIM, torch.device("cpu"))

    def update(case: str) -> Callable[[], object]:
        def run() -> None:
            shared = shared_routing(batch.observations, batch.next_observations)
            with shared if case == "shared" else nullcontext():
                agents[case].update(batch)

        return run

    # checked on the first update, while both agents have taken the same steps
    first = [agents[case].update(batch) for case in ("per call", "shared")]
    if first[0] != first[1]:  # the same weights and batch: the same losses, bit for bit
        raise SystemExit(f"{algo}: shared routing changed the losses: {first}")
    layout = observation_layout(True)
    calls: dict[str, Callable[[], object]] = {
        "per call": update("per call"),
        "shared": update("shared"),
        "routing alone": lambda: Routes.of(batch.observations, layout),
    }
    rounds: dict[str, list[float]] = {case: [] for case in calls}
    for _ in range(args.rounds):
        for case, call in calls.items():
            rounds[case].append(seconds_per_call(call, args.seconds))
    return {case: statistics.median(times) for case, times in rounds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1024, 8192])
    parser.add_argument("--algos", nargs="+", default=["cp_bc", "cp_iql"])
    parser.add_argument("--tasks", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=2.0, help="least timed seconds a round")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"# bench_routing  {date.today()}  {platform.processor() or platform.machine()}  "
          f"torch {torch.__version__}  1 thread  {args.tasks} tasks")  # fmt: skip
    print("| algo | batch | per call (anchor) steps/s | shared steps/s | shared / per call "
          "| routing of one batch, ms | routings per update saved, ms |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|")
    for algo in args.algos:
        for size in args.batches:
            t = measure(algo, size, args)
            print(f"# {algo} {size}: {t}", file=sys.stderr, flush=True)
            saved = (t["per call"] - t["shared"]) * 1000
            print(f"| {algo} | {size:,} | {1 / t['per call']:.3g} | {1 / t['shared']:.3g} | "
                  f"{t['per call'] / t['shared']:.2f}× | {t['routing alone'] * 1000:.2f} | "
                  f"{saved:.1f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
