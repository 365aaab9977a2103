"""The 256 CompoSuite tasks as Gymnasium environments, and a process pool that steps many.

`make(task)` builds one task; every task is also registered as `compo/<Task>-v0`. MuJoCo and
robosuite are imported only when an environment is built.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import gymnasium

from compo_offline.envs.vector import InvalidCallError, VectorEnv, WorkerError
from compo_offline.tasks import Task, all_tasks

if TYPE_CHECKING:
    from compo_offline.envs.composuite import CompoSuiteEnv

ENV_NAMESPACE = "compo"

# Offscreen frames without a display; MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")


def env_id(task: str | Task) -> str:
    """The Gymnasium id of a task, e.g. `compo/IIWA_Box_None_PickPlace-v0`."""
    return f"{ENV_NAMESPACE}/{Task.parse(task).name}-v0"


def make(
    task: str | Task | tuple[str, str, str, str],
    *,
    seed: int | None = None,
    task_id_obs: bool = True,
    horizon: int = 500,
    render_mode: str | None = None,
    **kwargs: Any,
) -> CompoSuiteEnv:
    """Build the environment of `task` (a name like `IIWA_Box_None_PickPlace` or a 4-tuple)."""
    from compo_offline.envs.composuite import CompoSuiteEnv

    return CompoSuiteEnv(
        task, seed=seed, task_id_obs=task_id_obs, horizon=horizon, render_mode=render_mode, **kwargs
    )


__all__ = ["ENV_NAMESPACE", "InvalidCallError", "VectorEnv", "WorkerError", "env_id", "make"]

for _task in all_tasks():
    if env_id(_task) not in gymnasium.registry:
        gymnasium.register(
            id=env_id(_task),
            entry_point="compo_offline.envs.composuite:CompoSuiteEnv",
            kwargs={"task": _task.name},
            disable_env_checker=True,
        )
