"""Batches of transitions from a Replay: one vectorized gather per key, no Python loop.

Uniform sampling draws rows uniformly over all valid transitions (larger tasks more often);
balanced sampling draws the same number from every task. The paper's batch is #tasks × 256.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from compo_offline.data.format import DatasetError
from compo_offline.data.replay import Replay

PER_TASK_BATCH: Final = 256


@dataclass(frozen=True)
class Batch:
    """One batch of transitions: float32, observations in the replay's dtype (float16 or 32)."""

    observations: np.ndarray  # (B, OBS_DIM)
    actions: np.ndarray  # (B, ACTION_DIM)
    rewards: np.ndarray  # (B,)
    next_observations: np.ndarray  # (B, OBS_DIM); for a terminal row, its own observation
    terminals: np.ndarray  # (B,) 1.0 where the episode terminated
    task_index: np.ndarray  # (B,) position in replay.tasks
    rows: np.ndarray  # (B,) the replay rows drawn


def _sources(replay: Replay, rows: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each Batch field: the replay array it comes from and the rows to take."""
    next_rows = replay.next_rows(rows)
    return {
        "observations": (replay.observations, rows),
        "actions": (replay.actions, rows),
        "rewards": (replay.rewards, rows),
        "next_observations": (replay.observations, next_rows),
        "terminals": (replay.terminals, rows),
        "task_index": (replay.task_index, rows),
    }


def _dtype(key: str, source: np.ndarray) -> np.dtype:
    # Observations keep the storage dtype: numpy casts float16 slowly, torch on the device fast.
    keep = key in ("observations", "next_observations", "task_index")
    return source.dtype if keep else np.dtype(np.float32)


def gather(replay: Replay, rows: np.ndarray, out: Batch | None = None) -> Batch:
    """The transitions at `rows` (valid rows of `replay`), into `out`'s arrays when given."""
    sources = _sources(replay, rows)
    if out is None:
        fields = {k: np.asarray(a[i], dtype=_dtype(k, a)) for k, (a, i) in sources.items()}
        return Batch(**fields, rows=rows)
    for key, (source, index) in sources.items():
        target = getattr(out, key)
        if source.dtype == target.dtype:  # mode="clip" lets take write straight into `target`
            np.take(source, index, axis=0, out=target, mode="clip")
        else:
            target[...] = source[index]
    out.rows[...] = rows
    return out


def empty_batch(replay: Replay, size: int) -> Batch:
    """Uninitialised arrays for batches of `size` rows of `replay` (see `gather`'s `out`)."""
    fields = {
        key: np.empty((size, *source.shape[1:]), _dtype(key, source))
        for key, (source, _) in _sources(replay, replay.valid[:0]).items()
    }
    return Batch(**fields, rows=np.empty(size, replay.valid.dtype))


class Sampler:
    """Draws batches from `replay`; by default #tasks × 256 rows, uniform over transitions.

    With `reuse=True` every batch is gathered into the same arrays, overwritten by the next
    `sample()` (no fresh memory to fault in: about twice as fast for large batches); copy what
    must outlive a step.
    """

    def __init__(
        self,
        replay: Replay,
        *,
        batch_size: int | None = None,
        balanced: bool = False,
        seed: int = 0,
        reuse: bool = False,
    ) -> None:
        tasks = len(replay.tasks)
        self.replay = replay
        self.batch_size = tasks * PER_TASK_BATCH if batch_size is None else batch_size
        self.balanced = balanced
        self._rng = np.random.default_rng(seed)
        self._counts = np.diff(replay.valid_offsets)
        if self.batch_size < 1:
            raise DatasetError(f"batch_size must be >= 1, got {self.batch_size}")
        if not len(replay.valid):
            raise DatasetError("the replay has no valid transitions to sample")
        if balanced:
            if self.batch_size % tasks:
                raise DatasetError(
                    f"balanced sampling needs a batch size divisible by the {tasks} tasks, "
                    f"got {self.batch_size}"
                )
            empty = [str(t) for t, n in zip(replay.tasks, self._counts, strict=True) if n == 0]
            if empty:
                raise DatasetError(f"balanced sampling: no valid transitions in {', '.join(empty)}")
        self._out = empty_batch(replay, self.batch_size) if reuse else None

    def rows(self) -> np.ndarray:
        """Draw the rows of one batch."""
        valid = self.replay.valid
        if not self.balanced:
            return np.asarray(valid[self._rng.integers(0, len(valid), self.batch_size)])
        per_task = self.batch_size // len(self.replay.tasks)
        drawn = self._rng.integers(0, self._counts[:, None], (len(self._counts), per_task))
        return np.asarray(valid[(self.replay.valid_offsets[:-1, None] + drawn).ravel()])

    def sample(self) -> Batch:
        """Draw one batch."""
        return gather(self.replay, self.rows(), self._out)

    def rng_state(self) -> dict[str, Any]:
        """The random generator's state as plain data (for checkpoints)."""
        return dict(self._rng.bit_generator.state)

    def set_rng_state(self, state: dict[str, Any]) -> None:
        """Continue the draws from a `rng_state()`."""
        self._rng.bit_generator.state = state
