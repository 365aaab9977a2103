"""Critic ensembles: n Q-networks (or value networks) whose outputs stack to (n, B, out).

Each critic is its own network. One batched network over the critics (weights (n, in, out), one
`baddbmm` a layer) was measured slower on CPU: 0.80× the separate MLPs for a forward and
backward of twin 256-256 critics at batch 8,192 on one thread (BENCHMARKS.md, "Twin critics").
The state-dict keys are those of an `nn.ModuleList` of the critics (`0.…`, `1.…`).
"""

from __future__ import annotations

import copy
from typing import Any, cast

import torch
from torch import nn

from compo_offline.networks import build_network
from compo_offline.networks.compositional import CompositionalNetwork
from compo_offline.networks.mlp import MLP


class CriticList(nn.ModuleList):
    """`n` critics evaluated on the same input, outputs stacked: (n, B, out_dim)."""

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """(B, obs_dim) [and (B, action_dim)] → (n, B, out_dim)."""
        return torch.stack([critic(obs, action) for critic in self])

    def forward_action_sets(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim) observations and (M, B, action_dim) action sets → (n, M, B, out_dim).

        Each critic computes the part that reads only the observation once per state (see its
        `forward_action_sets`).
        """
        critics = cast("list[MLP | CompositionalNetwork]", list(self))
        return torch.stack([critic.forward_action_sets(obs, actions) for critic in critics])

    def member(
        self, index: int, obs: torch.Tensor, action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Critic `index` alone: (B, obs_dim) [and (B, action_dim)] → (B, out_dim)."""
        return self[index](obs, action)


def build_critics(cfg: Any, n: int, *, obs_dim: int, action_dim: int = 0) -> CriticList:
    """`n` critics Q(s, a) (or values V(s) when `action_dim` is 0) of the `network` config.

    Members are built one after another, so the initial weights are those of `n` separate
    `build_network` calls under the same seed.
    """
    return CriticList(
        build_network(cfg, 1, obs_dim=obs_dim, action_dim=action_dim) for _ in range(n)
    )


def critics_and_targets(
    cfg: Any, n: int, *, obs_dim: int, action_dim: int, device: torch.device
) -> tuple[CriticList, CriticList]:
    """`build_critics` on `device`, and a frozen copy of them: the soft-updated targets."""
    critics = build_critics(cfg, n, obs_dim=obs_dim, action_dim=action_dim).to(device)
    return critics, copy.deepcopy(critics).requires_grad_(False)
