"""`compo <train|eval|collect> -m`: Hydra sweeps through the launchers, the job index, failures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from omegaconf import OmegaConf
from typer.testing import CliRunner

from compo_offline.cli import app
from compo_offline.config import compose
from compo_offline.resources import conf_dir
from compo_offline.sweep import run_sweep
from tests.data.synthetic_data import RUN_TASKS as TASKS


@pytest.fixture
def cwd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty working directory: a sweep must leave it empty."""
    folder = tmp_path / "cwd"
    folder.mkdir()
    monkeypatch.chdir(folder)
    return folder


def shared(data_root: Path, split_file: Path, runs: Path) -> list[str]:
    return [f"data.root={data_root}", f"split={split_file}", f"paths.runs={runs}", "device=cpu"]


def tiny(data_root: Path, split_file: Path, runs: Path) -> list[str]:
    return [*shared(data_root, split_file, runs), "train.steps=3", "train.batch_per_task=4"]


def index(runs: Path, command: str) -> list[dict[str, Any]]:
    (path,) = (runs / "sweeps" / command).glob("*/index.jsonl")
    return [json.loads(line) for line in path.read_text().splitlines()]


def no_run(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Replace the run functions (basic launcher: in this process); returns the configs seen."""
    seen: list[Any] = []
    monkeypatch.setattr("compo_offline.sweep._run", lambda command, cfg, resume: seen.append(cfg))
    return seen


def test_a_joblib_sweep_writes_every_run_directory_and_the_index(
    runner: CliRunner, data_root: Path, split_file: Path, tmp_path: Path, cwd: Path
) -> None:
    runs = tmp_path / "runs"
    args = ["train", "-m", "algo=bc,iql", "seed=0,1", *tiny(data_root, split_file, runs),
            "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "4 of 4 jobs ok; index: " in result.output
    jobs = index(runs, "train")
    assert [(j["job"], j["status"], j["error"]) for j in jobs] == [
        (n, "ok", None) for n in range(4)
    ]
    expected = [("bc", 0), ("bc", 1), ("iql", 0), ("iql", 1)]
    for job, (algo, seed) in zip(jobs, expected, strict=True):
        run = runs / "expert" / "custom-three" / algo / f"seed_{seed}"
        assert job["output"] == str(run) and job["start"] <= job["end"]
        assert {f"algo={algo}", f"seed={seed}"} <= set(job["overrides"])
        cfg = OmegaConf.load(run / "config.yaml")
        assert (cfg.algo.kind, cfg.seed) == (algo, seed)
        assert (run / "policy.pt").is_file()
    assert list(cwd.iterdir()) == []


def test_the_mini_paper_is_12_jobs_on_one_split(
    tmp_path: Path, cwd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = no_run(monkeypatch)
    result = run_sweep("train", ["experiment=mini_paper", f"paths.runs={tmp_path}"])
    assert not result.failed and len(result.jobs) == 12
    assert {(c.dataset.name, c.sampling.name, c.element, c.split_seed) for c in seen} == {
        ("scripted", "smallscale", "Box", 0)
    }
    assert sorted((c.algo.kind, c.network.name, c.seed) for c in seen) == sorted(
        (kind, network, seed)
        for kind in ("bc", "iql")
        for network in ("mlp", "compositional")
        for seed in range(3)
    )


def test_a_submitit_local_sweep_runs_to_completion(
    runner: CliRunner, data_root: Path, split_file: Path, tmp_path: Path, cwd: Path
) -> None:
    runs = tmp_path / "runs"
    args = ["train", "-m", "seed=0,1", *tiny(data_root, split_file, runs),
            "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=2"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert [j["status"] for j in index(runs, "train")] == ["ok", "ok"]
    assert sorted(p.name for p in (runs / "expert" / "custom-three" / "bc").iterdir()) == [
        "seed_0",
        "seed_1",
    ]
    assert list((runs / "sweeps" / "train").glob("*/.submitit"))  # submitit's folder: the sweep's
    assert list(cwd.iterdir()) == []


def test_a_failed_job_is_recorded_and_the_others_finish(
    runner: CliRunner,
    data_root: Path,
    split_file: Path,
    tmp_path: Path,
    cwd: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import compo_offline.train

    real = compo_offline.train.run_train

    def run_train(cfg: Any, **kwargs: Any) -> Any:
        if cfg.seed == 0:
            raise RuntimeError("diverged\nat step 2")
        return real(cfg, **kwargs)

    monkeypatch.setattr(compo_offline.train, "run_train", run_train)
    runs = tmp_path / "runs"
    result = runner.invoke(app, ["train", "-m", "seed=0,1", *tiny(data_root, split_file, runs)])
    assert result.exit_code == 1
    assert "job 0 failed (seed=0): RuntimeError: diverged at step 2" in result.output
    assert "1 of 2 jobs ok; index: " in result.output
    jobs = index(runs, "train")
    assert [(j["status"], j["error"]) for j in jobs] == [
        ("failed", "RuntimeError: diverged at step 2"),
        ("ok", None),
    ]
    assert [p.name for p in (runs / "expert" / "custom-three" / "bc").iterdir()] == ["seed_1"]
    assert list(cwd.iterdir()) == []


@pytest.mark.sim
def test_report_tabulates_an_evaluated_sweep(
    runner: CliRunner, data_root: Path, split_file: Path, tmp_path: Path, cwd: Path
) -> None:
    from compo_offline.report import run_report

    runs = tmp_path / "runs"
    sweep = ["-m", "algo=bc,cp_bc", *shared(data_root, split_file, runs)]
    result = runner.invoke(app, ["train", *sweep, "train.steps=3", "train.batch_per_task=4"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["eval", *sweep, "env.horizon=20", "eval.workers=1"])
    assert result.exit_code == 0, result.output
    assert [j["status"] for j in index(runs, "eval")] == ["ok", "ok"]
    report = run_report(compose("report", [f"paths.runs={runs}"]))
    assert [(r.dataset, r.sampling, r.algo, r.seeds) for r in report.rows] == [
        ("expert", "custom-three", "bc", ("0",)),
        ("expert", "custom-three", "cp_bc", ("0",)),
    ]
    assert list(cwd.iterdir()) == []


def sweep_params(preset: str) -> dict[str, list[str]]:
    """The composed `hydra.sweeper.params` of a preset, each as its list of values."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = hydra_compose("train", [f"experiment={preset}"], return_hydra_config=True)
    return {str(k): str(v).split(",") for k, v in (cfg.hydra.sweeper.get("params") or {}).items()}


PAPER = {"algo": ["bc", "iql", "cp_bc", "cp_iql"], "seed": ["0", "1", "2"]}


@pytest.mark.parametrize(
    ("preset", "own"),
    [
        ("paper_sweep", {}),
        ("compositional_warmstart_expert", {}),
        ("uniform", {"dataset": ["expert", "medium", "medium-replay", "warmstart"]}),
        ("restricted", {"element": ["IIWA", "PickPlace", "Hollowbox", "ObjectWall"]}),
    ],
)
def test_every_paper_preset_sweeps_4_algorithms_by_3_seeds(
    preset: str, own: dict[str, list[str]]
) -> None:
    assert sweep_params(preset) == {**own, **PAPER}  # its own key varies slowest
    extra = ["element=PickPlace"] if preset == "restricted" else []
    cfg = compose("train", [f"experiment={preset}", "algo=cp_iql", "seed=2", *extra])
    family = {"uniform": "uniform", "restricted": "restricted"}.get(preset, cfg.sampling.name)
    assert (cfg.sampling.name, cfg.network.name, cfg.seed) == (family, "compositional", 2)


def test_the_presets_with_a_sweep_are_these() -> None:
    presets = [p.stem for p in (conf_dir() / "experiment").glob("*.yaml")]
    assert sorted(p for p in presets if sweep_params(p)) == [
        "compositional_warmstart_expert", "mini_paper", "paper_sweep", "restricted", "uniform",
    ]  # fmt: skip


def test_a_preset_cell_is_one_sweep_of_12_jobs(
    tmp_path: Path, cwd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = no_run(monkeypatch)
    overrides = ["experiment=restricted", "element=IIWA", f"paths.runs={tmp_path}"]
    result = run_sweep("train", overrides)  # the command line's element wins over the list
    assert not result.failed and len(result.jobs) == 12
    assert sorted((c.algo.kind, c.network.name, c.seed) for c in seen) == sorted(
        (kind, network, seed)
        for kind in ("bc", "iql")
        for network in ("mlp", "compositional")
        for seed in range(3)
    )
    assert {c.element for c in seen} == {"IIWA"}
    assert len({job["output"] for job in result.jobs}) == 12
    assert result.index == result.sweep_dir / "index.jsonl"
    assert list(cwd.iterdir()) == []


def test_a_folded_preset_sweeps_its_table_block_by_block(
    tmp_path: Path, cwd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = no_run(monkeypatch)
    overrides = ["experiment=uniform", "algo=bc", "seed=0", f"paths.runs={tmp_path}"]
    result = run_sweep("train", overrides)
    assert not result.failed
    assert [(c.dataset.name, c.dataset.folder, c.sampling.name) for c in seen] == [
        ("expert", "expert", "uniform"),
        ("medium", "medium", "uniform"),
        ("medium-replay", "medium-replay-subsampled", "uniform"),
        ("warmstart", "warmstart", "uniform"),
    ]


def test_the_sweep_folder_follows_paths_runs_whatever_its_characters(
    tmp_path: Path, cwd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = no_run(monkeypatch)
    runs = tmp_path / "it's a, runs=folder"
    result = run_sweep("train", ["seed=0,1", f'paths.runs="{runs}"'])  # quoted as on a shell
    assert len(seen) == 2 and not result.failed
    assert result.sweep_dir.parent == runs / "sweeps" / "train"
    assert sorted(p.name for p in result.sweep_dir.iterdir()) == [
        "0", "1", "index.jsonl", "jobs", "multirun.yaml",
    ]  # fmt: skip
    assert list(cwd.iterdir()) == []


def test_collection_shards_are_one_job_each(
    runner: CliRunner, tmp_path: Path, cwd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = no_run(monkeypatch)
    tasks = ",".join(t.name for t in TASKS)
    args = ["collect", "-m", "--dataset", "warmstart", f"tasks=[{tasks}]", "shards=3",
            "shard=range(0,3)", f"data.root={tmp_path / 'data'}", f"paths.runs={tmp_path}"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert [(c.dataset.name, c.shards, c.shard) for c in seen] == [
        ("warmstart", 3, k) for k in range(3)
    ]
    assert {j["output"] for j in index(tmp_path, "collect")} == {
        str(tmp_path / "data" / "warmstart")
    }
    assert list(cwd.iterdir()) == []


def test_shorthand_options_become_sweep_overrides(
    runner: CliRunner, tmp_path: Path, cwd: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = no_run(monkeypatch)
    args = ["train", "-m", "--algo", "cp_iql", "--dataset", "medium", "seed=0,1",
            f"paths.runs={tmp_path}"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert [(c.algo.kind, c.network.name, c.dataset.name, c.seed) for c in seen] == [
        ("iql", "compositional", "medium", 0),
        ("iql", "compositional", "medium", 1),
    ]
    assert all(
        {"algo=cp_iql", "dataset=medium"} <= set(j["overrides"]) for j in index(tmp_path, "train")
    )


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["seed=0,1", "train.steps=abc"], "error: job 0 (seed=0): train.steps: Value 'abc'"),
        (["seed=0,1", "train.steps=0"], "error: job 0 (seed=0): train.steps=0 is out of range"),
        (["seed=0,-1"], "error: job 1 (seed=-1): seed must be >= 0"),
        (["seed=glob(*)"], "error: the sweep seed=glob(*) expands to no job"),
        (["debug=smoke"], "error: debug=smoke does not apply to compo train: it sets tasks"),
    ],
)  # fmt: skip
def test_bad_sweep_values_are_one_line_before_any_job_starts(
    runner: CliRunner,
    tmp_path: Path,
    cwd: Path,
    monkeypatch: pytest.MonkeyPatch,
    overrides: list[str],
    message: str,
) -> None:
    seen = no_run(monkeypatch)
    result = runner.invoke(app, ["train", "-m", *overrides, f"paths.runs={tmp_path}"])
    assert result.exit_code == 2, result.output
    assert result.output.startswith(message) and result.output.count("\n") == 1, result.output
    assert seen == [] and not (tmp_path / "sweeps").exists()
