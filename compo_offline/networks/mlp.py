"""The paper's non-compositional network: an MLP (2 × 256 ReLU by default)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import cast

import torch
import torch.nn.functional as F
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

    def forward_action_sets(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """A critic at M action sets: (B, in_dim) observations, (M, B, action_dim) → (M, B, out).

        The first layer's observation part (and bias) is computed once per state, not per set.
        """
        first = cast(nn.Linear, self.net[0])
        obs_dim = obs.shape[-1]
        shared = F.linear(obs, first.weight[:, :obs_dim], first.bias)
        return self.net[1:](shared + F.linear(actions, first.weight[:, obs_dim:]))
