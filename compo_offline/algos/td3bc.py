"""TD3+BC (Fujimoto & Gu, 2021) with the semantics and defaults of d3rlpy 2.8.1's TD3PlusBC.

Critics: L_Q = Σ_i E[(Q_i(s, a) − y)²], y = r + γ(1 − d)·min_i Q̄_i(s', ã'), with the smoothed
target action ã' = clip(π̄(s') + clip(σ·ε, −c, c), −1, 1), ε ~ N(0, I).
Actor, every `policy_delay`-th update: L_π = −λ·E[Q_1(s, π(s))] + E[(π(s) − a)²] with
λ = α / E|Q_1(s, π(s))| (no gradient through λ), π(s) = tanh(f(s)). The targets π̄ and Q̄
follow by Polyak averaging after each actor update. The actor learns on the 1st, 3rd, ...
update, as in d3rlpy; the updates between report the last actor losses.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import torch

from compo_offline.algos.base import (
    AgentBase,
    TensorBatch,
    adam,
    frozen,
    gradient_step,
    polyak_update,
    register,
    twin_critic_loss,
)
from compo_offline.networks.ensemble import critics_and_targets
from compo_offline.networks.heads import deterministic_tanh


@dataclass
class TD3BCConfig:
    kind: str = "td3bc"
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    adam_eps: float = 1e-8
    gamma: float = 0.99
    tau: float = 0.005  # soft target update rate (actor and critics)
    n_critics: int = 2
    alpha: float = 2.5  # weight of the Q term against the BC term, before normalisation
    target_noise: float = 0.2  # std σ of the target policy smoothing noise ...
    target_noise_clip: float = 0.5  # ... clipped at ±c
    policy_delay: int = 2  # critic updates per actor (and target) update
    steps: int = 300_000  # gradient updates


def smoothed_target_action(
    actions: torch.Tensor, noise: torch.Tensor, sigma: float, clip: float
) -> torch.Tensor:
    """clip(a + clip(σ·ε, −c, c), −1, 1)."""
    return (actions + (sigma * noise).clamp(-clip, clip)).clamp(-1.0, 1.0)


def td3bc_actor_loss(
    q: torch.Tensor, policy_actions: torch.Tensor, actions: torch.Tensor, alpha: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """−α/E|Q|·E[Q] + E[(π(s) − a)²] for Q = Q_1(s, π(s)); also the BC term alone."""
    lam = alpha / q.abs().mean().detach()
    bc = ((actions - policy_actions) ** 2).mean()
    return -lam * q.mean() + bc, bc


@register("td3bc", config=TD3BCConfig, label="TD3+BC")
class TD3BC(AgentBase):
    """TD3+BC over any network (`network=compositional` gives CP-TD3+BC)."""

    checkpointed = (
        "policy",
        "target_policy",
        "critics",
        "target_critics",
        "actor_optimizer",
        "critic_optimizer",
        "updates",
        "actor_loss",
        "bc_loss",
    )

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.policy = deterministic_tanh(network_cfg, action_dim, obs_dim=obs_dim).to(device)
        self.target_policy = copy.deepcopy(self.policy).requires_grad_(False)
        self.critics, self.target_critics = critics_and_targets(
            network_cfg, cfg.n_critics, obs_dim=obs_dim, action_dim=action_dim, device=device
        )
        self.actor_optimizer = adam(self.policy.parameters(), cfg.actor_learning_rate, cfg)
        self.critic_optimizer = adam(self.critics.parameters(), cfg.critic_learning_rate, cfg)
        self.updates = 0  # updates done; the actor learns when this is a multiple of the delay
        self.actor_loss = self.bc_loss = 0.0  # of the last actor update

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """Critic step; every `policy_delay`-th update also the actor step and the targets."""
        cfg = self.cfg
        with torch.no_grad():
            target_action = self.target_policy(batch.next_observations)
            next_action = smoothed_target_action(
                target_action,
                torch.randn_like(target_action),
                cfg.target_noise,
                cfg.target_noise_clip,
            )
            next_q = self.target_critics(batch.next_observations, next_action).min(dim=0).values
            y = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * next_q
        q_loss = twin_critic_loss(self.critics(batch.observations, batch.actions), y)
        gradient_step(self.critic_optimizer, q_loss)
        if self.updates % cfg.policy_delay == 0:
            with frozen(self.critics):
                policy_actions = self.policy(batch.observations)
                q = self.critics.member(0, batch.observations, policy_actions)
                actor_loss, bc = td3bc_actor_loss(q, policy_actions, batch.actions, cfg.alpha)
            gradient_step(self.actor_optimizer, actor_loss)
            polyak_update(self.target_critics, self.critics, cfg.tau)
            polyak_update(self.target_policy, self.policy, cfg.tau)
            self.actor_loss, self.bc_loss = actor_loss.item(), bc.item()
        self.updates += 1
        return {
            "critic_loss": q_loss.item(),
            "actor_loss": self.actor_loss,
            "bc_loss": self.bc_loss,
        }
