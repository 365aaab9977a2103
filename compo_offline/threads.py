"""How many torch CPU threads a process runs, and how its idle OpenMP threads wait.

- The CPUs a process may use are its affinity mask (`os.sched_getaffinity`), which taskset,
  cgroup cpusets and Slurm's `--cpus-per-task` restrict; not the machine's cores.
- The default thread count of training and of the PPO update is one per usable CPU, or
  `OMP_NUM_THREADS` when the user set it; `train.threads` / `behaviour.threads` override it.
  Small-batch work stays on one thread: SAC's updates (batch 100), a snapshot's batch-1
  rollout, and every policy call while an env pool steps (`envs.vector.single_torch_thread`).
- The wait policy: torch's bundled GNU OpenMP (libgomp) spins ~300,000 times at the end of every
  parallel region before it sleeps. When another process holds one of the cores, the thread on
  that core gets a time slice now and then, and every region waits for it: on 2 cores beside one
  busy process, torch's 2 spinning threads made a CP-IQL update 11x slower than one thread.
  `OMP_WAIT_POLICY=PASSIVE` puts waiting threads to sleep at once (BENCHMARKS.md,
  `scripts/bench_threads.py`).

libgomp reads `OMP_WAIT_POLICY` once, when it is loaded by `import torch`; setting it later has
no effect (`OMP_DISPLAY_ENV=VERBOSE` shows the spin count it took). So `compo_offline/__init__.py`
calls `configure_openmp()` before any module imports torch. Processes started from here (env
and collection workers) inherit the variable: they share the same cores, so it suits them too.
A user's own `OMP_WAIT_POLICY` (or `GOMP_SPINCOUNT`, which libgomp lets win over it) is kept.

This module imports nothing heavy: `compo --help` never loads torch.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping
from typing import Final

WAIT_POLICY: Final = "PASSIVE"


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity mask, else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity API (macOS, Windows)
        return os.cpu_count() or 1


def default_threads(environ: Mapping[str, str] = os.environ) -> int:
    """Torch threads of a process: one per usable CPU, or `OMP_NUM_THREADS` if the user set it."""
    given = environ.get("OMP_NUM_THREADS", "").strip()
    if given.isdigit() and int(given) > 0:
        return int(given)
    return usable_cpus()


def configure_openmp(environ: MutableMapping[str, str] = os.environ) -> None:
    """Make idle OpenMP threads sleep, unless the user chose a wait policy; before torch loads."""
    environ.setdefault("OMP_WAIT_POLICY", WAIT_POLICY)


def use_threads(threads: int | None) -> int:
    """Set torch's CPU thread count to `threads` (None: `default_threads()`); returns it."""
    import torch

    count = default_threads() if threads is None else int(threads)
    if count < 1:
        raise ValueError(f"threads must be >= 1, got {count}")
    torch.set_num_threads(count)
    return count
