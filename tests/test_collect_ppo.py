"""expert / medium / medium-replay from one tiny PPO run: snapshots, manifests, replay, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from compo_offline.behaviour.ppo_run import (
    PROGRESS,
    BehaviourRunError,
    PPORun,
    ppo_run_dir,
    replay_file,
)
from compo_offline.collect import resolve_tasks, run_collect
from compo_offline.config import ConfigError, compose
from compo_offline.data import verify_path
from compo_offline.data.layout import task_dir
from compo_offline.data.subsample import subsample_episodes
from compo_offline.tasks import Task, all_tasks, task_set_label

PUSH = "Jaco_Box_None_Push"  # terminates when the object is lifted
PICK = "IIWA_Box_None_PickPlace"  # never terminates: every episode is 50 steps
# 3 epochs of 100 steps per task (two 50-step episodes each); medium is reached as soon as the
# 2-episode window is full (after epoch 0), expert never.
TINY = ["env.horizon=50", "behaviour.steps=300", "behaviour.steps_per_epoch=100",
        "behaviour.train_pi_iters=3", "behaviour.train_v_iters=3", "behaviour.success_window=2",
        "behaviour.success_targets.medium=0.0", "behaviour.success_targets.expert=1.1",
        "transitions_per_task=130"]  # fmt: skip


def config(tmp: Path, dataset: str, *extra: str, task: str = PUSH, data: str = "data"):
    return compose(
        "collect",
        [f"dataset={dataset}", f"data.root={tmp / data}", f"paths.runs={tmp / 'runs'}",
         f"tasks=[{task}]", *TINY, *extra],
    )  # fmt: skip


def meta(path: Path) -> dict:
    return json.loads((path.parent / "meta.json").read_text())


def episode_ends(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with h5py.File(path) as f:
        terminals, timeouts = f["terminals"][:].astype(bool), f["timeouts"][:].astype(bool)
    return np.flatnonzero(terminals | timeouts), terminals, timeouts


@pytest.mark.sim
def test_one_ppo_run_serves_expert_medium_and_medium_replay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (expert,) = run_collect(config(tmp_path, "expert"), progress=False)
    assert "never reached expert success 110%" in capsys.readouterr().err
    report = verify_path(expert, expect_rows=130)
    assert not report.errors and not report.warnings, report
    ends, terminals, timeouts = episode_ends(expert)
    assert ends[-1] == 129 and timeouts[-1]  # the budget cut
    lengths = np.diff(np.concatenate(([-1], ends)))
    assert all(n == 50 for n, t in zip(lengths[:-1], terminals[ends[:-1]], strict=True) if not t)
    manifest = meta(expert)["policy"]
    assert manifest["threshold_reached"] is False and manifest["target_success"] == 1.1
    assert "clipped to [-1, 1]" in manifest["actions"]

    run = ppo_run_dir(config(tmp_path, "expert"), [Task.parse(PUSH)])
    checkpoint = (run / "checkpoint.pt").stat().st_mtime_ns
    (medium,) = run_collect(config(tmp_path, "medium"), progress=False)
    assert (run / "checkpoint.pt").stat().st_mtime_ns == checkpoint  # the run was reused
    manifest = meta(medium)["policy"]
    assert manifest["threshold_reached"] is True and manifest["epoch"] == 0
    assert Path(manifest["snapshot"]).name == "epoch_000000.pt"
    assert verify_path(medium, expect_rows=130).errors == []

    # medium-replay: the run's rows until medium was reached (epoch 0: 100 rows), all kept
    progress = json.loads((run / PROGRESS).read_text())["tasks"][PUSH]
    assert progress["targets"]["medium"]["epoch"] == 0 and progress["replay"]["rows"] == 100
    (replay,) = run_collect(config(tmp_path, "medium-replay"), progress=False)
    with h5py.File(replay) as f, h5py.File(replay_file(run, Task.parse(PUSH))) as source:
        assert len(f["rewards"]) == 100
        np.testing.assert_array_equal(f["observations"][:], source["observations"][:])
    assert meta(replay)["policy"]["subsampled"] is False
    # a smaller budget subsamples whole trajectories and cuts the last one with a timeout
    (cut,) = run_collect(
        config(tmp_path, "medium-replay", "transitions_per_task=70", data="data70"),
        progress=False,
    )
    assert verify_path(cut, expect_rows=70).errors == []
    ends, terminals, timeouts = episode_ends(cut)
    assert ends[-1] == 69 and timeouts[-1] and not terminals[-1]
    assert meta(cut)["policy"]["subsampled"] is True and meta(cut)["policy"]["rows_seen"] == 100


@pytest.mark.sim
def test_an_interrupted_ppo_run_resumes_without_duplicate_replay_rows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = config(tmp_path, "medium", "behaviour.success_targets.medium=1.1", task=PICK)
    tasks = resolve_tasks(cfg.tasks)
    save = PPORun._save
    calls = {"n": 0}

    def save_then_die(self: PPORun, agent: object) -> None:
        calls["n"] += 1
        if calls["n"] == 2:  # the replay of epoch 1 is on disk, its checkpoint is not
            raise KeyboardInterrupt
        save(self, agent)  # type: ignore[arg-type]

    monkeypatch.setattr(PPORun, "_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        PPORun(cfg, tasks).train(progress=False)
    monkeypatch.setattr(PPORun, "_save", save)
    run = PPORun(cfg, tasks)
    run.train(progress=False)
    assert run.epochs_done == 3 and run.finished
    with h5py.File(replay_file(run.dir, tasks[0])) as f:
        observations = f["observations"][:]
        timeouts = f["timeouts"][:].astype(bool)
    # 3 epochs × two 50-step episodes, each recorded once
    assert len(observations) == 300 and np.flatnonzero(timeouts).tolist() == list(
        range(49, 300, 50)
    )
    starts = observations[::50]
    assert len(np.unique(starts, axis=0)) == 6
    rows = json.loads((run.dir / PROGRESS).read_text())["tasks"][PICK]["replay"]["rows"]
    assert rows == 300


@pytest.mark.sim
def test_collecting_from_a_given_agent_and_refusals(tmp_path: Path) -> None:
    run_collect(config(tmp_path, "expert"), progress=False)
    run = ppo_run_dir(config(tmp_path, "expert"), [Task.parse(PUSH)])
    other = tmp_path / "elsewhere"
    (path,) = run_collect(
        config(tmp_path, "expert", f"behaviour.checkpoint={run}", f"paths.runs={other}", data="b"),
        progress=False,
    )
    assert not other.exists()  # nothing trained
    assert meta(path)["policy"]["snapshot"] == str(run / "snapshots" / "epoch_000002.pt")
    snapshot = run / "snapshots" / "epoch_000000.pt"
    (path,) = run_collect(
        config(tmp_path, "medium", f"behaviour.checkpoint={snapshot}", data="c"), progress=False
    )
    assert meta(path)["policy"]["threshold_reached"] is None
    with pytest.raises(BehaviourRunError, match="is not a PPO snapshot"):
        bad = config(tmp_path, "medium", f"behaviour.checkpoint={run / 'checkpoint.pt'}", data="g")
        run_collect(bad, progress=False)
    with pytest.raises(BehaviourRunError, match=r"other settings .*behaviour\.gamma"):
        run_collect(config(tmp_path, "expert", "behaviour.gamma=0.5", data="d"), progress=False)
    with pytest.raises(ConfigError, match=r"behaviour\.success_window=0 is out of range"):
        config(tmp_path, "expert", "behaviour.success_window=0", data="f")
    with pytest.raises(BehaviourRunError, match="not trained on IIWA_Box_None_Push"):
        run_collect(
            config(tmp_path, "expert", f"behaviour.checkpoint={run}", task=PICK.replace(
                "PickPlace", "Push"), data="e"),
            progress=False,
        )  # fmt: skip


def test_subsampling_keeps_whole_trajectories_and_exactly_the_budget() -> None:
    lengths = np.array([5, 3, 7, 2, 6])
    for seed in range(20):
        picks = subsample_episodes(lengths, 12, np.random.default_rng(seed))
        indices = [i for i, _ in picks]
        assert len(set(indices)) == len(indices)
        assert sum(keep for _, keep in picks) == 12
        assert all(keep == lengths[i] for i, keep in picks[:-1])  # only the last one is cut
        assert 0 < picks[-1][1] <= lengths[picks[-1][0]]
    assert subsample_episodes(lengths, 23, np.random.default_rng(0)) == [
        (0, 5), (1, 3), (2, 7), (3, 2), (4, 6)
    ]  # fmt: skip
    # uniform over trajectories: each is drawn first about equally often
    firsts = [subsample_episodes(lengths, 1, np.random.default_rng(s))[0][0] for s in range(2000)]
    assert np.allclose(np.bincount(firsts) / 2000, 0.2, atol=0.03)


def test_task_set_labels_do_not_depend_on_order() -> None:
    tasks = [Task.parse(PUSH), Task.parse(PICK)]
    assert task_set_label(tasks) == task_set_label(tasks[::-1])
    assert task_set_label(tasks).startswith("2tasks-")
    assert task_set_label(all_tasks()) == "all"


@pytest.mark.slow
@pytest.mark.sim
def test_the_smoke_preset_collects_verified_expert_data(tmp_path: Path) -> None:
    cfg = compose("collect", ["dataset=expert", "debug=smoke", f"data.root={tmp_path / 'data'}",
                              f"paths.runs={tmp_path / 'runs'}"])  # fmt: skip
    files = run_collect(cfg, progress=False)
    assert len(files) == 2
    for path in files:
        report = verify_path(path, expect_rows=2000)
        assert not report.errors and not report.warnings, report
        ends, terminals, _ = episode_ends(path)
        lengths = np.diff(np.concatenate(([-1], ends)))
        ended = terminals[ends[:-1]]
        assert all(n == 500 for n, t in zip(lengths[:-1], ended, strict=True) if not t)
        assert meta(path)["policy"]["threshold_reached"] is False


def _rank_pid(launcher: int, rank: int) -> int | None:
    """The pid of the torchrun worker of `rank` under the launcher process `launcher`."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            environ = (stat.parent / "environ").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile
        if ppid == launcher and f"RANK={rank}".encode() in environ:
            return int(stat.parent.name)
    return None


def _progress(run: Path) -> dict:
    try:
        return json.loads((run / PROGRESS).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


@pytest.mark.slow
@pytest.mark.sim
def test_a_two_rank_run_killed_with_kill_9_resumes_and_finishes(tmp_path: Path) -> None:
    tasks = ["IIWA_Box_None_PickPlace", "Kinova3_Box_None_PickPlace"]  # 50-step episodes
    overrides = [f"data.root={tmp_path / 'data'}", f"paths.runs={tmp_path / 'runs'}",
                 f"tasks=[{','.join(tasks)}]", *TINY, "behaviour.steps=2000",
                 "behaviour.success_targets.medium=1.1", "transitions_per_task=60",
                 "workers=1"]  # fmt: skip
    run = ppo_run_dir(config(tmp_path, "expert", *overrides), [Task.parse(t) for t in tasks])
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
               "-m", "compo_offline", "collect", "--dataset", "expert", *overrides]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    log = (tmp_path / "first.log").open("w")
    first = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 600
    while _progress(run).get("epochs_done", 0) < 3 and first.poll() is None:
        assert time.monotonic() < deadline, (tmp_path / "first.log").read_text()[-3000:]
        time.sleep(0.05)
    rank_1 = _rank_pid(first.pid, 1)
    assert rank_1 is not None, (tmp_path / "first.log").read_text()[-3000:]
    os.kill(rank_1, signal.SIGKILL)
    assert first.wait(timeout=300) != 0  # torchrun stops rank 0 and fails
    killed_at = _progress(run)
    assert not killed_at["finished"], "the run ended before it was killed"

    again = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    progress = _progress(run)
    assert progress["finished"] and progress["epochs_done"] == 20 > killed_at["epochs_done"]
    assert progress["world_size"] == 2
    for name in tasks:  # 20 epochs x 50 rows of each task, every episode recorded once
        assert progress["tasks"][name]["replay"]["rows"] == 1000
        with h5py.File(replay_file(run, Task.parse(name))) as f:
            observations, timeouts = f["observations"][:], f["timeouts"][:].astype(bool)
        assert len(observations) == 1000
        assert np.flatnonzero(timeouts).tolist() == list(range(49, 1000, 50))
        assert len(np.unique(observations[::50], axis=0)) == 20
        data = task_dir(tmp_path / "data", "expert", Task.parse(name)) / "data.hdf5"
        assert verify_path(data, expect_rows=60).errors == []  # collected by its rank
    epochs = [int(line.split(",")[0]) for line in (run / "metrics.csv").read_text().split()[1:]]
    assert epochs == list(range(20))
