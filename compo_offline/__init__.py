"""compo-offline: offline compositional RL on the 256 CompoSuite tasks (robosuite 1.5 + MuJoCo)."""

from __future__ import annotations

from typing import Any

from compo_offline.registration import register_when_gymnasium_loads
from compo_offline.threads import configure_openmp

__version__ = "0.1.0"

# Before anything imports torch: its OpenMP reads the wait policy once, when it loads.
configure_openmp()
# `gymnasium.make("compo/<Task>-v0")` works after `import compo_offline`, without importing
# gymnasium (and numpy) at CLI start.
register_when_gymnasium_loads()


def __getattr__(name: str) -> Any:
    # `compo_offline.load_policy` without importing torch for every user of the package
    if name == "load_policy":
        from compo_offline.runs import load_policy

        return load_policy
    raise AttributeError(f"module 'compo_offline' has no attribute {name!r}")
