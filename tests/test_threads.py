"""Torch thread defaults: the usable CPUs, OMP_NUM_THREADS, the wait policy torch loads with, the
explicit overrides of training, PPO and SAC, and the refusal of bad counts."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from compo_offline.behaviour.ppo_run import PPORun
from compo_offline.cli import app
from compo_offline.collect import resolve_tasks, run_collect
from compo_offline.config import ConfigError, compose
from compo_offline.threads import configure_openmp, default_threads, usable_cpus, use_threads
from compo_offline.train import run_train

REPO = Path(__file__).resolve().parent.parent
affinity = pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity"), reason="needs os.sched_setaffinity (Linux)"
)


@pytest.fixture(autouse=True)
def torch_threads() -> Iterator[None]:
    """The tests change torch's thread count of this process: put it back."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def python(code: str, env: dict[str, str], cpus: set[int] | None = None) -> str:
    """Run `code` in a fresh interpreter (on `cpus` only, if given); its stdout and stderr."""
    preexec = (lambda: os.sched_setaffinity(0, cpus)) if cpus is not None else None
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**env, "PYTHONPATH": str(REPO)},
        preexec_fn=preexec,
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout + out.stderr


def clean_env(**extra: str) -> dict[str, str]:
    """This environment without the OpenMP variables a test sets itself."""
    ours = ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "GOMP_SPINCOUNT")
    env = {k: v for k, v in os.environ.items() if k not in ours}
    return {**env, **extra}


@affinity
def test_the_default_is_one_thread_per_cpu_of_the_affinity_mask() -> None:
    assert usable_cpus() == len(os.sched_getaffinity(0))
    code = (
        "from compo_offline.threads import default_threads, usable_cpus, use_threads\n"
        "import torch\n"
        "print(usable_cpus(), default_threads(), use_threads(None), torch.get_num_threads())"
    )
    first = min(os.sched_getaffinity(0))
    assert python(code, clean_env(), cpus={first}).split() == ["1", "1", "1", "1"]


def test_a_users_omp_num_threads_is_the_default() -> None:
    assert default_threads({"OMP_NUM_THREADS": "3"}) == 3
    for ignored in ("", "0", "-1", "two"):
        assert default_threads({"OMP_NUM_THREADS": ignored}) == usable_cpus()
    assert default_threads({}) == usable_cpus()


def test_the_wait_policy_is_passive_unless_the_user_chose_one() -> None:
    env: dict[str, str] = {}
    configure_openmp(env)
    assert env == {"OMP_WAIT_POLICY": "PASSIVE"}
    mine = {"OMP_WAIT_POLICY": "ACTIVE"}
    configure_openmp(mine)
    assert mine == {"OMP_WAIT_POLICY": "ACTIVE"}


@pytest.mark.parametrize(
    ("code", "user_policy", "libgomp_reads"),
    [
        ("import compo_offline, torch", None, ["GOMP_SPINCOUNT = '0'"]),
        ("import compo_offline.cli, torch", None, ["GOMP_SPINCOUNT = '0'"]),
        ("import compo_offline, torch", "ACTIVE", ["OMP_WAIT_POLICY = 'ACTIVE'"]),
        # torch first: libgomp has read the environment before compo_offline sets it
        ("import torch, compo_offline", None, ["GOMP_SPINCOUNT = '300000'"]),
    ],
)
def test_torch_loads_with_the_wait_policy(
    code: str, user_policy: str | None, libgomp_reads: list[str]
) -> None:
    env = clean_env(OMP_DISPLAY_ENV="VERBOSE")  # libgomp prints what it read when it loads
    if user_policy is not None:
        env["OMP_WAIT_POLICY"] = user_policy
    shown = python(code, env)
    if "GOMP_SPINCOUNT" not in shown:
        pytest.skip("torch is not built with GNU OpenMP")
    for line in libgomp_reads:
        assert line in shown


def test_train_runs_on_its_threads_override_else_the_default(
    data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    def train(runs: Path, *extra: str) -> int:
        torch.set_num_threads(5)  # neither the default nor the override
        run_train(
            compose("train", [f"data.root={data_root}", f"paths.runs={runs}",
                              f"split={split_file}", "algo=bc", "train.steps=2",
                              "train.batch_per_task=8", *extra]),
            progress=False,
        )  # fmt: skip
        return torch.get_num_threads()

    assert train(tmp_path / "one", "train.threads=1") == 1
    assert train(tmp_path / "default") == default_threads()


@pytest.mark.sim
def test_the_ppo_update_runs_on_behaviour_threads(tmp_path: Path) -> None:
    from tests.test_collect_ppo import TINY

    torch.set_num_threads(5)
    cfg = compose("collect", ["dataset=expert", f"paths.runs={tmp_path}", *TINY,
                              "behaviour.steps=100", "behaviour.threads=2"])  # fmt: skip
    PPORun(cfg, resolve_tasks(["Jaco_Box_None_Push"])).train(progress=False)
    assert torch.get_num_threads() == 2


@pytest.mark.sim
@pytest.mark.parametrize(("extra", "threads"), [([], 1), (["behaviour.threads=2"], 2)])
def test_sac_collection_runs_one_thread_unless_told(
    tmp_path: Path, extra: list[str], threads: int
) -> None:
    from tests.test_collect import TINY

    torch.set_num_threads(5)
    no_updates = "behaviour.update_after=1000"  # the count is set before any; keep it quick
    cfg = compose("collect", ["dataset=warmstart", f"data.root={tmp_path}",
                              "tasks=[Jaco_Box_None_Push]", *TINY, no_updates, *extra])  # fmt: skip
    run_collect(cfg, progress=False)
    assert torch.get_num_threads() == threads


def test_use_threads_sets_torch_and_refuses_zero() -> None:
    assert use_threads(1) == 1 and torch.get_num_threads() == 1
    with pytest.raises(ValueError, match="threads must be >= 1, got 0"):
        use_threads(0)


def test_a_ppo_run_is_reused_whatever_its_threads(tmp_path: Path) -> None:
    tasks = resolve_tasks(["Jaco_Box_None_Push"])
    first = PPORun(compose("collect", ["dataset=expert", f"paths.runs={tmp_path}"]), tasks)
    again = compose("collect", ["dataset=expert", f"paths.runs={tmp_path}", "behaviour.threads=1"])
    assert PPORun(again, tasks).dir == first.dir


@pytest.mark.parametrize(
    ("command", "override"),
    [
        ("train", "train.threads=0"),
        ("train", "train.threads=-2"),
        ("collect", "behaviour.threads=0"),
        ("collect", "behaviour=sac behaviour.threads=-1"),
    ],
)
def test_bad_thread_counts_are_refused_in_one_line(command: str, override: str) -> None:
    *rest, threads = override.split()
    with pytest.raises(ConfigError) as err:
        compose(command, [*rest, threads])
    assert str(err.value) == f"{threads} is out of range; valid: null or >= 1"


def test_the_cli_refuses_zero_threads(runner: CliRunner) -> None:
    result = runner.invoke(app, ["train", "train.threads=0"])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        "error: train.threads=0 is out of range; valid: null or >= 1"
    ]
