"""Behaviour cloning with a deterministic policy (d3rlpy's BC, as the paper ran it).

Loss: mean((tanh(f(s)) − a)²) over the batch and action dims; action = tanh(f(s)).
Reference: Pomerleau (1991); d3rlpy `BC(policy_type="deterministic")`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from compo_offline.algos.base import AgentBase, TensorBatch, adam, gradient_step, register
from compo_offline.networks.heads import deterministic_tanh


@dataclass
class BCConfig:
    kind: str = "bc"
    learning_rate: float = 1e-3
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    adam_eps: float = 1e-8
    steps: int = 50_000  # gradient updates


def bc_loss(policy: torch.nn.Module, batch: TensorBatch) -> torch.Tensor:
    """MSE between the policy's tanh-squashed actions and the dataset actions."""
    return ((policy(batch.observations) - batch.actions) ** 2).mean()


@register("bc", config=BCConfig, label="BC")
class BC(AgentBase):
    """Deterministic behaviour cloning over any network (`network=compositional` gives CP-BC)."""

    checkpointed = ("policy", "optimizer")

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.policy = deterministic_tanh(network_cfg, action_dim, obs_dim=obs_dim).to(device)
        self.optimizer = adam(self.policy.parameters(), cfg.learning_rate, cfg)

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """One gradient step; returns the loss."""
        loss = bc_loss(self.policy, batch)
        gradient_step(self.optimizer, loss)
        return {"loss": loss.item()}
