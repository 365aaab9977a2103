"""Critic ensembles: n Q-networks evaluated together, outputs stacked to (n, B, out).

For the MLP the n critics are one batched network: each layer holds (n, in, out) weights and
runs as one `torch.baddbmm` over all critics, so twin critics cost one pass of kernels instead
of two. Other networks (the compositional one) keep one module per critic and stack outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch
from torch import nn

from compo_offline.networks import build_network
from compo_offline.networks.compositional import ACTIVATIONS
from compo_offline.networks.mlp import MLP


class EnsembleLinear(nn.Module):
    """`n` linear layers of one shape: (B, in) or (n, B, in) → (n, B, out) in one batched matmul."""

    def __init__(self, layers: Sequence[nn.Linear]) -> None:
        super().__init__()
        self.n = len(layers)
        self.weight = nn.Parameter(torch.stack([layer.weight.detach().T for layer in layers]))
        self.bias = nn.Parameter(torch.stack([layer.bias.detach()[None] for layer in layers]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # the same input for every member
            return torch.matmul(x, self.weight) + self.bias
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """`n` MLP critics as one network, with the weights `n` separate `MLP`s would start from."""

    def __init__(self, members: Sequence[MLP], activation: str) -> None:
        super().__init__()
        per_member = [[m for m in member.net if isinstance(m, nn.Linear)] for member in members]
        self.layers = nn.ModuleList(
            EnsembleLinear(group) for group in zip(*per_member, strict=True)
        )
        self.act = ACTIVATIONS[activation]()
        self.action_dim = members[0].action_dim
        self.out_dim = members[0].out_dim

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """(B, obs_dim) [and (B, action_dim)] → (n, B, out_dim)."""
        x = obs if action is None else torch.cat([obs, action], dim=-1)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = self.act(x)
        return x

    def member(
        self, index: int, obs: torch.Tensor, action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Critic `index` alone: (B, obs_dim) [and (B, action_dim)] → (B, out_dim)."""
        x = obs if action is None else torch.cat([obs, action], dim=-1)
        for i, layer in enumerate(self.layers):
            linear = cast(EnsembleLinear, layer)
            x = torch.addmm(linear.bias[index], x, linear.weight[index])
            if i < len(self.layers) - 1:
                x = self.act(x)
        return x


class CriticList(nn.Module):
    """`n` separate networks whose outputs are stacked: (n, B, out_dim)."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """(B, obs_dim) [and (B, action_dim)] → (n, B, out_dim)."""
        return torch.stack([member(obs, action) for member in self.members])

    def member(
        self, index: int, obs: torch.Tensor, action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Critic `index` alone: (B, obs_dim) [and (B, action_dim)] → (B, out_dim)."""
        return self.members[index](obs, action)


Critics = EnsembleMLP | CriticList


def build_critics(cfg: Any, n: int, *, obs_dim: int, action_dim: int = 0) -> Critics:
    """`n` critics Q(s, a) (or values V(s) when `action_dim` is 0) of the `network` config.

    Members are built one after another, so the initial weights are those of `n` separate
    `build_network` calls under the same seed.
    """
    members = [build_network(cfg, 1, obs_dim=obs_dim, action_dim=action_dim) for _ in range(n)]
    if cfg.name == "mlp":
        return EnsembleMLP([m for m in members if isinstance(m, MLP)], cfg.activation)
    return CriticList(members)
