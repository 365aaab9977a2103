"""Implicit Q-learning (Kostrikov et al., 2022) with the semantics of d3rlpy 1.1.1's IQL.

Value: expectile regression L_V = E[|τ − 1(u < 0)|·u²], u = min_i Q̄_i(s, a) − V(s).
Critics: L_Q = Σ_i E[(Q_i(s, a) − (r + γ(1 − d)·V(s')))²]; one Adam over the critics and V.
Actor: L_π = −E[min(exp(β·(min_i Q̄_i(s, a) − V(s))), w_max)·log π(a|s)], π = N(tanh(μ(s)), σ)
with a state-independent log σ = −5 + 7·sigmoid(θ). Targets Q̄ follow Q by Polyak averaging.
Deterministic action: tanh(μ(s)).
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
from compo_offline.networks.heads import StateIndependentGaussian


@dataclass
class IQLConfig:
    kind: str = "iql"
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4  # also the value function's
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    adam_eps: float = 1e-8
    gamma: float = 0.99
    tau: float = 0.005  # soft target update rate
    n_critics: int = 2
    expectile: float = 0.7
    weight_temp: float = 3.0  # advantage weight exp(weight_temp * A) ...
    max_weight: float = 100.0  # ... clipped at max_weight
    steps: int = 300_000  # gradient updates


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """E[|τ − 1(u < 0)|·u²] for u = diff."""
    weight = (expectile - (diff < 0).float()).abs()
    return (weight * diff**2).mean()


def advantage_weights(
    advantage: torch.Tensor, temperature: float, max_weight: float
) -> torch.Tensor:
    """min(exp(β·A), w_max)."""
    return (temperature * advantage).exp().clamp(max=max_weight)


@register("iql", config=IQLConfig, label="IQL")
class IQL(AgentBase):
    """IQL over any network (`network=compositional` gives CP-IQL)."""

    policy: StateIndependentGaussian
    checkpointed = (
        "policy",
        "critics",
        "target_critics",
        "value",
        "actor_optimizer",
        "critic_optimizer",
    )

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        mean = build_network(network_cfg, action_dim, obs_dim=obs_dim)
        self.policy = StateIndependentGaussian(mean, action_dim, LOG_STD_MIN, LOG_STD_MAX).to(
            device
        )
        self.critics, self.target_critics = critics_and_targets(
            network_cfg, cfg.n_critics, obs_dim=obs_dim, action_dim=action_dim, device=device
        )
        self.value = build_network(network_cfg, 1, obs_dim=obs_dim).to(device)
        self.actor_optimizer = adam(self.policy.parameters(), cfg.actor_learning_rate, cfg)
        critic_params = [*self.critics.parameters(), *self.value.parameters()]
        self.critic_optimizer = adam(critic_params, cfg.critic_learning_rate, cfg)

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """Critic and value step, actor step, then the soft target update."""
        cfg = self.cfg
        with torch.no_grad():
            target_q = self.target_critics(batch.observations, batch.actions).min(dim=0).values
            next_v = self.value(batch.next_observations)
            y = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * next_v
        q_loss = twin_critic_loss(self.critics(batch.observations, batch.actions), y)
        v_loss = expectile_loss(target_q - self.value(batch.observations), cfg.expectile)
        gradient_step(self.critic_optimizer, q_loss + v_loss)

        with torch.no_grad():
            weights = advantage_weights(
                target_q - self.value(batch.observations), cfg.weight_temp, cfg.max_weight
            )
        actor_loss = -(weights * self.policy.log_prob(batch.observations, batch.actions)).mean()
        gradient_step(self.actor_optimizer, actor_loss)
        polyak_update(self.target_critics, self.critics, cfg.tau)
        return {
            "critic_loss": q_loss.item(),
            "value_loss": v_loss.item(),
            "actor_loss": actor_loss.item(),
        }
