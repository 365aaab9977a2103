"""`compo train` end to end on tiny synthetic data: run directory, resume, refusals, policies."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from compo_offline.cli import app
from compo_offline.config import compose
from compo_offline.resources import published_splits_dir
from compo_offline.runs import load_policy, run_dir
from compo_offline.splits import check_split_file
from compo_offline.tasks import Task, all_tasks
from compo_offline.train import TrainingError, resolve_split, run_train

ALL_TASKS = set(all_tasks())


def config(data_root: Path, runs: Path, split_file: Path, *extra: str):
    return compose("train", [f"data.root={data_root}", f"paths.runs={runs}", f"split={split_file}",
                             "train.batch_per_task=16", "train.log_every=5", "train.checkpoint_every=10", *extra])  # fmt: skip


def test_a_run_writes_its_directory_and_a_loadable_policy(
    data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    cfg = config(data_root, tmp_path, split_file, "algo=cp_iql", "train.steps=12")
    result = run_train(cfg, progress=False)
    assert result.run_dir == tmp_path / "expert" / "custom-three" / "cp_iql" / "seed_0"
    assert result.steps == 12
    files = {p.name for p in result.run_dir.iterdir()}
    assert {
        "config.yaml",
        "split.json",
        "meta.json",
        "metrics.csv",
        "checkpoint.pt",
        "policy.pt",
    } <= files
    with (result.run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [5, 10, 12]
    assert set(rows[0]) == {"step", "critic_loss", "value_loss", "actor_loss", "updates_per_s"}
    meta = json.loads((result.run_dir / "meta.json").read_text())
    assert "torch" in meta["versions"] and "git_commit" in meta
    import compo_offline

    assert compo_offline.load_policy is load_policy
    policy = load_policy(result.run_dir)
    obs = torch.randn(4, 93).numpy()
    obs[:, 45:61] = 0
    obs[:, [45, 49, 53, 57]] = 1
    actions = policy.act(obs)
    assert actions.shape == (4, 8) and abs(actions).max() <= 1
    assert policy.act(obs[0]).shape == (8,)


def _agent_state(directory: Path) -> dict:
    return torch.load(directory / "checkpoint.pt", weights_only=True)["agent"]


@pytest.mark.parametrize("algo", ["bc", "iql"])
def test_resume_equals_one_run_bit_for_bit(
    data_root: Path, split_file: Path, tmp_path: Path, algo: str
) -> None:
    once = run_train(
        config(data_root, tmp_path / "once", split_file, f"algo={algo}", "train.steps=20"),
        progress=False,
    )
    first = config(data_root, tmp_path / "twice", split_file, f"algo={algo}", "train.steps=10")
    run_train(first, progress=False)
    second = run_train(
        config(data_root, tmp_path / "twice", split_file, f"algo={algo}", "train.steps=20"),
        resume=True,
        progress=False,
    )
    a, b = _agent_state(once.run_dir), _agent_state(second.run_dir)

    def flat(state, prefix=""):
        for key, value in state.items():
            if isinstance(value, dict):
                yield from flat(value, f"{prefix}{key}.")
            elif isinstance(value, torch.Tensor):
                yield f"{prefix}{key}", value

    pairs = dict(flat(b))
    for key, value in flat(a):
        assert torch.equal(value, pairs[key]), key
    with (second.run_dir / "metrics.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [5, 10, 15, 20]


def test_refusals(data_root: Path, split_file: Path, tmp_path: Path) -> None:
    cfg = config(data_root, tmp_path, split_file, "train.steps=5")
    run_train(cfg, progress=False)
    with pytest.raises(TrainingError, match="holds a finished run; pass --resume"):
        run_train(cfg, progress=False)
    changed = config(data_root, tmp_path, split_file, "train.steps=5", "algo.learning_rate=0.01")
    with pytest.raises(TrainingError, match=r"config differs in algo\.learning_rate"):
        run_train(changed, resume=True, progress=False)
    empty = tmp_path / "empty"
    missing = compose("train", [f"data.root={empty}", f"paths.runs={tmp_path}", "train.steps=5"])
    with pytest.raises(TrainingError) as refused:
        run_train(missing, progress=False)
    message = str(refused.value)
    assert "\n" not in message and len(message) - len(str(empty)) <= 260, message
    assert message.startswith(f"224 of 224 train tasks have no expert data under {empty} (")
    listed = message.partition(f"{empty} (")[2].partition("); ")[0].split(", ")
    assert [Task.parse(name) in ALL_TASKS for name in listed[:3]] == [True] * 3
    assert listed[3:] == ["..."] and "; run `compo collect --dataset expert`, or" in message
    assert message.endswith("or extract the published archives there, or set data.root=")


def test_run_directory_names() -> None:
    cfg = compose("train", ["algo=cp_bc", "sampling=restricted", "element=IIWA", "seed=2"])
    assert run_dir(cfg) == Path("runs/expert/restricted-IIWA/cp_bc/seed_2")
    cfg = compose("train", ["dataset=medium-replay", "seed=1", "split_seed=4"])
    assert run_dir(cfg) == Path("runs/medium-replay/uniform/bc/seed_1-split_4")
    cfg = compose("train", ["split=published:holdout/IIWA/2"])
    assert run_dir(cfg) == Path("runs/expert/published-holdout-IIWA-2/bc/seed_0")


def test_published_split_source_trains_on_the_papers_list() -> None:
    cfg = compose("train", ["split=published:compositional/3"])
    expected = check_split_file(published_splits_dir() / "compositional/split_3.json").split
    assert resolve_split(cfg) == expected


def test_cli_train(data_root: Path, split_file: Path, tmp_path: Path) -> None:
    args = ["train", f"data.root={data_root}", f"paths.runs={tmp_path}", f"split={split_file}",
            "train.steps=4", "train.batch_per_task=8", "--algo", "bc"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "custom-three/bc/seed_0" in result.output
    assert "row/s, task 2/2]" in result.stderr  # the loading bar, before the updates' bar
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "pass --resume" in again.output


def test_divergence_stops_with_the_step_and_loss_named(
    data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    cfg = config(
        data_root,
        tmp_path,
        split_file,
        "algo=iql",
        "train.steps=30",
        "algo.critic_learning_rate=1e30",
    )
    with pytest.raises(
        TrainingError, match=r"training diverged at step \d+: .*(nan|inf).*last good checkpoint"
    ):
        run_train(cfg, progress=False)


@pytest.mark.sim
def test_eval_every_logs_online_return_and_success(
    data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    cfg = config(data_root, tmp_path, split_file, "train.steps=10", "train.eval_every=10", "train.eval_tasks=2",
                 "env.horizon=5")  # fmt: skip
    result = run_train(cfg, progress=False)
    with (result.run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["eval_return"] == ""  # step 5: no evaluation
    last = rows[-1]
    assert 0.0 <= float(last["eval_return"]) <= 5.0 and float(last["eval_success"]) in (
        0.0,
        0.5,
        1.0,
    )


# Trains in a child process; the 8th update sends the process a signal after its batch is drawn.
_SIGNAL_CHILD = """
import os, signal, sys
from compo_offline.algos.iql import IQL
from compo_offline.config import compose
from compo_offline.train import run_train

update, calls = IQL.update, [0]
def signalled(self, batch):
    calls[0] += 1
    if calls[0] == 8:
        os.kill(os.getpid(), getattr(signal, sys.argv[1]))
    return update(self, batch)
IQL.update = signalled
try:
    run_train(compose("train", sys.argv[2:]), progress=False)
except KeyboardInterrupt as stopped:
    sys.exit(f"stopped: {stopped}")
"""


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_a_signal_saves_the_whole_update_and_resumes_bit_for_bit(
    data_root: Path, split_file: Path, tmp_path: Path, name: str
) -> None:
    import os
    import subprocess
    import sys

    common = ["algo=iql", "train.steps=20"]
    once = run_train(config(data_root, tmp_path / "once", split_file, *common), progress=False)
    cfg = config(data_root, tmp_path / "stopped", split_file, *common)
    overrides = [f"data.root={data_root}", f"paths.runs={tmp_path / 'stopped'}",
                 f"split={split_file}", "train.batch_per_task=16", "train.log_every=5",
                 "train.checkpoint_every=10", *common]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    child = subprocess.run(
        [sys.executable, "-c", _SIGNAL_CHILD, name, *overrides],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )  # fmt: skip
    assert child.returncode == 1, child.stderr
    assert torch.load(run_dir(cfg) / "checkpoint.pt", weights_only=True)["step"] == 8
    assert f"stopped: {name}: stopped after update 8" in child.stderr
    resumed = run_train(cfg, resume=True, progress=False)
    a, b = _agent_state(once.run_dir), _agent_state(resumed.run_dir)
    assert a.keys() == b.keys()
    for key in a:
        for tensor_key, value in _tensors(a[key]):
            assert torch.equal(value, dict(_tensors(b[key]))[tensor_key]), (key, tensor_key)
    losses = [{k: v for k, v in r.items() if k != "updates_per_s"} for r in _metrics(once.run_dir)]
    assert losses == [
        {k: v for k, v in r.items() if k != "updates_per_s"} for r in _metrics(resumed.run_dir)
    ]


def _tensors(state: object, prefix: str = ""):
    if isinstance(state, dict):
        for key, value in state.items():
            yield from _tensors(value, f"{prefix}{key}.")
    elif isinstance(state, torch.Tensor):
        yield prefix, state


def _metrics(directory: Path) -> list[dict[str, str]]:
    with (directory / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_a_split_file_with_expert_tasks_trains_on_the_compositional_mix(
    data_root: Path, tmp_path: Path
) -> None:
    from tests.data.synthetic_data import RUN_TASKS, write_task

    # the expert task has only expert data, the other train task only warmstart data
    write_task(data_root, "warmstart", RUN_TASKS[1], count=4, first_seed=50)
    path = tmp_path / "published.json"
    train, test = [t.to_list() for t in RUN_TASKS[:2]], [RUN_TASKS[2].to_list()]
    path.write_text(json.dumps({"train": train, "test": test, "expert": train[:1]}))
    cfg = config(data_root, tmp_path, path, "dataset=warmstart", "sampling=compositional",
                 "train.steps=3")  # fmt: skip
    result = run_train(cfg, progress=False)
    assert result.steps == 3
    saved = json.loads((result.run_dir / "split.json").read_text())
    assert saved["expert"] == train[:1]


def test_a_second_process_on_a_run_directory_is_refused(
    data_root: Path, split_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    from compo_offline.algos.bc import BC
    from compo_offline.errors import UserError

    cfg = config(data_root, tmp_path, split_file, "train.steps=4", "train.checkpoint_every=1")
    update, calls, refused = BC.update, [0], []

    def with_a_second_writer(self, batch):
        calls[0] += 1
        if calls[0] == 2:  # after the first checkpoint, a second process resumes the same run
            with pytest.raises(UserError) as err:
                run_train(cfg, resume=True, progress=False)
            refused.append(str(err.value))
        return update(self, batch)

    monkeypatch.setattr(BC, "update", with_a_second_writer)
    run_train(cfg, progress=False)
    assert refused and f"is in use by another compo process (pid {os.getpid()})" in refused[0]


@pytest.mark.parametrize("resume", [False, True])
def test_a_run_killed_before_its_first_checkpoint_starts_over(
    data_root: Path, split_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, resume: bool
) -> None:
    from compo_offline.algos.bc import BC

    update, calls = BC.update, [0]

    def killed(self, batch):
        calls[0] += 1
        if calls[0] == 7:  # after metrics rows, before the first checkpoint (step 10)
            raise SystemExit(137)
        return update(self, batch)

    cfg = config(data_root, tmp_path, split_file, "train.steps=12")
    monkeypatch.setattr(BC, "update", killed)
    with pytest.raises(SystemExit):
        run_train(cfg, progress=False)
    assert (run_dir(cfg) / "config.yaml").exists() and not (run_dir(cfg) / "checkpoint.pt").exists()
    monkeypatch.setattr(BC, "update", update)
    assert run_train(cfg, resume=resume, progress=False).steps == 12
    with (run_dir(cfg) / "metrics.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [5, 10, 12]
    with pytest.raises(TrainingError, match="holds a finished run"):
        run_train(cfg, progress=False)


def test_resume_of_a_run_that_never_started_says_how(
    data_root: Path, split_file: Path, tmp_path: Path
) -> None:
    cfg = config(data_root, tmp_path, split_file, "train.steps=4")
    with pytest.raises(TrainingError, match="holds no run; train without --resume"):
        run_train(cfg, resume=True, progress=False)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("train.batch_per_task=100000000", r"train.batch_per_task=100000000: a batch of 200,000,000 rows needs about [\d.]+ GiB"),
        ("train.cache_dir=/proc/nope", "cannot write the cache folder (cache_dir) /proc/nope: "),
        ("device=cuda:7", "device=cuda:7: torch .* sees \\d+ CUDA device\\(s\\); valid here: auto, cpu"),
    ],
)  # fmt: skip
def test_impossible_resources_are_one_line_before_anything_is_written(
    data_root: Path, split_file: Path, tmp_path: Path, override: str, message: str
) -> None:
    from compo_offline.errors import UserError

    cfg = config(data_root, tmp_path, split_file, "train.steps=2", override)
    with pytest.raises(UserError) as err:
        run_train(cfg, progress=False)
    assert re.search(message, str(err.value)) or message in str(err.value), err.value
    assert "\n" not in str(err.value)
    if "cache_dir" not in override:
        assert not (run_dir(cfg) / "config.yaml").exists()
