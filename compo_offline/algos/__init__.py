"""Offline algorithms by `algo.kind`; CP-BC / CP-IQL are these with `network=compositional`."""

from __future__ import annotations

from typing import Any

import torch

from compo_offline.algos.base import TensorBatch
from compo_offline.algos.bc import BC
from compo_offline.algos.iql import IQL

ALGORITHMS: dict[str, type[BC] | type[IQL]] = {"bc": BC, "iql": IQL}


def build_algorithm(
    cfg: Any, obs_dim: int, action_dim: int, device: torch.device, compile_networks: bool = False
) -> BC | IQL:
    """The algorithm of `cfg.algo` over the network of `cfg.network`."""
    agent = ALGORITHMS[cfg.algo.kind](cfg.algo, cfg.network, obs_dim, action_dim, device)
    if compile_networks:  # in place: state_dict keys stay those of the plain modules
        for module in vars(agent).values():
            if isinstance(module, torch.nn.Module):
                module.compile()
    return agent


def algo_label(cfg: Any) -> str:
    """The run-directory name of the algorithm with its network: bc, iql, cp_bc or cp_iql."""
    prefix = "cp_" if cfg.network.name == "compositional" else ""
    return prefix + cfg.algo.kind


__all__ = ["ALGORITHMS", "BC", "IQL", "TensorBatch", "algo_label", "build_algorithm"]
