"""Child process of the kill test: writes episodes of one task until killed.

Before each episode it prints how many are committed, so the parent can kill it during the
(large, fsynced) writes that follow.

Usage: python write_until_killed.py ROOT TASK (resumes where a killed run stopped).
"""

from __future__ import annotations

import sys
from pathlib import Path

from synthetic_data import CONFIG, POLICY, episode

from compo_offline.data import DatasetWriter
from compo_offline.tasks import Task

STEPS = 5000  # rows per episode: big enough that a kill usually lands inside the writes


def main() -> None:
    root, task = Path(sys.argv[1]), Task.parse(sys.argv[2])
    with DatasetWriter(root, "expert", task, policy=POLICY, config=CONFIG) as writer:
        while True:  # the parent kills this process mid-write
            part = episode(task, writer.episodes, steps=STEPS)
            print(writer.episodes, flush=True)
            writer.add_episode(**part)


if __name__ == "__main__":
    main()
