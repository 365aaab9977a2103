"""The `compo` CLI through typer's CliRunner, and its start-up imports in a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from compo_offline.cli import app
from compo_offline.config import compose
from compo_offline.demo import run_demo
from compo_offline.errors import UserError
from compo_offline.resources import splits_dir

COMMANDS = ("split", "collect", "train", "eval", "report", "data", "demo", "config")


def test_help_lists_every_command(runner: CliRunner) -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.output


def test_shell_completion(runner: CliRunner) -> None:
    shown = runner.invoke(app, ["--show-completion", "bash"], prog_name="compo")
    assert shown.exit_code == 0, shown.output
    assert "complete -o default -F _compo_completion compo" in shown.output
    env = {"_COMPO_COMPLETE": "complete_bash", "COMP_WORDS": "compo tr", "COMP_CWORD": "1"}
    completed = runner.invoke(app, [], prog_name="compo", env=env)
    assert completed.output == "train\n"
    assert "--install-completion" in runner.invoke(app, ["--help"]).output


def test_split_writes_one_selected_file(runner: CliRunner, tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["split", "sampling=restricted", "element=IIWA", "seed=3", f"out={tmp_path}"]
    )
    assert result.exit_code == 0, result.output
    written = tmp_path / "restricted" / "IIWA_split_3.json"
    assert result.output.split() == [str(written)]
    assert written.read_bytes() == (splits_dir() / "restricted/IIWA_split_3.json").read_bytes()


def test_split_without_sampling_writes_every_family(runner: CliRunner, tmp_path: Path) -> None:
    result = runner.invoke(app, ["split", "--seed", "1", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert len(result.output.split()) == 1 + 1 + 16 + 16
    result = runner.invoke(app, ["split", "element=Trashcan", "seed=2", f"out={tmp_path / 'e'}"])
    assert sorted(
        Path(p).relative_to(tmp_path / "e").as_posix() for p in result.output.split()
    ) == [
        "restricted/Trashcan_split_2.json",
        "smallscale/Trashcan_split_2.json",
    ]


def test_split_accepts_the_published_family_names(runner: CliRunner, tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["split", "sampling=holdout", "element=Box", "seed=1", f"out={tmp_path}"]
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "restricted/Box_split_1.json").is_file()


def test_split_layout_published_writes_the_papers_folder_names(
    runner: CliRunner, tmp_path: Path
) -> None:
    result = runner.invoke(app, ["split", "seed=3", "layout=published", f"out={tmp_path}"])
    assert result.exit_code == 0, result.output
    folders = {Path(p).relative_to(tmp_path).parts[0] for p in result.output.split()}
    assert folders == {"default", "compositional", "holdout", "smallscale"}
    written = tmp_path / "holdout" / "IIWA_split_3.json"
    assert written.read_bytes() == (splits_dir() / "restricted/IIWA_split_3.json").read_bytes()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["split", "sampling=restricted", "element=iiwa"], "unknown element 'iiwa'"),
        (["split", "sampling=uniform", "element=IIWA"], "applies only to sampling=restricted or smallscale"),
        (["split", "sampling=random"], "unknown sampling 'random'; valid: compositional, default"),
        (["split", "--seed", "1", "seed=2"], "--seed 1 conflicts with the override seed=2"),
        (["split", "--check"], "--check needs one or more split files"),
        (["train", "algo=foo"], "unknown algo 'foo'; valid: awac, bc, cp_awac, cp_bc, cp_cql, cp_iql, cp_td3bc, cql, iql, td3bc"),
        (["train", "--dataset", "medium", "dataset=expert"], "--dataset medium conflicts with the override dataset=expert"),
        (["train", "-m", "--seed", "1", "seed=0,1"], "--seed 1 conflicts with the override seed=0,1"),
        (["train", "-m", "algo=bc,foo"], "bad sweep: In 'shared': Could not find 'algo/foo'"),
        (["split", "-m", "seed=0,1"], "--multirun: sweeps apply to collect, train and eval, not split"),
        (["report", "-m"], "--multirun: sweeps apply to collect, train and eval, not report"),
        (["demo", "-m"], "--multirun: sweeps apply to collect, train and eval, not demo"),
        (["eval", "/nonexistent/run"], "run directory /nonexistent/run does not exist"),
        (["eval", "paths.runs=/nonexistent", "seed=4"], "run directory /nonexistent/expert/uniform/bc/seed_4 does not exist"),
        (["eval", "a", "b"], "one RUN_DIR at most, got a, b"),
        (["eval", "eval.episodes=0"], "eval.episodes must be >= 1, got 0"),
        (["config", "fit"], "no config for command 'fit'"),
        (["config", "train", "hydra.launcher.n_jobs=2"], "unknown config key 'hydra.launcher.n_jobs': launcher basic (Hydra's default) has no n_jobs; it is a key of hydra/launcher=joblib, hydra/launcher=local"),
        (["train", "-m", "seed=0,1", "hydra/launcher=slurm", "hydra.launcher.n_jobs=2"], "unknown config key 'hydra.launcher.n_jobs': launcher slurm has no n_jobs; it is a key of hydra/launcher=joblib, hydra/launcher=local"),
        (["train", "split=published:holdout/Jaco/0"], "split=published:holdout/Jaco/0: not a published list; valid: published:default/<k>, published:compositional/<k>, published:holdout/<Element>/<k> (k 0-9, Element Hollowbox, IIWA, ObjectWall, PickPlace)"),
        (["train", "split=published:default/10"], "split=published:default/10: not a published list"),
        (["split", "layout=paper"], "layout='paper'; valid: canonical, published"),
    ],
)  # fmt: skip
def test_user_errors_are_one_line_and_exit_2(
    runner: CliRunner, args: list[str], message: str
) -> None:
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert message in lines[0]
    assert "Traceback" not in result.output


def test_check_prints_one_line_per_file(runner: CliRunner, published_splits: Path) -> None:
    files = [
        splits_dir() / "compositional/split_0.json",
        published_splits / "holdout/IIWA_split_0.json",
    ]
    result = runner.invoke(app, ["split", "--check", *map(str, files)])
    assert result.exit_code == 0, result.output
    assert result.output.splitlines() == [
        f"ok  {files[0]}: compositional, train 224 (76 expert), test 32",
        f"ok  {files[1]}: restricted (IIWA), train 56, test 63",
    ]


def test_check_fails_on_a_bad_file_and_names_it(runner: CliRunner, tmp_path: Path) -> None:
    good = splits_dir() / "uniform/split_0.json"
    bad = tmp_path / "uniform" / "split_0.json"
    bad.parent.mkdir()
    data = json.loads(good.read_text())
    data["test"].append(data["train"][0])
    bad.write_text(json.dumps(data))
    result = runner.invoke(app, ["split", "--check", str(good), str(bad)])
    assert result.exit_code == 1
    task = "_".join(data["train"][0])
    assert f"FAIL {bad}: task {task} is in both train and test" in result.output
    assert "1 of 2 split files failed the checks" in result.output


def test_config_prints_the_composed_config(runner: CliRunner) -> None:
    result = runner.invoke(app, ["config", "train", "algo=iql", "seed=5"])
    assert result.exit_code == 0, result.output
    assert "kind: iql" in result.output and "split_seed: 5" in result.output


def test_config_prints_the_launcher_a_sweep_would_use(runner: CliRunner) -> None:
    args = ["config", "train", "hydra/launcher=slurm", "hydra.launcher.partition=gpu"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    launcher = result.output.partition("\nhydra:\n  launcher:\n")[2]
    for line in ("partition: gpu", "cpus_per_task: 8", "mem_gb: 32", "timeout_min: 720"):
        assert f"\n    {line}\n" in f"\n{launcher}", line
    assert "SlurmLauncher" in launcher
    shown = runner.invoke(app, ["config", "train", "--hydra"])
    assert "BasicLauncher" in shown.output.partition("\nhydra:\n  launcher:\n")[2]
    assert "hydra:" not in runner.invoke(app, ["config", "train"]).output


def test_shorthands_equal_overrides(runner: CliRunner) -> None:
    from compo_offline.cli import merge_shorthands

    assert merge_shorthands(["seed=1"], dataset="medium", seed=1) == ["seed=1", "dataset=medium"]
    assert compose("train", merge_shorthands([], dataset="medium")) == compose(
        "train", ["dataset=medium"]
    )


@pytest.mark.sim
def test_demo_runs_every_stage_and_prints_the_report(tmp_path: Path) -> None:
    overrides = [f"paths.runs={tmp_path}", "demo.transitions_per_task=300", "demo.train_steps=20",
                 "demo.algos=[bc,cp_bc]", "env.horizon=40", "demo.episodes=1"]  # fmt: skip
    lines: list[str] = []
    results = run_demo(compose("demo", overrides), echo=lines.append)
    assert [r.stage for r in results] == ["split", "collect", "train", "eval", "report"]
    assert [line.split()[:2] for line in lines if line.startswith("done")] == [
        ["done", r.stage] for r in results
    ]
    out = tmp_path / "demo"
    assert len(list((out / "splits").glob("*/*.json"))) == 34
    assert len(list((out / "data" / "scripted").glob("*/data.hdf5"))) == 2
    runs = out / "runs" / "scripted" / "custom-demo_split"
    assert len(list(runs.glob("*/seed_0/policy.pt"))) == 2
    for algo in ("bc", "cp_bc"):
        episodes = (runs / algo / "seed_0" / "eval" / "episodes.csv").read_text().splitlines()
        assert len(episodes) == 1 + 3  # header, 2 train tasks and 1 zero-shot task
    table = results[-1].detail
    assert "| scripted | custom-demo_split | BC | 1 |" in table and "CP-BC" in table
    assert (out / "runs" / "report" / "results.png").is_file()
    # a second run reuses what is there
    again = run_demo(compose("demo", overrides), echo=lines.append)
    assert again[-1].detail == table
    with pytest.raises(UserError, match=r"demo\.dataset='expert'; valid: scripted, warmstart"):
        run_demo(compose("demo", [*overrides, "demo.dataset=expert"]), echo=lines.append)


_IMPORT_PROBE = """
import sys
from compo_offline.cli import app
app({args!r}, standalone_mode=False)
heavy = ("torch", "mujoco", "robosuite", "h5py", "minari", "gymnasium", "numpy")
print("HEAVY=" + ",".join(m for m in heavy if m in sys.modules))
"""


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["data", "--help"],
        ["split", "sampling=uniform", "seed=0", "out=OUT"],
        ["split", "--check", "FILE"],
    ],
)
def test_help_and_split_do_not_import_torch_or_mujoco(args: list[str], tmp_path: Path) -> None:
    args = [a.replace("OUT", str(tmp_path)) for a in args]
    args = [str(splits_dir() / "uniform/split_0.json") if a == "FILE" else a for a in args]
    probe = _IMPORT_PROBE.format(args=args)
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=False
    )
    assert "HEAVY=\n" in result.stdout, result.stdout + result.stderr
