"""`compo report`: paper-style result tables and a figure from every evaluated run.

`run_report(cfg)` walks the run tree `<runs>/<dataset>/<sampling>/<algo>/seed_<n>[-split_<m>]/`
(`compo_offline.runs.train_runs`), reads each run's `eval/episodes.csv` and writes to
`<runs>/report/`:

    results.csv  results.md  results.tex  results.png  missing.txt

Per seed, returns and successes are averaged over each task's episodes, then over tasks; the
Train columns pool the train and expert groups (expert tasks are training tasks). A row gives
mean ± population std (ddof=0) over its seeds.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf

from compo_offline.datasets import NAMES as DATASETS
from compo_offline.errors import UserError
from compo_offline.io import atomic_write_text
from compo_offline.runs import CONFIG, EPISODES, EVAL_DIR, SETTINGS, train_runs
from compo_offline.tasks import ELEMENTS, Task

METRICS = ("train_return", "test_return", "train_success", "test_success")
HEADERS = ("Train Return", "Test Return", "Train Success", "Test Success")
# Run-directory label -> report name, in row order. The registry's labels
# (compo_offline.algos.display_names, which tests/algos checks this against) import torch,
# which `compo report` never does.
ALGO_NAMES = {
    "bc": "BC", "iql": "IQL", "td3bc": "TD3+BC", "cql": "CQL", "awac": "AWAC",
    "cp_bc": "CP-BC", "cp_iql": "CP-IQL", "cp_td3bc": "CP-TD3+BC", "cp_cql": "CP-CQL",
    "cp_awac": "CP-AWAC",
}  # fmt: skip
SAMPLING_ORDER = ("uniform", "compositional", "restricted", "smallscale", "custom")
CAPTION = (
    "Mean ± std over seeds (population std, ddof=0). Train: train and expert tasks; "
    "Test: zero-shot tasks. Per seed: mean over each task's episodes, then over tasks."
)

_SIDE = {"train": "train", "expert": "train", "test": "test"}  # episodes.csv group -> column


@dataclass(frozen=True)
class ReportRow:
    """One table row: one dataset × sampling × algorithm over its evaluated seeds."""

    dataset: str
    sampling: str  # run-directory label: uniform, restricted-IIWA, custom-<stem>, ...
    algo: str  # run-directory label: bc, iql, cp_bc, cp_iql, ...
    seeds: tuple[str, ...]  # seed folder names without `seed_`, e.g. 0 or 1-split_4
    mean: dict[str, float]  # METRICS -> mean over seeds (NaN when a seed has no such task)
    std: dict[str, float]  # METRICS -> population std over seeds
    element_success: tuple[float, ...]  # per ELEMENTS: zero-shot success, NaN where untested

    @property
    def name(self) -> str:
        """The algorithm's report name (BC, CP-IQL, TD3+BC, ...), else its run-directory label."""
        return ALGO_NAMES.get(self.algo, self.algo)


@dataclass(frozen=True)
class ReportResult:
    """What `run_report` wrote and found."""

    out: Path
    written: tuple[Path, ...]
    rows: tuple[ReportRow, ...]
    missing: tuple[str, ...]  # unevaluated runs, missing seeds and inconsistent runs, one a line
    warnings: tuple[str, ...] = ()  # runs skipped for a torn episodes.csv


@dataclass(frozen=True)
class _Seed:
    seed: str
    metrics: dict[str, float]
    elements: np.ndarray  # (len(ELEMENTS),)


# --- reading ---------------------------------------------------------------------------------


def _read_seed(path: Path, seed: str) -> _Seed:
    """Per-task means over episodes, then means over the train (+expert) and the test tasks."""
    episodes: dict[tuple[str, Task], list[tuple[float, float]]] = defaultdict(list)
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        absent = {"task", "group", "return", "success"} - set(reader.fieldnames or ())
        if absent:
            raise UserError(f"{path}: no column(s) {', '.join(sorted(absent))} in its header")
        try:
            for row in reader:
                if None in row.values() or None in row:
                    raise ValueError("not a whole row of the header's columns")
                if row["group"] not in _SIDE:
                    raise ValueError(f"group {row['group']!r}; valid: {', '.join(_SIDE)}")
                key = (_SIDE[row["group"]], Task.parse(row["task"]))
                episodes[key].append((float(row["return"]), float(row["success"])))
        except ValueError as err:
            raise UserError(f"{path}, line {reader.line_num}: {err}") from None
    per_task = {key: np.mean(values, axis=0) for key, values in episodes.items()}
    metrics = {}
    for side in ("train", "test"):
        means = [m for (s, _), m in per_task.items() if s == side]
        ret, success = np.mean(means, axis=0) if means else (math.nan, math.nan)
        metrics[f"{side}_return"], metrics[f"{side}_success"] = float(ret), float(success)
    test = [(task, m[1]) for (s, task), m in per_task.items() if s == "test"]
    elements = [[v for task, v in test if element in task] for element in ELEMENTS]
    return _Seed(seed, metrics, np.array([np.mean(v) if v else math.nan for v in elements]))


def _seed_key(seed: str) -> tuple[int, str]:
    number, _, rest = seed.partition("-")
    return int(number), rest


def _torn(path: Path) -> bool:
    """Whether a file's last line lacks its newline (the writer was stopped mid-row)."""
    with path.open("rb") as f:
        if f.seek(0, os.SEEK_END) == 0:
            return False
        f.seek(-1, os.SEEK_END)
        return f.read(1) != b"\n"


def _collect(
    runs: Path,
) -> tuple[dict[tuple[str, str, str], list[_Seed]], list[str], list[str]]:
    """Evaluated seeds by (dataset, sampling, algo), the runs that cannot count, the warnings."""
    groups: dict[tuple[str, str, str], list[_Seed]] = defaultdict(list)
    mujoco: dict[str, list[str]] = defaultdict(list)  # version -> runs evaluated on it
    problems, warnings = [], []
    for run in train_runs(runs):
        where, episodes = run.where, run.path / EVAL_DIR / EPISODES
        cfg: Any = OmegaConf.load(run.path / CONFIG)
        said = (OmegaConf.select(cfg, "dataset.name"), OmegaConf.select(cfg, "seed"))
        if said[0] not in (None, run.dataset) or said[1] not in (None, run.seed_number):
            problems.append(
                f"inconsistent (skipped): {where}: its config.yaml says "
                f"dataset {said[0]}, seed {said[1]}"
            )
        elif episodes.is_file() and _torn(episodes):
            line = (
                f"incomplete (skipped): {where}: the last row of {EVAL_DIR}/{EPISODES} is cut "
                f"(an interrupted evaluation); compo eval {where} completes it"
            )
            problems.append(line)
            warnings.append(line)
        elif episodes.is_file():
            groups[run.dataset, run.sampling, run.algo].append(_read_seed(episodes, run.seed))
            mujoco[_mujoco_version(run.path / EVAL_DIR / SETTINGS)].append(where)
        else:
            problems.append(f"unevaluated: {where}")
    if len(mujoco) > 1:
        problems.extend(
            f"evaluated on MuJoCo {version} (contacts differ between versions): "
            f"{len(where)} run(s): {', '.join(where)}"
            for version, where in sorted(mujoco.items())
        )
    return groups, problems, warnings


def _mujoco_version(settings: Path) -> str:
    """The MuJoCo version an evaluation ran on ('unknown' when its settings.json does not say)."""
    try:
        return str(json.loads(settings.read_text())["mujoco"])
    except (OSError, ValueError, KeyError, TypeError):
        return "unknown"


def _order(known: tuple[str, ...], name: str) -> tuple[int, str]:
    return (known.index(name), name) if name in known else (len(known), name)


def _row_key(key: tuple[str, str, str]) -> tuple[Any, ...]:
    """Paper order: datasets, then sampling families, then BC, IQL, CP-BC, CP-IQL."""
    dataset, sampling, algo = key
    family = sampling.partition("-")[0]
    return (
        _order(DATASETS, dataset),
        _order(SAMPLING_ORDER, family),
        sampling,
        _order(tuple(ALGO_NAMES), algo),
    )


def _row(key: tuple[str, str, str], seeds: list[_Seed]) -> ReportRow:
    seeds = sorted(seeds, key=lambda s: _seed_key(s.seed))
    values = {m: np.array([s.metrics[m] for s in seeds]) for m in METRICS}
    elements = np.array([s.elements for s in seeds])
    tested = (~np.isnan(elements)).sum(axis=0)
    per_element = np.where(tested > 0, np.nansum(elements, axis=0) / np.maximum(tested, 1), np.nan)
    return ReportRow(
        *key,
        seeds=tuple(s.seed for s in seeds),
        mean={m: float(np.mean(v)) for m, v in values.items()},
        std={m: float(np.std(v)) for m, v in values.items()},
        element_success=tuple(float(v) for v in per_element),
    )


def _missing_seeds(rows: list[ReportRow]) -> list[str]:
    """Per row, the seeds that other algorithms of the same dataset × sampling have."""
    present: dict[tuple[str, str], set[str]] = defaultdict(set)
    for row in rows:
        present[row.dataset, row.sampling].update(row.seeds)
    lines = []
    for row in rows:
        absent = sorted(present[row.dataset, row.sampling] - set(row.seeds), key=_seed_key)
        if absent:
            where = f"{row.dataset}/{row.sampling}/{row.algo}"
            lines.append(f"missing seeds: {where}: {', '.join(absent)}")
    return lines


# --- writing ---------------------------------------------------------------------------------


def _cell(row: ReportRow, metric: str, pm: str) -> str:
    mean, std = row.mean[metric], row.std[metric]
    return "n/a" if math.isnan(mean) else f"{mean:.2f}{pm}{std:.2f}"


def markdown_table(rows: tuple[ReportRow, ...] | list[ReportRow]) -> str:
    """The results as a Markdown table, with the caption on the line above it."""
    head = ["Dataset", "Sampling", "Algorithm", "Seeds", *HEADERS]
    lines = [CAPTION, "", "| " + " | ".join(head) + " |", "|---|---|---|---:" + "|---:" * 4 + "|"]
    for r in rows:
        cells = [r.dataset, r.sampling, r.name, str(len(r.seeds))]
        cells += [_cell(r, m, " ± ") for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    return re.sub(r"([_&%#$])", r"\\\1", text)


def _latex_table(rows: list[ReportRow]) -> str:
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        r"\caption{" + _tex(CAPTION).replace("±", r"$\pm$") + "}",
        r"\label{tab:results}",
        r"\begin{tabular}{llllcccc}",
        r"\toprule",
        " & ".join(["Dataset", "Sampling", "Algorithm", "Seeds", *HEADERS]) + r" \\",
    ]
    for i, r in enumerate(rows):
        if i == 0 or (r.dataset, r.sampling) != (rows[i - 1].dataset, rows[i - 1].sampling):
            lines.append(r"\midrule")
        cells = [_tex(r.dataset), _tex(r.sampling), _tex(r.name), str(len(r.seeds))]
        lines.append(" & ".join(cells + [_cell(r, m, r" $\pm$ ") for m in METRICS]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def _csv_table(rows: list[ReportRow]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    stats = [f"{m}_{s}" for m in METRICS for s in ("mean", "std")]
    writer.writerow(["dataset", "sampling", "algo", "algorithm", "n_seeds", "seeds", *stats])
    for r in rows:
        numbers = [repr(d[m]) for m in METRICS for d in (r.mean, r.std)]
        writer.writerow(
            [r.dataset, r.sampling, r.algo, r.name, len(r.seeds), " ".join(r.seeds), *numbers]
        )
    return buffer.getvalue()


def _write_figure(path: Path, rows: list[ReportRow]) -> None:
    """Train/test success bars per row, and the per-element zero-shot success heatmap."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure  # no pyplot: no global backend, Agg renders the PNG

    n = len(rows)
    labels = [f"{r.dataset}/{r.sampling} {r.name}" for r in rows]
    fig = Figure(figsize=(max(8.0, 0.8 * n + 2), 5 + 0.35 * n), layout="constrained")
    bars, heat = fig.subplots(2, 1, height_ratios=[3, max(1.5, 0.35 * n)])
    x = np.arange(n)
    for offset, side in ((-0.2, "train"), (0.2, "test")):
        mean = [r.mean[f"{side}_success"] for r in rows]
        std = [r.std[f"{side}_success"] for r in rows]
        bars.bar(x + offset, mean, 0.4, yerr=std, capsize=3, label=side)
    bars.set_xticks(x, [label.replace(" ", "\n") for label in labels], fontsize=8)
    bars.set_ylim(0, 1.05)
    bars.set_ylabel("success rate")
    bars.set_title("Success per algorithm (mean ± std over seeds)")
    bars.legend()
    data = np.ma.masked_invalid([r.element_success for r in rows])
    image = heat.imshow(
        data, vmin=0, vmax=1, aspect="auto", cmap=colormaps["viridis"].with_extremes(bad="0.85")
    )
    heat.set_xticks(range(len(ELEMENTS)), ELEMENTS, rotation=90, fontsize=8)
    heat.set_yticks(range(n), labels, fontsize=8)
    heat.set_title("Zero-shot success per element (test tasks containing it; grey: none)")
    fig.colorbar(image, ax=heat, label="success rate")
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, format="png", dpi=100)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def run_report(cfg: Any, *, runs_dir: str | os.PathLike[str] | None = None) -> ReportResult:
    """Tables and figure of every evaluated run below `runs_dir` (default `runs`, `paths.runs`)."""
    runs = Path(runs_dir if runs_dir is not None else cfg.runs or cfg.paths.runs)
    if not runs.is_dir():
        raise UserError(f"no run directory {runs}; pass RUNS_DIR or paths.runs=...")
    out = Path(cfg.out) if cfg.out is not None else runs / "report"
    groups, problems, warnings = _collect(runs)
    if not groups:
        found = f" ({len(problems)} run(s) without it)" if problems else ""
        raise UserError(
            f"no evaluated runs under {runs}: no <run>/{EVAL_DIR}/{EPISODES}{found}; "
            "run compo eval first"
        )
    rows = [_row(key, groups[key]) for key in sorted(groups, key=_row_key)]
    missing = (*problems, *_missing_seeds(rows))
    written = [
        atomic_write_text(out / "results.csv", _csv_table(rows)),
        atomic_write_text(out / "results.md", markdown_table(rows)),
        atomic_write_text(out / "results.tex", _latex_table(rows)),
        atomic_write_text(out / "missing.txt", "".join(f"{line}\n" for line in missing)),
    ]
    _write_figure(out / "results.png", rows)
    return ReportResult(out, (*written, out / "results.png"), tuple(rows), missing, tuple(warnings))
