"""The CompoSuite environments against the original benchmark's values and rules (composuite.md)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from compo_offline.envs import env_id, make
from compo_offline.envs.composuite import ActionError, CompoSuiteEnv
from compo_offline.envs.models import goal_position
from compo_offline.tasks import Task, UnknownNameError, all_tasks, observation_layout
from tests.envs.conftest import COVERING_TASKS

pytestmark = pytest.mark.sim

Build = Callable[[str], CompoSuiteEnv]
LAYOUT = observation_layout(True)
GOLDEN = Path(__file__).parent / "golden"
# the golden values are rounded to 6 decimals; the observation is float32
ROUNDED = 5e-7 + 1e-7
F = LAYOUT.fields


@pytest.fixture(scope="module")
def golden() -> dict:
    """Reset-time values measured on the original benchmark (6 decimals)."""
    return json.loads((GOLDEN / "golden_values_robosuite14.json").read_text())


def reset_obs(env: CompoSuiteEnv, seed: int = 0) -> np.ndarray:
    return env.reset(seed=seed)[0]


# --- reset values of the original ---------------------------------------------------------------


@pytest.mark.parametrize("task", COVERING_TASKS)
def test_reset_proprio_matches_the_original(build_env: Build, golden: dict, task: str) -> None:
    env = build_env(task)
    proprio = reset_obs(env)[LAYOUT.groups["robot0_proprio-state"]].astype(np.float64)
    expected = np.array(golden["proprio_at_reset"][env.task.robot])
    np.testing.assert_allclose(proprio, expected, rtol=0, atol=ROUNDED)


@pytest.mark.parametrize("obstacle", ["None", "GoalWall", "ObjectDoor", "ObjectWall"])
def test_reset_obstacle_state_matches_the_original(
    build_env: Build, golden: dict, obstacle: str
) -> None:
    task = "IIWA_Box_None_PickPlace" if obstacle == "None" else f"IIWA_Box_{obstacle}_Push"
    state = reset_obs(build_env(task))[LAYOUT.groups["obstacle-state"]]
    np.testing.assert_allclose(
        state, golden["obstacle_state_at_reset_IIWA"][obstacle], rtol=0, atol=ROUNDED
    )


def test_goal_positions_match_the_original(golden: dict) -> None:
    for key, pose in golden["goal_pose_at_reset"].items():
        objective, obj = key.split("/")
        position = goal_position(Task("IIWA", obj, "None", objective))
        np.testing.assert_allclose(position, pose[:3], atol=1e-9)


@pytest.mark.parametrize("task", COVERING_TASKS)
def test_reset_object_goal_and_ids(build_env: Build, golden: dict, task: str) -> None:
    env = build_env(task)
    obs = reset_obs(env)
    t = env.task
    assert obs[F["obj_pos"]][2] == pytest.approx(golden["object_rest_z"][t.object], abs=1e-6)
    np.testing.assert_array_equal(obs[F["obj_quat"]], [0, 0, 0, 1])
    key = f"{t.objective}/{t.object}"
    np.testing.assert_allclose(obs[F["goal_pos"]], golden["goal_pose_at_reset"][key][:3], atol=1e-6)
    np.testing.assert_array_equal(obs[F["goal_quat"]], [0, 0, 0, 1])
    for axis, block in [("robot", "robot_id"), ("object", "object_id"), ("obstacle", "obstacle_id"),
                        ("objective", "subtask_id")]:  # fmt: skip
        assert obs[F[block]].tolist() == golden["id_blocks"][f"{block}:{getattr(t, axis)}"]


# --- observation semantics ----------------------------------------------------------------------


def _rot(quat_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = (float(v) for v in quat_xyzw)
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.array([w, x, y, z]))
    return out.reshape(3, 3)


@pytest.mark.parametrize("task", COVERING_TASKS)
def test_observation_slices_agree_with_the_simulator(build_env: Build, task: str) -> None:
    env = build_env(task)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(15):
        obs, *_ = env.step(rng.uniform(-1, 1, 8))
    obs = obs.astype(np.float64)
    data, model = env.data, env.model
    np.testing.assert_allclose(
        obs[F["obj_pos"]], data.xpos[model.body(env.task.object + "_main").id], atol=1e-6
    )
    np.testing.assert_allclose(
        obs[F["robot0_eef_pos"]],
        data.site_xpos[model.site("gripper0_right_grip_site").id],
        atol=1e-6,
    )
    np.testing.assert_allclose(obs[F["robot0_joint_pos_cos"]], np.cos(data.qpos[:7]), atol=1e-6)
    eef_pos, eef_rot = obs[F["robot0_eef_pos"]], _rot(obs[F["robot0_eef_quat"]])
    for prefix in ("obj", "goal"):
        world = eef_pos + eef_rot @ obs[F[f"{prefix}_to_eef_pos"]]
        np.testing.assert_allclose(world, obs[F[f"{prefix}_pos"]], atol=1e-5)
        rel = eef_rot @ _rot(obs[F[f"{prefix}_to_eef_quat"]])
        np.testing.assert_allclose(rel, _rot(obs[F[f"{prefix}_quat"]]), atol=1e-5)
        assert obs[F[f"{prefix}_to_eef_quat"]][3] >= 0  # robosuite's mat2quat sign: w >= 0
    np.testing.assert_allclose(
        obs[F["obj_to_goal"]], obs[F["goal_pos"]] - obs[F["obj_pos"]], atol=1e-6
    )


def test_no_obstacle_is_the_zero_pose(build_env: Build) -> None:
    obs = reset_obs(build_env("IIWA_Box_None_PickPlace")).astype(np.float64)
    assert not obs[F["obstacle_pos"]].any() and not obs[F["obstacle_quat"]].any()
    eef_pos, eef_rot = obs[F["robot0_eef_pos"]], _rot(obs[F["robot0_eef_quat"]])
    # the world origin, seen from the gripper
    np.testing.assert_allclose(obs[F["obstacle_to_eef_pos"]], eef_rot.T @ -eef_pos, atol=1e-5)


def test_observation_without_task_ids_is_77_dims() -> None:
    env = make("Jaco_Box_None_Push", task_id_obs=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (77,) and obs.dtype == np.float32
    layout = observation_layout(False)
    with_ids = make("Jaco_Box_None_Push").reset(seed=0)[0]
    np.testing.assert_array_equal(
        obs[layout.groups["robot0_proprio-state"]], with_ids[LAYOUT.groups["robot0_proprio-state"]]
    )
    np.testing.assert_array_equal(obs[:45], with_ids[:45])


# --- controller and gripper ---------------------------------------------------------------------


def test_gripper_closes_at_the_original_rate(build_env: Build) -> None:
    env = build_env("IIWA_Box_None_PickPlace")
    env.reset(seed=0)
    close = np.zeros(8)
    close[7] = 1.0
    env.step(close)
    r_finger = env.model.actuator("gripper0_right_gripper_r_finger_joint").id
    # 0.25 of the way per env step from the middle of the range (robosuite 1.4), not 1.5's 0.2
    assert env.data.ctrl[r_finger] == pytest.approx(0.0046665 + 0.0161665 * 0.25, abs=1e-9)
    for _ in range(3):
        env.step(close)
    assert env.data.ctrl[r_finger] == pytest.approx(
        0.020833, abs=1e-9
    )  # fully closed after 4 (+0 → +1)
    hold = np.zeros(8)
    env.step(hold)
    assert env.data.ctrl[r_finger] == pytest.approx(0.020833, abs=1e-9)  # 0 holds


@pytest.mark.parametrize("task", COVERING_TASKS)
def test_controller_equals_robosuite_joint_position_controller(task: str) -> None:
    """A fixed action sequence gives robosuite 1.5's JOINT_POSITION trajectory (lite_physics=False)."""
    from robosuite.controllers.parts.generic.joint_pos import JointPositionController
    from robosuite.utils.binding_utils import MjSim

    env = make(task)
    env.reset(seed=5)
    sim = MjSim(env.model)
    sim.data.qpos[:] = env.data.qpos
    sim.data.qvel[:] = env.data.qvel
    sim.forward()
    arm = [j for j in range(env.model.njnt) if env.model.joint(j).name.startswith("robot0_")]
    assert len(arm) == 7
    arm_act = slice(0, 7)
    low, high = env.model.actuator_ctrlrange[arm_act].T
    controller = JointPositionController(
        sim,
        joint_indexes={"joints": arm, "qpos": arm, "qvel": arm},
        actuator_range=(low, high),
        lite_physics=False,
    )
    grip = slice(7, 9)
    sim.data.ctrl[grip] = env.model.actuator_ctrlrange[grip].mean(axis=1)  # gripper state 0
    rng = np.random.default_rng(1)
    for _ in range(20):
        action = rng.uniform(-1.2, 1.2, 8)
        action[7] = 0.0  # robosuite 1.5's gripper differs by design; hold it in both
        env.step(action)
        for substep in range(25):
            sim.forward()
            if substep == 0:
                controller.set_goal(np.clip(action[:7], -1, 1))
            sim.data.ctrl[arm_act] = np.clip(controller.run_controller(), low, high)
            sim.step()
        np.testing.assert_allclose(env.data.qpos[:7], sim.data.qpos[:7], atol=1e-6, rtol=0)
        np.testing.assert_allclose(env.data.qvel[:7], sim.data.qvel[:7], atol=1e-6, rtol=0)


# --- rewards and success in hand-built states ----------------------------------------------------


def move_grip_site(env: CompoSuiteEnv, target: np.ndarray, iters: int = 300) -> None:
    """Damped least-squares IK on the arm joints, in place (a test helper)."""
    model, data = env.model, env.data
    site = model.site("gripper0_right_grip_site").id
    jac = np.zeros((3, model.nv))
    for _ in range(iters):
        mujoco.mj_forward(model, data)
        error = target - data.site_xpos[site]
        if np.linalg.norm(error) < 1e-4:
            break
        mujoco.mj_jacSite(model, data, jac, None, site)
        j = jac[:, :7]
        data.qpos[:7] += j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(3), error)
    mujoco.mj_forward(model, data)
    assert np.linalg.norm(target - data.site_xpos[site]) < 1e-3


def place_object(env: CompoSuiteEnv, position: tuple[float, float, float]) -> None:
    joint = env.model.joint(f"{env.task.object}_joint0").qposadr[0]
    env.data.qpos[joint : joint + 3] = position
    env.data.qpos[joint + 3 : joint + 7] = (1, 0, 0, 0)
    mujoco.mj_forward(env.model, env.data)


def test_pick_place_success_needs_the_object_in_bin_and_the_gripper_near() -> None:
    env = make("Panda_Box_None_PickPlace")
    env.reset(seed=0)
    place_object(env, (0.1, 0.18, 0.85))
    assert env.current_reward()[0] < 1.0  # gripper far away
    move_grip_site(env, np.array([0.1, 0.18, 0.90]))
    assert env.current_reward() == (1.0, True)
    place_object(env, (0.1, 0.18, 0.95))  # above the bin: z outside (0.8, 0.9)
    move_grip_site(env, np.array([0.1, 0.18, 0.97]))
    reward, success = env.current_reward()
    assert reward < 1.0 and not success


def test_push_success_and_the_lift_termination() -> None:
    env = make("IIWA_Box_None_Push")
    env.reset(seed=0)
    place_object(env, (0.1 + 0.02, 0.13 - 0.02, 0.85))
    assert env.current_reward() == (1.0, True)  # within 3 cm in xy, no gripper condition
    place_object(env, (0.1 + 0.03, 0.13 - 0.02, 0.85))
    assert env.current_reward()[0] < 1.0
    place_object(env, (0.1, -0.25, 0.95))  # lifted 15 cm: the next step ends the episode
    _, _, terminated, truncated, _ = env.step(np.zeros(8))
    assert terminated and not truncated
    with pytest.raises(RuntimeError, match="the episode is over"):
        env.step(np.zeros(8))


def test_shelf_success_is_the_object_inside_the_opening() -> None:
    env = make("Jaco_Hollowbox_None_Shelf")
    env.reset(seed=0)
    place_object(env, (0.1, 0.26, 0.96))
    assert env.current_reward() == (1.0, True)
    place_object(env, (0.1, 0.17, 0.96))  # in front of the opening
    assert env.current_reward()[0] < 1.0


def test_trashcan_success_needs_the_gripper_outside_the_can() -> None:
    env = make("Panda_Box_None_Trashcan")
    env.reset(seed=0)
    place_object(env, (0.1, 0.18, 0.86))
    assert env.current_reward() == (1.0, True)
    move_grip_site(env, np.array([0.1, 0.14, 0.88]))  # gripper inside the can too
    assert env.current_reward() == (0.0, False)
    place_object(env, (0.1, 0.18, 1.0))  # above the can, the action opens: the drop term
    move_grip_site(env, np.array([-0.1, -0.1, 1.0]))
    assert env.current_reward(gripper_action=-1.0) == (0.95, False)
    assert env.current_reward(gripper_action=1.0)[0] < 0.95


@pytest.mark.parametrize("task", COVERING_TASKS)
def test_rollout_rewards_are_in_unit_range_and_success_means_one(
    build_env: Build, task: str
) -> None:
    env = build_env(task)
    env.reset(seed=11)
    rng = np.random.default_rng(11)
    for _ in range(40):
        obs, reward, terminated, _, info = env.step(rng.uniform(-1, 1, 8))
        assert 0.0 <= reward <= 1.0
        assert info["success"] == (reward == 1.0)
        assert obs.dtype == np.float32 and obs.shape == (93,) and np.isfinite(obs).all()
        if terminated:
            env.reset()


def test_sparse_rewards_are_one_at_success_and_zero_elsewhere() -> None:
    task = "Panda_Box_None_PickPlace"
    shaped, sparse = make(task), make(task, reward_shaping=False)
    shaped.reset(seed=3)
    sparse.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(10):
        action = rng.uniform(-1, 1, 8)
        _, dense_reward, *_ = shaped.step(action)
        _, reward, _, _, info = sparse.step(action)
        assert 0.0 < dense_reward < 1.0  # the staged reach term
        assert reward == 0.0 and not info["success"]
    place_object(sparse, (0.1, 0.18, 0.85))  # the object in its bin, the gripper above it
    move_grip_site(sparse, np.array([0.1, 0.18, 0.90]))
    _, reward, _, _, info = sparse.step(np.zeros(8))
    assert info["success"] and reward == 1.0
    shaped.close()
    sparse.close()


# --- episodes, seeding, placement ----------------------------------------------------------------


def test_same_seed_same_trajectory_and_truncation_at_the_horizon() -> None:
    env = make("Kinova3_Dumbbell_ObjectWall_PickPlace", horizon=12)
    actions = np.random.default_rng(2).uniform(-1, 1, (12, 8))

    def rollout(seed: int) -> np.ndarray:
        frames = [env.reset(seed=seed)[0]]
        for i, a in enumerate(actions):
            obs, _, terminated, truncated, _ = env.step(a)
            frames.append(obs)
            assert truncated == (i == len(actions) - 1) and not terminated
        return np.stack(frames)

    model = env.model
    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.array_equal(rollout(7)[0], rollout(8)[0])
    assert env.model is model  # reset does not rebuild the model


@pytest.mark.parametrize(
    ("task", "hr", "x_world"),
    [
        ("IIWA_Box_None_PickPlace", 0.02, (0.0, 0.2)),
        ("IIWA_Dumbbell_ObjectDoor_PickPlace", 0.045, (0.1, 0.2)),
        ("IIWA_Plate_ObjectWall_PickPlace", 0.06, (0.1, 0.2)),  # bounds cross: [0.14, 0.16]
    ],
)
def test_placements_stay_in_the_specified_ranges(
    task: str, hr: float, x_world: tuple[float, float]
) -> None:
    env = make(task)
    positions = np.array([reset_obs(env, seed)[F["obj_pos"]] for seed in range(150)])
    lo, hi = sorted((x_world[0] + hr, x_world[1] - hr))
    assert positions[:, 0].min() >= lo - 1e-6 and positions[:, 0].max() <= hi + 1e-6
    y_lo, y_hi = sorted((-0.385 + hr, -0.135 - hr))
    assert positions[:, 1].min() >= y_lo - 1e-6 and positions[:, 1].max() <= y_hi + 1e-6
    assert positions[:, 0].std() > 5e-4 and positions[:, 1].std() > 0.01  # spread, not a constant
    if "Object" in task:  # no placement overlaps the wall (xy distance > sum of the radii)
        distance = np.hypot(positions[:, 0] - 0.0090909, positions[:, 1] + 0.26)
        assert (distance > 0.1 + hr if "Wall" in task else distance > 0.07 + hr).all()


# --- API and bad input ---------------------------------------------------------------------------


def test_passes_gymnasium_env_checker(build_env: Build) -> None:
    check_env(build_env("Jaco_Dumbbell_GoalWall_Push"), skip_render_check=True)


_MAKE_PROBE = """
import {first}, {second}
env = gymnasium.make("compo/IIWA_Box_None_Push-v0")
print(env.unwrapped.task, env.reset(seed=0)[0].shape)
"""


@pytest.mark.parametrize("first", ["compo_offline", "gymnasium"])
def test_gymnasium_make_works_after_import_compo_offline(first: str) -> None:
    second = "gymnasium" if first == "compo_offline" else "compo_offline"
    probe = _MAKE_PROBE.format(first=first, second=second)
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=False
    )
    assert result.stdout == "IIWA_Box_None_Push (93,)\n", result.stderr


def test_registered_gymnasium_ids() -> None:
    assert all(env_id(t) in gymnasium.registry for t in all_tasks())
    env = gymnasium.make("compo/Panda_Plate_GoalWall_Shelf-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (93,)
    env.close()


def test_bad_input_gives_clear_errors(build_env: Build) -> None:
    with pytest.raises(UnknownNameError, match="unknown robot 'UR5'"):
        make("UR5_Box_None_PickPlace")
    env = build_env("IIWA_Box_None_PickPlace")
    env.reset(seed=0)
    with pytest.raises(ActionError, match=r"action has shape \(7,\); expected \(8,\)"):
        env.step(np.zeros(7))
    with pytest.raises(ActionError, match="non-finite"):
        env.step(np.array([0, 0, math.nan, 0, 0, 0, 0, 0]))


def test_rgb_array_frames() -> None:
    env = make("IIWA_Box_None_Trashcan", render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    try:
        frame = env.render()
    except Exception as err:  # no GL context on this machine (set MUJOCO_GL=egl or osmesa)
        pytest.skip(f"offscreen rendering unavailable: {err}")
    assert frame is not None and frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 0
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", [t.name for t in all_tasks()])
def test_every_task_builds_resets_and_steps(task: str) -> None:
    env = make(task)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, reward, *_ = env.step(env.action_space.sample())
    assert obs.shape == (93,) and 0.0 <= reward <= 1.0
