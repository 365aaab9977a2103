"""Behaviour cloning with a deterministic policy (d3rlpy's BC, as the paper ran it).

Loss: mean((tanh(f(s)) − a)²) over the batch and action dims; action = tanh(f(s)).
Reference: Pomerleau (1991); d3rlpy `BC(policy_type="deterministic")`.
"""

from __future__ import annotations

from typing import Any

import torch

from compo_offline.algos.base import TensorBatch, adam
from compo_offline.networks import build_network


def bc_loss(policy: torch.nn.Module, batch: TensorBatch) -> torch.Tensor:
    """MSE between the tanh-squashed policy output and the dataset actions."""
    return ((torch.tanh(policy(batch.observations)) - batch.actions) ** 2).mean()


class BC:
    """Deterministic behaviour cloning over any network (`network=compositional` gives CP-BC)."""

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.policy = build_network(network_cfg, action_dim, obs_dim=obs_dim).to(device)
        self.optimizer = adam(self.policy.parameters(), cfg.learning_rate, cfg)

    @property
    def actor(self) -> torch.nn.Module:
        """The network `act` uses (saved in policy.pt)."""
        return self.policy

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """One gradient step; returns the loss."""
        loss = bc_loss(self.policy, batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return {"loss": loss.item()}

    @torch.no_grad()
    def act(self, observations: torch.Tensor) -> torch.Tensor:
        """Deterministic actions tanh(f(s))."""
        return torch.tanh(self.policy(observations))

    def state_dict(self) -> dict[str, Any]:
        """Networks and optimiser state, for checkpoints."""
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` saved."""
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
