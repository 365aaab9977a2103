"""What a task's `data.hdf5` holds, the problem records of the checks, and episode arithmetic.

Keys (composuite.md §6): `observations` (N, 93), `actions` (N, 8), `rewards` (N,), `terminals`
(N,), `timeouts` (N,) and the optional `successes` (N,), flags 0/1. Readers also accept (N, 1)
shapes, bool / integer / float flags, float64 arrays and an optional `next_observations` (checked
by `verify`, never loaded: the next observation is the next row, except at episode ends).
A timeout is cleared where the terminal flag is set, as the published training code does.
No h5py here: the checks and the loader share these pieces.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from compo_offline.errors import UserError
from compo_offline.tasks import ACTION_DIM, OBS_DIM

DATA_FILE: Final = "data.hdf5"
META_FILE: Final = "meta.json"

# Row width of each 2-D key; every other key is one value per row.
WIDTHS: Final[dict[str, int]] = {
    "observations": OBS_DIM,
    "actions": ACTION_DIM,
    "next_observations": OBS_DIM,
}
REQUIRED_KEYS: Final = ("observations", "actions", "rewards", "terminals", "timeouts")
OPTIONAL_KEYS: Final = ("successes", "next_observations")
FLAG_KEYS: Final = ("terminals", "timeouts", "successes")
# The keys a writer stores and a loader fills, with their in-memory dtypes.
STORED_KEYS: Final = ("observations", "actions", "rewards", "terminals", "timeouts", "successes")
DTYPES: Final[dict[str, type]] = {
    "observations": np.float32,
    "actions": np.float32,
    "rewards": np.float32,
    "terminals": np.bool_,
    "timeouts": np.bool_,
    "successes": np.bool_,
}


class DatasetError(UserError):
    """A dataset file, folder or request that cannot be used as asked."""


def row_shape(key: str) -> tuple[int, ...]:
    """The shape of one row of `key`: `(width,)` for 2-D keys, `()` for the others."""
    return (WIDTHS[key],) if key in WIDTHS else ()


@dataclass(frozen=True)
class Problem:
    """One finding of a check: which file, key and (first) row, and what is wrong."""

    file: Path
    message: str
    key: str | None = None
    row: int | None = None
    warning: bool = False

    def describe(self) -> str:
        """`FILE: key: row R: message`, leaving out the parts that do not apply."""
        parts = [str(self.file)]
        if self.key is not None:
            parts.append(self.key)
        if self.row is not None:
            parts.append(f"row {self.row}")
        return ": ".join([*parts, self.message])

    def line(self) -> str:
        """The one-line report: `error: ...` or `warning: ...`."""
        return f"{'warning' if self.warning else 'error'}: {self.describe()}"


def episode_ends(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Rows that end an episode; the last row always does (an unfinished episode is cut there)."""
    ends = terminals | timeouts
    if len(ends):
        ends[-1] = True
    return ends


def valid_mask(terminals: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Rows whose transition is usable: not an episode end, or a terminal (nothing to bootstrap).

    A truncated episode's last row has no stored next observation, so it is left out, as D4RL's
    `qlearning_dataset` does.
    """
    return ~ends | terminals


def success_flags(rewards: np.ndarray, successes: np.ndarray | None) -> np.ndarray:
    """Per-row success: the stored flags, else reward 1 (the paper's success rule)."""
    return successes if successes is not None else rewards == 1.0


@dataclass(frozen=True)
class EpisodeStats:
    """Episode count, success rate and return statistics of some rows."""

    episodes: int
    successes: int
    return_sum: float
    return_sq_sum: float
    return_min: float
    return_max: float
    longest: int

    @classmethod
    def of(cls, rewards: np.ndarray, ends: np.ndarray, success: np.ndarray) -> EpisodeStats:
        """Statistics of the episodes delimited by `ends` (see `episode_ends`)."""
        if not len(rewards):
            return cls(0, 0, 0.0, 0.0, float("nan"), float("nan"), 0)
        stops = np.flatnonzero(ends) + 1
        starts = np.concatenate(([0], stops[:-1]))
        returns = np.add.reduceat(rewards.astype(np.float64), starts)
        succeeded = np.maximum.reduceat(success.astype(np.uint8), starts)
        return cls(
            episodes=len(starts),
            successes=int(succeeded.sum()),
            return_sum=float(returns.sum()),
            return_sq_sum=float(np.square(returns).sum()),
            return_min=float(returns.min()),
            return_max=float(returns.max()),
            longest=int((stops - starts).max()),
        )

    def __add__(self, other: EpisodeStats) -> EpisodeStats:
        return EpisodeStats(
            self.episodes + other.episodes,
            self.successes + other.successes,
            self.return_sum + other.return_sum,
            self.return_sq_sum + other.return_sq_sum,
            float(np.fmin(self.return_min, other.return_min)),
            float(np.fmax(self.return_max, other.return_max)),
            max(self.longest, other.longest),
        )

    @property
    def success_rate(self) -> float:
        """Fraction of episodes with at least one success step."""
        return self.successes / self.episodes if self.episodes else float("nan")

    @property
    def return_mean(self) -> float:
        """Mean undiscounted episode return."""
        return self.return_sum / self.episodes if self.episodes else float("nan")

    @property
    def return_std(self) -> float:
        """Population standard deviation of the episode returns."""
        if not self.episodes:
            return float("nan")
        return float(np.sqrt(max(self.return_sq_sum / self.episodes - self.return_mean**2, 0.0)))

    def to_dict(self) -> dict[str, float | int]:
        """The figures written to `meta.json` and shown by `compo data info`."""
        return {
            "episodes": self.episodes,
            "success_rate": self.success_rate,
            "return_mean": self.return_mean,
            "return_std": self.return_std,
            "return_min": self.return_min,
            "return_max": self.return_max,
            "longest_episode": self.longest,
        }
