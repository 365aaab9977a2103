"""The Gymnasium ids `compo/<Task>-v0`, registered once `compo_offline` and gymnasium are loaded.

`import compo_offline` makes `gymnasium.make("compo/<Task>-v0")` work without importing
gymnasium itself: gymnasium brings numpy, which would more than double the start-up of
`compo --help`. If gymnasium is loaded already the ids are registered at once; otherwise a finder
on `sys.meta_path` registers them right after gymnasium's own import completes.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from types import ModuleType
from typing import Any, Final

from compo_offline.tasks import Task, all_tasks

ENV_NAMESPACE: Final = "compo"
ENTRY_POINT: Final = "compo_offline.envs.composuite:CompoSuiteEnv"


def env_id(task: str | Task) -> str:
    """The Gymnasium id of a task, e.g. `compo/IIWA_Box_None_PickPlace-v0`."""
    return f"{ENV_NAMESPACE}/{Task.parse(task).name}-v0"


def register_envs() -> None:
    """Register every task in Gymnasium's registry (ids already there are left alone)."""
    import gymnasium

    for task in all_tasks():
        if env_id(task) not in gymnasium.registry:
            gymnasium.register(
                id=env_id(task),
                entry_point=ENTRY_POINT,
                kwargs={"task": task.name},
                disable_env_checker=True,
            )


class _RegisteringLoader(importlib.abc.Loader):
    """Gymnasium's own loader, which registers the tasks once the package has executed."""

    def __init__(self, loader: importlib.abc.Loader) -> None:
        self._loader = loader

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)
        register_envs()

    def __getattr__(self, name: str) -> Any:  # resource readers and the like: the real loader's
        return getattr(self._loader, name)


class _GymnasiumFinder(importlib.abc.MetaPathFinder):
    """Finds gymnasium through the other finders and wraps its loader; used once."""

    def find_spec(
        self, fullname: str, path: Any = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        if spec is not None and spec.loader is not None:
            spec.loader = _RegisteringLoader(spec.loader)
        return spec


def register_when_gymnasium_loads() -> None:
    """Register the tasks now if gymnasium is loaded, else as soon as it is imported."""
    if "gymnasium" in sys.modules:
        register_envs()
    elif not any(isinstance(finder, _GymnasiumFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, _GymnasiumFinder())
