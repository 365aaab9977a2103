"""The 256 CompoSuite tasks as Gymnasium environments, and a process pool that steps many.

`make(task)` builds one task; every task is also registered as `compo/<Task>-v0` (see
`compo_offline.registration`). MuJoCo and robosuite are imported only when an environment is
built.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

from compo_offline.envs.vector import InvalidCallError, VectorEnv, WorkerError
from compo_offline.registration import ENV_NAMESPACE, env_id
from compo_offline.tasks import Task

if TYPE_CHECKING:
    from compo_offline.envs.composuite import CompoSuiteEnv

# Offscreen frames without a display; MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")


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
