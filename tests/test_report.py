"""`compo report` on hand-made run trees: exact numbers, the four files, missing runs, the CLI."""

from __future__ import annotations

import csv
import math
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf
from typer.testing import CliRunner

from compo_offline.cli import app
from compo_offline.config import compose
from compo_offline.errors import UserError
from compo_offline.report import ReportRow, run_report
from compo_offline.tasks import ELEMENTS

TRAIN, EXPERT = "IIWA_Box_None_PickPlace", "Jaco_Plate_GoalWall_Push"
TEST_C, TEST_D = "Panda_Box_None_Shelf", "Kinova3_Dumbbell_None_Trashcan"
Episode = tuple[str, str, float, int]  # task, group, return, success


def episodes(seed: int, shift: float = 0.0) -> list[Episode]:
    """Several episodes per task; the expert task has three, the train task two."""
    return [
        (TRAIN, "train", 10 + seed + shift, 1),
        (TRAIN, "train", 20 + seed + shift, 0),
        (EXPERT, "expert", 30 + shift, 1),
        (EXPERT, "expert", 30 + shift, 1),
        (EXPERT, "expert", 60 + 3 * seed + shift, seed % 2),
        (TEST_C, "test", 5 * seed + shift, int(seed == 2)),
        (TEST_D, "test", 7 + shift, 1),
        (TEST_D, "test", 9 + 2 * seed + shift, 0),
    ]


def write_run(
    root: Path, where: str, *, rows: list[Episode] | None, dataset: str | None = None
) -> Path:
    """A run directory as `compo train` and `compo eval` leave it (no eval/ when rows is None)."""
    directory = root / where
    dataset_label, sampling, algo, seed_dir = where.split("/")
    seed = int(seed_dir.removeprefix("seed_").partition("-")[0])
    config = {
        "dataset": {"name": dataset or dataset_label},
        "sampling": {"name": sampling.partition("-")[0]},
        "element": sampling.partition("-")[2] or None,
        "algo": {"kind": algo.removeprefix("cp_")},
        "network": {"name": "compositional" if algo.startswith("cp_") else "mlp"},
        "seed": seed,
        "split": None,
    }
    directory.mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(config), directory / "config.yaml")
    (directory / "split.json").write_text('{"train": [], "test": []}\n')
    (directory / "policy.pt").write_bytes(b"")
    if rows is not None:
        lines = ["task,group,episode,return,success,steps,env_seed"]
        lines += [f"{t},{g},{i},{r},{s},500,{i}" for i, (t, g, r, s) in enumerate(rows)]
        (directory / "eval").mkdir()
        (directory / "eval" / "episodes.csv").write_text("\n".join(lines) + "\n")
    return directory


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    root = tmp_path / "runs"
    for seed in (0, 1, 2):
        write_run(root, f"expert/uniform/bc/seed_{seed}", rows=episodes(seed))
    for seed in (0, 1, 3):
        write_run(root, f"expert/uniform/cp_iql/seed_{seed}", rows=episodes(seed, 100.0))
    write_run(root, "expert/uniform/cp_iql/seed_2", rows=None)  # trained, not evaluated
    write_run(root, "expert/uniform/bc/seed_5", rows=episodes(5), dataset="medium")
    write_run(root, "medium/restricted-IIWA/foo_algo/seed_0-split_4", rows=episodes(0)[:5])
    write_run(root, "medium/uniform/iql/seed_0", rows=episodes(1))
    stray = root / "behaviour" / "ppo" / "seed_0" / "eval"  # no config.yaml: not a run
    stray.mkdir(parents=True)
    (stray / "episodes.csv").write_text("not,a,table\n")
    return root


def side_means(rows: list[Episode], groups: set[str]) -> tuple[float, float]:
    """Reference: mean over the tasks of `groups` of each task's mean return and success."""
    tasks: dict[str, list[Episode]] = {}
    for row in rows:
        if row[1] in groups:
            tasks.setdefault(row[0], []).append(row)
    returns = [sum(r[2] for r in ep) / len(ep) for ep in tasks.values()]
    successes = [sum(r[3] for r in ep) / len(ep) for ep in tasks.values()]
    return sum(returns) / len(returns), sum(successes) / len(successes)


def expected(seeds: list[int], shift: float = 0.0) -> dict[str, tuple[float, float]]:
    """metric -> (mean, population std) over seeds in table order, computed without numpy."""
    per_seed = {"train_return": [], "test_return": [], "train_success": [], "test_success": []}
    for seed in seeds:
        for side, groups in (("train", {"train", "expert"}), ("test", {"test"})):
            ret, success = side_means(episodes(seed, shift), groups)
            per_seed[f"{side}_return"].append(ret)
            per_seed[f"{side}_success"].append(success)
    return {m: (statistics.fmean(v), statistics.pstdev(v)) for m, v in per_seed.items()}


def assert_row(row: ReportRow, want: dict[str, tuple[float, float]]) -> None:
    for metric, (mean, std) in want.items():
        assert row.mean[metric] == pytest.approx(mean, rel=1e-12), metric
        assert row.std[metric] == pytest.approx(std, rel=1e-12, abs=1e-12), metric


def test_numbers_rows_and_missing_runs(runs: Path) -> None:
    result = run_report(compose("report", [f"paths.runs={runs}"]))
    assert [(r.dataset, r.sampling, r.name, r.seeds) for r in result.rows] == [
        ("expert", "uniform", "BC", ("0", "1", "2")),
        ("expert", "uniform", "CP-IQL", ("0", "1", "3")),
        ("medium", "uniform", "IQL", ("0",)),
        ("medium", "restricted-IIWA", "foo_algo", ("0-split_4",)),
    ]
    bc, cp_iql, iql, foo = result.rows
    # seed 0 by hand: train = mean(mean(10, 20), mean(30, 30, 60)) = 27.5, pooling the expert
    # task with the train task (not the episode mean 30, not the train task alone 15)
    assert expected([0])["train_return"] == (27.5, 0.0)
    assert expected([0])["test_success"] == (0.25, 0.0)
    assert bc.mean["train_return"] == pytest.approx(28.5)
    assert bc.std["train_return"] == pytest.approx(math.sqrt(2 / 3))
    assert_row(bc, expected([0, 1, 2]))
    assert_row(cp_iql, expected([0, 1, 3], 100.0))
    assert_row(iql, expected([1]))
    assert math.isnan(foo.mean["test_return"]) and foo.mean["train_return"] == 27.5

    by_element = dict(zip(ELEMENTS, bc.element_success, strict=True))
    assert by_element["Panda"] == pytest.approx(1 / 3)  # TEST_C succeeds for seed 2 only
    assert by_element["Kinova3"] == pytest.approx(0.5)
    assert by_element["None"] == pytest.approx(statistics.fmean([0.25, 0.25, 0.75]))
    assert math.isnan(by_element["IIWA"]) and math.isnan(by_element["Plate"])  # train only

    assert result.missing == (
        "inconsistent (skipped): expert/uniform/bc/seed_5: its config.yaml says dataset medium, seed 5",
        "unevaluated: expert/uniform/cp_iql/seed_2",
        "missing seeds: expert/uniform/bc: 3",
        "missing seeds: expert/uniform/cp_iql: 2",
    )
    assert (runs / "report" / "missing.txt").read_text() == "\n".join(result.missing) + "\n"


def test_runs_evaluated_on_different_mujoco_versions_are_flagged(runs: Path) -> None:
    for where in ("expert/uniform/bc/seed_0", "expert/uniform/bc/seed_1"):
        (runs / where / "eval" / "settings.json").write_text('{"mujoco": "3.3.7"}')
    (runs / "medium/uniform/iql/seed_0/eval/settings.json").write_text('{"mujoco": "3.9.0"}')
    flagged = [m for m in run_report(compose("report", [f"paths.runs={runs}"])).missing
               if "MuJoCo" in m]  # fmt: skip
    assert flagged[0] == (
        "evaluated on MuJoCo 3.3.7 (contacts differ between versions): 2 run(s): "
        "expert/uniform/bc/seed_0, expert/uniform/bc/seed_1"
    )
    assert flagged[1].startswith(
        "evaluated on MuJoCo 3.9.0 (contacts differ between versions): 1 run(s): medium/uniform/iql/seed_0"
    )
    assert flagged[2].startswith(
        "evaluated on MuJoCo unknown (contacts differ between versions): 5 run(s): "
    )


def test_files_hold_the_cells(runs: Path, tmp_path: Path) -> None:
    out = tmp_path / "tables"
    result = run_report(compose("report", [f"out={out}"]), runs_dir=runs)
    assert result.out == out
    names = ["results.csv", "results.md", "results.tex", "missing.txt", "results.png"]
    assert result.written == tuple(out / n for n in names)

    with (out / "results.csv").open(newline="") as f:
        table = list(csv.DictReader(f))
    assert [(r["algorithm"], r["n_seeds"], r["seeds"]) for r in table] == [
        ("BC", "3", "0 1 2"), ("CP-IQL", "3", "0 1 3"), ("IQL", "1", "0"), ("foo_algo", "1", "0-split_4"),
    ]  # fmt: skip
    for metric, (mean, std) in expected([0, 1, 3], 100.0).items():
        assert float(table[1][f"{metric}_mean"]) == pytest.approx(mean, rel=1e-12)
        assert float(table[1][f"{metric}_std"]) == pytest.approx(std, rel=1e-12, abs=1e-12)

    markdown = (out / "results.md").read_text()
    assert "population std, ddof=0" in markdown
    assert (
        "| Dataset | Sampling | Algorithm | Seeds | Train Return | Test Return | Train Success | Test Success |"
        in markdown
    )
    bc = expected([0, 1, 2])
    cells = " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in bc.values())
    assert f"| expert | uniform | BC | 3 | {cells} |" in markdown
    assert "| expert | uniform | BC | 3 | 28.50 ± 0.82 |" in markdown
    assert "| medium | restricted-IIWA | foo_algo | 1 | 27.50 ± 0.00 | n/a |" in markdown

    latex = (out / "results.tex").read_text()
    for needle in (r"\toprule", r"\midrule", r"\bottomrule", "ddof=0", "foo\\_algo",
                   r"expert & uniform & BC & 3 & 28.50 $\pm$ 0.82 & "):  # fmt: skip
        assert needle in latex, needle

    png = (out / "results.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 1000
    assert not list(out.glob(".*"))  # no temporary files left


def test_a_second_report_ignores_the_first_and_writes_the_same(runs: Path) -> None:
    cfg = compose("report", [f"runs={runs}"])
    first = run_report(cfg)
    texts = {p: p.read_text() for p in first.written if p.suffix != ".png"}
    second = run_report(cfg)
    assert repr(second.rows) == repr(first.rows)  # NaN cells: compare the printed form
    assert {p: p.read_text() for p in texts} == texts


def test_no_evaluated_runs_is_one_clear_error(tmp_path: Path) -> None:
    cfg = compose("report")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match=f"no evaluated runs under {tmp_path / 'empty'}: "):
        run_report(cfg, runs_dir=tmp_path / "empty")
    write_run(tmp_path / "trained", "expert/uniform/bc/seed_0", rows=None)
    with pytest.raises(UserError, match=r"\(1 run\(s\) without it\); run compo eval first"):
        run_report(cfg, runs_dir=tmp_path / "trained")
    with pytest.raises(UserError, match="no run directory"):
        run_report(cfg, runs_dir=tmp_path / "nowhere")


def test_cli_prints_the_table_missing_runs_and_paths(runs: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["report", str(runs), f"out={tmp_path / 'out'}"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert any(line.startswith("| expert | uniform | CP-IQL | 3 | ") for line in lines)
    assert "unevaluated: expert/uniform/cp_iql/seed_2" in lines
    assert lines[-5:] == [str(tmp_path / "out" / n) for n in
                          ("results.csv", "results.md", "results.tex", "missing.txt", "results.png")]  # fmt: skip

    result = runner.invoke(app, ["report", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert (
        result.output.strip()
        == f"error: no evaluated runs under {tmp_path / 'out'}: no <run>/eval/episodes.csv; run compo eval first"
    )
    result = runner.invoke(app, ["report", "a", "b"])
    assert result.exit_code == 2 and "one RUNS_DIR at most" in result.output


def test_cli_defaults_to_paths_runs_and_refuses_two_run_trees(runs: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["report", f"paths.runs={runs}"])
    assert result.exit_code == 0, result.output
    assert str(runs / "report" / "results.md") in result.output.splitlines()
    result = runner.invoke(app, ["report", str(runs), "runs=elsewhere"])
    assert result.exit_code == 2
    assert f"--runs {runs} conflicts with the override runs=elsewhere" in result.output


def test_report_never_imports_torch(runs: Path) -> None:
    probe = (
        "import sys\nfrom compo_offline.cli import app\n"
        f"app(['report', {str(runs)!r}], standalone_mode=False)\n"
        "print('TORCH' if 'torch' in sys.modules else 'NO TORCH')\n"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert result.stdout.splitlines()[-1] == "NO TORCH", result.stdout + result.stderr


def test_a_torn_episodes_csv_is_warned_about_and_listed_missing(runs: Path) -> None:
    torn = runs / "expert/uniform/bc/seed_1/eval/episodes.csv"
    data = torn.read_bytes()
    torn.write_bytes(data[: data.rfind(b",")])  # the last row cut before its env_seed
    result = CliRunner().invoke(app, ["report", str(runs)])
    assert result.exit_code == 0, result.output
    line = (
        "incomplete (skipped): expert/uniform/bc/seed_1: the last row of eval/episodes.csv is "
        "cut (an interrupted evaluation); compo eval expert/uniform/bc/seed_1 completes it"
    )
    assert f"warning: {line}\n" in result.stderr
    assert line in (runs / "report" / "missing.txt").read_text().splitlines()
    bc = next(r for r in run_report(compose("report", [f"runs={runs}"])).rows
              if r.algo == "bc" and r.dataset == "expert")  # fmt: skip
    assert bc.seeds == ("0", "2")


def test_a_short_row_inside_episodes_csv_is_one_line(runs: Path) -> None:
    path = runs / "expert/uniform/bc/seed_1/eval/episodes.csv"
    lines = path.read_text().splitlines()
    lines[2] = lines[2].rpartition(",")[0].rpartition(",")[0]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(UserError, match=r"episodes.csv, line 3: not a whole row"):
        run_report(compose("report", [f"runs={runs}"]))
