"""The process pool: batching, seeding, same-step auto-reset, failures and shutdown.

Most tests drive `FakeEnv`, whose observation echoes what happened, so every transition can be
checked exactly; one `sim` test runs two real tasks through the default factory.
"""

from __future__ import annotations

import gc
import itertools
import multiprocessing as mp
import os
import signal
import time
import types
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.spaces import Box

from compo_offline.envs.vector import InvalidCallError, VectorEnv, WorkerError
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task, all_tasks

# Lengths 2, 3, 4, 2, 3; the Push task (index 1) ends by termination, the others by truncation.
# With two workers, worker 0 holds the first three and worker 1 the last two.
TASKS = [t.name for t in all_tasks()[:5]]


class FakeEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """obs = [task index, step in episode, sum of the last action, a draw made at reset].

    `fault=(task name, kind, n)` misbehaves in that task: at its n-th step since construction
    "raise", "exit" (os._exit(3)), "sleep" or "sigint" (Ctrl-C to the parent, then sleep), or
    "slow" (replies after 0.5 s); or at construction "build" (raise) and "wide" (a 5-dim
    observation).
    """

    observation_space = Box(-np.inf, np.inf, (4,), np.float32)
    action_space = Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def __init__(self, task: Task, fault: tuple[str, str, int] | None = None) -> None:
        self.index = all_tasks().index(task)
        self.length = 2 + self.index % 3
        self.terminates = task.objective == "Push"
        self.fault = fault if fault is not None and fault[0] == task.name else None
        self.total_steps = self.t = self.episodes = 0
        self.draw = np.float32(0.0)
        if self.fault and self.fault[1] == "build":
            raise RuntimeError(f"cannot build {task.name}")
        if self.fault and self.fault[1] == "wide":
            self.observation_space = Box(-np.inf, np.inf, (5,), np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        self.episodes += 1
        self.draw = np.float32(self.np_random.random())
        return self._obs(np.float32(0.0)), {"episode": self.episodes}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.total_steps += 1
        if self.fault and self.fault[2] == self.total_steps:
            kind = self.fault[1]
            if kind == "raise":
                raise RuntimeError("boom in step")
            if kind == "exit":
                os._exit(3)
            if kind == "sigint":
                os.kill(os.getppid(), signal.SIGINT)  # spawned: the parent is the pool's process
            time.sleep(0.5 if kind == "slow" else 30)
        self.t += 1
        total = np.sum(action)
        done = self.t == self.length
        info = {"t": self.t, "success": done}
        return (
            self._obs(total),
            float(total),
            done and self.terminates,
            done and not self.terminates,
            info,
        )

    def _obs(self, total: np.float32) -> np.ndarray:
        return np.array([self.index, self.t, total, self.draw], dtype=np.float32)


def actions_seq(steps: int, n: int = len(TASKS)) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32) for _ in range(steps)]


def worker_pids(vec: VectorEnv) -> list[int]:
    return [r["pid"] for r in vec.memory_per_worker()]


def assert_stopped(vec: VectorEnv, pids: list[int]) -> None:
    """The pool is closed and its workers are reaped (no orphans, no zombies)."""
    assert vec.closed
    assert not {p.pid for p in mp.active_children()} & set(pids)
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    with pytest.raises(InvalidCallError, match="closed"):
        vec.step(np.zeros((vec.num_envs, ACTION_DIM)))


@pytest.fixture(scope="module")
def pool() -> Iterator[VectorEnv]:
    with VectorEnv(TASKS, num_workers=2, env_fn=FakeEnv) as vec:
        yield vec


def test_batched_shapes_and_contiguous_groups(pool: VectorEnv) -> None:
    assert (pool.num_envs, pool.num_workers) == (5, 2)
    assert pool.tasks == [Task.parse(t) for t in TASKS]
    assert pool.single_observation_space == FakeEnv.observation_space
    assert pool.single_action_space == FakeEnv.action_space

    obs, infos = pool.reset(seed=0)
    assert obs.shape == (5, 4) and obs.dtype == np.float32
    assert all(set(info) == {"episode"} for info in infos)
    assert obs[:, 0].tolist() == [0, 1, 2, 3, 4]  # batch order is task order

    obs, rewards, terminated, truncated, infos = pool.step(actions_seq(1)[0])
    assert obs.shape == (5, 4) and obs.dtype == np.float32
    assert rewards.shape == (5,) and rewards.dtype == np.float64
    assert terminated.shape == truncated.shape == (5,)
    assert terminated.dtype == truncated.dtype == np.bool_
    assert len(infos) == 5 and all(isinstance(info, dict) for info in infos)


def test_memory_report_has_one_entry_per_worker(pool: VectorEnv) -> None:
    report = pool.memory_per_worker()
    assert [r["worker"] for r in report] == [0, 1]
    assert [r["num_envs"] for r in report] == [3, 2]
    assert [r["tasks"] for r in report] == [TASKS[:3], TASKS[3:]]
    assert len({r["pid"] for r in report} | {os.getpid()}) == 3
    for r in report:
        assert 10 * 2**20 < r["rss_bytes"] <= r["peak_rss_bytes"] < 2 * 2**30  # bytes, not kB


def test_reset_seeds_env_i_with_seed_plus_i(pool: VectorEnv) -> None:
    obs, _ = pool.reset(seed=11)
    alone = [FakeEnv(Task.parse(t)).reset(seed=11 + i)[0] for i, t in enumerate(TASKS)]
    np.testing.assert_array_equal(obs, np.stack(alone))
    assert len(set(obs[:, 3].tolist())) == 5  # the envs draw independently

    obs_list, _ = pool.reset(seed=[11, 12, 13, 14, 15])
    np.testing.assert_array_equal(obs_list, obs)
    obs_some, _ = pool.reset(seed=[3, None, 13, None, 15])
    assert obs_some[0, 3] == FakeEnv(Task.parse(TASKS[0])).reset(seed=3)[0][3]
    np.testing.assert_array_equal(obs_some[[2, 4]], obs[[2, 4]])


def test_same_step_autoreset_returns_only_real_transitions(pool: VectorEnv) -> None:
    obs, infos = pool.reset(seed=0)
    lengths = [2, 3, 4, 2, 3]
    episodes = [info["episode"] for info in infos]
    ended = [0] * 5
    for actions in actions_seq(8):
        prev = obs
        obs, rewards, terminated, truncated, infos = pool.step(actions)
        for i in range(5):
            total = np.sum(actions[i])
            done = terminated[i] or truncated[i]
            stepped = infos[i]["final_observation"] if done else obs[i]
            # one real step from the previous observation, with this step's action
            assert stepped[1] == prev[i, 1] + 1
            assert stepped[2] == total and rewards[i] == float(total)
            assert stepped[3] == prev[i, 3]  # same episode
            if done:
                ended[i] += 1
                episodes[i] += 1
                assert stepped[1] == lengths[i]
                assert (terminated[i], truncated[i]) == (i == 1, i != 1)
                assert infos[i]["final_info"] == {"t": lengths[i], "success": True}
                assert infos[i]["episode"] == episodes[i]  # the new episode's reset info
                assert obs[i, 1] == 0 and obs[i, 2] == 0  # the new episode's first observation
            else:
                assert infos[i] == {"t": obs[i, 1], "success": False}
    assert ended == [4, 2, 2, 4, 2]


def rollout(vec: VectorEnv, seed: int, steps: int) -> list[Any]:
    out: list[Any] = [vec.reset(seed=seed)[0]]
    for actions in actions_seq(steps):
        obs, rewards, terminated, truncated, infos = vec.step(actions)
        finals = [info.get("final_observation", np.zeros(4, np.float32)) for info in infos]
        out += [obs, rewards, terminated, truncated, np.stack(finals)]
    return out


def test_same_seed_same_results_whatever_the_number_of_workers(pool: VectorEnv) -> None:
    with VectorEnv(TASKS, num_workers=1, env_fn=FakeEnv) as single:
        expected = rollout(single, seed=5, steps=9)
    got = rollout(pool, seed=5, steps=9)
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(rollout(pool, seed=6, steps=0)[0], expected[0])


def test_bad_calls_raise_clear_errors_and_keep_the_pool(pool: VectorEnv) -> None:
    pool.reset(seed=0)
    good = np.zeros((5, ACTION_DIM))
    with pytest.raises(InvalidCallError, match=r"actions have shape \(5, 7\); expected \(5, 8\)"):
        pool.step(np.zeros((5, 7)))
    with pytest.raises(InvalidCallError, match=r"actions have shape \(8,\); expected \(5, 8\)"):
        pool.step(np.zeros(8))
    for bad in (np.nan, np.inf, 1e39):  # 1e39 overflows float32
        actions = good.copy()
        actions[3, 2] = bad
        with pytest.raises(
            InvalidCallError, match=r"env 3 \(IIWA_Box_None_Trashcan\) are not finite"
        ):
            pool.step(actions)
    with pytest.raises(InvalidCallError, match="numeric array"):
        pool.step([["a"] * ACTION_DIM] * 5)
    for seed in (-1, True, "3", [1, 2], [1, 2, 3, 4, -5]):
        with pytest.raises(InvalidCallError, match="seed must be"):
            pool.reset(seed=seed)  # type: ignore[arg-type]
    with pytest.raises(InvalidCallError, match=r"mask must be a bool array of shape \(5,\)"):
        pool.reset(mask=[1, 0, 0, 0, 0])
    assert not pool.closed
    assert pool.step(good)[0].shape == (5, 4)


def test_without_autoreset_a_finished_env_must_be_reset() -> None:
    # More workers than tasks: one per task.
    with VectorEnv(TASKS[:2], num_workers=4, env_fn=FakeEnv, autoreset=False) as vec:
        assert vec.num_workers == 2
        a = np.zeros((2, ACTION_DIM))
        with pytest.raises(InvalidCallError, match="never reset"):
            vec.step(a)
        vec.reset(seed=0)
        vec.step(a)
        obs, _, terminated, truncated, infos = vec.step(a)
        assert truncated.tolist() == [True, False] and not terminated.any()
        assert obs[:, 1].tolist() == [2, 2] and "final_observation" not in infos[0]
        with pytest.raises(InvalidCallError, match=r"env 0 \(IIWA_Box_None_PickPlace\)"):
            vec.step(a)
        obs, infos = vec.reset(mask=terminated | truncated)
        assert obs[:, 1].tolist() == [0, 2] and infos[1] == {}
        obs, _, terminated, _, _ = vec.step(a)
        assert obs[:, 1].tolist() == [1, 3] and terminated.tolist() == [False, True]
    assert vec.closed
    vec.close()  # a second close is fine


def test_exception_in_an_env_names_the_task_and_stops_the_pool() -> None:
    vec = VectorEnv(
        TASKS, num_workers=2, env_fn=FakeEnv, env_kwargs={"fault": (TASKS[3], "raise", 2)}
    )
    pids = worker_pids(vec)
    vec.reset(seed=0)
    vec.step(np.zeros((5, ACTION_DIM)))
    with pytest.raises(WorkerError, match=f"task {TASKS[3]} raised in worker 1") as err:
        vec.step(np.zeros((5, ACTION_DIM)))
    assert "Traceback" in str(err.value) and "RuntimeError: boom in step" in str(err.value)
    assert err.value.tasks == [Task.parse(TASKS[3])]
    assert_stopped(vec, pids)


def test_failures_while_building_stop_every_worker() -> None:
    before = {p.pid for p in mp.active_children()}
    with pytest.raises(WorkerError, match=f"task {TASKS[4]} raised") as err:
        VectorEnv(
            TASKS, num_workers=2, env_fn=FakeEnv, env_kwargs={"fault": (TASKS[4], "build", 0)}
        )
    assert f"RuntimeError: cannot build {TASKS[4]}" in str(err.value)
    with pytest.raises(
        InvalidCallError, match=r"env 2 \(IIWA_Box_None_Shelf\) has spaces Box.*\(5,\)"
    ):
        VectorEnv(TASKS, num_workers=2, env_fn=FakeEnv, env_kwargs={"fault": (TASKS[2], "wide", 0)})
    assert {p.pid for p in mp.active_children()} <= before
    with pytest.raises(InvalidCallError, match="at least one task"):
        VectorEnv([], env_fn=FakeEnv)
    with pytest.raises(InvalidCallError, match="num_workers must be a positive int"):
        VectorEnv(TASKS, num_workers=0, env_fn=FakeEnv)
    with pytest.raises(InvalidCallError, match="env_fn and env_kwargs must be picklable"):
        VectorEnv(TASKS, env_fn=lambda task: FakeEnv(task))


def test_worker_dying_mid_step_names_its_tasks_quickly() -> None:
    vec = VectorEnv(
        TASKS, num_workers=2, env_fn=FakeEnv, env_kwargs={"fault": (TASKS[1], "exit", 1)}
    )
    pids = worker_pids(vec)
    vec.reset(seed=0)
    start = time.monotonic()
    with pytest.raises(
        WorkerError, match=r"worker 0 \(pid \d+, tasks .*\) died: exit code 3"
    ) as err:
        vec.step(np.zeros((5, ACTION_DIM)))
    assert time.monotonic() - start < 5
    assert err.value.tasks == [Task.parse(t) for t in TASKS[:3]]
    assert ", ".join(TASKS[:3]) in str(err.value) and TASKS[3] not in str(err.value)
    assert_stopped(vec, pids)


@pytest.mark.parametrize("call", ["step", "memory_per_worker"])
def test_worker_killed_while_idle_names_its_tasks(call: str) -> None:
    vec = VectorEnv(TASKS, num_workers=2, env_fn=FakeEnv)
    pids = worker_pids(vec)
    vec.reset(seed=0)
    os.kill(pids[1], signal.SIGKILL)
    os.waitid(os.P_PID, pids[1], os.WEXITED | os.WNOWAIT)  # dead, left for the pool to reap
    with pytest.raises(WorkerError, match=r"worker 1 .* died: killed by SIGKILL") as err:
        if call == "step":
            vec.step(np.zeros((5, ACTION_DIM)))
        else:
            vec.memory_per_worker()
    assert err.value.tasks == [Task.parse(t) for t in TASKS[3:]]
    assert_stopped(vec, pids)


def test_dropping_the_pool_stops_its_workers() -> None:
    vec = VectorEnv(TASKS[:2], env_fn=FakeEnv)
    pids = worker_pids(vec)
    del vec
    gc.collect()
    assert not {p.pid for p in mp.active_children()} & set(pids)


def test_silent_worker_times_out() -> None:
    vec = VectorEnv(
        TASKS[:2], env_fn=FakeEnv, env_kwargs={"fault": (TASKS[1], "sleep", 1)}, timeout=0.3
    )
    pids = worker_pids(vec)
    vec.reset(seed=0)
    start = time.monotonic()
    with pytest.raises(
        WorkerError, match=rf"no reply within 0.3 s from worker\(s\) \[1\] \(tasks {TASKS[1]}\)"
    ):
        vec.step(np.zeros((2, ACTION_DIM)))
    assert time.monotonic() - start < 3
    assert_stopped(vec, pids)


def test_a_suspended_pool_does_not_time_out_on_waking(monkeypatch: pytest.MonkeyPatch) -> None:
    """A process stopped longer than the timeout (SIGSTOP, a laptop's sleep) with its workers
    finds its clock jumped on waking: the timeout counts only the waits it made while running."""
    import compo_offline.envs.vector as vector

    vec = VectorEnv(
        TASKS[:2], env_fn=FakeEnv, env_kwargs={"fault": (TASKS[1], "slow", 1)}, timeout=2.0
    )
    vec.reset(seed=0)
    readings = itertools.count()

    def suspended_once() -> float:  # 100 s pass between the first reading and the next
        return time.perf_counter() + (100.0 if next(readings) > 0 else 0.0)

    # the pool's clock only, not the process's time module
    monkeypatch.setattr(vector, "time", types.SimpleNamespace(monotonic=suspended_once))
    obs, *_ = vec.step(np.zeros((2, ACTION_DIM)))  # worker 1 replies after 0.5 s
    monkeypatch.undo()
    assert obs.shape == (2, 4)
    vec.close()


@pytest.fixture
def python_ctrl_c() -> Iterator[None]:
    """Python's own SIGINT handler, also when the suite was started with SIGINT ignored (a
    background job of a non-interactive shell, `make test &`, inherits it ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.usefixtures("python_ctrl_c")
def test_ctrl_c_during_step_stops_the_workers() -> None:
    vec = VectorEnv(
        TASKS[:2], num_workers=2, env_fn=FakeEnv, env_kwargs={"fault": (TASKS[0], "sigint", 2)}
    )
    pids = worker_pids(vec)
    vec.reset(seed=0)
    os.kill(pids[1], signal.SIGINT)  # workers leave Ctrl-C to the parent
    time.sleep(0.2)
    vec.step(np.zeros((2, ACTION_DIM)))
    with pytest.raises(KeyboardInterrupt):
        vec.step(np.zeros((2, ACTION_DIM)))
    assert_stopped(vec, pids)


@pytest.mark.sim
def test_real_tasks_in_the_default_pool(build_env: Callable[[str], gymnasium.Env]) -> None:
    tasks = ["IIWA_Box_None_PickPlace", "Jaco_Dumbbell_GoalWall_Push"]  # built by test_env.py too
    with VectorEnv(tasks, env_kwargs={"horizon": 3}) as vec:
        assert vec.num_workers == min(2, os.cpu_count() or 1)
        assert vec.single_observation_space.shape == (OBS_DIM,)
        assert vec.single_action_space.shape == (ACTION_DIM,)
        obs, _ = vec.reset(seed=4)
        assert obs.shape == (2, OBS_DIM) and obs.dtype == np.float32
        np.testing.assert_array_equal(obs[1], build_env(tasks[1]).reset(seed=5)[0])
        for _ in range(3):
            obs, _, terminated, truncated, infos = vec.step(np.zeros((2, ACTION_DIM)))
        assert (terminated | truncated).all()
        assert all(isinstance(info["final_info"]["success"], bool) for info in infos)
        assert all(info["final_observation"].shape == (OBS_DIM,) for info in infos)
