"""The CompoSuite task registry: axes, elements, task names and the flat observation layout.

This is the one place that knows the published spellings, the order of the four axes, the
one-hot slot orders of the original benchmark and the index ranges of the 93-dim observation
(77-dim without task ids). Networks, environments and data checks read them from here.
"""

from __future__ import annotations

import builtins
import difflib
import hashlib
import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Final

from compo_offline.errors import UserError

# Public API order of each axis (the order of CompoSuite's `make` arguments and of the task
# product used by the split generators).
ROBOTS: Final = ("IIWA", "Jaco", "Kinova3", "Panda")
OBJECTS: Final = ("Box", "Dumbbell", "Plate", "Hollowbox")
OBSTACLES: Final = ("None", "GoalWall", "ObjectDoor", "ObjectWall")
OBJECTIVES: Final = ("PickPlace", "Push", "Shelf", "Trashcan")

AXES: Final[dict[str, tuple[str, ...]]] = {
    "robot": ROBOTS,
    "object": OBJECTS,
    "obstacle": OBSTACLES,
    "objective": OBJECTIVES,
}
AXIS_NAMES: Final = tuple(AXES)
ELEMENTS: Final = tuple(itertools.chain.from_iterable(AXES.values()))
ELEMENT_AXIS: Final[dict[str, str]] = {e: axis for axis, els in AXES.items() for e in els}

# Slot order of each one-hot block in the original observation. Robots and obstacles do NOT
# follow the API order above (composuite.md §2.1).
ONE_HOT_SLOTS: Final[dict[str, tuple[str, ...]]] = {
    "object": ("Box", "Dumbbell", "Plate", "Hollowbox"),
    "robot": ("IIWA", "Jaco", "Panda", "Kinova3"),
    "obstacle": ("None", "ObjectWall", "ObjectDoor", "GoalWall"),
    "objective": ("PickPlace", "Push", "Shelf", "Trashcan"),
}

NUM_TASKS: Final = 4**4

# Module order of the compositional network (composuite.md §7.1): one module per axis.
COMPOSITIONAL_CHAIN: Final = ("obstacle", "object", "objective", "robot")


class UnknownNameError(UserError):
    """A task, element or axis name that is not one of the published spellings."""


def _unknown(kind: str, name: object, valid: Sequence[str]) -> UnknownNameError:
    by_lower = {v.lower(): v for v in valid}
    close = difflib.get_close_matches(str(name).lower(), list(by_lower), n=1, cutoff=0.5)
    hint = f" (did you mean {by_lower[close[0]]!r}?)" if close else ""
    return UnknownNameError(f"unknown {kind} {name!r}; valid: {', '.join(valid)}{hint}")


def check_element(name: object, axis: str | None = None) -> str:
    """Return `name` if it is an element (of `axis`, when given), else raise UnknownNameError.

    Python's None is accepted as the obstacle "None", as in CompoSuite's `make`.
    """
    if name is None and axis in (None, "obstacle"):
        name = "None"
    if axis is None:
        if name not in ELEMENT_AXIS:
            raise _unknown("element", name, ELEMENTS)
        return str(name)
    if axis not in AXES:
        raise _unknown("axis", axis, AXIS_NAMES)
    if name not in AXES[axis]:
        raise _unknown(axis, name, AXES[axis])
    return str(name)


def element_axis(element: str) -> str:
    """The axis ("robot", "object", "obstacle" or "objective") an element belongs to."""
    return ELEMENT_AXIS[check_element(element)]


@dataclass(frozen=True, order=True)
class Task:
    """One of the 256 tasks; fields hold the published spellings (obstacle "None" as a string)."""

    robot: str
    object: str
    obstacle: str
    objective: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacle", check_element(self.obstacle, "obstacle"))
        for axis in ("robot", "object", "objective"):
            check_element(getattr(self, axis), axis)

    @property
    def name(self) -> str:
        """The published task name, e.g. `IIWA_Box_None_PickPlace`."""
        return "_".join(self.elements)

    @property
    def elements(self) -> tuple[str, str, str, str]:
        """(robot, object, obstacle, objective)."""
        return (self.robot, self.object, self.obstacle, self.objective)

    def __contains__(self, element: builtins.object) -> bool:  # the field `object` shadows it
        return element in self.elements

    def __str__(self) -> str:
        return self.name

    def to_list(self) -> list[str]:
        """The split-file form `[robot, object, obstacle, objective]`."""
        return list(self.elements)

    @classmethod
    def parse(cls, value: str | Sequence[str | None] | Task) -> Task:
        """Build a task from a name (`IIWA_Box_None_PickPlace`), a 4-sequence, or a Task."""
        if isinstance(value, Task):
            return value
        if isinstance(value, str):
            parts: Sequence[str | None] = value.split("_")
        elif isinstance(value, Sequence) and not isinstance(value, (bytes, bytearray)):
            parts = value
        else:
            raise UnknownNameError(
                f"not a task: {value!r}; expected a name like IIWA_Box_None_PickPlace"
            )
        if len(parts) != 4:
            raise UnknownNameError(
                f"not a task: {value!r}; expected robot_object_obstacle_objective, "
                "e.g. IIWA_Box_None_PickPlace"
            )
        robot, obj, obstacle, objective = parts
        return cls(robot, obj, obstacle, objective)  # type: ignore[arg-type]


def all_tasks() -> list[Task]:
    """The 256 tasks in the product order robot × object × obstacle × objective."""
    return [Task(*combo) for combo in itertools.product(*AXES.values())]


def tasks_with(element: str) -> list[Task]:
    """The 64 tasks that contain `element`, in product order."""
    check_element(element)
    return [t for t in all_tasks() if element in t]


def task_set_label(tasks: Iterable[Task]) -> str:
    """`all` for the 256 tasks, else `<n>tasks-<hash of the sorted names>` (run folder names)."""
    names = sorted({t.name for t in tasks})
    if len(names) == NUM_TASKS:
        return "all"
    digest = hashlib.sha256(",".join(names).encode()).hexdigest()[:8]
    return f"{len(names)}tasks-{digest}"


def parse_tasks(values: Iterable[str | Sequence[str | None] | Task]) -> list[Task]:
    """Parse many tasks (names, 4-lists or Tasks)."""
    return [Task.parse(v) for v in values]


# --- observation layout -------------------------------------------------------------------------

# (field, width) in the flat order; each group below is a robosuite "<modality>-state" block.
_OBJECT_STATE = (("obj_pos", 3), ("obj_quat", 4), ("obj_to_eef_pos", 3), ("obj_to_eef_quat", 4))
_OBSTACLE_STATE = (
    ("obstacle_pos", 3),
    ("obstacle_quat", 4),
    ("obstacle_to_eef_pos", 3),
    ("obstacle_to_eef_quat", 4),
)
_GOAL_STATE = (
    ("goal_pos", 3),
    ("goal_quat", 4),
    ("goal_to_eef_pos", 3),
    ("goal_to_eef_quat", 4),
    ("obj_to_goal", 3),
)
_TASK_IDS = (("object_id", 4), ("robot_id", 4), ("obstacle_id", 4), ("subtask_id", 4))
_PROPRIO = (
    ("robot0_joint_pos_cos", 7),
    ("robot0_joint_pos_sin", 7),
    ("robot0_joint_vel", 7),
    ("robot0_eef_pos", 3),
    ("robot0_eef_quat", 4),
    ("robot0_gripper_qpos", 2),
    ("robot0_gripper_qvel", 2),
)

# One-hot block of each axis in the observation.
ONE_HOT_KEYS: Final[dict[str, str]] = {
    "object": "object_id",
    "robot": "robot_id",
    "obstacle": "obstacle_id",
    "objective": "subtask_id",
}


@dataclass(frozen=True)
class ObservationLayout:
    """Index ranges of the flat observation vector.

    `fields` maps each observable (e.g. `obj_pos`) to its slice; `groups` maps each wrapper key
    (`object-state`, `obstacle-state`, `goal-state`, the four `*_id` blocks and
    `robot0_proprio-state`) to its slice, in flat order.
    """

    fields: dict[str, slice]
    groups: dict[str, slice]
    dim: int
    task_id_obs: bool

    @property
    def task_id_slice(self) -> slice:
        """The 16 task-id entries: the object, robot, obstacle and objective blocks."""
        if not self.task_id_obs:
            raise ValueError("this layout has no task ids (task_id_obs=False)")
        return slice(self.groups["object_id"].start, self.groups["subtask_id"].stop)

    def one_hot_slice(self, axis: str) -> slice:
        """Slice of the one-hot block of `axis` (robot, object, obstacle or objective)."""
        if not self.task_id_obs:
            raise ValueError("this layout has no task ids (task_id_obs=False)")
        return self.groups[ONE_HOT_KEYS[axis]]

    def encode_task(self, task: Task) -> list[float]:
        """The 16 task-id entries of `task`, in flat order (object, robot, obstacle, objective)."""
        out: list[float] = []
        for axis in ONE_HOT_KEYS:
            slots = ONE_HOT_SLOTS[axis]
            out.extend(1.0 if s == getattr(task, axis) else 0.0 for s in slots)
        return out

    def decode_task(self, observation: Sequence[float]) -> Task:
        """The task whose one-hot ids are set in `observation` (argmax per block)."""
        chosen: dict[str, str] = {}
        for axis in ONE_HOT_KEYS:
            block = list(observation[self.one_hot_slice(axis)])
            chosen[axis] = ONE_HOT_SLOTS[axis][max(range(4), key=block.__getitem__)]
        return Task(chosen["robot"], chosen["object"], chosen["obstacle"], chosen["objective"])


@cache
def observation_layout(task_id_obs: bool = True) -> ObservationLayout:
    """The published flat observation layout: 93 dims with task ids, 77 without."""
    groups_spec: list[tuple[str, tuple[tuple[str, int], ...]]] = [
        ("object-state", _OBJECT_STATE),
        ("obstacle-state", _OBSTACLE_STATE),
        ("goal-state", _GOAL_STATE),
    ]
    if task_id_obs:
        groups_spec += [(key, ((key, width),)) for key, width in _TASK_IDS]
    groups_spec.append(("robot0_proprio-state", _PROPRIO))

    fields: dict[str, slice] = {}
    groups: dict[str, slice] = {}
    start = 0
    for group, members in groups_spec:
        group_start = start
        for name, width in members:
            fields[name] = slice(start, start + width)
            start += width
        groups[group] = slice(group_start, start)
    return ObservationLayout(fields=fields, groups=groups, dim=start, task_id_obs=task_id_obs)


OBS_DIM: Final = observation_layout(True).dim
OBS_DIM_NO_TASK_IDS: Final = observation_layout(False).dim
ACTION_DIM: Final = 8
# Steps per episode of the benchmark and its datasets (CompoSuite `env_horizon`).
HORIZON: Final = 500
