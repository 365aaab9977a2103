"""One CompoSuite task as a Gymnasium environment on MuJoCo, compiled once and reset in place.

robosuite assembles and compiles the model (`models.compile_task`); everything per step runs
here on the raw `mujoco` API: the joint-position controller of robosuite's JOINT_POSITION
config (goal q + 0.05·a once per env step, τ = M(q)(kp·e − kd·q̇) + bias each substep, clipped to
the actuator limits), the Rethink gripper at robosuite 1.4's rate (0.01 per substep, 0.25 per
env step), 25 substeps of 0.002 s, then the 93-dim observation and the staged reward.

The observation is read, as robosuite does, right after the last substep without another
forward pass: joint values are the integrated ones, body poses and contacts those computed at
the start of that substep.
"""

from __future__ import annotations

import math
from typing import Any, Final, SupportsFloat

import gymnasium
import mujoco
import numpy as np

from compo_offline.envs.control import fill_observation, run_substeps
from compo_offline.envs.models import (
    OBJECTS,
    OBSTACLE_POSES,
    OBSTACLES,
    compile_task,
    goal_position,
)
from compo_offline.envs.rewards import OBJECTIVE_REWARDS, RewardState, push_lifted
from compo_offline.errors import UserError
from compo_offline.tasks import ACTION_DIM, Task, observation_layout

SUBSTEPS: Final = 25
JOINT_DELTA: Final = 0.05  # rad per unit action (JOINT_POSITION output range)
KP: Final = 50.0
KD: Final = 2.0 * math.sqrt(KP)  # critically damped
GRIPPER_SPEED: Final = 0.01  # per substep: robosuite 1.4's 0.25 per env step
OPEN_FINGERS: Final = (0.020833, -0.020833)  # (l, r) finger joint positions
MAX_PLACEMENT_TRIES: Final = 5000
BIN1_REFERENCE: Final = (0.1, -0.26, 0.8)
OBJECT_Z_OFFSET: Final = 0.02


class ActionError(UserError):
    """An action of the wrong shape or with non-finite entries."""


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    """low + (high − low)·U[0, 1), as legacy numpy's `uniform`, which the original sampler used.

    For the Plate beside a wall the bounds cross (0.16 > 0.14); this still draws between them,
    where `Generator.uniform` would raise.
    """
    return low + (high - low) * float(rng.random())


class CompoSuiteEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """A CompoSuite task: 8-dim joint-delta + gripper actions, 93-dim (or 77-dim) observations."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 20}  # noqa: RUF012

    def __init__(
        self,
        task: str | Task | tuple[str, str, str, str],
        *,
        seed: int | None = None,
        task_id_obs: bool = True,
        horizon: int = 500,
        reward_shaping: bool = True,
        render_mode: str | None = None,
        camera: str = "frontview",
        width: int = 256,
        height: int = 256,
    ) -> None:
        self.task = Task.parse(task)
        if render_mode not in (None, "rgb_array"):
            raise UserError(f"render_mode={render_mode!r}; valid: None, 'rgb_array'")
        if horizon < 1:
            raise UserError(f"horizon must be >= 1, got {horizon}")
        self.horizon = horizon
        self.reward_shaping = reward_shaping  # False: reward 1 at success, else 0 (the original's)
        self.render_mode = render_mode
        self._camera, self._width, self._height = camera, width, height
        self._renderer: mujoco.Renderer | None = None
        self._seed = seed

        model, parts = compile_task(self.task)
        self.model, self.data = model, mujoco.MjData(model)
        robot, gripper = parts["robot"], parts["gripper"]
        joint = model.joint
        self._arm_qpos = np.array([joint(n).qposadr[0] for n in robot.joints])
        self._arm_dof = np.array([joint(n).dofadr[0] for n in robot.joints])
        self._arm_act = np.array([model.actuator(n).id for n in robot.actuators])
        self._torque_low, self._torque_high = model.actuator_ctrlrange[self._arm_act].T.copy()
        self._init_qpos = np.asarray(robot.init_qpos, dtype=np.float64)
        # gripper joints in robosuite's order (l, r); actuators in the model's order (r, l)
        self._finger_qpos = np.array([joint(n).qposadr[0] for n in gripper.joints])
        self._finger_dof = np.array([joint(n).dofadr[0] for n in gripper.joints])
        self._grip_act = np.array([model.actuator(n).id for n in gripper.actuators])
        low, high = model.actuator_ctrlrange[self._grip_act].T
        self._grip_mid, self._grip_half = (high + low) / 2.0, (high - low) / 2.0

        obj = parts["object"]
        self._obj_body = model.body(obj.root_body).id
        self._obj_qpos = joint(obj.joints[0]).qposadr[0]
        self._goal_body = model.body(parts["goal"].root_body).id
        self._grip_site = model.site(gripper.important_sites["grip_site"]).id
        self._hand_body = model.body(robot.eef_name["right"]).id

        # Fixed bodies are placed once: the original's sampler put them at the same pose each reset.
        model.body_pos[self._goal_body] = goal_position(self.task)
        self._obstacle_body = None
        if parts["obstacle"] is not None:
            self._obstacle_body = model.body(parts["obstacle"].root_body).id
            pos, quat = OBSTACLE_POSES[self.task.obstacle]
            model.body_pos[self._obstacle_body] = pos
            model.body_quat[self._obstacle_body] = quat

        geom_mask = lambda names: np.isin(  # noqa: E731
            np.arange(model.ngeom), [model.geom(n).id for n in names]
        )
        self._obj_geoms = geom_mask(obj.contact_geoms)
        important = gripper.important_geoms
        pad_l, pad_r = (
            geom_mask(important["left_fingerpad"]),
            geom_mask(important["right_fingerpad"]),
        )
        if self.task.object == "Plate":
            finger_l, finger_r = (
                geom_mask(important["left_finger"]),
                geom_mask(important["right_finger"]),
            )
            self._grasp_pairs = [((finger_r, pad_l)), ((finger_l, pad_r))]
        else:
            self._grasp_pairs = [(pad_l, pad_r)]

        self._reward_fn = OBJECTIVE_REWARDS[self.task.objective]
        self._layout = observation_layout(task_id_obs)
        # the observation buffer; the task ids never change
        self._obs = np.zeros(self._layout.dim)
        if task_id_obs:
            self._obs[self._layout.task_id_slice] = self._layout.encode_task(self.task)
        # object, obstacle (a stand-in row when there is none) and goal marker
        self._pose_bodies = np.array([self._obj_body, self._obstacle_body or 0, self._goal_body])
        self._obj_to_goal, self._proprio = self._observation_spans()
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, shape=(self._layout.dim,), dtype=np.float32
        )
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

        self._gripper_state = np.zeros(2)
        self._force = np.zeros(model.nv)
        self._mass_force = np.zeros(model.nv)
        self._check_contiguous()
        self._timestep = 0
        self._episode_over = True

    def _observation_spans(self) -> tuple[slice, slice]:
        """obj_to_goal and the proprio block, after checking the layout the kernel writes.

        `fill_observation` writes the object, obstacle and goal blocks as 14 entries each from 0.
        """
        fields = self._layout.fields
        position = 0
        for body in ("obj", "obstacle", "goal"):
            for part, width in (("pos", 3), ("quat", 4), ("to_eef_pos", 3), ("to_eef_quat", 4)):
                if fields[f"{body}_{part}"] != slice(position, position + width):
                    raise RuntimeError(f"observation layout: {body}_{part} is not where expected")
                position += width
        return fields["obj_to_goal"], self._layout.groups["robot0_proprio-state"]

    def _check_contiguous(self) -> None:
        """The compiled loop addresses the arm and gripper by start index and length."""
        for name, indices in [
            ("arm qpos", self._arm_qpos),
            ("arm dofs", self._arm_dof),
            ("arm actuators", self._arm_act),
            ("gripper actuators", self._grip_act),
        ]:
            if not np.array_equal(indices, np.arange(indices[0], indices[0] + len(indices))):
                raise RuntimeError(f"{self.task}: {name} are not contiguous: {indices}")

    # --- episode --------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: robot at its initial pose, fingers open, the object placed anew."""
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None
        super().reset(seed=seed)
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        data.qpos[self._arm_qpos] = self._init_qpos
        data.qpos[self._finger_qpos] = OPEN_FINGERS
        data.qpos[self._obj_qpos : self._obj_qpos + 3] = self._sample_object_position()
        data.qpos[self._obj_qpos + 3 : self._obj_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
        self._gripper_state[:] = 0.0
        mujoco.mj_forward(model, data)
        self._timestep = 0
        self._episode_over = False
        return self._observation(), {"success": False}

    def _sample_object_position(self) -> tuple[float, float, float]:
        """robosuite's UniformRandomSampler on the central half of table 1 (composuite.md §1.5)."""
        shape = OBJECTS[self.task.object]
        hr = shape.horizontal_radius
        x_low = 0.0 if self.task.obstacle in ("ObjectWall", "ObjectDoor") else -0.1
        z = BIN1_REFERENCE[2] + OBJECT_Z_OFFSET - shape.bottom
        obstacle = OBSTACLES.get(self.task.obstacle)
        for _ in range(MAX_PLACEMENT_TRIES):
            x = _uniform(self.np_random, x_low + hr, 0.1 - hr) + BIN1_REFERENCE[0]
            y = _uniform(self.np_random, -0.125 + hr, 0.125 - hr) + BIN1_REFERENCE[1]
            if obstacle is not None:
                (ox, oy, oz), _ = OBSTACLE_POSES[self.task.obstacle]
                close = math.hypot(x - ox, y - oy) <= obstacle.horizontal_radius + hr
                if close and z - oz <= obstacle.top - shape.bottom:
                    continue
            return x, y, z
        raise RuntimeError(f"{self.task}: no valid object placement in {MAX_PLACEMENT_TRIES} tries")

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply one action for 25 substeps; returns (obs, reward, terminated, truncated, info)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ActionError(f"{self.task}: action has shape {a.shape}; expected ({ACTION_DIM},)")
        if not np.isfinite(a).all():
            raise ActionError(f"{self.task}: action has non-finite entries: {a.tolist()}")
        if self._episode_over:
            raise RuntimeError(f"{self.task}: the episode is over; call reset() first")
        a = np.clip(a, -1.0, 1.0)
        self._simulate(a)
        self._timestep += 1

        reward, success = self.current_reward(float(a[7]))
        if not self.reward_shaping:
            reward = float(success)
        obj_z = float(self.data.xpos[self._obj_body][2])
        terminated = self.task.objective == "Push" and push_lifted(obj_z)
        truncated = self._timestep >= self.horizon
        self._episode_over = terminated or truncated
        return self._observation(), reward, terminated, truncated, {"success": success}

    def _simulate(self, a: np.ndarray) -> None:
        goal = self.data.qpos[self._arm_qpos] + JOINT_DELTA * a[:7]
        run_substeps(
            self.model._address,
            self.data._address,
            SUBSTEPS,
            self.data.qpos,
            self.data.qvel,
            self.data.qfrc_bias,
            self.data.ctrl,
            self._force,
            self._mass_force,
            int(self._arm_qpos[0]),
            int(self._arm_dof[0]),
            int(self._arm_act[0]),
            goal,
            KP,
            KD,
            self._torque_low,
            self._torque_high,
            int(self._grip_act[0]),
            self._gripper_state,
            GRIPPER_SPEED * float(np.sign(a[7])),
            self._grip_mid,
            self._grip_half,
        )

    # --- observation and reward -----------------------------------------------------------------

    def _contact(
        self, group_a: np.ndarray, group_b: np.ndarray, g1: np.ndarray, g2: np.ndarray
    ) -> bool:
        return bool((group_a[g1] & group_b[g2]).any() or (group_a[g2] & group_b[g1]).any())

    def _grasping(self) -> bool:
        ncon = self.data.ncon
        if ncon == 0:
            return False
        g1, g2 = self.data.contact.geom1[:ncon], self.data.contact.geom2[:ncon]
        obj = self._obj_geoms
        return any(
            self._contact(obj, a, g1, g2) and self._contact(obj, b, g1, g2)
            for a, b in self._grasp_pairs
        )

    def current_reward(self, gripper_action: float = 0.0) -> tuple[float, bool]:
        """Reward and success of the simulator state as it is now (after a step or mj_forward).

        `gripper_action` is the gripper entry of the action that led here (Trashcan's drop term
        reads its sign).
        """
        data = self.data
        state = RewardState(
            obj_pos=data.xpos[self._obj_body].copy(),
            grip_pos=data.site_xpos[self._grip_site].copy(),
            grasp=self._grasping(),
            goal_pos=data.xpos[self._goal_body].copy(),
            hand_z_axis=data.xmat[self._hand_body].reshape(3, 3)[:, 2].copy(),
            gripper_action=gripper_action,
        )
        return self._reward_fn(state)

    def _observation(self) -> np.ndarray:
        data = self.data
        fill_observation(
            self._obs,
            data.xpos,
            data.xquat,
            data.xmat,
            data.site_xpos,
            data.qpos,
            data.qvel,
            self._pose_bodies,
            self._obstacle_body is not None,
            self._grip_site,
            self._hand_body,
            int(self._arm_qpos[0]),
            int(self._arm_dof[0]),
            len(self._arm_qpos),
            self._finger_qpos,
            self._finger_dof,
            self._obj_to_goal.start,
            self._proprio.start,
        )
        return self._obs.astype(np.float32)

    # --- rendering ------------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """An RGB frame from the configured camera (render_mode="rgb_array"), else None."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self._height, self._width)
        self._renderer.update_scene(self.data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the offscreen renderer, if one was made."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
