"""The scripted expert: its Jacobian, its noise, its errors, and success on fixed seeds."""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import pytest

from compo_offline.behaviour.scripted import (
    ALIGNED,
    PASS_INSIDE_REACH,
    SITE_ROTATION,
    ScriptedError,
    ScriptedExpert,
    _angle,
    _kinematics,
    _topple_target,
    _turn,
    across_bar,
    site_jacobian,
    site_reach,
    task_script,
)
from compo_offline.envs.composuite import CompoSuiteEnv
from compo_offline.envs.models import OBJECTS, TRASHCAN_POS
from compo_offline.tasks import HORIZON, Task, UnknownNameError, all_tasks, observation_layout


def first_success(env: CompoSuiteEnv, seed: int) -> int | None:
    """The step (from 1) of the first reward 1 under the expert, as `compo eval` counts it."""
    expert = ScriptedExpert([env.task])
    obs, _ = env.reset(seed=seed)
    for step in range(1, HORIZON + 1):
        obs, reward, terminated, _, _ = env.step(expert.act(obs[None])[0])
        if reward == 1.0:
            return step
        if terminated:
            return None
    return None


@pytest.mark.sim
def test_kinematic_jacobian_equals_the_envs(build_env: Callable[[str], CompoSuiteEnv]) -> None:
    import mujoco

    env = build_env("IIWA_Box_None_PickPlace")
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):  # a pose away from the initial one
        obs, *_ = env.step(rng.uniform(-1, 1, 8))
    fields = observation_layout(True).fields
    angles = np.arctan2(obs[fields["robot0_joint_pos_sin"]], obs[fields["robot0_joint_pos_cos"]])
    jac, rotation = site_jacobian("IIWA", angles)

    data = copy.copy(env.data)
    mujoco.mj_forward(env.model, data)
    jacp, jacr = np.zeros((3, env.model.nv)), np.zeros((3, env.model.nv))
    mujoco.mj_jacSite(env.model, data, jacp, jacr, env._grip_site)
    arm = env._arm_dof
    np.testing.assert_allclose(jac, np.vstack([jacp[:, arm], jacr[:, arm]]), atol=1e-5)
    np.testing.assert_allclose(rotation, data.site_xmat[env._grip_site].reshape(3, 3), atol=1e-5)


@pytest.mark.sim
def test_solves_box_pickplace(build_env: Callable[[str], CompoSuiteEnv]) -> None:
    assert first_success(build_env("IIWA_Box_None_PickPlace"), seed=0) is not None


@pytest.mark.sim
def test_noise_is_seeded(build_env: Callable[[str], CompoSuiteEnv]) -> None:
    obs, _ = build_env("IIWA_Box_None_PickPlace").reset(seed=0)
    batch = np.stack([obs, obs])
    tasks = ["IIWA_Box_None_PickPlace"] * 2
    clean = ScriptedExpert(tasks).act(batch)
    assert clean.dtype == np.float32 and clean.shape == (2, 8)
    np.testing.assert_array_equal(clean, ScriptedExpert(tasks).act(batch))  # deterministic
    a = ScriptedExpert(tasks, noise=0.3, seed=1).act(batch)
    b = ScriptedExpert(tasks, noise=0.3, seed=1).act(batch)
    c = ScriptedExpert(tasks, noise=0.3, seed=2).act(batch)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, clean)
    assert np.abs(a).max() <= 1.0


@pytest.mark.parametrize("noise", [-0.1, float("nan"), float("inf")])
def test_bad_noise_is_one_line(noise: float) -> None:
    with pytest.raises(ScriptedError, match="noise must be a finite number >= 0") as err:
        ScriptedExpert(["IIWA_Box_None_PickPlace"], noise=noise)
    assert "\n" not in str(err.value)


def test_unknown_task_is_one_line() -> None:
    with pytest.raises(UnknownNameError, match="unknown object 'Bx'") as err:
        ScriptedExpert(["IIWA_Bx_None_PickPlace"])
    assert "\n" not in str(err.value)


@pytest.mark.sim
def test_observations_of_the_wrong_shape() -> None:
    expert = ScriptedExpert(["IIWA_Box_None_PickPlace"])
    with pytest.raises(ScriptedError, match=r"shape \(2, 93\); expected \(1, 93\)"):
        expert.act(np.zeros((2, 93)))


def test_waypoints_clear_the_fixtures() -> None:
    """The composed waypoints keep the held object clear of walls and the can's rim."""
    wall_end, wall_top = 0.11, 1.10  # the GoalWall's free end and top (composuite.md §1.3)
    for task in all_tasks():
        script = task_script(task)
        radius = OBJECTS[task.object].horizontal_radius
        if task.objective in ("PickPlace", "Trashcan"):
            assert script.carry_z - script.below > 0.90  # table 2's walls
        if task.objective == "Trashcan":
            assert script.carry_z - script.below > TRASHCAN_POS[2] + 0.16  # the can's rim
        if task.obstacle == "GoalWall" and task.objective in ("PickPlace", "Trashcan"):
            # lifted over the wall instead of around its end
            assert script.wall_detour_x is None and script.over_wall_z is not None
            assert script.over_wall_z - script.below > wall_top
        elif task.obstacle == "GoalWall":
            assert script.wall_detour_x - radius > wall_end
            assert script.wall_detour_x + radius < 0.29  # inside table 1's rim
        if task.object == "Hollowbox" and task.objective == "Trashcan":
            # lowered into the can, the grip site above the can's top (outside the env's test)
            origin_z = script.finish[2]
            assert origin_z < TRASHCAN_POS[2] + 0.105 < origin_z + script.grasp[2]


def closest_site_approach(robot: str, target: np.ndarray, rotation: np.ndarray) -> float:
    """How near the grip site comes to `target` with the hand within `ALIGNED` of `rotation`:
    the best of 24 lightly damped Gauss-Newton solves from seeded random joint angles (a reference
    independent of `site_reach`'s march out from the reset pose)."""
    arm = _kinematics(robot)
    limited = arm.high > arm.low
    low, high = np.where(limited, arm.low, -np.pi), np.where(limited, arm.high, np.pi)
    rng = np.random.default_rng(0)
    best = np.inf
    for _ in range(24):
        angles = rng.uniform(low, high)
        for _ in range(150):
            jac, site_rotation = site_jacobian(robot, angles)
            e = rotation @ site_rotation.T
            turn = 0.5 * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
            error = np.concatenate([target - arm.data.site_xpos[arm.site], turn])
            angles += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), error)
            angles[limited] = np.clip(angles[limited], arm.low[limited], arm.high[limited])
        _, site_rotation = site_jacobian(robot, angles)
        if _angle(site_rotation, rotation) < ALIGNED:
            best = min(best, float(np.linalg.norm(target - arm.data.site_xpos[arm.site])))
    return best


@pytest.mark.parametrize("robot", ["Jaco", "Kinova3"])
def test_site_reach_is_the_farthest_the_hand_gets(robot: str) -> None:
    """Upright at the table's height in the GoalWall's plane: the reach is reached, and 1 cm
    beyond it no start gets the site within 4 mm."""
    y, height = -0.01, 0.865
    reach = site_reach(robot, y, height, np.eye(3))
    assert 0.15 < reach < 0.3
    assert closest_site_approach(robot, np.array([reach, y, height]), SITE_ROTATION) < 0.002
    assert closest_site_approach(robot, np.array([reach + 0.01, y, height]), SITE_ROTATION) > 0.004


def test_site_reach_of_a_height_out_of_reach_is_one_line() -> None:
    with pytest.raises(ScriptedError, match="does not reach") as error:
        site_reach("Jaco", -0.01, 2.5, np.eye(3))
    assert "\n" not in str(error.value)


def test_the_goal_walls_end_is_passed_inside_the_arms_reach() -> None:
    """Round the GoalWall's end, Push 3 cm inside the reach at its carry, the Shelf at it, but
    never nearer the end than 1 cm past the object's radius; the 8 cm margin past the end where
    the arm reaches further (the IIWA's Box Push)."""
    wall_end, wall_y = 0.11, -0.01
    for task in all_tasks():
        script = task_script(task)
        if script.wall_detour_x is None:
            continue
        reach = site_reach(task.robot, wall_y, script.carry_z + script.grasp[2], script.carry_tilt)
        inside = reach - PASS_INSIDE_REACH[task.objective]
        clear = wall_end + OBJECTS[task.object].horizontal_radius + 0.01
        assert script.wall_detour_x <= max(inside, clear) + 1e-9
    kinova = task_script(Task("Kinova3", "Hollowbox", "GoalWall", "Push"))
    reach = site_reach("Kinova3", wall_y, kinova.carry_z + kinova.grasp[2], np.eye(3))
    assert kinova.wall_detour_x == pytest.approx(reach - 0.03)
    assert kinova.wall_detour_x < wall_end + OBJECTS["Hollowbox"].horizontal_radius + 0.08
    iiwa = task_script(Task("IIWA", "Box", "GoalWall", "Push"))
    assert iiwa.wall_detour_x == pytest.approx(wall_end + OBJECTS["Box"].horizontal_radius + 0.08)


def test_pushed_round_the_goal_wall_an_upright_hands_object_is_carried_as_high_as_it_may() -> None:
    """Push with the GoalWall: the Box, the cup and the lying Dumbbell (upright hands) are carried
    1.5 cm under the height at which the env ends the episode; the Plate, and every object
    without the wall, with its lowest point 1 cm over the table (0.82)."""
    from compo_offline.envs.rewards import push_lifted

    for robot in ("IIWA", "Jaco", "Kinova3", "Panda"):
        for obj in ("Box", "Hollowbox", "Dumbbell", "Plate"):
            script = task_script(Task(robot, obj, "GoalWall", "Push"))
            assert script.finish[2] == script.carry_z
            if obj == "Plate":
                assert script.carry_z - script.below == pytest.approx(0.83)
            else:
                assert not push_lifted(script.carry_z) and push_lifted(script.carry_z + 0.016)
            no_wall = task_script(Task(robot, obj, "None", "Push"))
            assert no_wall.carry_z - no_wall.below == pytest.approx(0.83)


def test_carried_over_the_goal_wall_it_comes_down_3_cm_past_it() -> None:
    """Over the GoalWall the held object stays at the over-wall height until its near edge is
    3 cm (the clearance) past the wall's face (y −0.01), then heads down to the carry height."""
    wall_y, clearance = -0.01, 0.03
    for name in ("IIWA_Box_GoalWall_PickPlace", "Jaco_Plate_GoalWall_Trashcan"):
        script = task_script(Task.parse(name))
        edge = wall_y + OBJECTS[script.task.object].horizontal_radius + clearance
        assert script.over_wall_z is not None
        for y, height in ((edge - 0.002, script.over_wall_z), (edge + 0.002, script.carry_z)):
            target = script.carry_target(np.array([0.1, y, script.over_wall_z]))
            assert target == pytest.approx([0.1, 0.18, height]), (name, y)


def test_shelf_carry_clears_the_shelfs_floor() -> None:
    """Into the shelf the object's lowest point is carried 1.5 cm above the shelf's floor
    (z 0.945), the cup 8 mm, the Jaco's Box round the GoalWall 3.5 cm."""
    for task in all_tasks():
        if task.objective != "Shelf":
            continue
        script = task_script(task)
        expected = {"Hollowbox": 0.008}.get(task.object, 0.015)
        if (task.robot, task.object, task.obstacle) == ("Jaco", "Box", "GoalWall"):
            expected = 0.035
        assert script.carry_z - script.below - 0.945 == pytest.approx(expected), task


def test_dumbbell_enters_the_shelf_wrist_last() -> None:
    """Carried into the shelf, the tilted hand points at it (+y), so its wrist trails away."""
    for robot in ("IIWA", "Panda"):
        script = task_script(Task(robot, "Dumbbell", "None", "Shelf"))
        approach = script.carry_tilt @ np.array([0.0, 0.0, -1.0])
        assert approach[1] > 0.8 and abs(approach[0]) < 1e-9
        # turned about z only: the bar stays upright in the hand
        assert (script.carry_tilt @ script.grasp_tilt.T)[2] == pytest.approx([0, 0, 1])


def test_dumbbell_behind_the_door_is_taken_unturned_beyond_the_openings_centre() -> None:
    """The Dumbbell's side grasp comes from the robot's side tilted 58°, turned 30° about the
    vertical towards +y (the IIWA's 20° behind the door, the Panda's 45° with the GoalWall).
    Behind the door, placed beyond y −0.235 (the opening's centre is at −0.26), it is not
    turned; elsewhere the turn does not depend on where the Dumbbell stands."""
    down = np.array([0.0, 0.0, -1.0])

    def approach(yaw: float) -> list[float]:
        tilt, turn = np.radians(58), np.radians(yaw)
        return [np.sin(tilt) * np.cos(turn), np.sin(tilt) * np.sin(turn), -np.cos(tilt)]

    near, far = np.array([0.15, -0.2, 0.868]), np.array([0.15, -0.29, 0.868])
    for robot in ("IIWA", "Jaco", "Kinova3", "Panda"):
        door = task_script(Task(robot, "Dumbbell", "ObjectDoor", "Shelf"))
        near_yaw = 20 if robot == "IIWA" else 30
        assert door.grasp_tilt_at(near) @ down == pytest.approx(approach(near_yaw)), robot
        assert door.grasp_tilt_at(far) @ down == pytest.approx(approach(0)), robot
        for obstacle in ("None", "ObjectWall", "GoalWall"):
            script = task_script(Task(robot, "Dumbbell", obstacle, "Shelf"))
            yaw = 45 if (robot, obstacle) == ("Panda", "GoalWall") else 30
            for obj in (near, far):
                assert script.grasp_tilt_at(obj) @ down == pytest.approx(approach(yaw)), obstacle


def test_only_the_panda_leans_behind_object_walls_and_pushing_round_the_goal_wall() -> None:
    """Behind an object wall or door the Panda's hand leans back 12° (wrist towards +x) to take
    the object, and so does its carry round the GoalWall's end for Push; upright for the other
    arms, without a wall, and taking the object with the GoalWall."""
    down = np.array([0.0, 0.0, -1.0])
    lean = np.sin(np.radians(12))
    for robot in ("IIWA", "Jaco", "Kinova3", "Panda"):
        for obstacle in ("None", "ObjectWall", "ObjectDoor"):
            script = task_script(Task(robot, "Box", obstacle, "PickPlace"))
            wrist = -(script.grasp_tilt @ down)  # from the site
            leans = robot == "Panda" and obstacle != "None"
            assert wrist[0] == pytest.approx(lean if leans else 0.0)
        for obj in ("Box", "Hollowbox"):
            script = task_script(Task(robot, obj, "GoalWall", "Push"))
            assert -(script.grasp_tilt @ down)[0] == pytest.approx(0.0)
            assert -(script.carry_tilt @ down)[0] == pytest.approx(lean if robot == "Panda" else 0)


def test_the_panda_leans_away_from_the_goal_wall_to_push_over_and_take_the_dumbbell() -> None:
    """With the GoalWall the Panda's upright hand leans 15° about x, its wrist towards −y (away
    from the wall), to push the Dumbbell over and take the lying bar, and carries it unleaned;
    the other arms, and the Panda with other obstacles, do not lean that way."""
    down = np.array([0.0, 0.0, -1.0])
    for robot in ("IIWA", "Jaco", "Kinova3", "Panda"):
        for obstacle in ("GoalWall", "ObjectWall"):
            for objective in ("PickPlace", "Push", "Trashcan"):
                script = task_script(Task(robot, "Dumbbell", obstacle, objective))
                wrist = -(script.grasp_tilt @ down)  # from the site
                leans = robot == "Panda" and obstacle == "GoalWall"
                assert wrist[1] == pytest.approx(-np.sin(np.radians(15)) if leans else 0.0)
                assert (script.carry_tilt @ down)[1] == pytest.approx(0.0)


def test_upright_box_reaches_its_bottom() -> None:
    script = task_script(Task.parse("IIWA_Box_None_PickPlace"))
    assert script.below == pytest.approx(0.03)


def test_held_plate_is_carried_clear_of_the_table_without_ending_push() -> None:
    """The pinched Plate hangs tilted: Push carries it higher, still under the lift limit."""
    table_top, lift_limit = 0.82, 0.9  # composuite.md §4.2: Push ends when z_obj > 0.9
    for robot in ("IIWA", "Panda"):  # the arms that tilt it 40°
        upright = task_script(Task(robot, "Box", "None", "Push"))
        plate = task_script(Task(robot, "Plate", "None", "Push"))
        assert upright.carry_z - upright.below == pytest.approx(table_top + 0.01)
        assert plate.carry_z - plate.below == pytest.approx(table_top + 0.01)
        # held turned 50° about x (far side down), the lowest point is the disc's far rim,
        # bottom face: z' = y·sin(−50°) + z·cos(−50°) about the grasp point (0, −0.035, 0.02)
        a = np.radians(-50)
        origin = 0.035 * np.sin(a) - 0.02 * np.cos(a)
        rim = 0.095 * np.sin(a) - 0.007 * np.cos(a)  # the rim at y 0.06, the face at z 0.013
        assert plate.below == pytest.approx(origin - rim)  # 3.76 cm, not the bounding box's 5.9
        assert plate.carry_z < lift_limit - 0.03
        # levelled for the shelf: the disc goes in nearly flat, its stem the lowest part
        shelf = task_script(Task(robot, "Plate", "None", "Shelf"))
        assert shelf.below < 0.03


def test_a_lifted_plate_heads_for_the_goal_short_of_table_1s_far_edge() -> None:
    """Held on table 1 (edge at y −0.01), the Plate goes up and on towards table 2's centre, in y
    only as far as its radius and the clearance (3 cm) short of that edge; once past that line
    it keeps its y until it is up; up, it goes to the goal. The Box goes straight up first."""
    for name, moves in (("Plate", True), ("Box", False)):
        script = task_script(Task("IIWA", name, "None", "PickPlace"))
        short = -0.01 - OBJECTS[name].horizontal_radius - 0.03
        rest_z = 0.82 - OBJECTS[name].bottom
        for y, target_y in ((-0.3, short), (short + 0.01, short + 0.01)):
            target = script.carry_target(np.array([0.15, y, rest_z]))
            expected = [0.1, target_y, script.carry_z] if moves else [0.15, y, script.carry_z]
            assert target == pytest.approx(expected), (name, y)
        up = script.carry_target(np.array([0.15, -0.3, script.carry_z]))
        assert up == pytest.approx([0.1, 0.18, script.carry_z])


def test_only_the_side_grasped_dumbbell_moves_while_lifted_and_only_round_the_goal_wall() -> None:
    """The Dumbbell held from the side at the GoalWall's detour (its Shelf) heads for the shelf
    as it rises; without an obstacle, or pushed over (GoalWall PickPlace), it goes straight up."""
    rest_z = 0.82 - OBJECTS["Dumbbell"].bottom
    short = -0.01 - OBJECTS["Dumbbell"].horizontal_radius - 0.03
    shelf = task_script(Task("IIWA", "Dumbbell", "GoalWall", "Shelf"))
    assert shelf.wall_detour_x is not None and not shelf.topple
    x = shelf.wall_detour_x
    target = shelf.carry_target(np.array([x, -0.3, rest_z]))
    assert target == pytest.approx([x, short, shelf.carry_z])
    for task in (
        Task("IIWA", "Dumbbell", "None", "Shelf"),
        Task("IIWA", "Dumbbell", "GoalWall", "PickPlace"),
    ):
        script = task_script(task)
        height = script.over_wall_z if script.over_wall_z is not None else script.carry_z
        target = script.carry_target(np.array([0.15, -0.3, rest_z]))
        assert target == pytest.approx([0.15, -0.3, height]), task


def test_plate_behind_object_walls_is_pinched_by_its_goal_side_rim_or_turned_to_the_robot() -> None:
    """Behind an object wall or door the IIWA and the Jaco (the Kinova3 for Push) take the Plate
    by its +y rim, the hand tilted towards −y. The others take the −y rim, some arms that rim
    turned about z towards −x (the Kinova3 20°, the Panda behind the wall 10°, the Jaco's Shelf
    30° behind the wall and 10° at the door). The hand always tilts towards the disc's centre,
    40° (28° on the Jaco and for the IIWA's Shelf at the door, 24° for the Jaco's behind the
    wall); unturned, the object reaches as far below its origin as without the wall."""
    turned_to_robot = {
        ("Kinova3", "ObjectWall"): 20,
        ("Kinova3", "ObjectDoor"): 20,
        ("Panda", "ObjectWall"): 10,
        ("Jaco", "ObjectWall"): 30,
        ("Jaco", "ObjectDoor"): 10,
    }
    down = np.array([0.0, 0.0, -1.0])
    for task in all_tasks():
        if task.object != "Plate" or task.obstacle not in ("ObjectWall", "ObjectDoor"):
            continue
        script = task_script(task)
        no_wall = task_script(Task(task.robot, "Plate", "None", task.objective))
        goal_rim = task.objective != "Shelf" and (
            task.robot in ("IIWA", "Jaco") or (task.robot, task.objective) == ("Kinova3", "Push")
        )
        # the pinched rim's direction from the disc's centre, about z from +x
        rim = 90.0 if goal_rim else -90.0 - turned_to_robot.get((task.robot, task.obstacle), 0)
        c, s = np.cos(np.radians(rim)), np.sin(np.radians(rim))
        assert script.grasp == pytest.approx((0.035 * c, 0.035 * s, 0.02), abs=1e-12), task
        approach = script.grasp_tilt @ down
        quick = task.robot == "Jaco" or task.name == "IIWA_Plate_ObjectDoor_Shelf"
        tilt = np.radians(24 if task.name == "Jaco_Plate_ObjectWall_Shelf" else 28 if quick else 40)
        expected = [-c * np.sin(tilt), -s * np.sin(tilt), -np.cos(tilt)]
        assert approach == pytest.approx(expected, abs=1e-12), task
        if rim in (90.0, -90.0):  # turned, the stem's box corners reach a little differently
            assert script.below == pytest.approx(no_wall.below)


def test_plate_round_the_goal_wall_to_push_is_pinched_turned_towards_the_far_side() -> None:
    """With the GoalWall, Push takes the Plate's −y rim turned 20° about z towards +x on every
    arm, so that the wrist trailing the tilted hand lies past the wall's end (x 0.11) at the
    marker; the Jaco's other GoalWall tasks keep their turn towards −x (15°)."""
    down = np.array([0.0, 0.0, -1.0])
    wall_end = 0.11
    for robot in ("IIWA", "Jaco", "Kinova3", "Panda"):
        script = task_script(Task(robot, "Plate", "GoalWall", "Push"))
        rim = np.radians(-90.0 + 20.0)  # the pinched rim's direction from the centre, from +x
        c, s = np.cos(rim), np.sin(rim)
        assert script.grasp == pytest.approx((0.035 * c, 0.035 * s, 0.02), abs=1e-12), robot
        # the hand's axis points from the rim towards the centre, so the wrist lies beyond the
        # rim the other way: at the marker (the grip site there), past the wall's end in x
        approach = script.grasp_tilt @ down
        assert approach[:2] @ np.array([c, s]) < 0
        site_at_finish = np.array(script.finish) + np.array(script.grasp)
        wrist = site_at_finish - 0.2 * approach  # ~20 cm of hand behind the grip site
        assert wrist[0] > wall_end + 0.03  # unturned it would be at x ≈ 0.1, inside the wall
    jaco = task_script(Task("Jaco", "Plate", "GoalWall", "PickPlace"))
    rim = np.radians(-90.0 - 15.0)
    assert jaco.grasp == pytest.approx((0.035 * np.cos(rim), 0.035 * np.sin(rim), 0.02))


def test_plate_tilt_is_28_degrees_on_the_jaco_and_for_some_goal_wall_tasks() -> None:
    """The hand tilts 28° (not 40°) towards the disc's centre on the Jaco, and with the GoalWall
    for every PickPlace (the IIWA's 24°, the Panda's 30°) and the Kinova3's Trashcan; elsewhere
    40°. It pinches the −y rim, the Jaco's with the GoalWall turned 15° towards −x."""
    down = np.array([0.0, 0.0, -1.0])
    for task in all_tasks():
        if task.object != "Plate" or task.obstacle in ("ObjectWall", "ObjectDoor"):
            continue  # there some arms take the other rim (the test above)
        goal_wall = task.obstacle == "GoalWall" and (
            task.objective == "PickPlace" or (task.robot, task.objective) == ("Kinova3", "Trashcan")
        )
        expected = 40.0
        if task.robot == "Jaco" or goal_wall:
            expected = 28.0
        if goal_wall and task.objective == "PickPlace":
            expected = {"IIWA": 24.0, "Panda": 30.0}.get(task.robot, expected)
        script = task_script(task)
        approach = script.grasp_tilt @ down
        tilt = np.degrees(np.arctan2(np.hypot(approach[0], approach[1]), -approach[2]))
        assert tilt == pytest.approx(expected), task
        rim = -90.0
        if (task.obstacle, task.objective) == ("GoalWall", "Push"):
            rim = -70.0
        elif (task.robot, task.obstacle) == ("Jaco", "GoalWall"):
            rim = -105.0
        c, s = np.cos(np.radians(rim)), np.sin(np.radians(rim))
        assert script.grasp == pytest.approx((0.035 * c, 0.035 * s, 0.02), abs=1e-12), task
        assert approach[:2] == pytest.approx(
            [-c * np.sin(np.radians(tilt)), -s * np.sin(np.radians(tilt))]
        )


def test_dumbbell_is_pushed_over_with_an_obstacle_except_for_the_shelf() -> None:
    """Toppled (with an obstacle, and the Panda's Push without one), the Dumbbell lies on its
    discs' rims (radius 4.5 cm) with its bar along y, and the upright hand is turned a quarter
    turn so that its fingers close across the bar (x)."""
    table_top, lift_limit = 0.82, 0.9
    for task in all_tasks():
        if task.object != "Dumbbell":
            continue
        script = task_script(task)
        pandas_push = (task.robot, task.objective) == ("Panda", "Push")
        expected = task.objective != "Shelf" and (task.obstacle != "None" or pandas_push)
        assert script.topple == expected
        if not script.topple:
            continue
        assert script.below == pytest.approx(0.045)
        closing = script.grasp_tilt @ SITE_ROTATION[:, 0]  # the fingers close along site x
        assert abs(closing[1]) < 1e-12 and abs(closing[0]) > 0.97
        if task.objective == "Push" and task.obstacle == "GoalWall":
            assert script.carry_z == pytest.approx(lift_limit - 0.015)  # as high as it may
        elif task.objective == "Push":
            assert script.carry_z - script.below == pytest.approx(table_top + 0.01)
            assert script.carry_z < lift_limit - 0.02


@pytest.mark.parametrize(
    ("robot", "obstacle", "turn", "height"),
    [("IIWA", "GoalWall", 0.0, -0.01), ("Kinova3", "GoalWall", 20.0, -0.01),
     ("Panda", "ObjectDoor", 0.0, 0.0)],
)  # fmt: skip
def test_topple_pushes_the_top_disc_along_y_or_turned_towards_x(
    robot: str, obstacle: str, turn: float, height: float
) -> None:
    """The push's waypoints on hand-built states: beside the top disc (7.5 cm back from it
    along the push, 1 cm below its centre, the Panda's at the door level with it), then 3 cm
    past it; a falling Dumbbell is left alone. The push is along +y, the Kinova3's turned 20°
    towards +x."""
    script = task_script(Task(robot, "Dumbbell", obstacle, "PickPlace"))
    push = np.array([np.sin(np.radians(turn)), np.cos(np.radians(turn)), 0.0])
    obj = np.array([0.1, -0.3, 0.872])
    top = obj + np.array([0.0, 0.0, 0.045])
    beside = top - 0.075 * push + np.array([0.0, 0.0, height])
    above = beside + np.array([0.0, 0.0, 0.06])
    upright, upside_down = np.eye(3), _turn(0, np.pi)
    for rotation in (upright, upside_down):
        far = np.array([0.1, -0.5, above[2] + 0.005])  # beyond an object wall's plane
        assert _topple_target(script, obj, rotation, far) == pytest.approx(above)
        near = beside + np.array([0.003, 0.0, 0.03])
        assert _topple_target(script, obj, rotation, near) == pytest.approx(beside)
        pushing = beside + 0.02 * push
        assert _topple_target(script, obj, rotation, pushing) == pytest.approx(
            top + 0.03 * push + np.array([0, 0, height])
        )
    falling = _turn(0, np.radians(-50))
    site = np.array([0.1, -0.28, 0.93])
    top_z = obj[2] + 0.045 * np.cos(np.radians(50))
    assert _topple_target(script, obj, falling, site) == pytest.approx([0.1, -0.28, top_z + 0.06])


def hand_row(
    obj: np.ndarray,
    site: np.ndarray,
    fingers: tuple[float, float] = (0.0, 0.0),
    finger_speed: float = 0.0,
) -> np.ndarray:
    """A 93-dim observation: arm joints at 0, the object upright at `obj`, the grip site at
    `site`, the fingers at `fingers` (left, right joint) moving apart at `finger_speed`."""
    layout = observation_layout(True)
    row = np.zeros(layout.dim)
    row[layout.fields["robot0_joint_pos_cos"]] = 1.0
    row[layout.fields["obj_quat"]] = [0.0, 0.0, 0.0, 1.0]
    row[layout.fields["obj_pos"]] = obj
    row[layout.fields["robot0_eef_pos"]] = site
    row[layout.fields["robot0_gripper_qpos"]] = fingers
    row[layout.fields["robot0_gripper_qvel"]] = [finger_speed, -finger_speed]
    return row


def test_cup_opens_up_to_2_cm_above_its_grasp_point_but_for_the_shelf() -> None:
    """The closed fingers 1.6 cm above the Hollowbox's grasp point (3 cm over its origin), on
    the approach line: they open there (−1) for PickPlace, Push and Trashcan, and go on down,
    closed (+1), for the Shelf, which opens only within 12 mm."""
    obj = np.array([0.1, -0.26, 0.828])
    site = obj + np.array([0.0, 0.0, 0.03 + 0.016])
    row = hand_row(obj, site, fingers=(-0.0115, 0.0115))  # closed on nothing
    for objective, grip in (("PickPlace", -1), ("Push", -1), ("Trashcan", -1), ("Shelf", 1)):
        action = ScriptedExpert([Task("Jaco", "Hollowbox", "None", objective)]).act(row[None])
        assert action[0, 7] == grip, objective


def test_a_turned_plate_is_still_held_3_cm_from_its_grasp_point() -> None:
    """Fingers stopped half closed on something (gap 0), the grip site 2 or 3 cm beside the
    grasp point: the Plate, which turns in the fingers, is held at both and carried (+1); the
    Box only at 2 cm, and at 3 cm the fingers open (−1) to take it again."""
    obj = np.array([0.1, -0.26, 0.84])
    for name, grasp, holds_at_3_cm in (
        ("Plate", (0.0, -0.035, 0.02), True),
        ("Box", (0, 0, 0.005), False),
    ):
        for off, held in ((0.02, True), (0.03, holds_at_3_cm)):
            row = hand_row(obj, obj + np.array(grasp) + np.array([off, 0, 0]))
            expert = ScriptedExpert([Task("IIWA", name, "None", "PickPlace")])
            assert expert.act(row[None])[0, 7] == (1 if held else -1), (name, off)


def test_moving_fingers_hold_an_object_off_the_table() -> None:
    """Fingers half closed on something, the grip site 1.5 cm beside the Box's grasp point (off
    the approach line, so not about to close there): still, they hold it (+1) on the table and
    lifted 2 cm; moving, as when the object turns in them, they hold it only lifted, and on the
    table they open (−1) to take it again."""
    expert = ScriptedExpert([Task("IIWA", "Box", "None", "PickPlace")])
    rest = np.array([0.1, -0.26, 0.85])
    for lift, finger_speed, grip in ((0, 0, 1), (0.02, 0, 1), (0, 0.05, -1), (0.02, 0.05, 1)):
        obj = rest + np.array([0.0, 0.0, lift])
        row = hand_row(obj, obj + np.array([0.015, 0.0, 0.005]), finger_speed=finger_speed)
        assert expert.act(row[None])[0, 7] == grip, (lift, finger_speed)


def test_the_hand_turns_across_the_bar_the_shorter_way() -> None:
    """Of the two hand turns that close the fingers across a lying bar, the nearer one."""
    for hand_deg, bar_deg, expected_deg in (
        (80, 100, 100),
        (80, -80, 100),
        (-60, 0, 0),
        (0, 10, 10),
    ):
        hand = _turn(2, np.radians(hand_deg)) @ SITE_ROTATION
        bar_yaw = np.radians(bar_deg)
        bar = np.array([np.cos(bar_yaw), np.sin(bar_yaw), 0.0])
        assert np.degrees(across_bar(hand, bar)) == pytest.approx(expected_deg)


# One task per objective and per obstacle, and one per solved object (each 10/10 in the bench).
COVERING = [
    "IIWA_Box_GoalWall_Push",
    "IIWA_Box_ObjectWall_Shelf",
    "Panda_Box_ObjectDoor_Trashcan",
    "IIWA_Hollowbox_None_PickPlace",
    "IIWA_Dumbbell_None_Trashcan",
    "Panda_Dumbbell_None_Shelf",
    "Panda_Plate_None_Shelf",
    "Panda_Hollowbox_ObjectWall_PickPlace",
    "IIWA_Dumbbell_ObjectWall_PickPlace",  # pushed over, then taken lying
    "Jaco_Dumbbell_ObjectDoor_Push",
    "IIWA_Plate_ObjectDoor_Trashcan",  # the Plate by its goal-side rim
]


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("task", COVERING)
def test_solves_each_objective_and_obstacle(
    task: str, build_env: Callable[[str], CompoSuiteEnv]
) -> None:
    env = build_env(task)
    assert [first_success(env, seed) is not None for seed in (0, 1)] == [True, True]


@pytest.mark.sim
@pytest.mark.slow
def test_in_a_pool_with_same_step_resets() -> None:
    """Reactive, nothing to reset: after VectorEnv's same-step reset the next episode succeeds."""
    from compo_offline.envs import VectorEnv

    tasks = ["IIWA_Box_None_PickPlace", "Panda_Box_None_Trashcan"]
    horizon = 340
    expert = ScriptedExpert(tasks)
    succeeded = np.zeros((2, len(tasks)), dtype=bool)  # episode × env
    with VectorEnv(tasks, num_workers=2, env_kwargs={"horizon": horizon}) as pool:
        obs, _ = pool.reset(seed=0)
        for step in range(2 * horizon):
            obs, rewards, _, truncated, _ = pool.step(expert.act(obs))
            succeeded[step // horizon] |= rewards == 1.0
            assert truncated.all() == ((step + 1) % horizon == 0)
    assert succeeded.all()
