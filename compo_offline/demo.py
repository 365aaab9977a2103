"""`compo demo`: the whole pipeline, small, in minutes; stages that do not exist yet are skipped.

Split lists → a warmstart collection on a few tasks → BC, IQL and CP-BC trained on it for a few
hundred updates. A skipped stage is reported as skipped: the demo never fakes a stage's output.
Everything goes below `demo.out`; running it again reuses what is already there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from compo_offline.io import atomic_write_text
from compo_offline.splits import FAMILIES, check_split_file, write_splits


@dataclass(frozen=True)
class StageResult:
    """What one pipeline stage of the demo did."""

    stage: str
    ran: bool
    detail: str

    def line(self) -> str:
        """One summary line for the terminal."""
        return f"{'done   ' if self.ran else 'skipped'}  {self.stage:<8} {self.detail}"


def _demo_split(cfg: Any, out: Path) -> str:
    seed = 0 if cfg.seed is None else cfg.seed
    paths = write_splits(out / "splits", FAMILIES, seeds=[seed])
    for path in paths:
        check_split_file(path)
    return f"wrote and checked {len(paths)} split lists (seed {seed}) in {out / 'splits'}"


def _demo_collect(cfg: Any, out: Path) -> str:
    from compo_offline.collect import run_collect
    from compo_offline.config import compose

    tasks = ",".join(cfg.demo.tasks)
    overrides = [
        "dataset=warmstart",
        f"data.root={out / 'data'}",
        f"tasks=[{tasks}]",
        f"transitions_per_task={cfg.demo.transitions_per_task}",
        f"seed={cfg.seed}",
    ]
    files = run_collect(compose("collect", overrides))
    return (
        f"warmstart data ({cfg.demo.transitions_per_task} rows each, per-task SAC): "
        + ", ".join(str(f) for f in files)
    )


def _demo_train(cfg: Any, out: Path) -> str:
    from compo_offline.config import compose
    from compo_offline.splits import Split
    from compo_offline.tasks import parse_tasks
    from compo_offline.train import CHECKPOINT, run_dir, run_train

    split_file = out / "demo_split.json"
    atomic_write_text(split_file, Split(tuple(parse_tasks(cfg.demo.tasks)), ()).to_json())
    lines = []
    for algo in cfg.demo.algos:
        train_cfg = compose(
            "train",
            [
                f"algo={algo}",
                "dataset=warmstart",
                f"data.root={out / 'data'}",
                f"paths.runs={out / 'runs'}",
                f"split={split_file}",
                f"seed={cfg.seed}",
                f"train.steps={cfg.demo.train_steps}",
                f"train.log_every={max(1, cfg.demo.train_steps // 4)}",
            ],
        )
        resume = (run_dir(train_cfg) / CHECKPOINT).exists()  # a rerun finds the runs done
        result = run_train(train_cfg, resume=resume)
        lines.append(f"{algo} → {result.run_dir}")
    return f"{cfg.demo.train_steps} updates each: " + "; ".join(lines)


# Pipeline order: the function that runs a stage, or why the demo skips it.
STAGES: dict[str, Callable[[Any, Path], str] | str] = {
    "split": _demo_split,
    "collect": _demo_collect,
    "train": _demo_train,
    "eval": "not implemented yet",
    "report": "not implemented yet",
}


def run_demo(cfg: Any) -> list[StageResult]:
    """Run every stage that exists on tiny sizes below `cfg.demo.out`; report the skipped ones."""
    out = Path(cfg.demo.out)
    results = []
    for stage, run in STAGES.items():
        if isinstance(run, str):
            results.append(StageResult(stage, False, run))
        else:
            results.append(StageResult(stage, True, run(cfg, out)))
    return results
