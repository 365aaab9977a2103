"""Memory: loading and sampling grow RSS by at most 1.1× the raw bytes of the loaded arrays.

Measured in a fresh process: the baseline is its RSS after imports, the peak its VmHWM after
loading and sampling (Linux /proc). 329 MB of data: the allocator's and each task's transient
buffers are a few MB whatever the size, so much smaller data would measure those instead
(scripts/bench_data.py measures 8 tasks × 1M rows).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from synthetic_data import episode, write_h5

from compo_offline.tasks import HORIZON, all_tasks

TASKS = all_tasks()[::64]
ROWS = 200_000  # per task

CHILD = """
import json, sys
from compo_offline.data import Sampler, load_tasks

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024

baseline = status("VmRSS")
open("/proc/self/clear_refs", "w").write("5")  # VmHWM counts from here
replay = load_tasks(sys.argv[1], "expert", sys.argv[2:])
sampler = Sampler(replay, seed=0)
for _ in range(100):
    sampler.sample()
print(json.dumps({"growth": status("VmHWM") - baseline, "raw": replay.data_nbytes}))
"""


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc")
def test_rss_growth_stays_within_1_1_times_the_raw_arrays(tmp_path: Path) -> None:
    for task in TASKS:
        parts = [episode(task, seed, steps=HORIZON) for seed in range(ROWS // HORIZON)]
        rows = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        write_h5(tmp_path / "expert" / task.name / "data.hdf5", rows)
    args = [sys.executable, "-c", CHILD, str(tmp_path), *(t.name for t in TASKS)]
    result = json.loads(subprocess.run(args, capture_output=True, text=True, check=True).stdout)
    assert result["raw"] == len(TASKS) * ROWS * (93 * 4 + 8 * 4 + 4 + 3)
    assert result["growth"] <= 1.1 * result["raw"], result
