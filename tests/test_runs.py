"""compo_offline.runs: the layout below paths.runs, the device, torch files and the metrics CSV."""

from __future__ import annotations

import ast
import csv
import sys
from pathlib import Path

import pytest
import torch

from compo_offline.config import compose
from compo_offline.errors import UserError
from compo_offline.runs import (
    DeviceError,
    MetricsCSV,
    RunError,
    eval_target,
    load_torch,
    ppo_run_dir,
    resolve_device,
    run_dir,
    save_torch,
    scripted_eval_dir,
    train_runs,
)
from compo_offline.tasks import Task, task_set_label

PACKAGE = Path(__file__).resolve().parent.parent / "compo_offline"


def test_every_run_kind_has_its_directory() -> None:
    cfg = compose("train", ["algo=cp_iql", "dataset=medium", "seed=2", "paths.runs=out"])
    assert run_dir(cfg) == Path("out/medium/uniform/cp_iql/seed_2")
    assert eval_target(compose("eval", ["algo=cp_iql", "dataset=medium", "seed=2",
                                        "paths.runs=out"])) == run_dir(cfg)  # fmt: skip
    assert eval_target(compose("eval", ["run=somewhere/else"])) == Path("somewhere/else")
    tasks = [Task.parse("IIWA_Box_None_Push")]
    scripted = compose("eval", ["policy=scripted", "behaviour.noise=0.1", "tasks=all"])
    label = task_set_label(tasks)
    assert scripted_eval_dir(scripted, tasks) == Path(f"runs/scripted/{label}-noise_0.1")
    assert ppo_run_dir(compose("collect", ["seed=4"]), tasks) == Path(
        f"runs/behaviour/ppo/{label}/seed_4"
    )


def test_train_runs_finds_the_seed_folders_and_names_their_parts(tmp_path: Path) -> None:
    for folder in ("expert/uniform/bc/seed_0", "medium/restricted-IIWA/cp_iql/seed_3-split_4",
                   "behaviour/ppo/all/seed_0/snapshots", "sweeps/train/2025-01-01_00-00-00/0",
                   "expert/uniform/iql/seed_1"):  # fmt: skip
        (tmp_path / folder).mkdir(parents=True)
        (tmp_path / folder / "config.yaml").write_text("seed: 0\n")
    (tmp_path / "expert/uniform/iql/seed_1/config.yaml").unlink()  # no config: not a run
    found = [(r.where, r.dataset, r.sampling, r.algo, r.seed, r.seed_number)
             for r in train_runs(tmp_path)]  # fmt: skip
    assert found == [
        ("expert/uniform/bc/seed_0", "expert", "uniform", "bc", "0", 0),
        ("medium/restricted-IIWA/cp_iql/seed_3-split_4", "medium", "restricted-IIWA", "cp_iql",
         "3-split_4", 3),
    ]  # fmt: skip


def test_cpu_and_auto_resolve_here_and_a_missing_gpu_is_one_line() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    missing = f"cuda:{torch.cuda.device_count()}"
    with pytest.raises(DeviceError) as err:
        resolve_device(missing)
    message = str(err.value)
    assert message.startswith(f"device={missing}: torch (") and "\n" not in message
    assert message.endswith(
        ", ".join(["auto", "cpu", *(f"cuda:{i}" for i in range(torch.cuda.device_count()))])
    )
    assert isinstance(err.value, UserError)


def test_save_torch_is_atomic_and_a_torn_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "state.pt"
    save_torch({"w": torch.arange(3.0)}, path)
    assert torch.equal(load_torch(path)["w"], torch.arange(3.0))
    assert [p.name for p in tmp_path.iterdir()] == ["state.pt"]  # no temporary left
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(RunError, match=r"^cannot read .*state\.pt: ") as err:
        load_torch(path)
    assert "\n" not in str(err.value)


def _rows(path: Path) -> list[list[str]]:
    with path.open(newline="") as f:
        return list(csv.reader(f))


def test_metrics_csv_appends_rows_and_a_resume_keeps_those_up_to_its_checkpoint(
    tmp_path: Path,
) -> None:
    path = tmp_path / "metrics.csv"
    log = MetricsCSV(path, ["step", "loss", "rate"])
    for step in (5, 10, 15):
        log.append({"step": step, "loss": f"{step / 10:.6g}", "rate": "1.00"})
    log.append({"step": 20, "rate": "2.00"})  # a column without a value stays empty
    assert _rows(path) == [["step", "loss", "rate"], ["5", "0.5", "1.00"], ["10", "1", "1.00"],
                           ["15", "1.5", "1.00"], ["20", "", "2.00"]]  # fmt: skip
    assert path.read_bytes().startswith(b"step,loss,rate\r\n5,0.5,1.00\r\n")  # csv's dialect
    resumed = MetricsCSV(path, ["step", "loss", "rate"], keep_through=10)
    assert _rows(path) == [["step", "loss", "rate"], ["5", "0.5", "1.00"], ["10", "1", "1.00"]]
    resumed.append({"step": 15, "loss": "7", "rate": "1.00"})
    assert _rows(path)[-1] == ["15", "7", "1.00"]
    MetricsCSV(path, ["step", "loss", "rate"])  # a fresh run starts the file anew
    assert _rows(path) == [["step", "loss", "rate"]]


def _imports(path: Path) -> set[str]:
    """The compo_offline modules a module imports, at its top or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m.startswith("compo_offline")}


@pytest.mark.parametrize(
    "module", ["train", "evaluate", "runs", "report", "sweep", "collect", "behaviour.ppo_run"]
)
def test_the_run_modules_import_no_cycle(module: str) -> None:
    """No chain of imports (lazy ones included) leads from a run module back to itself."""
    graph = {
        ".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts): _imports(p)
        for p in PACKAGE.rglob("*.py")
    }
    start = f"compo_offline.{module}"
    seen, stack = set(), list(graph[start])
    while stack:
        name = stack.pop()
        assert name != start, f"{start} imports itself through {sorted(seen)}"
        if name not in seen:
            seen.add(name)
            stack.extend(graph.get(name, set()) | graph.get(f"{name}.__init__", set()))


def test_report_and_the_layout_do_not_load_torch(tmp_path: Path) -> None:
    import subprocess

    code = "import compo_offline.report, compo_offline.runs, sys; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
