"""Split lists: the committed files, regeneration, the published files and every broken rule."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import pytest

from compo_offline.resources import splits_dir
from compo_offline.splits import (
    Split,
    SplitError,
    check_split,
    check_split_file,
    find_split_file,
    generate_split,
    load_task_list,
    write_splits,
)
from compo_offline.tasks import ELEMENTS, Task, all_tasks, tasks_with

ALL = set(all_tasks())


def committed(pattern: str) -> list[Path]:
    return sorted(splits_dir().glob(pattern))


def assert_uniform(split: Split) -> None:
    assert len(split.train) == 224 and len(split.test) == 32
    assert len(set(split.train)) == 224 and len(set(split.test)) == 32
    assert set(split.train) | set(split.test) == ALL


def assert_compositional(split: Split) -> None:
    assert_uniform(split)
    assert split.expert is not None and len(set(split.expert)) == 76
    assert set(split.expert) <= set(split.train)
    counts = Counter(e for t in split.expert for e in t.elements)
    assert counts == dict.fromkeys(ELEMENTS, 19)


def assert_restricted(split: Split, element: str) -> None:
    assert len(set(split.train)) == 56 and len(set(split.test)) == 63
    holding = [t for t in split.train if element in t]
    assert len(holding) == 1
    assert set(split.test) | set(holding) == set(tasks_with(element))
    assert not set(split.train) & set(split.test)


def assert_smallscale(split: Split, element: str) -> None:
    assert len(set(split.train)) == 32 and len(set(split.test)) == 32
    assert set(split.train) | set(split.test) == set(tasks_with(element))


def test_every_family_element_and_seed_is_committed() -> None:
    assert len(committed("uniform/split_*.json")) == 10
    assert len(committed("compositional/split_*.json")) == 10
    for element in ELEMENTS:
        for family in ("restricted", "smallscale"):
            names = [p.name for p in committed(f"{family}/{element}_split_*.json")]
            assert names == sorted(f"{element}_split_{k}.json" for k in range(10))
    assert len(committed("*/*.json")) == 340


def test_committed_lists_hold_their_invariants() -> None:
    for path in committed("uniform/*.json"):
        assert_uniform(check_split_file(path).split)
    for path in committed("compositional/*.json"):
        assert_compositional(check_split_file(path).split)
    for path in committed("restricted/*.json"):
        checked = check_split_file(path)
        assert checked.element == path.name.split("_")[0]
        assert_restricted(checked.split, checked.element)
    for path in committed("smallscale/*.json"):
        checked = check_split_file(path)
        assert checked.family == "smallscale"
        assert_smallscale(checked.split, path.name.split("_")[0])


def test_regenerating_reproduces_the_committed_bytes(tmp_path: Path) -> None:
    written = write_splits(tmp_path)
    assert len(written) == 340
    for path in written:
        relative = path.relative_to(tmp_path)
        assert path.read_bytes() == (splits_dir() / relative).read_bytes(), relative


def test_seeds_give_different_splits_and_the_same_seed_the_same() -> None:
    assert generate_split("uniform", 3) == generate_split("uniform", 3)
    tests = {frozenset(generate_split("uniform", k).test) for k in range(10)}
    assert len(tests) == 10
    # each element has its own stream: restricted IIWA and Jaco are not the same permutation
    iiwa = generate_split("restricted", 0, "IIWA")
    jaco = generate_split("restricted", 0, "Jaco")
    assert [t.robot for t in iiwa.train] != [t.robot for t in jaco.train]


def test_generated_files_are_the_published_json_format() -> None:
    data = json.loads((splits_dir() / "compositional/split_0.json").read_text())
    assert list(data) == ["train", "test", "expert"]
    assert all(isinstance(t, list) and len(t) == 4 for t in data["train"])
    assert any(t[2] == "None" for t in data["train"])  # obstacle None as a string


def test_published_lists_pass_and_their_families_are_inferred(published_splits: Path) -> None:
    files = sorted(published_splits.glob("*/*.json"))
    assert len(files) == 60
    for path in files:
        checked = check_split_file(path)
        if path.parent.name == "default":
            assert checked.family == "uniform"
            assert_uniform(checked.split)
        elif path.parent.name == "compositional":
            assert_compositional(checked.split)
        else:
            element = path.name.split("_")[0]
            assert (checked.family, checked.element) == ("restricted", element)
            assert_restricted(checked.split, element)


def test_family_is_inferred_from_contents_outside_known_folders(
    published_splits: Path, tmp_path: Path
) -> None:
    cases = {
        "default/split_1.json": ("uniform", None),
        "compositional/split_1.json": ("compositional", None),
        "holdout/ObjectWall_split_1.json": ("restricted", "ObjectWall"),
    }
    for i, (source, expected) in enumerate(cases.items()):
        copy = tmp_path / f"mine_{i}.json"  # no family folder, no element in the name
        copy.write_text((published_splits / source).read_text())
        checked = check_split_file(copy)
        assert (checked.family, checked.element) == expected
    small = tmp_path / "list.json"
    small.write_text(generate_split("smallscale", 2, "Plate").to_json())
    assert (check_split_file(small).family, check_split_file(small).element) == (
        "smallscale",
        "Plate",
    )


def test_committed_lists_are_not_the_published_ones(published_splits: Path) -> None:
    for k in range(10):
        ours = check_split_file(splits_dir() / f"uniform/split_{k}.json").split
        theirs = check_split_file(published_splits / f"default/split_{k}.json").split
        assert set(ours.test) != set(theirs.test)


def test_find_split_file_accepts_the_published_folder_names(published_splits: Path) -> None:
    assert find_split_file(splits_dir(), "uniform", 4) == splits_dir() / "uniform/split_4.json"
    assert find_split_file(published_splits, "uniform", 4).parent.name == "default"
    found = find_split_file(published_splits, "holdout", 2, "PickPlace")
    assert found == published_splits / "holdout/PickPlace_split_2.json"
    with pytest.raises(SplitError, match="no split file"):
        find_split_file(published_splits, "restricted", 2, "Jaco")


def test_custom_lists_need_only_distinct_disjoint_valid_tasks(tmp_path: Path) -> None:
    path = tmp_path / "two.json"
    path.write_text(
        json.dumps(
            {"train": [["IIWA", "Box", "None", "Push"]], "test": [["Jaco", "Box", "None", "Push"]]}
        )
    )
    split = load_task_list(path)
    assert split.train == (Task.parse("IIWA_Box_None_Push"),)
    path.write_text(
        json.dumps(
            {"train": [["IIWA", "Box", "None", "Push"]], "test": [["IIWA", "Box", "None", "Push"]]}
        )
    )
    with pytest.raises(SplitError, match="IIWA_Box_None_Push is in both train and test"):
        load_task_list(path)


# --- broken files: each names the file, the offending task and the rule ----------------------


def _write(tmp_path: Path, folder: str, name: str, data: object) -> Path:
    path = tmp_path / folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _uniform() -> dict:
    return generate_split("uniform", 0).to_dict()


def _compositional() -> dict:
    return generate_split("compositional", 0).to_dict()


def _restricted() -> dict:
    return generate_split("restricted", 0, "IIWA").to_dict()


def _swap_expert_for_other_train_task(data: dict) -> dict:
    expert = {tuple(t) for t in data["expert"]}
    first = data["expert"][0]
    other = next(t for t in data["train"] if tuple(t) not in expert and t[0] != first[0])
    data["expert"][0] = other
    return data


def _break(data: dict, key: str, index: int, value: list) -> dict:
    data[key][index] = value
    return data


BROKEN = [
    ("uniform", "split_0.json", '{"train": [["IIWA", ', "malformed JSON"),
    ("uniform", "split_0.json", [1, 2], "expected a JSON object"),
    ("uniform", "split_0.json", {"train": []}, "missing key 'test'"),
    ("uniform", "split_0.json", {**_uniform(), "val": []}, "unknown key 'val'"),
    ("uniform", "split_0.json", _break(_uniform(), "train", 5, ["IIWAX", "Box", "None", "Push"]),
     "train[5] = [\"IIWAX\", \"Box\", \"None\", \"Push\"]: unknown robot 'IIWAX'"),
    ("uniform", "split_0.json", _break(_uniform(), "test", 1, ["IIWA", "Box", "Push"]), "test[1]"),
    ("uniform", "split_0.json", {**_uniform(), "train": _uniform()["train"][:-1]},
     "train has 223 tasks; uniform needs 224"),
    ("uniform", "split_0.json", _break(_uniform(), "train", 0, _uniform()["train"][1]),
     "appears 2 times in train"),
    ("uniform", "split_0.json", _break(_uniform(), "train", 0, _uniform()["test"][0]),
     "is in both train and test"),
    ("compositional", "split_0.json", {k: v for k, v in _compositional().items() if k != "expert"},
     "compositional splits need an 'expert' list"),
    ("compositional", "split_0.json", _break(_compositional(), "expert", 0, _compositional()["test"][0]),
     "is not in train (expert must be a subset)"),
    ("compositional", "split_0.json", _swap_expert_for_other_train_task(_compositional()),
     "expert tasks; each element needs exactly 19"),
    ("uniform", "split_0.json", _compositional(), "an 'expert' list belongs to compositional"),
    ("holdout", "IIWA_split_0.json", _break(_restricted(), "test", 0, ["Jaco", "Box", "None", "Push"]),
     "test task Jaco_Box_None_Push does not contain IIWA"),
    ("restricted", "Box_split_0.json", _restricted(), "does not contain Box"),
]  # fmt: skip


@pytest.mark.parametrize(("folder", "name", "data", "message"), BROKEN)
def test_broken_files_name_the_file_task_and_rule(
    tmp_path: Path, folder: str, name: str, data: object, message: str
) -> None:
    path = _write(tmp_path, folder, name, data)
    with pytest.raises(SplitError) as err:
        check_split_file(path)
    assert str(err.value).startswith(str(path))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_restricted_train_needs_exactly_one_task_with_the_element() -> None:
    split = generate_split("restricted", 1, "Shelf")
    outsider = next(t for t in split.train if "Shelf" not in t)
    # move a Shelf task from test into train in place of a task without Shelf
    two = Split(tuple(split.test[0] if t == outsider else t for t in split.train), split.test[1:])
    with pytest.raises(
        SplitError, match="train has 2 tasks with Shelf; restricted needs exactly 1"
    ):
        check_split(two, "restricted", "Shelf")
    none = Split(tuple(outsider if "Shelf" in t else t for t in split.train), split.test)
    with pytest.raises(SplitError, match="train has 0 tasks with Shelf"):
        check_split(Split(tuple(dict.fromkeys(none.train)), none.test), "restricted", "Shelf")


def test_generation_rejects_bad_arguments() -> None:
    with pytest.raises(SplitError, match="unknown sampling 'random'; valid: uniform"):
        generate_split("random", 0)
    with pytest.raises(SplitError, match="needs an element"):
        generate_split("restricted", 0)
    with pytest.raises(SplitError, match="applies only to sampling=restricted or smallscale"):
        generate_split("uniform", 0, "IIWA")
    with pytest.raises(SplitError, match="seed must be >= 0"):
        generate_split("uniform", -1)


def test_a_file_that_is_not_utf8_is_one_line_everywhere(tmp_path: Path, runner) -> None:
    from compo_offline.cli import app
    from compo_offline.collect import resolve_tasks

    path = tmp_path / "split_0.json"
    path.write_bytes(b'{"train": [["IIWA", "Box", "None", "Push\xff"]], "test": []}')
    message = f"{path}: not UTF-8 text (byte 40); a split file is JSON in UTF-8"
    with pytest.raises(SplitError, match=re.escape(message)):
        load_task_list(path)
    with pytest.raises(SplitError, match=re.escape(message)):
        resolve_tasks(str(path))
    result = runner.invoke(app, ["split", "--check", str(path)])
    assert result.exit_code == 1 and f"FAIL {message}" in result.output
    assert "Traceback" not in result.output
