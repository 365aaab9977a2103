"""Workers die with their parent: env pools and the collection pool, killed by SIGKILL or SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from compo_offline import procs
from compo_offline.data import DatasetWriter
from compo_offline.data.format import DatasetError
from tests.data.synthetic_data import CONFIG, POLICY, episode
from tests.envs.test_vector import TASKS

REPO = Path(__file__).resolve().parent.parent

# A parent whose two env workers are busy (FakeEnv sleeps 30 s in its first step).
_ENV_PARENT = f"""
from compo_offline.envs.vector import VectorEnv
from tests.envs.test_vector import FakeEnv
import numpy as np
vec = VectorEnv({TASKS[:2]!r}, num_workers=2, env_fn=FakeEnv,
                env_kwargs={{"fault": ({TASKS[0]!r}, "sleep", 1)}})
print(*[r["pid"] for r in vec.memory_per_worker()], flush=True)
vec.reset(seed=0)
vec.step(np.zeros((2, 8)))
"""

# A parent collecting two tasks in two worker processes that are busy for a minute.
_COLLECT_PARENT = """
import sys
from compo_offline.collect import _collect_in_processes
from tests.test_procs import busy_job
_collect_in_processes(2, [(busy_job, (sys.argv[1], k)) for k in range(2)], False)
"""


def busy_job(folder: str, k: int, progress: bool = False) -> None:
    """A collection job that writes its pid and stays busy."""
    Path(folder, f"{k}.pid").write_text(str(os.getpid()))
    time.sleep(60)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie has exited (in a container nobody may reap it)


def _start(code: str, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)  # fmt: skip


def _kill_and_wait_for(parent: subprocess.Popen[str], sig: int, workers: list[int]) -> float:
    """Seconds until every worker is gone after the parent got `sig` (fails after 10 s)."""
    assert all(_alive(pid) for pid in workers)
    parent.send_signal(sig)
    parent.wait(10)
    start = time.monotonic()
    while any(_alive(pid) for pid in workers):
        if time.monotonic() - start > 10:
            for pid in workers:
                if _alive(pid):
                    os.kill(pid, signal.SIGKILL)
            pytest.fail(f"workers outlived their parent by more than 10 s ({signal.Signals(sig)})")
        time.sleep(0.05)
    return time.monotonic() - start


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_env_workers_die_with_their_parent(sig: int) -> None:
    parent = _start(_ENV_PARENT)
    assert parent.stdout is not None
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert len(workers) == 2
    time.sleep(0.5)  # the workers are in their step
    assert _kill_and_wait_for(parent, sig, workers) < 3


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_collection_workers_die_with_their_parent(tmp_path: Path, sig: int) -> None:
    parent = _start(_COLLECT_PARENT, str(tmp_path))
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("*.pid"))) < 2:
        assert time.monotonic() < deadline and parent.poll() is None, "the workers did not start"
        time.sleep(0.05)
    time.sleep(0.1)
    workers = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
    assert _kill_and_wait_for(parent, sig, workers) < 3


def test_a_worker_whose_parent_died_commits_no_data(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writer = DatasetWriter(tmp_path, "expert", TASKS[0], policy=POLICY, config=CONFIG)
    writer.add_episode(**episode(writer.task, seed=1))
    monkeypatch.setattr(procs, "_parent", os.getppid() + 1_000_000)  # not our parent any more
    with pytest.raises(DatasetError, match="was stopped; not committed"):
        writer.finish()
    assert not writer.path.exists()


def killed_job(cfg: object, task: str, seed: int, progress: bool = False) -> None:
    """A collection job whose process is killed (as by the OOM killer)."""
    os.kill(os.getpid(), signal.SIGKILL)


def refused_job(cfg: object, task: str, seed: int, progress: bool = False) -> None:
    """A collection job that fails with a user error."""
    raise DatasetError(f"{task}: no such thing")


def test_a_dead_collection_worker_is_one_line_naming_its_task_and_signal() -> None:
    from compo_offline.collect import WorkerDied, _collect_in_processes

    start = time.monotonic()
    with pytest.raises(WorkerDied) as err:
        _collect_in_processes(2, [(killed_job, (None, TASKS[1], 0))], progress=False)
    assert time.monotonic() - start < 30
    message = str(err.value)
    assert f"the worker collecting {TASKS[1]} (pid " in message
    assert "died: killed by SIGKILL" in message and "\n" not in message
    with pytest.raises(DatasetError, match=f"^{TASKS[0]}: no such thing$"):
        _collect_in_processes(2, [(refused_job, (None, TASKS[0], 0))], progress=False)


def test_the_cli_prints_a_dead_env_worker_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    import typer

    from compo_offline.cli import _user_errors
    from compo_offline.envs.vector import WorkerError

    @_user_errors
    def evaluate() -> None:
        raise WorkerError(f"worker 1 (pid 7, tasks {TASKS[0]}) died: killed by SIGKILL", [])

    with pytest.raises(typer.Exit) as exit_:
        evaluate()
    assert exit_.value.exit_code == 1
    assert (
        capsys.readouterr().err
        == f"error: worker 1 (pid 7, tasks {TASKS[0]}) died: killed by SIGKILL\n"
    )


def unpicklable_job(cfg: object, task: str, seed: int, progress: bool = False) -> None:
    """A collection job failing with a user error whose __init__ takes other arguments."""
    from compo_offline.data.format import Problem
    from compo_offline.data.reader import FileProblem

    raise FileProblem(Problem(Path(task), "broken"))


def test_a_user_error_that_cannot_be_pickled_still_arrives_as_one_line() -> None:
    from compo_offline.collect import _collect_in_processes
    from compo_offline.errors import UserError

    with pytest.raises(UserError, match=f"^{TASKS[0]}: broken$"):
        _collect_in_processes(1, [(unpicklable_job, (None, TASKS[0], 0))], progress=False)
