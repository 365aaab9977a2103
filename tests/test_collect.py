"""`compo collect --dataset warmstart` on a tiny budget: verified files, exact budget, resume."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from compo_offline.collect import CollectionError, resolve_tasks, run_collect, shard_tasks
from compo_offline.config import compose
from compo_offline.data import DatasetWriter, verify_path
from compo_offline.io import DiskFull
from compo_offline.splits import generate_split
from compo_offline.tasks import Task, all_tasks

pytestmark = pytest.mark.sim

TASK = "Jaco_Box_None_Push"
TINY = ["behaviour.start_steps=60", "behaviour.update_after=60", "behaviour.update_every=30",
        "behaviour.batch_size=16", "behaviour.hidden_sizes=[16,16]", "env.horizon=50",
        "transitions_per_task=130"]  # fmt: skip


def config(root: Path, *extra: str):
    return compose(
        "collect", ["dataset=warmstart", f"data.root={root}", f"tasks=[{TASK}]", *TINY, *extra]
    )


def test_warmstart_collection_holds_the_budget_in_verified_episodes(tmp_path: Path) -> None:
    (path,) = run_collect(config(tmp_path), progress=False)
    assert path == tmp_path / "warmstart" / TASK / "data.hdf5"
    report = verify_path(path, expect_rows=130)
    assert not report.errors and not report.warnings, report
    with h5py.File(path) as f:
        terminals, timeouts = f["terminals"][:].astype(bool), f["timeouts"][:].astype(bool)
        actions = f["actions"][:]
    ends = np.flatnonzero(terminals | timeouts)
    assert ends[-1] == 129 and timeouts[-1]  # the budget cut is a timeout at the final row
    lengths = np.diff(np.concatenate(([-1], ends)))
    assert all(n <= 50 for n in lengths)  # truncation at the horizon
    assert all(n == 50 for n, t in zip(lengths[:-1], terminals[ends[:-1]], strict=True) if not t)
    assert np.abs(actions).max() <= 1.0
    # a second run skips the finished task
    mtime = path.stat().st_mtime_ns
    assert run_collect(config(tmp_path), progress=False) == [path]
    assert path.stat().st_mtime_ns == mtime


def test_an_interrupted_task_starts_over_without_its_old_rows(tmp_path: Path) -> None:
    task = Task.parse(TASK)
    with DatasetWriter(tmp_path, "warmstart", task, policy={"kind": "sac"}, config={}) as writer:
        rows = 7
        writer.add_episode(
            observations=np.full((rows, 93), 9.0, np.float32), actions=np.zeros((rows, 8), np.float32),
            rewards=np.zeros(rows, np.float32), terminals=np.eye(rows, dtype=bool)[-1],
            timeouts=np.zeros(rows, bool), successes=np.zeros(rows, bool),
        )  # fmt: skip
    (path,) = run_collect(config(tmp_path), progress=False)
    with h5py.File(path) as f:
        observations = f["observations"][:]
    assert len(observations) == 130 and not (observations == 9.0).all(axis=1).any()


def test_task_lists_and_refusals(tmp_path: Path) -> None:
    assert resolve_tasks("all") == all_tasks()
    with pytest.raises(CollectionError, match=r"^tasks given more than once: IIWA_Box_None_Push$"):
        resolve_tasks(["IIWA_Box_None_Push", "Jaco_Box_None_Push", "IIWA_Box_None_Push"])
    with pytest.raises(CollectionError, match="not 'all', 'train', 'test', a list"):
        resolve_tasks("nowhere.json")
    with pytest.raises(CollectionError, match=r"^tasks=train needs a config naming a split$"):
        resolve_tasks("train")
    with pytest.raises(CollectionError, match="dataset=random has no behaviour agent here"):
        run_collect(compose("collect", ["dataset=random"]), progress=False)
    with pytest.raises(DiskFull, match="not enough free disk"):
        run_collect(config(tmp_path, "transitions_per_task=100000000000"), progress=False)


def test_shards_split_the_task_list_into_disjoint_jobs() -> None:
    tasks = all_tasks()[:10]
    shares = [shard_tasks(tasks, i, 3) for i in range(3)]
    assert sorted(t for share in shares for t in share) == sorted(tasks)
    assert shares[0] == tasks[0::3]
    with pytest.raises(CollectionError, match="0 <= shard < shards"):
        shard_tasks(tasks, 3, 3)
    with pytest.raises(CollectionError, match=r"needs behaviour\.checkpoint"):
        run_collect(compose("collect", ["dataset=expert", "shards=2"]), progress=False)


def test_tasks_train_and_test_name_the_configured_split() -> None:
    cfg = compose("collect", ["sampling=smallscale", "element=Box", "split_seed=3"])
    split = generate_split("smallscale", 3, "Box")
    assert resolve_tasks("train", cfg) == list(split.train)
    assert resolve_tasks("test", cfg) == list(split.test)
