"""The task registry: spellings, names, errors and the 93-dim observation layout."""

from __future__ import annotations

import pytest

from compo_offline.tasks import (
    AXES,
    ELEMENTS,
    OBS_DIM,
    OBS_DIM_NO_TASK_IDS,
    Task,
    UnknownNameError,
    all_tasks,
    check_element,
    element_axis,
    observation_layout,
    parse_tasks,
    tasks_with,
)


def test_axes_use_the_published_spellings() -> None:
    assert AXES == {
        "robot": ("IIWA", "Jaco", "Kinova3", "Panda"),
        "object": ("Box", "Dumbbell", "Plate", "Hollowbox"),
        "obstacle": ("None", "GoalWall", "ObjectDoor", "ObjectWall"),
        "objective": ("PickPlace", "Push", "Shelf", "Trashcan"),
    }
    assert len(set(ELEMENTS)) == 16


def test_256_distinct_tasks_in_product_order() -> None:
    tasks = all_tasks()
    assert len(set(tasks)) == 256
    assert tasks[0].name == "IIWA_Box_None_PickPlace"
    assert tasks[1].name == "IIWA_Box_None_Push"
    assert tasks[-1].name == "Panda_Hollowbox_ObjectWall_Trashcan"


def test_names_round_trip_for_every_task() -> None:
    for task in all_tasks():
        assert Task.parse(task.name) == task
        assert Task.parse(task.to_list()) == task
        assert task.name == "_".join(task.to_list())


def test_python_none_is_the_obstacle_none() -> None:
    assert Task.parse(["Jaco", "Plate", None, "Shelf"]) == Task.parse("Jaco_Plate_None_Shelf")
    assert check_element(None, "obstacle") == "None"


def test_tasks_with_an_element() -> None:
    holding = tasks_with("ObjectDoor")
    assert len(holding) == 64
    assert all(t.obstacle == "ObjectDoor" for t in holding)
    assert element_axis("ObjectDoor") == "obstacle"
    assert element_axis("Kinova3") == "robot"


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (
            "iiwa_Box_None_PickPlace",
            "unknown robot 'iiwa'; valid: IIWA, Jaco, Kinova3, Panda (did you mean 'IIWA'?)",
        ),
        ("Kinova_Box_None_PickPlace", "(did you mean 'Kinova3'?)"),
        (
            "IIWA_Boxx_None_PickPlace",
            "unknown object 'Boxx'; valid: Box, Dumbbell, Plate, Hollowbox (did you mean 'Box'?)",
        ),
        (
            "IIWA_Box_Wall_PickPlace",
            "unknown obstacle 'Wall'; valid: None, GoalWall, ObjectDoor, ObjectWall",
        ),
        ("IIWA_Box_None_Pick", "unknown objective 'Pick'; valid: PickPlace, Push, Shelf, Trashcan"),
        ("IIWA_Box_None", "expected robot_object_obstacle_objective"),
    ],
)
def test_unknown_names_list_the_valid_ones(value: str, expected: str) -> None:
    with pytest.raises(UnknownNameError) as err:
        Task.parse(value)
    assert expected in str(err.value)
    assert "\n" not in str(err.value)


def test_unknown_element_without_axis() -> None:
    with pytest.raises(UnknownNameError, match=r"unknown element 'Shelve'.*did you mean 'Shelf'"):
        check_element("Shelve")


def test_parse_tasks_accepts_mixed_forms() -> None:
    tasks = parse_tasks(["IIWA_Box_None_Push", ["Panda", "Plate", "GoalWall", "Shelf"]])
    assert [t.name for t in tasks] == ["IIWA_Box_None_Push", "Panda_Plate_GoalWall_Shelf"]


# The published index table (composuite.md §2.1), inclusive ranges written out by hand.
PUBLISHED_93 = {
    "obj_pos": (0, 2), "obj_quat": (3, 6), "obj_to_eef_pos": (7, 9), "obj_to_eef_quat": (10, 13),
    "obstacle_pos": (14, 16), "obstacle_quat": (17, 20), "obstacle_to_eef_pos": (21, 23),
    "obstacle_to_eef_quat": (24, 27), "goal_pos": (28, 30), "goal_quat": (31, 34),
    "goal_to_eef_pos": (35, 37), "goal_to_eef_quat": (38, 41), "obj_to_goal": (42, 44),
    "object_id": (45, 48), "robot_id": (49, 52), "obstacle_id": (53, 56), "subtask_id": (57, 60),
    "robot0_joint_pos_cos": (61, 67), "robot0_joint_pos_sin": (68, 74),
    "robot0_joint_vel": (75, 81), "robot0_eef_pos": (82, 84), "robot0_eef_quat": (85, 88),
    "robot0_gripper_qpos": (89, 90), "robot0_gripper_qvel": (91, 92),
}  # fmt: skip


def test_observation_layout_matches_the_published_table() -> None:
    layout = observation_layout(True)
    assert layout.dim == OBS_DIM == 93
    assert {k: (s.start, s.stop - 1) for k, s in layout.fields.items()} == PUBLISHED_93
    assert list(layout.fields) == list(PUBLISHED_93)  # flat order
    groups = {k: (s.start, s.stop - 1) for k, s in layout.groups.items()}
    assert groups == {
        "object-state": (0, 13), "obstacle-state": (14, 27), "goal-state": (28, 44),
        "object_id": (45, 48), "robot_id": (49, 52), "obstacle_id": (53, 56),
        "subtask_id": (57, 60), "robot0_proprio-state": (61, 92),
    }  # fmt: skip


def test_layout_without_task_ids_is_77_dims() -> None:
    layout = observation_layout(False)
    assert layout.dim == OBS_DIM_NO_TASK_IDS == 77
    groups = {k: (s.start, s.stop - 1) for k, s in layout.groups.items()}
    assert groups == {
        "object-state": (0, 13), "obstacle-state": (14, 27), "goal-state": (28, 44),
        "robot0_proprio-state": (45, 76),
    }  # fmt: skip
    with pytest.raises(ValueError, match="no task ids"):
        layout.one_hot_slice("robot")


@pytest.mark.parametrize(
    ("name", "hot"),
    [
        # slot orders: object Box Dumbbell Plate Hollowbox; robot IIWA Jaco Panda Kinova3;
        # obstacle None ObjectWall ObjectDoor GoalWall; objective PickPlace Push Shelf Trashcan
        ("IIWA_Box_None_PickPlace", [45, 49, 53, 57]),
        ("Kinova3_Hollowbox_GoalWall_Trashcan", [48, 52, 56, 60]),
        ("Panda_Plate_ObjectWall_Push", [47, 51, 54, 58]),
        ("Jaco_Dumbbell_ObjectDoor_Shelf", [46, 50, 55, 59]),
    ],
)
def test_one_hot_slots_follow_the_original_order(name: str, hot: list[int]) -> None:
    layout = observation_layout(True)
    observation = [0.5] * 45 + layout.encode_task(Task.parse(name)) + [0.5] * 32
    assert [i for i in range(45, 61) if observation[i] == 1.0] == hot
    assert sum(observation[45:61]) == 4.0
    assert layout.decode_task(observation) == Task.parse(name)


def test_decode_inverts_encode_for_every_task() -> None:
    layout = observation_layout(True)
    for task in all_tasks():
        assert layout.decode_task([0.0] * 45 + layout.encode_task(task) + [0.0] * 32) == task
