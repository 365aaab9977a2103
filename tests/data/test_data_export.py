"""`compo data info` and `compo data export` (npz and Minari), through the CLI and directly."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from synthetic_data import concat, episodes, write_task
from typer.testing import CliRunner

from compo_offline.cli import app, parse_task_selection
from compo_offline.data import load_tasks, run_data_info
from compo_offline.data.format import EpisodeStats, episode_ends
from compo_offline.tasks import Task

TASKS = [Task.parse(n) for n in ("IIWA_Box_None_Push", "Kinova3_Plate_ObjectDoor_PickPlace")]


@pytest.fixture
def root(tmp_path: Path) -> Path:
    write_task(tmp_path, "expert", TASKS[0], 4)
    write_task(tmp_path, "expert", TASKS[1], 6, first_seed=20)
    write_task(tmp_path, "warmstart", TASKS[1], 3, first_seed=40)
    return tmp_path


def _stats(count: int, first_seed: int) -> EpisodeStats:
    rows = concat(episodes(TASKS[0], count, first_seed))
    ends = episode_ends(rows["terminals"], rows["timeouts"])
    return EpisodeStats.of(rows["rewards"], ends, rows["successes"])


def test_info_per_dataset_and_task(root: Path, runner: CliRunner) -> None:
    expert, warmstart = run_data_info(root)
    assert (expert.dataset, warmstart.dataset) == ("expert", "warmstart")
    assert [t.name for t in expert.tasks] == [t.name for t in TASKS]
    assert expert.tasks[0].stats == _stats(4, 0)
    assert expert.stats == _stats(4, 0) + _stats(6, 20)
    assert expert.rows == sum(
        len(concat(episodes(TASKS[0], n, s))["rewards"]) for n, s in ((4, 0), (6, 20))
    )
    result = runner.invoke(app, ["data", "info", str(root), "--tasks"])
    assert result.exit_code == 0, result.output
    s = _stats(3, 40)
    rows = len(concat(episodes(TASKS[0], 3, 40))["rewards"])
    assert result.output.splitlines()[-1] == (
        f"  {TASKS[1].name:<36} {'':>5} {rows:>13,} {3:>9,} {s.success_rate:>8.1%}  "
        f"{s.return_mean:.2f} ± {s.return_std:.2f} [{s.return_min:.2f}, {s.return_max:.2f}]"
    )
    assert [line.split()[0] for line in result.output.splitlines()] == [
        "dataset", "expert", TASKS[0].name, TASKS[1].name, "warmstart", TASKS[1].name,
    ]  # fmt: skip
    one_file = root / "expert" / TASKS[0].name / "data.hdf5"
    result = runner.invoke(app, ["data", "info", str(one_file)])
    assert result.output.splitlines()[1].split()[:4] == [
        "expert",
        "1",
        f"{expert.tasks[0].rows:,}",
        "4",
    ]


def test_npz_holds_the_valid_transitions(root: Path, runner: CliRunner) -> None:
    out = root / "out" / "expert.npz"
    args = [
        "data",
        "export",
        str(root),
        "--dataset",
        "expert",
        "--format",
        "npz",
        "--out",
        str(out),
    ]
    result = runner.invoke(app, [*args, f"tasks=[{TASKS[1]}, {TASKS[0]}]"])
    assert result.exit_code == 0, result.output
    assert result.stdout == f"{out}\n" and os.listdir(out.parent) == ["expert.npz"]
    replay = load_tasks(root, "expert", [TASKS[1], TASKS[0]])
    rows = replay.valid
    with np.load(out) as data:
        assert sorted(data.files) == sorted(
            ["observations", "actions", "next_observations", "rewards", "terminals", "timeouts", "successes", "task_index", "tasks", "datasets"]
        )  # fmt: skip
        # every episode ends (d3rlpy's MDPDataset asserts it): the 4 + 6 stored episodes
        terminals, timeouts = data["terminals"], data["timeouts"]
        assert (terminals | timeouts).sum() == 10 and (terminals | timeouts)[-1]
        assert timeouts.any() and not (terminals & timeouts).any()
        # a timeout row is the one before a truncated episode's dropped last row
        assert replay.timeouts[rows[timeouts] + 1].all()
        np.testing.assert_array_equal(data["observations"], replay.observations[rows])
        np.testing.assert_array_equal(
            data["next_observations"], replay.observations[replay.next_rows(rows)]
        )
        for key in ("actions", "rewards", "terminals", "successes", "task_index"):
            np.testing.assert_array_equal(data[key], getattr(replay, key)[rows], err_msg=key)
        assert data["tasks"].tolist() == [TASKS[1].name, TASKS[0].name]
        assert data["datasets"].tolist() == ["expert", "expert"]
        assert data["observations"].dtype == np.float32 and data["terminals"].dtype == np.bool_


def test_export_shows_a_loading_bar(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from compo_offline.data.export import run_data_export

    run_data_export(root, "expert", None, "npz", root / "a.npz")
    assert "row/s, task 2/2]" in capsys.readouterr().err
    run_data_export(root, "expert", None, "npz", root / "b.npz", progress=False)
    assert capsys.readouterr().err == ""


def test_minari_export_loads_offline(
    root: Path, runner: CliRunner, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "elsewhere"))
    out = tmp_path / "minari"
    args = [
        "data",
        "export",
        str(root),
        "--dataset",
        "expert",
        "--format",
        "minari",
        "--out",
        str(out),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert result.stdout == f"{out / 'composuite' / 'expert-v0'}\n"
    assert os.environ["MINARI_DATASETS_PATH"] == str(tmp_path / "elsewhere")  # restored
    assert sorted(os.listdir(out)) == ["composuite"]

    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out))
    dataset = minari.load_dataset("composuite/expert-v0")
    replay = load_tasks(root, "expert", TASKS)
    assert dataset.total_steps == len(replay.valid)
    assert dataset.total_episodes == 10
    assert dataset.observation_space.shape == (93,) and dataset.action_space.shape == (8,)
    assert dataset.spec.env_spec is None
    assert (
        "No env spec: each task is its own environment" in dataset.storage.metadata["description"]
    )
    start = 0
    for ep in dataset.iterate_episodes():
        steps = len(ep.actions)
        end = start + steps
        np.testing.assert_array_equal(ep.observations[:-1], replay.observations[start:end])
        np.testing.assert_array_equal(ep.actions, replay.actions[start:end])
        np.testing.assert_array_equal(ep.rewards, replay.rewards[start:end])
        np.testing.assert_array_equal(
            ep.infos["success"], np.r_[False, replay.successes[start:end]]
        )
        if ep.terminations[-1]:  # the final observation is not stored: the last one repeated
            assert not ep.truncations.any()
            np.testing.assert_array_equal(ep.observations[-1], ep.observations[-2])
            start = end
        else:  # truncated: the dropped last row's observation is the final one
            assert ep.truncations[-1] and not ep.truncations[:-1].any()
            np.testing.assert_array_equal(ep.observations[-1], replay.observations[end])
            start = end + 1
    assert start == replay.rows

    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert (
        result.output
        == f"error: {out / 'composuite' / 'expert-v0'} exists; remove it or export to another --out\n"
    )


def test_minari_export_to_a_relative_out_from_another_folder(
    root: Path, runner: CliRunner, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    args = ["data", "export", str(root), "--dataset", "expert", "--format", "minari"]
    result = runner.invoke(app, [*args, "--out", "minari/"])
    assert result.exit_code == 0, result.output
    written = work / "minari" / "composuite" / "expert-v0"
    assert result.stdout == f"{written}\n" and (written / "data").is_dir()

    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(work / "minari"))
    assert minari.load_dataset("composuite/expert-v0").total_episodes == 4 + 6


@pytest.mark.sim
def test_a_one_task_minari_export_recovers_its_environment(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import minari

    from compo_offline.data.export import run_data_export

    written = run_data_export(root, "expert", [TASKS[1]], "minari", tmp_path / "minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    dataset = minari.load_dataset("composuite/expert-v0")
    assert written == tmp_path / "minari" / "composuite" / "expert-v0"
    assert dataset.spec.env_spec.id == f"compo/{TASKS[1]}-v0"
    env = dataset.recover_environment()
    try:
        assert env.unwrapped.task == TASKS[1]
        obs, _ = env.reset(seed=0)
        assert dataset.observation_space.contains(obs)
    finally:
        env.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--format", "csv"], "error: unknown format 'csv'; valid: minari, npz"),
        (["--format", "npz", "task=[IIWA_Box_None_Push]"], "error: unknown argument 'task=[IIWA_Box_None_Push]'; valid: tasks=[Robot_Object_Obstacle_Objective,...]"),
        (["--format", "npz", "tasks=[Jaco_Box_None_Push]"], "error: no expert data for task Jaco_Box_None_Push under {root}: expected {root}/expert/Jaco_Box_None_Push/data.hdf5 (or the per-robot archive layout <root>/<dataset>-<robot>-offline-comp-data/<Task>/data.hdf5)"),
    ],
)  # fmt: skip
def test_export_errors_are_one_line(
    root: Path, runner: CliRunner, args: list[str], message: str
) -> None:
    base = ["data", "export", str(root), "--dataset", "expert", "--out", str(root / "x.npz")]
    result = runner.invoke(app, [*base, *args])
    assert result.exit_code == 2
    assert result.output == message.format(root=root) + "\n"
    assert not (root / "x.npz").exists()


def test_task_selection_syntax() -> None:
    assert parse_task_selection(None) is None
    assert parse_task_selection(["tasks=[A, 'B']"]) == ["A", "B"]
    assert parse_task_selection(["tasks=A,B"]) == ["A", "B"]
    assert parse_task_selection(["tasks=[]"]) == []
