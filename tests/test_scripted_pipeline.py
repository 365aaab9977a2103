"""The scripted expert as a dataset (`compo collect --dataset scripted`) and in `compo eval`."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from compo_offline.collect import run_collect
from compo_offline.config import compose
from compo_offline.data import verify_path
from compo_offline.errors import UserError
from compo_offline.evaluate import EvalError, run_eval
from compo_offline.io import DiskFull
from compo_offline.runs import scripted_eval_dir
from compo_offline.tasks import Task

pytestmark = pytest.mark.sim

PICK, PUSH = "Panda_Box_None_PickPlace", "IIWA_Box_None_Push"
HORIZON = 60


def collect_config(root: Path, tasks: list[str], *extra: str):
    return compose("collect", ["dataset=scripted", f"data.root={root}", f"tasks=[{','.join(tasks)}]",
                               f"env.horizon={HORIZON}", "transitions_per_task=150",
                               "behaviour.noise=0.2", *extra])  # fmt: skip


def arrays(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path) as f:
        return {key: f[key][:] for key in f}


def test_scripted_data_is_verified_seeded_and_independent_of_its_neighbours(tmp_path: Path) -> None:
    both = run_collect(collect_config(tmp_path / "a", [PICK, PUSH], "workers=2"), progress=False)
    assert both == [tmp_path / "a" / "scripted" / task / "data.hdf5" for task in (PICK, PUSH)]
    for path in both:
        report = verify_path(path, expect_rows=150)
        assert not report.errors and not report.warnings, report
    data = arrays(both[0])
    assert set(data) >= {"observations", "actions", "rewards", "terminals", "timeouts", "successes"}
    assert data["timeouts"][-1] and np.flatnonzero(data["timeouts"]).tolist() == [59, 119, 149]
    assert np.abs(data["actions"]).max() <= 1.0
    np.testing.assert_array_equal(data["successes"], data["rewards"] == 1.0)
    meta = json.loads((both[0].parent / "meta.json").read_text())
    assert meta["policy"]["kind"] == "scripted" and meta["policy"]["noise"] == 0.2
    assert meta["success_rate"] == pytest.approx(
        np.mean([s.any() for s in np.split(data["successes"], [60, 120])])
    )

    (alone,) = run_collect(collect_config(tmp_path / "b", [PICK]), progress=False)
    for key, values in arrays(alone).items():  # same rows whatever is collected beside it
        np.testing.assert_array_equal(values, data[key], err_msg=key)
    (noisier,) = run_collect(collect_config(tmp_path / "c", [PICK], "behaviour.noise=0.3"),
                             progress=False)  # fmt: skip
    assert not np.array_equal(arrays(noisier)["actions"], data["actions"])


def test_scripted_collection_refusals_write_nothing(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="noise must be a finite number >= 0"):
        run_collect(collect_config(tmp_path, [PICK], "behaviour.noise=-0.1"), progress=False)
    assert not (tmp_path / "scripted").exists()
    with pytest.raises(UserError, match="unknown"):
        run_collect(collect_config(tmp_path, ["Panda_Box_None_Pickplace"]), progress=False)
    # per-task data: sharded sweeps need no behaviour checkpoint
    (path,) = run_collect(collect_config(tmp_path, [PICK, PUSH], "shards=2", "shard=1"),
                          progress=False)  # fmt: skip
    assert path.parent.name == PUSH


def test_a_full_disk_leaves_no_partial_task_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_space(*_: object, **__: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(h5py.Dataset, "__setitem__", no_space)  # assembling data.hdf5 fails
    with pytest.raises(DiskFull, match="no space left on device writing"):
        run_collect(collect_config(tmp_path, [PICK, PUSH]), progress=False)
    left = {p.name for p in (tmp_path / "scripted").glob("*/*")}
    assert left == {".lock"}  # no partial rows, no data file: only the writers' lock files


def eval_config(runs: Path, *extra: str):
    return compose("eval", ["policy=scripted", f"paths.runs={runs}", f"env.horizon={HORIZON}",
                            "eval.workers=1", *extra])  # fmt: skip


def test_eval_policy_scripted_writes_a_run_like_evaluation(tmp_path: Path) -> None:
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [Task.parse(PICK).to_list()],
                                 "test": [Task.parse(PUSH).to_list()]}))  # fmt: skip
    result = run_eval(eval_config(tmp_path, f"tasks={split}", "episodes=2"), progress=False)
    assert result.run_dir == scripted_eval_dir(
        eval_config(tmp_path), [Task.parse(PICK), Task.parse(PUSH)]
    )
    assert result.run_dir.parent == tmp_path / "scripted"
    assert {g: s["episodes"] for g, s in result.summary["groups"].items()} == {
        "train": 2,
        "test": 2,
    }
    settings = json.loads((result.run_dir / "eval" / "settings.json").read_text())
    assert settings["policy"] == "scripted" and settings["noise"] == 0.0
    rows = result.episodes_csv.read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("task,group,episode")

    listed = run_eval(
        eval_config(tmp_path, f"tasks=[{PUSH}]", "behaviour.noise=0.1"), progress=False
    )
    assert list(listed.summary["groups"]) == ["tasks"]
    assert listed.run_dir.name.endswith("-noise_0.1")


def test_eval_policy_scripted_refusals(tmp_path: Path) -> None:
    with pytest.raises(EvalError, match="policy=scripted needs tasks="):
        run_eval(eval_config(tmp_path), progress=False)
    with pytest.raises(EvalError, match="drop run="):
        run_eval(eval_config(tmp_path, f"tasks=[{PUSH}]", f"run={tmp_path}"), progress=False)
    with pytest.raises(EvalError, match="tasks= applies to policy=scripted"):
        run_eval(compose("eval", [f"tasks=[{PUSH}]", f"run={tmp_path}"]), progress=False)
    with pytest.raises(UserError, match="noise must be a finite number >= 0"):
        run_eval(eval_config(tmp_path, f"tasks=[{PUSH}]", "behaviour.noise=nan"), progress=False)
    assert not (tmp_path / "scripted").exists()
