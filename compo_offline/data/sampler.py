"""Batches of transitions from a Replay: one vectorized gather per key, no Python loop.

Uniform sampling draws rows uniformly over all valid transitions (larger tasks more often);
balanced sampling draws the same number from every task. The paper's batch is #tasks × 256.
`TensorSampler` hands the batches to training as float32 tensors on any torch device.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import numpy as np

if TYPE_CHECKING:  # torch is imported only by the tensor path: `compo --help` never loads it
    import torch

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


Allocate = Callable[[tuple[int, ...], np.dtype], np.ndarray]


def empty_batch(replay: Replay, size: int, allocate: Allocate = np.empty) -> Batch:
    """Uninitialised arrays for batches of `size` rows of `replay` (see `gather`'s `out`).

    `allocate(shape, dtype)` makes each array (e.g. in pinned memory).
    """
    fields = {
        key: allocate((size, *source.shape[1:]), _dtype(key, source))
        for key, (source, _) in _sources(replay, replay.valid[:0]).items()
    }
    return Batch(**fields, rows=allocate((size,), replay.valid.dtype))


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


TENSOR_KEYS: Final = ("observations", "actions", "rewards", "next_observations", "terminals")
_COLUMNS: Final = ("rewards", "terminals")  # (B,) in a Batch, (B, 1) as tensors


def pinned(shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """A numpy array in page-locked host memory (CUDA copies from it run asynchronously)."""
    import torch

    size = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    buffer = torch.empty(size, dtype=torch.uint8, pin_memory=True)
    return buffer.numpy().view(dtype).reshape(shape)


class TensorSampler:
    """A Sampler's batches as float32 tensors on `device`: `TENSOR_KEYS`, rewards and terminals
    as (B, 1) columns. The tensors are valid until the next `sample()`.

    Rows are gathered straight into reused host arrays; observations cross to the device in the
    replay's dtype (float16 halves the copy) and become float32 there. On CUDA the host arrays
    are pinned and copied with `non_blocking=True`: two sets alternate, and a set is refilled
    only once a CUDA event says its last copy is done, which in a training loop it always is by
    then, so sampling never waits for the device. On the CPU the tensors share the arrays.
    Give it a Sampler made without `reuse` (it keeps its own arrays).
    """

    def __init__(self, sampler: Sampler, device: torch.device | str = "cpu") -> None:
        import torch

        self.sampler = sampler
        self.device = torch.device(device)
        self._async = self.device.type == "cuda"
        sets = 2 if self._async else 1
        allocate: Allocate = pinned if self._async else np.empty
        self._hosts = [
            empty_batch(sampler.replay, sampler.batch_size, allocate) for _ in range(sets)
        ]
        self._copied: list[Any] = [None] * sets  # a CUDA event per set, once copied from
        self._turn = 0

    def sample(self) -> dict[str, torch.Tensor]:
        """Draw one batch, on the device."""
        import torch

        turn, self._turn = self._turn, (self._turn + 1) % len(self._hosts)
        if self._copied[turn] is not None:
            self._copied[turn].synchronize()  # done long ago: the set before last
        host = gather(self.sampler.replay, self.sampler.rows(), self._hosts[turn])
        moved = {
            key: torch.from_numpy(getattr(host, key)).to(self.device, non_blocking=self._async)
            for key in TENSOR_KEYS
        }
        if self._async:
            self._copied[turn] = torch.cuda.Event()
            self._copied[turn].record(torch.cuda.current_stream(self.device))
        tensors = {key: tensor.float() for key, tensor in moved.items()}
        for key in _COLUMNS:
            tensors[key] = tensors[key].unsqueeze(1)
        return tensors
