"""The paper's non-compositional network: an MLP (2 × 256 ReLU by default)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import nn

from compo_offline.networks.compositional import ACTIVATIONS


class MLP(nn.Module):
    """Observations [concatenated with actions, for critics] → `out_dim`, PyTorch's default init."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        *,
        action_dim: int = 0,
        activation: str = "relu",
        output_activation: str = "identity",
    ) -> None:
        super().__init__()
        sizes = [in_dim + action_dim, *hidden_sizes]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
        layers += [nn.Linear(sizes[-1], out_dim), ACTIVATIONS[output_activation]()]
        self.net = nn.Sequential(*layers)
        self.action_dim = action_dim
        self.out_dim = out_dim

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """(B, in_dim) [and (B, action_dim)] → (B, out_dim)."""
        if self.action_dim:
            assert action is not None, "this network needs an action"
            obs = torch.cat([obs, action], dim=-1)
        return self.net(obs)
