"""Staged rewards and success of the four objectives (composuite.md §4).

Each objective maps a `RewardState` (the few simulator quantities the rules read) to
`(reward, success)`. The reward is 1.0 exactly in a success state and otherwise the maximum of
the staged terms, all of which stay below 1 (0.9, 0.7, 0.9 and 0.95 at most).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np

from compo_offline.envs.models import BIN2_POS, SHELF_POS, TRASHCAN_POS


@dataclass
class RewardState:
    """What the reward rules read after a step."""

    obj_pos: np.ndarray  # object root-body origin, world
    grip_pos: np.ndarray  # the gripper's grip_site, world
    grasp: bool  # robosuite's two-fingerpad grasp test (Plate: its finger variant)
    goal_pos: np.ndarray  # goal marker body position (Push reads it)
    hand_z_axis: np.ndarray  # third column of the right_hand body rotation (Shelf reads it)
    gripper_action: float  # the action's gripper entry (Trashcan reads its sign)


def _reach(state: RewardState) -> float:
    return 0.2 * (1.0 - math.tanh(10.0 * float(np.linalg.norm(state.grip_pos - state.obj_pos))))


def _lift(state: RewardState, target_z: float) -> float:
    if not state.grasp:
        return 0.0
    return 0.3 + 0.2 * (1.0 - math.tanh(5.0 * abs(target_z - float(state.obj_pos[2]))))


def _hover(state: RewardState, r_lift: float, centre: tuple[float, float], above: bool) -> float:
    if r_lift <= 0.45:
        return 0.0
    d_xy = math.hypot(centre[0] - state.obj_pos[0], centre[1] - state.obj_pos[1])
    return (0.5 if above else r_lift) + 0.2 * (1.0 - math.tanh(2.0 * d_xy))


def pick_place(state: RewardState) -> tuple[float, bool]:
    """Bring the object into table 2 and keep the gripper near it."""
    bx, by, bz = BIN2_POS["PickPlace"]
    x, y, z = (float(v) for v in state.obj_pos)
    r_reach = _reach(state)
    in_bin = bx - 0.2 < x < bx + 0.2 and by - 0.175 < y < by + 0.175 and bz < z < bz + 0.1
    if in_bin and r_reach / 0.2 > 0.35:
        return 1.0, True
    r_grasp = 0.3 if state.grasp else 0.0
    r_lift = _lift(state, bz + 0.25)
    above = abs(x - bx) < 0.2 and abs(y - by) < 0.175
    r_hover = _hover(state, r_lift, (bx, by), above)
    r_drop = 0.0
    if state.grasp and above:
        r_drop = 0.7 + 0.2 * (1.0 - math.tanh(5.0 * max(z - (bz + 0.1), 0.0)))
    return max(r_reach, r_grasp, r_lift, r_hover, r_drop), False


def push(state: RewardState) -> tuple[float, bool]:
    """Slide the object onto the goal marker without lifting it."""
    offset = state.goal_pos - state.obj_pos
    if math.hypot(offset[0], offset[1]) <= 0.03 and state.obj_pos[2] <= BIN2_POS["Push"][2] + 0.1:
        return 1.0, True
    r_grasp = 0.3 if state.grasp else 0.0
    r_approach = 0.0
    if state.grasp:
        r_approach = 0.3 + 0.4 * (1.0 - math.tanh(5.0 * float(np.linalg.norm(offset))))
    return max(_reach(state), r_grasp, r_approach), False


PUSH_LIFT_HEIGHT: Final = 0.1  # above the table body, the object origin's lift that ends Push


def push_lifted(obj_z: float) -> bool:
    """Push ends the episode once the object is lifted over 10 cm above the table body."""
    return obj_z - BIN2_POS["Push"][2] > PUSH_LIFT_HEIGHT


_SHELF_X: Final = (SHELF_POS[0] - 0.2, SHELF_POS[0] + 0.2)
_SHELF_Z_BOTTOM: Final = SHELF_POS[2] + 0.145  # top of the shelf's bottom block
_SHELF_THICKNESS: Final = 0.05
_SHELF_HEIGHT: Final = 0.15


def shelf(state: RewardState) -> tuple[float, bool]:
    """Lift the object into the shelf opening."""
    x, y, z = (float(v) for v in state.obj_pos)
    in_x = _SHELF_X[0] < x < _SHELF_X[1]
    if (
        in_x
        and SHELF_POS[1] - _SHELF_HEIGHT < y < SHELF_POS[1]
        and (_SHELF_Z_BOTTOM < z < _SHELF_Z_BOTTOM + _SHELF_HEIGHT)
    ):
        return 1.0, True
    r_grasp = 0.3 if state.grasp else 0.0
    r_lift = _lift(state, 1.05)
    in_front = in_x and _SHELF_Z_BOTTOM + _SHELF_THICKNESS < z < _SHELF_Z_BOTTOM + _SHELF_HEIGHT
    r_align = r_approach = 0.0
    if in_front:
        axis = state.hand_z_axis
        cos_angle = float(axis[1]) / float(np.linalg.norm(axis))
        r_align = 0.5 + 0.3 * (1.0 - math.tanh(math.acos(max(-1.0, min(1.0, cos_angle)))))
        if r_align > 0.6:
            y_dist = max(SHELF_POS[1] - 0.1 - y, 0.0)
            r_approach = 0.8 + 0.1 * (1.0 - math.tanh(5.0 * y_dist))
    return max(_reach(state), r_grasp, r_lift, r_align, r_approach), False


_CAN_LOW: Final = (TRASHCAN_POS[0] - 0.08, TRASHCAN_POS[1] - 0.08, TRASHCAN_POS[2] + 0.005)
_CAN_HIGH: Final = (TRASHCAN_POS[0] + 0.08, TRASHCAN_POS[1] + 0.08, TRASHCAN_POS[2] + 0.105)
_CAN_LIFT_Z: Final = TRASHCAN_POS[2] + 0.005 + 0.08 + 0.2  # 20 cm above the can's rim


def _in_can(p: np.ndarray) -> bool:
    return all(lo < float(v) < hi for lo, v, hi in zip(_CAN_LOW, p, _CAN_HIGH, strict=True))


def trashcan(state: RewardState) -> tuple[float, bool]:
    """Drop the object into the trash can, the gripper outside it."""
    if _in_can(state.obj_pos):
        # object in the can: success unless the gripper is in there too; no staged reward
        success = not _in_can(state.grip_pos)
        return (1.0 if success else 0.0), success
    x, y = float(state.obj_pos[0]), float(state.obj_pos[1])
    r_grasp = 0.3 if state.grasp else 0.0
    r_lift = _lift(state, _CAN_LIFT_Z)
    above = _CAN_LOW[0] < x < _CAN_HIGH[0] and _CAN_LOW[1] < y < _CAN_HIGH[1]
    r_hover = _hover(state, r_lift, (TRASHCAN_POS[0], TRASHCAN_POS[1]), above)
    r_drop = 0.95 if above and state.gripper_action < 0 else 0.0
    return max(_reach(state), r_grasp, r_lift, r_hover, r_drop), False


OBJECTIVE_REWARDS: Final[dict[str, Callable[[RewardState], tuple[float, bool]]]] = {
    "PickPlace": pick_place,
    "Push": push,
    "Shelf": shelf,
    "Trashcan": trashcan,
}
