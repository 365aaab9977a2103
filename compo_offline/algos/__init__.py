"""Offline algorithms: each module of this package registers one (the contract: `base.py`).

`algorithms()` imports them all on first use, so adding an algorithm is its module and its
`conf/algo/<name>.yaml` (plus `cp_<name>.yaml` for the compositional network); nothing here.
CP-BC, CP-IQL, ... are the same algorithms with `network=compositional`.
"""

from __future__ import annotations

import functools
import importlib
import pkgutil
from typing import Any

import torch

from compo_offline.algos.base import REGISTRY, AlgorithmSpec, OfflineAgent, TensorBatch

COMPOSITIONAL_PREFIX = "cp_"


@functools.cache
def algorithms() -> dict[str, AlgorithmSpec]:
    """Every registered algorithm by name, in name order."""
    for module in pkgutil.iter_modules(__path__):
        if module.name != "base":
            importlib.import_module(f"{__name__}.{module.name}")
    return dict(sorted(REGISTRY.items()))


def build_algorithm(
    cfg: Any, obs_dim: int, action_dim: int, device: torch.device, compile_networks: bool = False
) -> OfflineAgent:
    """The algorithm of `cfg.algo` over the network of `cfg.network`."""
    agent = algorithms()[cfg.algo.kind].agent(cfg.algo, cfg.network, obs_dim, action_dim, device)
    if compile_networks:  # in place: state_dict keys stay those of the plain modules
        for module in vars(agent).values():
            if isinstance(module, torch.nn.Module):
                module.compile()
    return agent


def algo_label(cfg: Any) -> str:
    """The run-directory name of the algorithm with its network: bc, cp_bc, td3bc, cp_td3bc, ..."""
    prefix = COMPOSITIONAL_PREFIX if cfg.network.name == "compositional" else ""
    return prefix + cfg.algo.kind


def display_names() -> dict[str, str]:
    """Run-directory label → report name (bc → BC, cp_bc → CP-BC), every algorithm, then CP-."""
    specs = algorithms().values()
    return {s.name: s.label for s in specs} | {
        COMPOSITIONAL_PREFIX + s.name: "CP-" + s.label for s in specs
    }


__all__ = [
    "AlgorithmSpec",
    "OfflineAgent",
    "TensorBatch",
    "algo_label",
    "algorithms",
    "build_algorithm",
    "display_names",
]
