"""Grasps, carries and drops against the original benchmark's own trajectories.

`golden/golden_contact_robosuite14.json` holds four episodes of a scripted grasp controller
recorded on the original CompoSuite (robosuite 1.4.0, mujoco 2.3.7), Box with no obstacle, one per
robot and objective. Replaying their actions from the same object pose must give the same object,
end-effector and gripper trajectories and the same rewards: this is what pins MuJoCo to 3.3.7,
whose box-box contact depth is the original's (3.9's differs by up to 2 cm in the drops).
"""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from compo_offline.envs import make
from compo_offline.envs.models import warn_if_other_mujoco
from compo_offline.tasks import observation_layout

pytestmark = pytest.mark.sim

RECORDED = json.loads(
    (Path(__file__).parent / "golden" / "golden_contact_robosuite14.json").read_text()
)
FIELDS = observation_layout(True).fields
TOLERANCE = 1e-5  # m, for positions; the project measured <= 7.4e-7 on mujoco 3.3.7


@pytest.mark.parametrize("episode", RECORDED["episodes"], ids=lambda e: e["task"])
def test_replayed_grasp_follows_the_original(episode: dict) -> None:
    env = make(episode["task"])
    env.reset(seed=episode["seed"])
    joint = env.model.joint(f"{env.task.object}_joint0").qposadr[0]
    env.data.qpos[joint : joint + 3] = episode["obj_init_pos"]
    env.data.qpos[joint + 3 : joint + 7] = episode["obj_init_quat_wxyz"]
    mujoco.mj_forward(env.model, env.data)
    observations = [env._observation()]
    rewards = []
    for action in episode["actions"]:
        obs, reward, terminated, truncated, _ = env.step(np.array(action))
        observations.append(obs)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    obs = np.array(observations, dtype=np.float64)
    assert len(obs) == len(episode["obj_pos"])
    for name, key in [("obj_pos", "obj_pos"), ("robot0_eef_pos", "eef_pos"),
                      ("robot0_gripper_qpos", "gripper_qpos")]:  # fmt: skip
        error = np.abs(obs[:, FIELDS[name]] - np.array(episode[key])).max(axis=1)
        worst = int(error.argmax())
        assert error[worst] <= TOLERANCE, f"{key} differs by {error[worst]:.2e} at row {worst}"
    np.testing.assert_allclose(rewards, episode["rewards"], rtol=0, atol=1e-5)
    # success (reward exactly 1) at exactly the recorded steps
    assert [r == 1.0 for r in rewards] == [r == 1.0 for r in episode["rewards"]]
    first_success = 1 + rewards.index(1.0)
    assert first_success == episode["first_success_step"]
    assert sum(rewards) == pytest.approx(episode["return"], abs=1e-4)


def test_another_mujoco_gets_one_warning_line_per_process(capsys: pytest.CaptureFixture) -> None:
    warn_if_other_mujoco.cache_clear()
    warn_if_other_mujoco("3.3.7")
    assert capsys.readouterr().err == ""
    warn_if_other_mujoco("3.9.0")
    warn_if_other_mujoco("3.9.0")
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "MuJoCo 3.9.0 is installed, not 3.3.7" in err
    assert "contacts differ from the original benchmark's" in err
