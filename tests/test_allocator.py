"""The training processes' malloc settings: freed 8 MiB blocks come back without page faults."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from compo_offline.allocator import reuse_freed_memory

# In a fresh interpreter, 20 rounds like an update step's activations: six 8 MiB blocks written
# and alive together, then all freed; print the minor page faults of the last 19 rounds (numpy:
# glibc malloc underneath, as under torch's CPU allocator).
FAULTS = """
import json, resource, sys
import numpy as np
from compo_offline.allocator import reuse_freed_memory
applied = reuse_freed_memory() if sys.argv[1] == "reuse" else False
step = lambda: [np.ones(2**21, np.float32) for _ in range(6)]
step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(19):
    step()
print(json.dumps([applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before]))
"""


def faults(mode: str, env: dict[str, str] | None = None) -> tuple[bool, int]:
    out = subprocess.run(
        [sys.executable, "-c", FAULTS, mode], capture_output=True, text=True, check=True, env=env
    )
    applied, count = json.loads(out.stdout)
    return applied, count


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_instead_of_faulting_in_fresh_pages() -> None:
    default_applied, default_faults = faults("default")
    applied, reuse_faults = faults("reuse")
    assert not default_applied and applied
    assert default_faults > 19 * 2048  # glibc trims the freed heap: fresh 4 KiB pages each round
    assert reuse_faults < 200


def test_the_users_own_malloc_settings_win() -> None:
    assert reuse_freed_memory({"MALLOC_MMAP_THRESHOLD_": "65536"}) is False
    assert reuse_freed_memory({"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=0"}) is False
