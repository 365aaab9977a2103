"""Every readable variant: layouts, folder spellings, aliases, shapes, dtypes and compression."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from synthetic_data import KEYS, concat, episodes, write_h5

from compo_offline.data import DatasetError, canonical_dataset, find_task_file, load_tasks
from compo_offline.data.format import DTYPES
from compo_offline.tasks import Task

TASK = Task.parse("Panda_Hollowbox_GoalWall_PickPlace")


def _rows() -> dict[str, np.ndarray]:
    return concat(episodes(TASK, 4, first_seed=10))


def _assert_loaded(root: Path, dataset: str, rows: dict[str, np.ndarray]) -> None:
    replay = load_tasks(root, dataset, [TASK])
    for key in KEYS:
        np.testing.assert_array_equal(getattr(replay, key), rows[key], err_msg=key)
        assert getattr(replay, key).dtype == DTYPES[key], key


@pytest.mark.parametrize(
    ("folder", "dataset"),
    [
        ("expert/{task}", "expert"),
        ("expert/{task}.hdf5", "expert"),
        ("expert-panda-offline-comp-data/{task}", "expert"),
        ("medium-panda-offline-comp-data/{task}.hdf5", "medium"),
        ("med-replay-subs/{task}", "medium-replay-subsampled"),
        ("medium-replay/{task}", "medium-replay"),
        ("med-replay-subs-panda-offline-comp-data/{task}", "medium-replay"),
        ("random/{task}", "random"),
        ("warmstart/{task}", "warmstart"),
    ],
)
def test_every_layout_is_found(tmp_path: Path, folder: str, dataset: str) -> None:
    rows = _rows()
    path = write_h5(tmp_path / folder.format(task=TASK.name) / "data.hdf5", rows)
    assert find_task_file(tmp_path, dataset, TASK) == path
    _assert_loaded(tmp_path, dataset, rows)


def test_random_and_warmstart_are_different_datasets(tmp_path: Path) -> None:
    write_h5(tmp_path / "random" / TASK.name / "data.hdf5", _rows())
    assert canonical_dataset("random") != canonical_dataset("warmstart")
    with pytest.raises(DatasetError, match=r"^no warmstart data for task Panda_Hollowbox"):
        find_task_file(tmp_path, "warmstart", TASK)


def test_a_task_stored_twice_is_an_error(tmp_path: Path) -> None:
    for folder in ("expert", "expert-panda-offline-comp-data"):
        write_h5(tmp_path / folder / TASK.name / "data.hdf5", _rows())
    with pytest.raises(DatasetError, match=r"is stored more than once: .*; keep one"):
        find_task_file(tmp_path, "expert", TASK)


def test_unknown_dataset_names_the_valid_ones() -> None:
    with pytest.raises(DatasetError) as err:
        canonical_dataset("medium_replay")
    assert str(err.value) == (
        "unknown dataset 'medium_replay'; valid: expert, medium, medium-replay-subsampled, "
        "warmstart, random, scripted, medium-replay (= medium-replay-subsampled), "
        "med-replay-subs (= medium-replay-subsampled)"
    )


def _as_column(a: np.ndarray) -> np.ndarray:
    return a.reshape(-1, 1)


@pytest.mark.parametrize(
    "variant",
    [
        {"rewards": _as_column, "terminals": _as_column, "timeouts": _as_column},
        {"terminals": lambda a: a.astype(np.uint8), "timeouts": lambda a: a.astype(np.float32)},
        {"successes": _as_column, "terminals": lambda a: a.astype(np.float64)},
        {"observations": lambda a: a.astype(np.float64), "actions": lambda a: a.astype(np.float64)},
        {"rewards": lambda a: a.astype(np.float64)},
    ],
    ids=["n-by-1", "uint8-and-float-flags", "float64-flags", "float64-arrays", "float64-rewards"],
)
@pytest.mark.parametrize("compression", [None, "gzip"])
def test_shapes_and_dtypes_are_normalised(
    tmp_path: Path, variant: dict, compression: str | None
) -> None:
    rows = _rows()
    stored = {key: variant.get(key, lambda a: a)(value) for key, value in rows.items()}
    write_h5(tmp_path / "expert" / TASK.name / "data.hdf5", stored, compression=compression)
    _assert_loaded(tmp_path, "expert", rows)


def test_timeouts_are_cleared_where_terminal(tmp_path: Path) -> None:
    rows = _rows()
    stored = dict(rows, timeouts=rows["timeouts"] | rows["terminals"])
    write_h5(tmp_path / "expert" / TASK.name / "data.hdf5", stored)
    _assert_loaded(tmp_path, "expert", rows)


def test_successes_are_optional_and_then_read_from_rewards(tmp_path: Path) -> None:
    rows = _rows()
    stored = {k: v for k, v in rows.items() if k != "successes"}
    write_h5(tmp_path / "expert" / TASK.name / "data.hdf5", stored)
    replay = load_tasks(tmp_path, "expert", [TASK])
    np.testing.assert_array_equal(replay.successes, rows["rewards"] == 1.0)
    assert replay.successes.any()


def test_next_observations_are_accepted_and_not_loaded(tmp_path: Path) -> None:
    rows = _rows()
    following = np.concatenate([rows["observations"][1:], rows["observations"][-1:]])
    write_h5(tmp_path / "expert" / TASK.name / "data.hdf5", dict(rows, next_observations=following))
    replay = load_tasks(tmp_path, "expert", [TASK])
    np.testing.assert_array_equal(replay.observations, rows["observations"])
    assert not hasattr(replay, "next_observations")
