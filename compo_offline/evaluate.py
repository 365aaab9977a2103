"""Online evaluation: roll a policy out on many tasks at once (the paper's protocol).

Each env runs one window of `horizon` steps with the deterministic policy; an env whose episode
terminates early (Push lifts the object) is reset at once and keeps running inside the window.
The task's return is the sum of the window's rewards; it succeeds if any step's reward is 1.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from compo_offline.envs import VectorEnv


@dataclass(frozen=True)
class WindowResult:
    """Per-env return and success of one evaluation window."""

    returns: np.ndarray  # (n,) float64
    successes: np.ndarray  # (n,) bool


def rollout_window(
    act: Callable[[np.ndarray], np.ndarray], pool: VectorEnv, *, seed: int, horizon: int
) -> WindowResult:
    """Run every env of `pool` for `horizon` steps under `act` (batched observations → actions)."""
    obs, _ = pool.reset(seed=seed)
    returns = np.zeros(pool.num_envs)
    successes = np.zeros(pool.num_envs, dtype=bool)
    for _ in range(horizon):
        obs, rewards, _, _, _ = pool.step(act(obs))
        returns += rewards
        successes |= rewards == 1.0
    return WindowResult(returns, successes)
