"""The staged reward terms, with the formulas of composuite.md §4 written out independently."""

from __future__ import annotations

from math import acos, hypot, sqrt, tanh

import numpy as np
import pytest

from compo_offline.envs.rewards import RewardState, pick_place, push, push_lifted, shelf, trashcan

DOWN = np.array([0.0, 0.0, -1.0])  # gripper pointing down


def state(
    obj, grip, grasp=False, goal=(0.1, 0.13, 0.83), hand_z=DOWN, gripper_action=0.0
) -> RewardState:
    return RewardState(np.array(obj, float), np.array(grip, float), grasp, np.array(goal, float),
                       np.asarray(hand_z, float), gripper_action)  # fmt: skip


def reach(obj, grip) -> float:
    return 0.2 * (1 - tanh(10 * float(np.linalg.norm(np.subtract(grip, obj)))))


def test_pick_place_terms() -> None:
    obj, grip = (0.15, -0.3, 0.85), (0.0, -0.1, 1.0)
    assert pick_place(state(obj, grip)) == (pytest.approx(reach(obj, grip)), False)
    # grasped and lifted to 1.0, not above table 2: hover beats lift
    obj, grip = (0.1, -0.2, 1.0), (0.1, -0.2, 1.0)
    r_lift = 0.3 + 0.2 * (1 - tanh(5 * abs(1.05 - 1.0)))
    r_hover = r_lift + 0.2 * (1 - tanh(2 * hypot(0.0, 0.18 + 0.2)))
    assert pick_place(state(obj, grip, grasp=True)) == (pytest.approx(r_hover), False)
    # grasped above table 2 at z 0.95: drop term
    obj = (0.1, 0.2, 0.95)
    r_drop = 0.7 + 0.2 * (1 - tanh(5 * 0.05))
    assert pick_place(state(obj, obj, grasp=True)) == (pytest.approx(r_drop), False)
    # in the bin with the gripper 7 cm away: success; 8 cm: not
    assert pick_place(state((0.1, 0.18, 0.85), (0.1, 0.18, 0.92))) == (1.0, True)
    assert pick_place(state((0.1, 0.18, 0.85), (0.1, 0.18, 0.93)))[1] is False


def test_push_terms_and_termination() -> None:
    goal = (0.1, 0.13, 0.83)
    obj, grip = (0.1, 0.0, 0.85), (0.1, 0.0, 0.86)
    r_approach = 0.3 + 0.4 * (1 - tanh(5 * sqrt(0.13**2 + 0.02**2)))
    assert push(state(obj, grip, grasp=True, goal=goal)) == (pytest.approx(r_approach), False)
    assert push(state(obj, grip, grasp=False, goal=goal)) == (
        pytest.approx(reach(obj, grip)),
        False,
    )
    assert push(state((0.12, 0.13, 0.85), grip, goal=goal)) == (1.0, True)
    assert push(state((0.1, 0.13, 0.91), grip, goal=goal))[1] is False  # too high
    assert push_lifted(0.901) and not push_lifted(0.9)


def test_shelf_terms() -> None:
    grip = (0.1, 0.1, 1.0)
    obj = (0.1, 0.1, 1.0)  # in front of the opening (0.995 < z < 1.095), hand pointing down
    r_align = 0.5 + 0.3 * (1 - tanh(acos(0.0)))
    assert shelf(state(obj, grip)) == (pytest.approx(r_align), False)
    # hand pointing at the shelf (+y): align 0.8, approach term
    r_approach = 0.8 + 0.1 * (1 - tanh(5 * (0.23 - 0.1)))
    assert shelf(state(obj, grip, hand_z=(0, 1, 0))) == (pytest.approx(r_approach), False)
    assert shelf(state((0.1, 0.25, 0.97), grip)) == (1.0, True)
    assert shelf(state((0.1, 0.25, 1.1), grip))[1] is False


def test_trashcan_terms() -> None:
    obj, grip = (0.1, 0.18, 1.0), (0.3, 0.3, 1.2)
    assert trashcan(state(obj, grip, gripper_action=-0.5)) == (0.95, False)  # above, opening
    assert trashcan(state(obj, grip, gripper_action=0.5)) == (
        pytest.approx(reach(obj, grip)),
        False,
    )
    obj = (0.1, 0.0, 1.09)  # grasped beside the can, high enough for the hover term
    r_lift = 0.3 + 0.2 * (1 - tanh(5 * abs(1.11 - 1.09)))
    assert r_lift > 0.45
    r_hover = r_lift + 0.2 * (1 - tanh(2 * 0.18))
    assert trashcan(state(obj, obj, grasp=True)) == (pytest.approx(r_hover), False)
    assert trashcan(state((0.1, 0.18, 0.86), grip)) == (1.0, True)
    assert trashcan(state((0.1, 0.18, 0.86), (0.1, 0.18, 0.9))) == (0.0, False)  # gripper inside
