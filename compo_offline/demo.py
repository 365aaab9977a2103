"""`compo demo`: the whole pipeline, small, in a few minutes on 2 cores.

Split lists → noisy scripted-expert episodes (or `demo.dataset=warmstart`: per-task SAC) on the
demo's training tasks → BC and CP-BC trained (`demo.algos`) → each evaluated online on its
training and zero-shot tasks → the report table. With the scripted data the agents learn: the
table shows train success. Everything goes below `demo.out`; running it again reuses what is
already there (finished collections, runs and evaluations are skipped by each stage itself).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from compo_offline.errors import UserError
from compo_offline.io import atomic_write_text
from compo_offline.splits import FAMILIES, Split, check_split_file, write_splits

SPLIT_FILE = "demo_split.json"
DATASETS = ("scripted", "warmstart")  # what the demo can collect by itself


@dataclass(frozen=True)
class StageResult:
    """What one pipeline stage of the demo did."""

    stage: str
    seconds: float
    detail: str

    def line(self) -> str:
        """One summary line for the terminal."""
        return f"done  {self.stage:<8} {self.seconds:6.1f} s  {self.detail}"


def _demo_split(cfg: Any, out: Path) -> str:
    from compo_offline.tasks import parse_tasks

    seed = 0 if cfg.seed is None else cfg.seed
    paths = write_splits(out / "splits", FAMILIES, seeds=[seed])
    for path in paths:
        check_split_file(path)
    split = Split(tuple(parse_tasks(cfg.demo.tasks)), tuple(parse_tasks(cfg.demo.test_tasks)))
    atomic_write_text(out / SPLIT_FILE, split.to_json())
    return (
        f"wrote and checked {len(paths)} split lists (seed {seed}) in {out / 'splits'}; "
        f"the demo's own list: {out / SPLIT_FILE}"
    )


def _demo_collect(cfg: Any, out: Path) -> str:
    from compo_offline.collect import run_collect
    from compo_offline.config import compose

    overrides = [
        f"dataset={cfg.demo.dataset}",
        f"data.root={out / 'data'}",
        f"tasks=[{','.join(cfg.demo.tasks)}]",
        f"transitions_per_task={cfg.demo.transitions_per_task}",
        f"seed={cfg.seed}",
        f"env.horizon={cfg.env.horizon}",
        f"workers={cfg.demo.workers}",
    ]
    if cfg.demo.dataset == "scripted":
        overrides.append(f"behaviour.noise={cfg.demo.noise}")
    files = run_collect(compose("collect", overrides))
    source = {"scripted": f"scripted expert, noise {cfg.demo.noise}", "warmstart": "per-task SAC"}
    return (
        f"{cfg.demo.dataset} data ({cfg.demo.transitions_per_task} rows each, "
        f"{source[cfg.demo.dataset]}): " + ", ".join(str(f) for f in files)
    )


def _train_overrides(cfg: Any, out: Path, algo: str) -> list[str]:
    return [
        f"algo={algo}",
        f"dataset={cfg.demo.dataset}",
        f"data.root={out / 'data'}",
        f"paths.runs={out / 'runs'}",
        f"split={out / SPLIT_FILE}",
        f"seed={cfg.seed}",
        f"env.horizon={cfg.env.horizon}",
    ]


def _demo_train(cfg: Any, out: Path) -> str:
    from compo_offline.config import compose
    from compo_offline.runs import CHECKPOINT, run_dir
    from compo_offline.train import run_train

    lines = []
    for algo in cfg.demo.algos:
        steps = cfg.demo.train_steps
        extra = [f"train.steps={steps}", f"train.log_every={max(1, steps // 4)}"]
        train_cfg = compose("train", [*_train_overrides(cfg, out, algo), *extra])
        resume = (run_dir(train_cfg) / CHECKPOINT).exists()  # a rerun finds the runs done
        result = run_train(train_cfg, resume=resume)
        lines.append(f"{algo} → {result.run_dir}")
    return f"{cfg.demo.train_steps} updates each: " + "; ".join(lines)


def _demo_eval(cfg: Any, out: Path) -> str:
    from compo_offline.config import compose
    from compo_offline.evaluate import run_eval

    lines = []
    for algo in cfg.demo.algos:
        overrides = [*_train_overrides(cfg, out, algo), f"episodes={cfg.demo.episodes}"]
        result = run_eval(compose("eval", overrides))
        groups = result.summary["groups"]
        scores = ", ".join(f"{g} success {v['success']:.2f}" for g, v in groups.items())
        lines.append(f"{algo}: {scores} → {result.episodes_csv}")
    windows = f"{cfg.demo.episodes} {cfg.env.horizon}-step window(s) per task"
    return f"{windows}: " + "; ".join(lines)


def _demo_report(cfg: Any, out: Path) -> str:
    from compo_offline.config import compose
    from compo_offline.report import markdown_table, run_report

    result = run_report(compose("report", [f"runs={out / 'runs'}"]))
    return f"tables and figure in {result.out}\n\n{markdown_table(result.rows)}"


# Pipeline order: the function that runs each stage.
STAGES: dict[str, Callable[[Any, Path], str]] = {
    "split": _demo_split,
    "collect": _demo_collect,
    "train": _demo_train,
    "eval": _demo_eval,
    "report": _demo_report,
}


def run_demo(cfg: Any, echo: Callable[[str], None] = print) -> list[StageResult]:
    """Run every stage on tiny sizes below `cfg.demo.out`, echoing a line as each one ends."""
    if cfg.demo.dataset not in DATASETS:
        raise UserError(f"demo.dataset={cfg.demo.dataset!r}; valid: {', '.join(DATASETS)}")
    out = Path(cfg.demo.out)
    results = []
    for stage, run in STAGES.items():
        echo(f"...   {stage}")
        start = time.perf_counter()
        detail = run(cfg, out)
        result = StageResult(stage, time.perf_counter() - start, detail)
        echo(result.line())
        results.append(result)
    return results
