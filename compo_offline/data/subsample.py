"""Whole-trajectory subsampling of one task's file to a row budget (the medium-replay rule).

When a file holds more rows than the budget, trajectories are drawn uniformly without
replacement until the budget is reached; the last one drawn is cut there and ends with a timeout,
so the result holds exactly the budget. A file within the budget is kept whole, in order.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from compo_offline.data.checks import RowChecks
from compo_offline.data.format import DTYPES, STORED_KEYS, row_shape
from compo_offline.data.reader import TaskFile
from compo_offline.data.writer import DatasetWriter


def subsample_episodes(
    lengths: np.ndarray, budget: int, rng: np.random.Generator
) -> list[tuple[int, int]]:
    """(episode index, rows kept) in the order drawn; only the last pair may be cut short."""
    if int(lengths.sum()) <= budget:
        return [(i, int(n)) for i, n in enumerate(lengths)]
    picks, left = [], budget
    for i in rng.permutation(len(lengths)):
        keep = min(int(lengths[i]), left)
        picks.append((int(i), keep))
        left -= keep
        if left == 0:
            break
    return picks


def episode_bounds(path: Path) -> np.ndarray:
    """(E, 2) start and stop rows of the file's episodes."""
    with TaskFile(path) as file:
        stops = np.flatnonzero(file.flags(RowChecks(path, None)).ends) + 1
    return np.stack([np.concatenate(([0], stops[:-1])), stops], axis=1)


def write_subsample(
    source: Path,
    writer: DatasetWriter,
    bounds: np.ndarray,
    picks: list[tuple[int, int]],
    bar: Any = None,
) -> None:
    """Copy the picked episodes of `source` into `writer`; a cut one ends with a timeout.

    `bar` (a tqdm bar) advances by each episode's rows."""
    with TaskFile(source) as file:
        for index, keep in picks:
            start, stop = (int(x) for x in bounds[index])
            rows = slice(start, start + keep)
            arrays: dict[str, np.ndarray] = {}
            for key in STORED_KEYS:
                dtype = np.uint8 if DTYPES[key] is np.bool_ else DTYPES[key]  # as stored
                arrays[key] = np.empty((keep, *row_shape(key)), dtype)
                file.read(key, rows, arrays[key])
            if start + keep < stop:  # cut at the budget: not an end the environment decided
                arrays["terminals"][-1], arrays["timeouts"][-1] = 0, 1
            writer.add_episode(**arrays)
            if bar is not None:
                bar.update(keep)
    if bar is not None:
        bar.close()
