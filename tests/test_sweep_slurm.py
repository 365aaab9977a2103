"""Sweeps on Slurm: the watcher's pieces here, and real jobs on a one-node Slurm (`-m slurm`).

The `slurm` tests start munged, slurmctld and slurmd on this host with scripts/slurm_local.sh
(`make test-slurm` installs slurm-wlm and munge first) and stop them after; they skip where
slurmctld cannot start.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from compo_offline.errors import UserError
from compo_offline.sweep import _pending_notice_s, _slurm_watcher_class, pending_notices
from tests.data.synthetic_data import RUN_TASKS

REPO = Path(__file__).resolve().parent.parent
# small enough for any node: the slurm preset's 8 CPUs and 32 GB would wait on a small host
FITS = ["hydra/launcher=slurm", "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=1",
        "hydra.launcher.timeout_min=10"]  # fmt: skip


def test_pending_jobs_are_named_once_past_the_threshold() -> None:
    since: dict[str, float] = {}
    queue = "7_0|PENDING|PartitionConfig\n7_1|RUNNING|None\n"
    assert pending_notices(queue, since, now=100.0, after_s=60) == []
    assert pending_notices(queue, since, now=150.0, after_s=60) == []
    (line,) = pending_notices(queue, since, now=161.0, after_s=60)
    assert line.startswith("Slurm job 7_0 is still PENDING after 61 s, reason: PartitionConfig.")
    assert "hydra.launcher.cpus_per_task / mem_gb / gpus_per_node" in line
    assert pending_notices(queue, since, now=500.0, after_s=60) == []  # named once
    assert pending_notices("7_0|RUNNING|None\n", since, now=501.0, after_s=60) == []
    assert since == {}


def test_without_accounting_sacct_is_reported_once_and_not_polled(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
) -> None:
    calls = tmp_path / "calls"
    fake = tmp_path / "bin" / "sacct"
    fake.parent.mkdir()
    fake.write_text(
        f"#!/bin/sh\necho x >> {calls}\necho 'accounting storage is disabled' >&2\nexit 1\n"
    )
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}{os.pathsep}{os.environ['PATH']}")
    watcher = _slurm_watcher_class()(delay_s=600)
    watcher.register_job("12_0")
    for _ in range(3):
        watcher.update()
    assert capfd.readouterr().err == (  # once, and sacct's own stderr not at all
        "warning: sacct fails (accounting storage is disabled): job states come from the jobs' "
        "files\n"
    )
    assert calls.read_text() == "x\n"  # the probe only
    assert watcher.submitted == ["12_0"] and watcher.get_state("12_0") == "UNKNOWN"


def test_without_sacct_at_all_the_watcher_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))  # no Slurm clients
    _slurm_watcher_class()(delay_s=600).update()
    assert capfd.readouterr().err.startswith("warning: sacct fails (sacct: No such file")


@pytest.mark.parametrize("value", ["soon", "0", "-5"])
def test_a_bad_pending_threshold_is_one_line(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv("COMPO_PENDING_NOTICE_S", value)
    with pytest.raises(UserError, match=f"COMPO_PENDING_NOTICE_S='{value}': give a number"):
        _pending_notice_s()


# --- a real one-node Slurm ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def slurm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """The environment of a started one-node Slurm (SLURM_CONF); the daemons stop after."""
    state = tmp_path_factory.mktemp("slurm")
    script = str(REPO / "scripts" / "slurm_local.sh")
    try:
        started = subprocess.run([script, "start", str(state)], capture_output=True, text=True,
                                 timeout=120, check=False)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"slurmctld cannot start here: {err}")
    if started.returncode != 0:
        pytest.skip(f"slurmctld cannot start here: {started.stderr.strip()}")
    conf = started.stdout.strip().splitlines()[-1].removeprefix("SLURM_CONF=")
    try:
        yield {**os.environ, "SLURM_CONF": conf, "PYTHONPATH": str(REPO)}
    finally:
        subprocess.run([script, "stop", str(state)], check=False)


def compo(env: dict[str, str], cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "compo_offline", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600, check=False)  # fmt: skip


@pytest.mark.slurm
def test_a_two_job_training_sweep_runs_on_slurm(
    slurm: dict[str, str], data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    runs = tmp_path / "runs"
    result = compo(slurm, tmp_path, "train", "-m", "seed=0,1", f"data.root={data_root}",
                   f"split={split_file}", f"paths.runs={runs}", "device=cpu", "train.steps=3",
                   "train.batch_per_task=4", *FITS)  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 of 2 jobs ok" in result.stdout
    for seed in (0, 1):
        assert (runs / "expert" / "custom-three" / "bc" / f"seed_{seed}" / "policy.pt").is_file()
    assert result.stderr.count("sacct fails") == 1, result.stderr  # no accounting here
    assert "Bypassing sacct error" not in result.stderr


@pytest.mark.slurm
def test_a_sharded_collection_runs_on_slurm(slurm: dict[str, str], tmp_path: Path) -> None:
    tasks = ",".join(t.name for t in RUN_TASKS[:2])
    result = compo(slurm, tmp_path, "collect", "-m", "dataset=warmstart", f"tasks=[{tasks}]",
                   "transitions_per_task=100", "env.horizon=50", "shards=2", "shard=range(0,2)",
                   f"data.root={tmp_path / 'data'}", f"paths.runs={tmp_path / 'runs'}", *FITS)  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 of 2 jobs ok" in result.stdout
    for task in RUN_TASKS[:2]:
        assert (tmp_path / "data" / "warmstart" / task.name / "data.hdf5").is_file()


@pytest.mark.slurm
def test_a_job_slurm_refuses_is_one_line(
    slurm: dict[str, str], data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    result = compo(
        slurm,
        tmp_path,
        "train",
        "-m",
        "seed=0",
        f"data.root={data_root}",
        f"split={split_file}",
        f"paths.runs={tmp_path}",
        *FITS,
        "hydra.launcher.mem_gb=100000",
    )  # fmt: skip  (more memory than the node)
    assert result.returncode == 2
    assert result.stderr.splitlines()[-1].startswith("error: Slurm refused the jobs: sbatch: ")
    assert "Traceback" not in result.stderr


@pytest.mark.slurm
def test_a_job_that_cannot_start_is_named_and_ctrl_c_cancels_it(
    slurm: dict[str, str], data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    """More CPUs than the node has: Slurm queues the job, and it would wait forever."""
    args = [sys.executable, "-m", "compo_offline", "train", "-m", "seed=0",
            f"data.root={data_root}", f"split={split_file}", f"paths.runs={tmp_path}",
            *FITS, f"hydra.launcher.cpus_per_task={2 * (os.cpu_count() or 1)}"]  # fmt: skip
    env = {**slurm, "COMPO_PENDING_NOTICE_S": "3"}
    sweep = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert sweep.stderr is not None
    try:
        seen = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = sweep.stderr.readline()
            seen.append(line)
            if "is still PENDING" in line or not line:
                break
        assert "is still PENDING after" in seen[-1] and "reason: " in seen[-1], "".join(seen)
        sweep.send_signal(signal.SIGINT)
        rest = sweep.communicate(timeout=60)[1]
    finally:
        sweep.kill()  # no-op once it ended; a failed assertion must not leave it polling
    assert "cancelled Slurm jobs" in rest, rest
    queue = subprocess.run(["squeue", "-h"], env=slurm, capture_output=True, text=True, check=True)
    assert queue.stdout.strip() == ""
