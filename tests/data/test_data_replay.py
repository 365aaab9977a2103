"""Loading for training: one replay, the compositional mix, float16, the memory-mapped cache."""

from __future__ import annotations

import json
import shutil
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_data import KEYS, concat, episodes, write_task

from compo_offline.data import DatasetError, Sampler, load_tasks
from compo_offline.data import replay as replay_module
from compo_offline.data.sampler import TENSOR_KEYS, TensorSampler, gather
from compo_offline.tasks import Task

TASKS = [Task.parse(n) for n in ("IIWA_Box_None_Push", "Jaco_Plate_ObjectWall_Shelf", "Panda_Dumbbell_GoalWall_Trashcan")]  # fmt: skip
EPISODES = {TASKS[0]: 5, TASKS[1]: 3, TASKS[2]: 7}


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """Tasks in `expert` and `medium`: the medium rows use other seeds than the expert ones."""
    for task, count in EPISODES.items():
        write_task(tmp_path, "expert", task, count, first_seed=0)
        write_task(tmp_path, "medium", task, count, first_seed=100)
    return tmp_path


def _rows(task: Task, dataset: str) -> dict[str, np.ndarray]:
    return concat(episodes(task, EPISODES[task], 0 if dataset == "expert" else 100))


def test_tasks_are_concatenated_in_order_with_a_task_index(root: Path) -> None:
    replay = load_tasks(root, "medium", TASKS)
    parts = [_rows(t, "medium") for t in TASKS]
    for key in KEYS:
        np.testing.assert_array_equal(getattr(replay, key), concat(parts)[key], err_msg=key)
    sizes = [len(p["rewards"]) for p in parts]
    np.testing.assert_array_equal(replay.offsets, np.cumsum([0, *sizes]))
    np.testing.assert_array_equal(replay.task_index, np.repeat([0, 1, 2], sizes))
    assert replay.tasks == tuple(TASKS) and replay.datasets == ("medium",) * 3
    assert replay.task_index.dtype == np.uint8 and replay.valid.dtype == np.int32
    assert replay.observations.flags.c_contiguous


@pytest.mark.parametrize("cache", [False, True])
def test_progress_shows_tasks_and_rows_per_second(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], cache: bool
) -> None:
    cache_dir = tmp_path / "cache" if cache else None
    replay = load_tasks(root, "expert", TASKS, cache_dir=cache_dir, progress=True)
    err = capsys.readouterr().err
    final = err.replace("\r", "\n").strip().splitlines()[-1]
    assert final.startswith("loading: 100%") and "row/s" in final and "task 3/3" in final
    assert f"{replay.rows}/{replay.rows}" in final
    load_tasks(root, "expert", TASKS)
    assert capsys.readouterr().err == ""


def test_valid_rows_leave_out_truncated_episode_ends_only(root: Path) -> None:
    replay = load_tasks(root, "expert", TASKS)
    truncated_end = replay.timeouts  # cleared where terminal: exactly the truncated last rows
    np.testing.assert_array_equal(replay.valid, np.flatnonzero(~truncated_end))
    for t in range(3):
        inside = replay.valid[replay.valid_offsets[t] : replay.valid_offsets[t + 1]]
        assert (replay.task_index[inside] == t).all()
    rows = replay.valid
    following = replay.next_rows(rows)
    assert (following[replay.terminals[rows]] == rows[replay.terminals[rows]]).all()
    assert (following[~replay.terminals[rows]] == rows[~replay.terminals[rows]] + 1).all()
    assert (replay.task_index[following] == replay.task_index[rows]).all()  # never crosses tasks


def test_compositional_mix_reads_expert_tasks_from_expert(root: Path) -> None:
    replay = load_tasks(root, "medium", TASKS, expert_tasks=[TASKS[1]])
    assert replay.datasets == ("medium", "expert", "medium")
    expected = concat(
        [_rows(TASKS[0], "medium"), _rows(TASKS[1], "expert"), _rows(TASKS[2], "medium")]
    )
    for key in KEYS:
        np.testing.assert_array_equal(getattr(replay, key), expected[key], err_msg=key)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda r: load_tasks(r, "medium", []), "no tasks given"),
        (lambda r: load_tasks(r, "medium", [TASKS[0], TASKS[0].name]), "tasks given more than once: IIWA_Box_None_Push"),
        (lambda r: load_tasks(r, "medium", TASKS[:1], expert_tasks=TASKS[1:2]), "expert tasks must be among the tasks; these are not: Jaco_Plate_ObjectWall_Shelf"),
        (lambda r: load_tasks(r, "warmstart", TASKS[:1]), "no warmstart data for task IIWA_Box_None_Push under {root}: expected {root}/warmstart/IIWA_Box_None_Push/data.hdf5"),
        (lambda r: load_tasks(r, "medium", TASKS, obs_dtype="float64"), "obs_dtype 'float64'; valid: float32, float16"),
    ],
)  # fmt: skip
def test_bad_requests_are_one_line_errors(root: Path, call: object, message: str) -> None:
    with pytest.raises(DatasetError) as err:
        call(root)  # type: ignore[operator]
    assert str(err.value).startswith(message.format(root=root))


def test_float16_observations(root: Path) -> None:
    full = load_tasks(root, "expert", TASKS)
    half = load_tasks(root, "expert", TASKS, obs_dtype="float16")
    assert half.observations.dtype == np.float16
    np.testing.assert_array_equal(half.observations, full.observations.astype(np.float16))
    assert half.data_nbytes == full.data_nbytes - full.observations.nbytes // 2
    batch = gather(half, half.valid[:10])
    assert batch.observations.dtype == np.float16 and batch.actions.dtype == np.float32


def test_the_cache_is_memory_mapped_equal_and_built_once(
    root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = root / "cache"
    full = load_tasks(root, "expert", TASKS, expert_tasks=TASKS[:1])
    mapped = load_tasks(root, "expert", TASKS, expert_tasks=TASKS[:1], cache_dir=cache)
    assert isinstance(mapped.observations, np.memmap)
    for key in (*KEYS, "task_index", "valid", "offsets", "valid_offsets"):
        np.testing.assert_array_equal(getattr(mapped, key), getattr(full, key), err_msg=key)
    assert mapped.tasks == full.tasks and mapped.datasets == full.datasets
    assert len(list(cache.iterdir())) == 1

    def fail(*args: object) -> None:
        raise AssertionError("rebuilt")

    monkeypatch.setattr(replay_module, "_build_cache", fail)
    again = load_tasks(root, "expert", TASKS, expert_tasks=TASKS[:1], cache_dir=cache)
    np.testing.assert_array_equal(again.observations, full.observations)


def _map_flags(path: str) -> set[str]:
    """The VmFlags of this process's mapping of `path` (/proc/self/smaps)."""
    with open("/proc/self/smaps", encoding="ascii", errors="replace") as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        if line.endswith(" " + path):
            flags = next(x for x in lines[i + 1 :] if x.startswith("VmFlags:"))
            return set(flags.split()[1:])
    raise AssertionError(f"{path} is not mapped")


@pytest.mark.parametrize("fits", [True, False])
def test_the_cache_is_mapped_for_random_access_and_read_once_when_it_fits(
    root: Path, monkeypatch: pytest.MonkeyPatch, fits: bool
) -> None:
    load_tasks(root, "expert", TASKS, cache_dir=root / "cache")  # built
    read: list[str] = []
    real_open = open

    def counting_open(path: object, *args: object, **kwargs: object) -> object:
        read.append(Path(str(path)).name)
        return real_open(path, *args, **kwargs)  # type: ignore[call-overload]

    monkeypatch.setattr(replay_module, "open", counting_open, raising=False)
    monkeypatch.setattr(replay_module, "available_memory", lambda: 2**40 if fits else 1000)
    mapped = load_tasks(root, "expert", TASKS, cache_dir=root / "cache")
    assert sorted(read) == (
        sorted(f"{k}.npy" for k in (*KEYS, "task_index", "valid")) if fits else []
    )
    assert "rr" in _map_flags(str(mapped.observations.filename))  # madvise(MADV_RANDOM)


def test_the_cache_checks_free_disk_first(root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(2**40, 2**40, 2**20))
    with pytest.raises(
        DatasetError,
        match=r"^not enough free disk for the cache in .*cache: it needs 0\.00 GiB \(and 1\.00 GiB left free\), 0\.00 GiB is free$",
    ):
        load_tasks(root, "expert", TASKS, cache_dir=root / "cache")
    assert list((root / "cache").iterdir()) == []


def test_a_load_larger_than_memory_is_refused(root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(replay_module, "available_memory", lambda: 1000)
    with pytest.raises(DatasetError, match="load it through a memory-mapped cache"):
        load_tasks(root, "expert", TASKS)


def test_uniform_batches_are_seeded_and_valid(root: Path) -> None:
    replay = load_tasks(root, "expert", TASKS)
    sampler = Sampler(replay, seed=3)
    batch = sampler.sample()
    assert sampler.batch_size == 3 * 256 and batch.observations.shape == (768, 93)
    assert np.isin(batch.rows, replay.valid).all()
    np.testing.assert_array_equal(Sampler(replay, seed=3).sample().rows, batch.rows)
    np.testing.assert_array_equal(batch.observations, replay.observations[batch.rows])
    np.testing.assert_array_equal(batch.actions, replay.actions[batch.rows])
    np.testing.assert_array_equal(batch.rewards, replay.rewards[batch.rows])
    np.testing.assert_array_equal(batch.terminals, replay.terminals[batch.rows].astype(np.float32))
    np.testing.assert_array_equal(batch.task_index, replay.task_index[batch.rows])
    np.testing.assert_array_equal(
        batch.next_observations, replay.observations[replay.next_rows(batch.rows)]
    )
    # Uniform over transitions: each task in proportion to its valid rows.
    drawn = np.bincount(
        np.concatenate([sampler.sample().task_index for _ in range(50)]), minlength=3
    )
    share = np.diff(replay.valid_offsets) / len(replay.valid)
    np.testing.assert_allclose(drawn / drawn.sum(), share, atol=0.02)


def test_balanced_batches_hold_the_same_count_per_task(root: Path) -> None:
    replay = load_tasks(root, "expert", TASKS)
    batch = Sampler(replay, balanced=True, seed=0).sample()
    np.testing.assert_array_equal(np.bincount(batch.task_index), [256, 256, 256])
    assert np.isin(batch.rows, replay.valid).all()
    with pytest.raises(DatasetError, match="divisible by the 3 tasks, got 100"):
        Sampler(replay, balanced=True, batch_size=100)


@pytest.mark.parametrize("obs_dtype", ["float32", "float16"])
def test_reused_arrays_hold_the_same_batches(root: Path, obs_dtype: str) -> None:
    replay = load_tasks(root, "expert", TASKS, obs_dtype=obs_dtype)
    fresh, reused = Sampler(replay, seed=5), Sampler(replay, seed=5, reuse=True)
    first = reused.sample()
    fresh.sample()
    for _ in range(3):
        expected, got = fresh.sample(), reused.sample()
        assert got is first  # the same arrays, refilled
        for field in (
            "observations",
            "actions",
            "rewards",
            "next_observations",
            "terminals",
            "task_index",
            "rows",
        ):
            np.testing.assert_array_equal(
                getattr(got, field), getattr(expected, field), err_msg=field
            )
            assert getattr(got, field).dtype == getattr(expected, field).dtype, field


def test_the_generator_state_round_trips_through_json(root: Path) -> None:
    replay = load_tasks(root, "expert", TASKS)
    sampler = Sampler(replay, seed=9)
    sampler.sample()
    state = json.loads(json.dumps(sampler.rng_state()))
    expected = [sampler.sample().rows for _ in range(2)]
    resumed = Sampler(replay, seed=0)
    resumed.set_rng_state(state)
    for rows in expected:
        np.testing.assert_array_equal(resumed.sample().rows, rows)


def _tensor_batches_equal(tensors: dict, batch) -> None:
    for key in TENSOR_KEYS:
        expected = getattr(batch, key).astype(np.float32)
        if key in ("rewards", "terminals"):
            expected = expected[:, None]
        assert tensors[key].dtype == torch.float32, key
        np.testing.assert_array_equal(tensors[key].cpu().numpy(), expected, err_msg=key)


@pytest.mark.parametrize("obs_dtype", ["float32", "float16"])
def test_tensor_batches_are_the_sampler_batches_as_float32(root: Path, obs_dtype: str) -> None:
    replay = load_tasks(root, "expert", TASKS, obs_dtype=obs_dtype)
    fresh, tensors = Sampler(replay, seed=4), TensorSampler(Sampler(replay, seed=4))
    for _ in range(3):  # the reused host arrays are refilled each time
        got = tensors.sample()
        assert got["rewards"].shape == got["terminals"].shape == (768, 1)
        assert got["observations"].device.type == "cpu"
        _tensor_batches_equal(got, fresh.sample())


def test_tensor_batches_go_to_any_device(root: Path) -> None:
    replay = load_tasks(root, "expert", TASKS, obs_dtype="float16")
    got = TensorSampler(Sampler(replay, batch_size=64), torch.device("meta")).sample()
    assert set(got) == set(TENSOR_KEYS)
    for key, tensor in got.items():
        assert tensor.device.type == "meta" and tensor.dtype == torch.float32, key
    assert got["observations"].shape == (64, 93) and got["terminals"].shape == (64, 1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_batches_come_from_pinned_memory_without_waiting(root: Path) -> None:
    replay = load_tasks(root, "expert", TASKS, obs_dtype="float16")
    fresh, tensors = Sampler(replay, seed=2), TensorSampler(Sampler(replay, seed=2), "cuda")
    for host in tensors._hosts:
        assert torch.from_numpy(host.observations).is_pinned()
    for _ in range(4):  # both host sets refilled while earlier copies may still run
        got = tensors.sample()
        assert got["observations"].device.type == "cuda"
        _tensor_batches_equal(got, fresh.sample())
