"""glibc malloc settings for training processes: freed tensor memory is reused, not unmapped.

glibc serves an allocation above its mmap threshold (dynamic, 128 KiB up to 32 MiB) with fresh
pages from `mmap` and unmaps them when it is freed. Every update step allocates its activations
anew (an (8192, 256) float32 tensor is 8 MiB), so each one page-faults again when first written:
the bias copy of `addmm` took 11 % of an AWAC step at batch 8,192 on one thread (BENCHMARKS.md,
"The algorithm family"). Fixing the threshold at glibc's largest and never trimming the heap
keeps freed blocks for the next step, as jemalloc or tcmalloc (PyTorch's CPU tuning guide)
would. The cost: the process keeps its peak heap resident, which a training process reaches
every step anyway. Allocations above 32 MiB still use `mmap`.

A user's own `MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_` or `GLIBC_TUNABLES` wins: then
nothing is changed.
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Mapping

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
MMAP_THRESHOLD_MAX = 32 * 2**20  # glibc's largest on 64-bit systems
TRIM_THRESHOLD_MAX = 2**31 - 1  # an int: in effect, never give the heap's top back
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")


def reuse_freed_memory(environ: Mapping[str, str] = os.environ) -> bool:
    """Apply the settings to this process; True when they were applied.

    A no-op (False) off Linux, on a C library without `mallopt` (musl), or when the user set
    malloc's own variables.
    """
    if not sys.platform.startswith("linux") or any(name in environ for name in USER_SETTINGS):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_MAX)
    )
