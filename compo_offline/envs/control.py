"""The 25-substep control loop, compiled: robosuite's JOINT_POSITION law on the raw MuJoCo API.

Each substep: `mj_step1` (kinematics, mass matrix, bias forces), the arm torques
τ = M(q)·(kp·(q_goal − q) − kd·q̇) + bias clipped to the actuator limits, the Rethink gripper
target moved by ±speed and clipped to [-1, 1] (robosuite 1.4 updated it every substep), then
`mj_step2`. numba compiles the loop once per process and calls MuJoCo's C functions directly,
so a step costs what the physics costs (a Python loop over substeps added ~40%).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import mujoco
import numba
import numpy as np

_LIB = ctypes.CDLL(str(Path(mujoco.__file__).parent / f"libmujoco.so.{mujoco.__version__}"))
# Pointers travel as 64-bit integers: numba passes them through unchanged.
_PTR = ctypes.c_uint64
_mj_step1 = ctypes.CFUNCTYPE(None, _PTR, _PTR)(("mj_step1", _LIB))
_mj_step2 = ctypes.CFUNCTYPE(None, _PTR, _PTR)(("mj_step2", _LIB))
_mj_mulM = ctypes.CFUNCTYPE(None, _PTR, _PTR, _PTR, _PTR)(("mj_mulM", _LIB))


@numba.njit(nogil=True)
def run_substeps(
    model: int,
    data: int,
    substeps: int,
    qpos: np.ndarray,
    qvel: np.ndarray,
    qfrc_bias: np.ndarray,
    ctrl: np.ndarray,
    force: np.ndarray,
    mass_force: np.ndarray,
    arm_qpos: int,
    arm_dof: int,
    arm_act: int,
    goal: np.ndarray,
    kp: float,
    kd: float,
    torque_low: np.ndarray,
    torque_high: np.ndarray,
    grip_act: int,
    grip_state: np.ndarray,
    grip_delta: float,
    grip_mid: np.ndarray,
    grip_half: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Advance `substeps` physics steps under the arm controller and the gripper ramp.

    `model`/`data` are the addresses of the MjModel/MjData whose arrays are passed alongside;
    `force` and `mass_force` are zero-initialised nv-vectors (only the arm entries are written).
    The arm occupies contiguous ranges starting at `arm_qpos`, `arm_dof` and `arm_act`; the two
    gripper actuators start at `grip_act`. `grip_state` is updated in place.
    """
    n = goal.shape[0]
    force_ptr = force.ctypes.data
    mass_ptr = mass_force.ctypes.data
    for _ in range(substeps):
        _mj_step1(model, data)
        for j in range(n):
            force[arm_dof + j] = (goal[j] - qpos[arm_qpos + j]) * kp - qvel[arm_dof + j] * kd
        _mj_mulM(model, data, mass_ptr, force_ptr)
        for j in range(n):
            torque = mass_force[arm_dof + j] + qfrc_bias[arm_dof + j]
            ctrl[arm_act + j] = min(max(torque, torque_low[j]), torque_high[j])
        grip_state[0] = min(max(grip_state[0] + grip_delta, -1.0), 1.0)
        grip_state[1] = min(max(grip_state[1] - grip_delta, -1.0), 1.0)
        for j in range(2):
            ctrl[grip_act + j] = grip_mid[j] + grip_half[j] * grip_state[j]
        _mj_step2(model, data)


@numba.njit(nogil=True, cache=True)
def fill_observation(
    out: np.ndarray,
    xpos: np.ndarray,
    xquat: np.ndarray,
    xmat: np.ndarray,
    site_xpos: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    bodies: np.ndarray,
    has_obstacle: bool,
    grip_site: int,
    hand_body: int,
    arm_qpos: int,
    arm_dof: int,
    n_arm: int,
    finger_qpos: np.ndarray,
    finger_dof: np.ndarray,
    obj_to_goal: int,
    proprio: int,
) -> None:  # pragma: no cover - compiled
    """Write the observation (composuite.md §2.1) into `out` (task ids are left as they are).

    `bodies` are the object, obstacle and goal-marker bodies; the pose blocks fill `out[0:42]`
    as [pos, quat xyzw, pos in eef, quat in eef xyzw] each. Without an obstacle its pose is
    zero, related to the gripper as the identity rotation at the world origin. Quaternions in
    the eef frame take robosuite's sign: w >= 0 (at w == 0, x >= 0).
    """
    ex, ey, ez = site_xpos[grip_site, 0], site_xpos[grip_site, 1], site_xpos[grip_site, 2]
    w, x, y, z = xquat[hand_body, 0], xquat[hand_body, 1], xquat[hand_body, 2], xquat[hand_body, 3]
    for row in range(3):
        body = bodies[row]
        base = 14 * row
        zero = row == 1 and not has_obstacle
        if zero:
            px = py = pz = 0.0
            qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
            for k in range(7):
                out[base + k] = 0.0
        else:
            px, py, pz = xpos[body, 0], xpos[body, 1], xpos[body, 2]
            qw, qx, qy, qz = xquat[body, 0], xquat[body, 1], xquat[body, 2], xquat[body, 3]
            out[base], out[base + 1], out[base + 2] = px, py, pz
            out[base + 3], out[base + 4], out[base + 5], out[base + 6] = qx, qy, qz, qw
        dx, dy, dz = px - ex, py - ey, pz - ez
        for k in range(3):  # R_eefᵀ(p − p_eef): column k of the hand's rotation matrix
            out[base + 7 + k] = (
                xmat[hand_body, k] * dx + xmat[hand_body, 3 + k] * dy + xmat[hand_body, 6 + k] * dz
            )
        # q_eef⁻¹ ⊗ q
        rw = w * qw + x * qx + y * qy + z * qz
        rx = w * qx - x * qw - y * qz + z * qy
        ry = w * qy + x * qz - y * qw - z * qx
        rz = w * qz - x * qy + y * qx - z * qw
        if rw < 0.0 or (rw == 0.0 and rx < 0.0):
            rw, rx, ry, rz = -rw, -rx, -ry, -rz
        out[base + 10], out[base + 11], out[base + 12], out[base + 13] = rx, ry, rz, rw
    for k in range(3):
        out[obj_to_goal + k] = xpos[bodies[2], k] - xpos[bodies[0], k]
    p = proprio
    for j in range(n_arm):
        angle = qpos[arm_qpos + j]
        out[p + j] = np.cos(angle)
        out[p + n_arm + j] = np.sin(angle)
        out[p + 2 * n_arm + j] = qvel[arm_dof + j]
    p += 3 * n_arm
    out[p], out[p + 1], out[p + 2] = ex, ey, ez
    out[p + 3], out[p + 4], out[p + 5], out[p + 6] = x, y, z, w
    for j in range(2):
        out[p + 7 + j] = qpos[finger_qpos[j]]
        out[p + 9 + j] = qvel[finger_dof[j]]
