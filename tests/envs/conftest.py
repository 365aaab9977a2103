"""Environments are expensive to build (0.6-1.9 s): build each task once per test session."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from compo_offline.envs.composuite import CompoSuiteEnv

# Four tasks that together hold each of the 16 elements once.
COVERING_TASKS = (
    "IIWA_Box_None_PickPlace",
    "Jaco_Dumbbell_GoalWall_Push",
    "Kinova3_Plate_ObjectDoor_Shelf",
    "Panda_Hollowbox_ObjectWall_Trashcan",
)


@pytest.fixture(scope="session")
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
