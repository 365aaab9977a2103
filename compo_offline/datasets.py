"""The offline datasets: one table of their names, folders, aliases and behaviour agents.

`name` is what `dataset=` and `--dataset` take and what run directories, reports and help show;
`folder` is the dataset's folder below `data.root` (the published archives' name), and `aliases`
are the other folder names it is read from. The config (`conf/dataset/<name>.yaml`, whose folder
comes from here), the data store's layout, `compo collect`, `compo report` and the CLI help all
read this table. It imports nothing, so `compo --help` stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final


@dataclass(frozen=True)
class Dataset:
    """One offline dataset of the benchmark (or of this project)."""

    name: str  # dataset=, run directories, report rows
    folder: str  # below data.root
    aliases: tuple[str, ...]  # other folder names it is read from
    behaviour: str | None  # the behaviour agent `compo collect` runs (None: published only)
    summary: str  # one line for help texts


# In the paper's table order; scripted is this project's own.
DATASETS: Final = (
    Dataset("expert", "expert", (), "ppo", "multi-task PPO at 90% success per task"),
    Dataset("medium", "medium", (), "ppo", "multi-task PPO at 30% success per task"),
    Dataset("medium-replay", "medium-replay-subsampled", ("med-replay-subs",), "ppo",
            "PPO's transitions until 30% success, subsampled"),
    Dataset("warmstart", "warmstart", (), "sac", "every transition of one SAC agent per task"),
    Dataset("random", "random", (), None, "the 2023 release's random-like data"),
    Dataset("scripted", "scripted", (), "scripted", "episodes of the scripted expert"),
)  # fmt: skip

NAMES: Final = tuple(d.name for d in DATASETS)


def find_dataset(name: str) -> Dataset | None:
    """The dataset a name, folder or alias stands for; None when it is none of them."""
    for dataset in DATASETS:
        if name in (dataset.name, dataset.folder, *dataset.aliases):
            return dataset
    return None


def spellings(dataset: Dataset) -> tuple[str, ...]:
    """Every folder name a dataset is read from: its folder first, then its name and aliases."""
    return tuple(dict.fromkeys((dataset.folder, dataset.name, *dataset.aliases)))


def collected_by() -> dict[str, str]:
    """Dataset name -> the behaviour agent that collects it, for the collectable datasets."""
    return {d.name: d.behaviour for d in DATASETS if d.behaviour is not None}


def help_line(*, collectable: bool = False) -> str:
    """`expert (multi-task PPO ...), ...`: the datasets for a help text."""
    shown = [d for d in DATASETS if d.behaviour is not None or not collectable]
    return "; ".join(f"{d.name} ({d.summary})" for d in shown)
