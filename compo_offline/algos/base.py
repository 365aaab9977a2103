"""What every offline algorithm shares: the tensor batch it learns from, Adam from a config."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class TensorBatch:
    """A minibatch of transitions as float tensors on the training device."""

    observations: torch.Tensor  # (B, obs_dim)
    actions: torch.Tensor  # (B, action_dim)
    rewards: torch.Tensor  # (B, 1)
    next_observations: torch.Tensor  # (B, obs_dim)
    terminals: torch.Tensor  # (B, 1), 1.0 where the episode ended in a terminal state


def adam(params: Iterable[torch.nn.Parameter], lr: float, cfg: Any) -> torch.optim.Adam:
    """Adam with the betas and eps of the algorithm config (d3rlpy's defaults: 0.9/0.999, 1e-8)."""
    return torch.optim.Adam(params, lr=lr, betas=tuple(cfg.adam_betas), eps=cfg.adam_eps)
