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
