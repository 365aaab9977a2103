"""A process pool that steps many different tasks at once, several envs per worker process.

The tasks are split into contiguous groups, one per worker; each worker builds its group's envs
and steps them in order. One `step` is one message round trip per worker: the worker gets its
slice of the actions and sends back stacked arrays.

Design choices:
- Workers start with the `spawn` method: MuJoCo and OpenGL are not fork-safe, and a fresh
  interpreter inherits nothing from the parent (torch threads, GL contexts). `spawn` works on
  every platform; `forkserver` saved only ~0.05 s per pool of two here, which building one env
  (0.6–1.9 s) dwarfs.
- Same-step auto-reset: when an episode ends during `step`, the worker resets that env at once;
  `obs[i]` is the first observation of the new episode and `infos[i]` holds `final_observation`
  and `final_info` of the finished one. Every returned transition is real (Gymnasium's default
  next-step mode returns a step whose action is ignored).
- Seeding: `reset(seed=s)` seeds env i with `s + i`, so env i alone is reproduced by
  `make(tasks[i]).reset(seed=s + i)`, whatever the number of workers.
- Failures never hang: the parent waits on the pipes and on the process sentinels together, so
  an exception in an env, a dead worker or a silent one (see `timeout`) raises `WorkerError`
  naming the tasks, and the pool is closed. Workers ignore SIGINT, so Ctrl-C reaches only the
  parent, which terminates them; a parent that dies any other way takes them with it
  (`procs.exit_with_parent`).

The infos are a list of dicts, one per env, rather than Gymnasium's dict of arrays, so this is
not a `gymnasium.vector.VectorEnv`.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing as mp
import os
import pickle
import signal
import time
import traceback
import weakref
from collections.abc import Callable, Iterable, Iterator, Sequence
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from types import TracebackType
from typing import Any, Final, TypedDict, TypeGuard

import gymnasium
import numpy as np
import numpy.typing as npt
from gymnasium.spaces import Box

from compo_offline.errors import ReportedError, UserError
from compo_offline.procs import describe_exit, exit_with_parent
from compo_offline.tasks import Task

EnvFn = Callable[..., gymnasium.Env]
StepResult = tuple[
    npt.NDArray[Any],
    npt.NDArray[np.float64],
    npt.NDArray[np.bool_],
    npt.NDArray[np.bool_],
    list[dict[str, Any]],
]

_CLOSE_GRACE_S: Final = 5.0  # time the workers get to close their envs before SIGTERM
_REAP_S: Final = 1.0  # time a dying worker gets to report its exit code
_WAIT_PIECE_S: Final = 1.0  # the reply timeout is counted in waits up to this long
_START_S: Final = 60.0  # added to the build timeout: a fresh interpreter importing numpy, gymnasium


class InvalidCallError(UserError):
    """Actions, seeds or a mask the pool cannot use, or a call it cannot serve now."""


class WorkerError(ReportedError, RuntimeError):
    """A worker raised, died or stopped answering; `tasks` are the tasks it was running."""

    def __init__(self, message: str, tasks: Sequence[Task]) -> None:
        super().__init__(message)
        self.tasks = list(tasks)


class WorkerMemory(TypedDict):
    """Memory of one worker process, read from /proc/<pid>/status."""

    worker: int
    pid: int
    num_envs: int
    tasks: list[str]
    rss_bytes: int
    peak_rss_bytes: int


@contextlib.contextmanager
def single_torch_thread() -> Iterator[None]:
    """Run the block (a policy stepping a pool) with one torch CPU thread.

    While the workers step, extra torch threads in the main process only spin and take their
    cores: on 2 cores, 500 PPO steps of 2 envs took 30 s with torch's 2 threads and 3.8 s with 1.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def make_env(task: Task, **kwargs: Any) -> gymnasium.Env:
    """Build one CompoSuite env with `compo_offline.envs.make` (the default env factory)."""
    from compo_offline.envs import make  # not at the top: that package imports this module

    return make(task, **kwargs)


class VectorEnv:
    """Steps many different tasks at once in `num_workers` processes, several envs per process.

    Args:
        tasks: task names, 4-sequences or Tasks; duplicates are allowed.
        num_workers: processes to spread the tasks over in contiguous groups (default
            min(len(tasks), os.cpu_count())); more workers than tasks is reduced to one per task.
        env_fn: picklable module-level factory `env_fn(task, **env_kwargs) -> gymnasium.Env`
            whose envs have Box observation and action spaces of one shape.
        env_kwargs: keyword arguments passed to `env_fn` for every env.
        autoreset: reset an env in the same step its episode ends; when False, stepping a
            finished env is an error until `reset` (e.g. with `mask`) restarts it.
        timeout: seconds one env may take for one build, reset or step; a worker silent for
            longer than that times its number of envs (plus 60 s to start, when building) is
            declared hung (None: wait as long as the workers live).
    """

    def __init__(
        self,
        tasks: Iterable[str | Sequence[str | None] | Task],
        num_workers: int | None = None,
        *,
        env_fn: EnvFn = make_env,
        env_kwargs: dict[str, Any] | None = None,
        autoreset: bool = True,
        timeout: float | None = 120.0,
    ) -> None:
        self._tasks = [Task.parse(t) for t in tasks]
        n = len(self._tasks)
        if n == 0:
            raise InvalidCallError("VectorEnv needs at least one task")
        if num_workers is None:
            num_workers = os.cpu_count() or 1
        if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
            raise InvalidCallError(f"num_workers must be a positive int; got {num_workers!r}")
        if timeout is not None and not timeout > 0:
            raise InvalidCallError(f"timeout must be positive seconds or None; got {timeout!r}")
        try:
            pickle.dumps((env_fn, env_kwargs))
        except (pickle.PicklingError, AttributeError, TypeError) as e:
            raise InvalidCallError(
                f"env_fn and env_kwargs must be picklable (module-level), as the workers are "
                f"spawned: {e}"
            ) from None
        self._timeout = timeout
        self._autoreset = autoreset

        num_workers = min(num_workers, n)
        base, extra = divmod(n, num_workers)
        sizes = [base + (w < extra) for w in range(num_workers)]
        starts = list(itertools.accumulate(sizes, initial=0))
        self._bounds: list[tuple[int, int]] = list(itertools.pairwise(starts))

        self._procs: list[BaseProcess] = []
        self._conns: list[Connection] = []
        # Runs on close(), on garbage collection and at interpreter exit, whichever comes first.
        self._finalizer = weakref.finalize(self, _stop_workers, self._procs, self._conns)
        ctx = mp.get_context("spawn")
        try:
            for w, (lo, hi) in enumerate(self._bounds):
                parent_conn, child_conn = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker,
                    args=(
                        child_conn,
                        _EnvGroup(self._tasks[lo:hi], env_fn, env_kwargs, autoreset),
                        os.getpid(),
                    ),
                    name=f"VectorEnv-{w}",
                    daemon=True,
                )
                proc.start()
                child_conn.close()  # so the parent sees EOF when the worker dies
                self._procs.append(proc)
                self._conns.append(parent_conn)
            spaces = self._roundtrip(
                {w: ("build", None) for w in range(num_workers)}, extra_s=_START_S
            )
        except BaseException:
            self._finalizer()
            raise
        per_env = [pair for w in range(num_workers) for pair in spaces[w]]
        self.single_observation_space, self.single_action_space = self._check_spaces(per_env)

        obs_space = self.single_observation_space
        self._obs = np.zeros((n, *obs_space.shape), obs_space.dtype)
        self._running = np.zeros(n, dtype=bool)  # env has an episode that may be stepped

    # --- properties ---------------------------------------------------------------------------

    @property
    def num_envs(self) -> int:
        """Number of envs (one per task entry)."""
        return len(self._tasks)

    @property
    def num_workers(self) -> int:
        """Number of worker processes."""
        return len(self._bounds)

    @property
    def tasks(self) -> list[Task]:
        """The task of each env, in batch order."""
        return list(self._tasks)

    @property
    def closed(self) -> bool:
        """Whether the workers are stopped (by `close`, a worker failure or an interrupt)."""
        return not self._finalizer.alive

    # --- batched API --------------------------------------------------------------------------

    def reset(
        self,
        seed: int | Sequence[int | None] | None = None,
        *,
        mask: npt.ArrayLike | None = None,
    ) -> tuple[npt.NDArray[Any], list[dict[str, Any]]]:
        """Reset the envs (those where `mask` is True) and return the batched observations.

        `seed=s` seeds env i with `s + i`; a list gives each env its own seed (None: unseeded).
        Envs outside `mask` keep their episode: their row is their latest observation and their
        info is empty.
        """
        self._check_open()
        selected = self._parse_mask(mask)
        seeds = self._parse_seeds(seed)
        messages: dict[int, tuple[str, Any]] = {}
        for w, (lo, hi) in enumerate(self._bounds):
            chosen = [(i - lo, seeds[i]) for i in range(lo, hi) if selected[i]]
            if chosen:
                messages[w] = ("reset", chosen)
        replies = self._roundtrip(messages)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for w, (obs, worker_infos) in replies.items():
            lo = self._bounds[w][0]
            rows = [lo + j for j, _ in messages[w][1]]
            self._obs[rows] = obs
            for i, info in zip(rows, worker_infos, strict=True):
                infos[i] = info
        self._running |= selected
        return self._obs.copy(), infos

    def step(self, actions: npt.ArrayLike) -> StepResult:
        """Step each env with its row of `actions`: (obs, rewards, terminated, truncated, infos)."""
        self._check_open()
        batch = self._check_actions(actions)
        if not self._running.all():
            idle = np.flatnonzero(~self._running)
            raise InvalidCallError(
                f"no running episode in {self._describe(idle)} (finished or never reset); "
                "call reset() (reset(mask=...) for some envs) before step()"
            )
        replies = self._roundtrip(
            {w: ("step", batch[lo:hi]) for w, (lo, hi) in enumerate(self._bounds)}
        )
        parts = [replies[w] for w in range(self.num_workers)]
        self._obs = np.concatenate([p[0] for p in parts])
        rewards = np.concatenate([p[1] for p in parts])
        terminated = np.concatenate([p[2] for p in parts])
        truncated = np.concatenate([p[3] for p in parts])
        infos = [info for p in parts for info in p[4]]
        if not self._autoreset:
            self._running = ~(terminated | truncated)
        return self._obs.copy(), rewards, terminated, truncated, infos

    def memory_per_worker(self) -> list[WorkerMemory]:
        """Resident memory (now and peak) of each worker process and the envs it holds (Linux)."""
        self._check_open()
        report: list[WorkerMemory] = []
        for w, (proc, (lo, hi)) in enumerate(zip(self._procs, self._bounds, strict=True)):
            assert proc.pid is not None  # started processes have a pid
            status = _proc_status_kb(proc.pid) if proc.is_alive() else {}
            if "VmRSS" not in status:  # dead, or a zombie not yet reaped
                error = self._death_error(w)
                self._finalizer()
                raise error
            report.append(
                WorkerMemory(
                    worker=w,
                    pid=proc.pid,
                    num_envs=hi - lo,
                    tasks=[t.name for t in self._tasks[lo:hi]],
                    rss_bytes=status["VmRSS"] * 1024,
                    peak_rss_bytes=status["VmHWM"] * 1024,
                )
            )
        return report

    def close(self) -> None:
        """Stop the workers, letting them close their envs first; safe to call more than once."""
        if self.closed:
            return
        try:
            for conn in self._conns:
                with contextlib.suppress(OSError):  # a worker that is already gone
                    conn.send(("close", None))
            deadline = time.monotonic() + _CLOSE_GRACE_S
            for proc in self._procs:
                proc.join(max(0.0, deadline - time.monotonic()))
        finally:
            self._finalizer()

    def __enter__(self) -> VectorEnv:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- internals ----------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self.closed:
            raise InvalidCallError("this VectorEnv is closed (by close() or a worker failure)")

    def _check_spaces(
        self, per_env: list[tuple[gymnasium.Space, gymnasium.Space]]
    ) -> tuple[Box, Box]:
        """The spaces of env 0, after checking that every env has Box spaces of its shapes."""
        obs0, act0 = per_env[0]
        for i, (obs_space, act_space) in enumerate(per_env):
            if not (isinstance(obs_space, Box) and isinstance(act_space, Box)):
                problem = "VectorEnv needs Box spaces"
            elif (obs_space.shape, obs_space.dtype, act_space.shape, act_space.dtype) != (
                obs0.shape,
                obs0.dtype,
                act0.shape,
                act0.dtype,
            ):
                problem = f"env 0 has {obs0} and {act0}"
            else:
                continue
            self.close()
            raise InvalidCallError(
                f"{self._describe([i])} has spaces {obs_space} and {act_space}; {problem}"
            )
        assert isinstance(obs0, Box) and isinstance(act0, Box)  # checked in the loop
        return obs0, act0

    def _describe(self, indices: Iterable[int]) -> str:
        return ", ".join(f"env {i} ({self._tasks[i].name})" for i in indices)

    def _parse_mask(self, mask: npt.ArrayLike | None) -> npt.NDArray[np.bool_]:
        if mask is None:
            return np.ones(self.num_envs, dtype=bool)
        selected = np.asarray(mask)
        if selected.dtype != np.bool_ or selected.shape != (self.num_envs,):
            raise InvalidCallError(
                f"mask must be a bool array of shape ({self.num_envs},); "
                f"got {selected.dtype} of shape {selected.shape}"
            )
        return selected

    def _parse_seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        n = self.num_envs
        if seed is None:
            return [None] * n
        if _is_seed(seed):
            return [int(seed) + i for i in range(n)]
        seeds = list(seed) if isinstance(seed, (Sequence, np.ndarray)) else None
        if (
            isinstance(seed, str)
            or seeds is None
            or len(seeds) != n
            or not all(s is None or _is_seed(s) for s in seeds)
        ):
            raise InvalidCallError(
                f"seed must be None, a non-negative int (env i gets seed + i) or a list of {n} "
                f"non-negative ints or None; got {seed!r}"
            )
        return [None if s is None else int(s) for s in seeds]

    def _check_actions(self, actions: npt.ArrayLike) -> npt.NDArray[Any]:
        expected = (self.num_envs, *self.single_action_space.shape)
        try:
            with np.errstate(over="ignore"):  # an overflow becomes inf, reported below
                batch = np.asarray(actions, dtype=self.single_action_space.dtype)
        except (TypeError, ValueError):
            raise InvalidCallError(f"actions must be a numeric array of shape {expected}") from None
        if batch.shape != expected:
            raise InvalidCallError(
                f"actions have shape {batch.shape}; expected {expected} "
                f"(one action of shape {self.single_action_space.shape} per env)"
            )
        not_finite = ~np.isfinite(batch).reshape(self.num_envs, -1).all(axis=1)
        if not_finite.any():
            raise InvalidCallError(
                f"actions of {self._describe(np.flatnonzero(not_finite))} are not finite "
                "(NaN or inf)"
            )
        return batch

    def _roundtrip(
        self, messages: dict[int, tuple[str, Any]], extra_s: float = 0.0
    ) -> dict[int, Any]:
        """Send each worker its message and gather the replies; any failure closes the pool.

        A worker may take `timeout` seconds per env it holds, plus `extra_s`.
        """
        try:
            for w, message in messages.items():
                try:
                    self._conns[w].send(message)
                except OSError:  # broken pipe: the worker is gone
                    raise self._death_error(w) from None
            return self._gather(list(messages), extra_s)
        except BaseException:  # incl. KeyboardInterrupt: replies are pending, so stop everyone
            self._finalizer()
            raise

    def _gather(self, workers: list[int], extra_s: float) -> dict[int, Any]:
        owner: dict[Any, int] = {}  # pipes and process sentinels
        for w in workers:
            owner[self._conns[w]] = owner[self._procs[w].sentinel] = w
        budget = None
        if self._timeout is not None and workers:
            budget = self._timeout * max(len(self._group(w)) for w in workers) + extra_s
        # The budget is spent in short waits, each counted at most its own length: a process
        # suspended for longer than the budget (SIGSTOP, a laptop's sleep) with its workers
        # does not find it spent when it runs again.
        piece = None if budget is None else min(_WAIT_PIECE_S, budget / 4)
        waited = 0.0
        replies: dict[int, Any] = {}
        while len(replies) < len(workers):
            waiting = [obj for obj, w in owner.items() if w not in replies]
            start = time.monotonic()
            ready = wait(waiting, timeout=piece)
            if piece is not None:
                waited += min(time.monotonic() - start, piece)
            if not ready and budget is not None and waited < budget:
                continue
            if not ready:
                silent = [w for w in workers if w not in replies]
                tasks = [t for w in silent for t in self._group(w)]
                raise WorkerError(
                    f"no reply within {budget:g} s from worker(s) {silent} "
                    f"(tasks {', '.join(t.name for t in tasks)}); an env hangs or is too slow "
                    "for the timeout",
                    tasks,
                )
            for w in sorted({owner[obj] for obj in ready}):  # pipe and sentinel may both be ready
                conn = self._conns[w]
                # A worker may reply and then exit; read what it sent before judging it dead.
                try:
                    if not conn.poll():
                        raise EOFError
                    status, payload = conn.recv()
                except (EOFError, OSError):
                    raise self._death_error(w) from None
                if status == "error":
                    task_name, text = payload
                    raise WorkerError(
                        f"task {task_name} raised in worker {w}:\n{text}", [Task.parse(task_name)]
                    )
                replies[w] = payload
        return {w: replies[w] for w in workers}

    def _group(self, w: int) -> list[Task]:
        lo, hi = self._bounds[w]
        return self._tasks[lo:hi]

    def _death_error(self, w: int) -> WorkerError:
        proc = self._procs[w]
        proc.join(_REAP_S)
        tasks = self._group(w)
        return WorkerError(
            f"worker {w} (pid {proc.pid}, tasks {', '.join(t.name for t in tasks)}) "
            f"died: {describe_exit(proc.exitcode)}",
            tasks,
        )


# --- worker side ----------------------------------------------------------------------------


class _EnvGroup:
    """The envs of one worker; `current` names the task being run, for error reports."""

    def __init__(
        self,
        tasks: list[Task],
        env_fn: EnvFn,
        env_kwargs: dict[str, Any] | None,
        autoreset: bool,
    ) -> None:
        self.tasks = tasks
        self.env_fn = env_fn
        self.env_kwargs = dict(env_kwargs or {})
        self.autoreset = autoreset
        self.envs: list[gymnasium.Env] = []
        self.current = ""

    def build(self, _: None) -> list[tuple[gymnasium.Space, gymnasium.Space]]:
        for task in self.tasks:
            self.current = task.name
            self.envs.append(self.env_fn(task, **self.env_kwargs))
        return [(env.observation_space, env.action_space) for env in self.envs]

    def reset(self, seeds: list[tuple[int, int | None]]) -> tuple[np.ndarray, list[dict]]:
        obs, infos = [], []
        for i, seed in seeds:
            self.current = self.tasks[i].name
            first, info = self.envs[i].reset(seed=seed)
            obs.append(first)
            infos.append(info)
        return self._stack(obs), infos

    def step(self, actions: np.ndarray) -> StepResult:
        obs, rewards, terminated, truncated, infos = [], [], [], [], []
        for task, env, action in zip(self.tasks, self.envs, actions, strict=True):
            self.current = task.name
            ob, reward, term, trunc, info = env.step(action)
            if self.autoreset and (term or trunc):
                final = {"final_observation": ob, "final_info": info}
                ob, reset_info = env.reset()
                info = {**reset_info, **final}
            obs.append(ob)
            rewards.append(reward)
            terminated.append(term)
            truncated.append(trunc)
            infos.append(info)
        return (
            self._stack(obs),
            np.asarray(rewards, dtype=np.float64),
            np.asarray(terminated, dtype=bool),
            np.asarray(truncated, dtype=bool),
            infos,
        )

    def close(self) -> None:
        for task, env in zip(self.tasks, self.envs, strict=False):
            self.current = task.name
            env.close()

    def _stack(self, obs: list[np.ndarray]) -> np.ndarray:
        return np.stack(obs).astype(self.envs[0].observation_space.dtype, copy=False)


def _worker(conn: Connection, group: _EnvGroup, parent: int) -> None:
    """Serve the parent's commands for one group of envs until told to close."""
    exit_with_parent(parent)  # a busy worker never notices the closed pipe
    # Ctrl-C reaches the whole process group; the parent decides when workers stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    handlers: dict[str, Callable[[Any], Any]] = {
        "build": group.build,
        "reset": group.reset,
        "step": group.step,
    }
    with contextlib.suppress(EOFError, BrokenPipeError, ConnectionResetError):  # parent gone
        while True:
            command, data = conn.recv()
            if command == "close":
                group.close()
                return
            try:
                conn.send(("ok", handlers[command](data)))  # pickles first: a bad reply raises here
            except (BrokenPipeError, ConnectionResetError):
                return  # the parent is gone
            except Exception:
                conn.send(("error", (group.current, traceback.format_exc())))
                return


def _stop_workers(procs: list[BaseProcess], conns: list[Connection]) -> None:
    """Terminate the workers still alive, reap them all and close the pipes."""
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(_CLOSE_GRACE_S)
        if proc.is_alive():  # ignored SIGTERM
            proc.kill()
            proc.join()
        proc.close()
    for conn in conns:
        conn.close()


def _is_seed(value: object) -> TypeGuard[int | np.integer[Any]]:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and bool(value >= 0)


def _proc_status_kb(pid: int) -> dict[str, int]:
    """The `kB` fields of /proc/<pid>/status (VmRSS, VmHWM, ...)."""
    fields: dict[str, int] = {}
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            key, _, value = line.partition(":")
            if value.strip().endswith(" kB"):
                fields[key] = int(value.split()[0])
    return fields
