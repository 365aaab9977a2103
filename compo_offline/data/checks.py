"""Row-level checks of one data file, fed block by block; shared by `verify` and the loader.

Each kind of finding keeps its first row and a count of the rows it affects, so a file with a
million bad rows still gives one line per key and kind.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from compo_offline.data.format import META_FILE, DatasetError, Problem, episode_ends
from compo_offline.io import sha256_file
from compo_offline.tasks import HORIZON, ONE_HOT_KEYS, Task, observation_layout

# (low, high) of the keys whose values have a published range; outside it is a warning.
RANGES = {"actions": (-1.0, 1.0), "rewards": (0.0, 1.0)}


@dataclass
class _Finding:
    row: int
    count: int
    message: str
    warning: bool
    unit: str


class RowChecks:
    """Collects the findings of one file; `problems()` turns them into one Problem each."""

    def __init__(self, file: Path, task: Task | None, horizon: int = HORIZON) -> None:
        self.file = file
        self.task = task
        self.horizon = horizon
        self._findings: dict[tuple[str, str], _Finding] = {}
        layout = observation_layout(True)
        columns = range(layout.dim)
        self._id_columns = np.array(
            [i for axis in ONE_HOT_KEYS for i in columns[layout.one_hot_slice(axis)]]
        )
        self._expected_ids = (
            np.asarray(layout.encode_task(task), dtype=np.float32) if task is not None else None
        )

    def note(
        self,
        key: str,
        kind: str,
        rows: np.ndarray,
        start: int,
        message: str,
        *,
        warning: bool = False,
        unit: str = "rows",
    ) -> None:
        """Record that `rows` (counted from `start`) of `key` show the finding `kind`."""
        found = self._findings.get((key, kind))
        if found is None:
            first = start + int(rows[0])
            self._findings[(key, kind)] = _Finding(first, len(rows), message, warning, unit)
        else:
            found.count += len(rows)

    def values(self, key: str, start: int, block: np.ndarray) -> None:
        """Check a block of rows of a float key that starts at row `start`."""
        bad = ~np.isfinite(block)
        if bad.any():
            rows = np.flatnonzero(bad.reshape(len(block), -1).any(axis=1))
            value = block[rows[0]].reshape(-1)[bad[rows[0]].reshape(-1)][0]
            self.note(key, "non-finite", rows, start, f"value {value} is not finite")
        if key in RANGES:
            low, high = RANGES[key]
            outside = (block < low) | (block > high)
            if outside.any():
                rows = np.flatnonzero(outside.reshape(len(block), -1).any(axis=1))
                value = block[rows[0]].reshape(-1)[outside[rows[0]].reshape(-1)][0]
                message = f"value {value:g} is outside [{low:g}, {high:g}]"
                self.note(key, "range", rows, start, message, warning=True)
        if key == "observations" and self._expected_ids is not None:
            wrong = (block[:, self._id_columns] != self._expected_ids).any(axis=1)
            if wrong.any():
                rows = np.flatnonzero(wrong)
                seen = observation_layout(True).decode_task(block[rows[0]].tolist())
                self.note(
                    key,
                    "task-ids",
                    rows,
                    start,
                    f"one-hot task ids say {seen}, the folder says {self.task}",
                )

    def flag(self, key: str, raw: np.ndarray) -> np.ndarray:
        """Check a whole flag array (any dtype, one value per row); return it as bool."""
        if raw.dtype == np.bool_:
            return raw
        bad = (raw != 0) & (raw != 1)
        if bad.any():
            rows = np.flatnonzero(bad)
            self.note(key, "flag", rows, 0, f"flag value {raw[rows[0]]} is not 0 or 1")
        return raw != 0

    def episodes(self, terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
        """Check where episodes end (last row, horizon); return the episode-end mask."""
        rows = len(terminals)
        if rows and not (terminals[-1] or timeouts[-1]):
            self.note(
                "terminals",
                "unfinished",
                np.array([rows - 1]),
                0,
                "the last row is not an episode end (neither terminal nor timeout)",
            )
        ends = episode_ends(terminals, timeouts)
        stops = np.flatnonzero(ends) + 1
        lengths = np.diff(stops, prepend=0)
        long = np.flatnonzero(lengths > self.horizon)
        if len(long):
            starts = stops[long] - lengths[long]
            self.note(
                "timeouts",
                "long-episode",
                starts,
                0,
                f"episode of {lengths[long[0]]} steps (starting here) is longer than the "
                f"horizon of {self.horizon}",
                warning=True,
                unit="episodes",
            )
        return ends

    def problems(self) -> list[Problem]:
        """One Problem per key and kind, naming the first row and how many rows are affected."""
        out = []
        for (key, _), found in self._findings.items():
            more = f" ({found.count} {found.unit})" if found.count > 1 else ""
            out.append(Problem(self.file, found.message + more, key, found.row, found.warning))
        return out

    def raise_errors(self) -> None:
        """Raise a DatasetError naming the first error found so far, if any."""
        errors = [p for p in self.problems() if not p.warning]
        if errors:
            more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
            raise DatasetError(f"{errors[0].describe()}{more}; `compo data verify` lists them all")


def meta_problems(path: Path, rows: int, *, checksum: bool = True) -> list[Problem]:
    """Compare a data file of `rows` rows with the `meta.json` beside it, when there is one.

    `checksum=False` skips the sha256, which reads the whole file.
    """
    meta_path = path.parent / META_FILE
    if not meta_path.is_file():
        return []
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        return [Problem(meta_path, f"not readable JSON: {' '.join(str(err).split())}")]
    if not isinstance(meta, dict):
        return [Problem(meta_path, "not a JSON object")]
    problems = []
    if checksum and "sha256" in meta and meta["sha256"] != sha256_file(path):
        problems.append(
            Problem(path, f"sha256 checksum does not match {META_FILE} (the file changed)")
        )
    if "rows" in meta and meta["rows"] != rows:
        problems.append(Problem(meta_path, f"says {meta['rows']} rows, the file has {rows}"))
    return problems
