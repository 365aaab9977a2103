"""Transitions of a behaviour agent as dataset episodes: the rows every collector stores.

Collection (`collect.py`) and the PPO run's replay (`ppo_run.py`) both turn a stream of one env's
transitions into whole episodes in the store's keys, so they live below both of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from compo_offline.io import check_free_space

BYTES_PER_ROW: Final = 400  # ~0.4 GB per 1M rows while writing (raw parts + the assembled file)
KEYS: Final = ("observations", "actions", "rewards", "terminals", "timeouts", "successes")

Episode = dict[str, np.ndarray]  # one whole episode in the store's keys


def check_free_disk(root: Path, rows: int) -> None:
    """Stop before writing when the projected size (~0.4 GB per 1M rows) does not fit."""
    root.mkdir(parents=True, exist_ok=True)
    check_free_space(root, rows * BYTES_PER_ROW, f"{rows:,} rows")


def step_info(info: dict[str, Any]) -> dict[str, Any]:
    """The info of a pool step itself: after an auto-reset it is under `final_info`."""
    final = info.get("final_info")
    return info if final is None else final


@dataclass
class Recorder:
    """Turns one env's transitions into whole episodes, handed to `on_episode` as they end.

    Counts the episodes and their successes (an episode succeeds when any step does), and shows
    them on `bar` (a tqdm) when one is given, one update per row.
    """

    on_episode: Callable[[Episode], None]  # e.g. a DatasetWriter's add_episode
    bar: Any = None
    rows: dict[str, list[Any]] = field(default_factory=lambda: {k: [] for k in KEYS})
    episodes: int = 0
    successes: int = 0

    def record(
        self, obs: np.ndarray, action: np.ndarray, reward: float, terminated: bool,
        truncated: bool, info: dict[str, Any],
    ) -> None:  # fmt: skip
        """One transition with the action as executed; an episode end hands the episode on."""
        timeout = truncated and not terminated  # the published convention
        success = bool(info.get("success", False))
        row = (obs, np.clip(action, -1.0, 1.0), reward, terminated, timeout, success)
        for key, value in zip(KEYS, row, strict=True):
            self.rows[key].append(value)
        if self.bar is not None:
            self.bar.update(1)
        if terminated or truncated:
            self._write(cut=False)

    def finish(self) -> None:
        """Write the unfinished episode, cut with a timeout at its last row (budget reached)."""
        if self.rows["rewards"]:
            self._write(cut=True)

    def discard(self) -> None:
        """Forget the episode in progress."""
        self.rows = {k: [] for k in KEYS}

    def _write(self, cut: bool) -> None:
        arrays = {
            "observations": np.asarray(self.rows["observations"], np.float32),
            "actions": np.asarray(self.rows["actions"], np.float32),
            "rewards": np.asarray(self.rows["rewards"], np.float32),
            "terminals": np.asarray(self.rows["terminals"], bool),
            "timeouts": np.asarray(self.rows["timeouts"], bool),
            "successes": np.asarray(self.rows["successes"], bool),
        }
        if cut:
            arrays["timeouts"][-1] = True
        self.on_episode(arrays)
        self.episodes += 1
        self.successes += int(arrays["successes"].any())
        if self.bar is not None:
            rate = self.successes / self.episodes
            self.bar.set_postfix(episodes=self.episodes, success=f"{rate:.0%}")
        self.discard()
