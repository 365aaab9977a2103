"""Advantage-weighted actor-critic (Nair et al., 2020) as d3rlpy 2.8.1's AWAC.

Critics: L_Q = Σ_i E[(Q_i(s, a) − y)²], y = r + γ(1 − d)·(min_i Q̄_i(s', ã') − log π̃(ã'|s')),
ã' ~ π̃(·|s') = tanh(N(μ(s'), σ²)): d3rlpy's SAC backup with its temperature fixed at 1.
Actor: L_π = −Σ_b w_b·log π(a_b|s_b), π = N(tanh(μ(s)), σ²) with a state-independent
log σ = −6 + 6·sigmoid(θ), and weights w = B·softmax_b(A_b / λ) over the batch, where
A = min_i Q_i(s, a) − V(s) and V(s) = mean over N actions ã ~ π(·|s), clipped to [−1, 1], of
min_i Q_i(s, ã): the batch normalisation d3rlpy uses in place of a max weight. Targets Q̄
follow Q by Polyak averaging; deterministic action tanh(μ(s)).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from compo_offline.algos.base import (
    AgentBase,
    TensorBatch,
    adam,
    gradient_step,
    polyak_update,
    register,
    twin_critic_loss,
)
from compo_offline.networks import build_network
from compo_offline.networks.ensemble import critics_and_targets
from compo_offline.networks.heads import StateIndependentGaussian, squashed_log_prob


@dataclass
class AWACConfig:
    kind: str = "awac"
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    adam_eps: float = 1e-8
    gamma: float = 0.99
    tau: float = 0.005  # soft target update rate
    n_critics: int = 2
    lam: float = 1.0  # λ: weights softmax(A / λ)
    n_action_samples: int = 1  # N policy actions per state for V(s)
    steps: int = 300_000  # gradient updates


LOG_STD_MIN, LOG_STD_MAX = -6.0, 0.0


def awac_weights(advantage: torch.Tensor, lam: float) -> torch.Tensor:
    """B·softmax(A / λ) over the batch: (B, 1) weights averaging 1."""
    flat = advantage.reshape(-1)
    return (torch.softmax(flat / lam, dim=0) * flat.numel()).view(-1, 1)


@register("awac", config=AWACConfig, label="AWAC")
class AWAC(AgentBase):
    """AWAC over any network (`network=compositional` gives CP-AWAC)."""

    policy: StateIndependentGaussian
    checkpointed = (
        "policy",
        "critics",
        "target_critics",
        "actor_optimizer",
        "critic_optimizer",
    )

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.action_dim = action_dim
        mean = build_network(network_cfg, action_dim, obs_dim=obs_dim)
        self.policy = StateIndependentGaussian(mean, action_dim, LOG_STD_MIN, LOG_STD_MAX).to(
            device
        )
        self.critics, self.target_critics = critics_and_targets(
            network_cfg, cfg.n_critics, obs_dim=obs_dim, action_dim=action_dim, device=device
        )
        self.actor_optimizer = adam(self.policy.parameters(), cfg.actor_learning_rate, cfg)
        self.critic_optimizer = adam(self.critics.parameters(), cfg.critic_learning_rate, cfg)

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """Critic step, actor step against the updated critics, then the soft target update."""
        cfg = self.cfg
        obs, size = batch.observations, batch.observations.shape[0]
        with torch.no_grad():
            mu = self.policy.mean(batch.next_observations)
            log_std = self.policy.log_std()
            u = mu + log_std.exp() * torch.randn_like(mu)
            next_q = self.target_critics(batch.next_observations, torch.tanh(u)).min(dim=0).values
            soft_q = next_q - squashed_log_prob(u, mu, log_std)
            y = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * soft_q
        q_loss = twin_critic_loss(self.critics(obs, batch.actions), y)
        gradient_step(self.critic_optimizer, q_loss)

        policy = self.policy.distribution(obs)  # with gradients, for the loss below
        with torch.no_grad():
            q = self.critics(obs, batch.actions).min(dim=0).values
            n = cfg.n_action_samples
            noise = torch.randn(n, size, self.action_dim, device=obs.device)
            sampled = (policy.loc.detach() + policy.scale.detach() * noise).clamp(-1.0, 1.0)
            sampled_q = self.critics(obs.repeat(n, 1), sampled.reshape(n * size, -1))
            v = sampled_q.min(dim=0).values.view(n, size, 1).mean(dim=0)
            weights = awac_weights(q - v, cfg.lam)
        log_prob = policy.log_prob(batch.actions).sum(dim=-1, keepdim=True)
        actor_loss = -(log_prob * weights).sum()
        gradient_step(self.actor_optimizer, actor_loss)
        polyak_update(self.target_critics, self.critics, cfg.tau)
        return {"critic_loss": q_loss.item(), "actor_loss": actor_loss.item()}
