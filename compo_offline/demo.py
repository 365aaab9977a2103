"""`compo demo`: the whole pipeline, small, in minutes; stages that do not exist yet are skipped.

A skipped stage is reported as skipped: the demo never fakes a stage's output.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


# Pipeline order: the function that runs a stage, or why the demo skips it.
STAGES: dict[str, Callable[[Any, Path], str] | str] = {
    "split": _demo_split,
    "collect": "not implemented yet",
    "train": "needs the dataset that collect writes (collect is not implemented yet)",
    "eval": "not implemented yet",
    "report": "not implemented yet",
}


def run_demo(cfg: Any) -> list[StageResult]:
    """Run every stage that can run on tiny sizes below `cfg.demo.out`; report the skipped ones."""
    out = Path(cfg.demo.out)
    results = []
    for stage, run in STAGES.items():
        if isinstance(run, str):
            results.append(StageResult(stage, False, run))
        else:
            results.append(StageResult(stage, True, run(cfg, out)))
    return results
