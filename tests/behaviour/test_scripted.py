"""The scripted expert: its Jacobian, its noise, its errors, and success on fixed seeds."""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from compo_offline.behaviour.scripted import ScriptedError, ScriptedExpert, site_jacobian
from compo_offline.envs.composuite import CompoSuiteEnv
from compo_offline.tasks import HORIZON, UnknownNameError, observation_layout

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def build_env() -> Iterator[Callable[[str], CompoSuiteEnv]]:
    from compo_offline.envs import make

    built: dict[str, CompoSuiteEnv] = {}

    def build(task: str) -> CompoSuiteEnv:
        if task not in built:
            built[task] = make(task)
        return built[task]

    yield build
    for env in built.values():
        env.close()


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


def test_solves_box_pickplace(build_env: Callable[[str], CompoSuiteEnv]) -> None:
    assert first_success(build_env("IIWA_Box_None_PickPlace"), seed=0) is not None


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


def test_observations_of_the_wrong_shape() -> None:
    expert = ScriptedExpert(["IIWA_Box_None_PickPlace"])
    with pytest.raises(ScriptedError, match=r"shape \(2, 93\); expected \(1, 93\)"):
        expert.act(np.zeros((2, 93)))


# One task per objective and per obstacle, over the four robots and the four objects.
COVERING = [
    "Jaco_Box_GoalWall_Push",
    "Kinova3_Hollowbox_ObjectWall_Shelf",
    "Panda_Box_ObjectDoor_Trashcan",
    "IIWA_Hollowbox_None_PickPlace",
]


@pytest.mark.slow
@pytest.mark.parametrize("task", COVERING)
def test_solves_each_objective_and_obstacle(
    task: str, build_env: Callable[[str], CompoSuiteEnv]
) -> None:
    env = build_env(task)
    assert [first_success(env, seed) is not None for seed in (0, 1)] == [True, True]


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
