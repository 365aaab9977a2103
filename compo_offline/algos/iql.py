"""Implicit Q-learning (Kostrikov et al., 2022) with the semantics of d3rlpy 1.1.1's IQL.

Value: expectile regression L_V = E[|τ − 1(u < 0)|·u²], u = min_i Q̄_i(s, a) − V(s).
Critics: L_Q = Σ_i E[(Q_i(s, a) − (r + γ(1 − d)·V(s')))²]; one Adam over the critics and V.
Actor: L_π = −E[min(exp(β·(min_i Q̄_i(s, a) − V(s))), w_max)·log π(a|s)], π = N(tanh(μ(s)), σ)
with a state-independent log σ = −5 + 7·sigmoid(θ). Targets Q̄ follow Q by Polyak averaging.
Deterministic action: tanh(μ(s)).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

from compo_offline.algos.base import TensorBatch, adam
from compo_offline.networks import build_network

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class GaussianPolicy(nn.Module):
    """μ(s) from any network and a learned, state-independent log-std squeezed into [-5, 2]."""

    def __init__(self, mean: nn.Module, action_dim: int) -> None:
        super().__init__()
        self.mean = mean
        self.log_std_param = nn.Parameter(torch.zeros(1, action_dim))  # log σ starts at −1.5

    def log_std(self) -> torch.Tensor:
        """The log-std vector, (1, action_dim)."""
        return LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) * torch.sigmoid(self.log_std_param)

    def log_prob(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log N(a; tanh(μ(s)), σ), summed over action dims: (B, 1)."""
        loc = torch.tanh(self.mean(observations))
        dist = torch.distributions.Normal(loc, self.log_std().exp())
        return dist.log_prob(actions).sum(dim=-1, keepdim=True)


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """E[|τ − 1(u < 0)|·u²] for u = diff."""
    weight = (expectile - (diff < 0).float()).abs()
    return (weight * diff**2).mean()


def critic_loss(q_values: list[torch.Tensor], target: torch.Tensor) -> torch.Tensor:
    """Σ_i mean((Q_i − y)²)."""
    return sum(((q - target) ** 2).mean() for q in q_values)  # type: ignore[return-value]


def advantage_weights(
    advantage: torch.Tensor, temperature: float, max_weight: float
) -> torch.Tensor:
    """min(exp(β·A), w_max)."""
    return (temperature * advantage).exp().clamp(max=max_weight)


class IQL:
    """IQL over any network (`network=compositional` gives CP-IQL)."""

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        mean = build_network(network_cfg, action_dim, obs_dim=obs_dim)
        self.policy = GaussianPolicy(mean, action_dim).to(device)
        self.critics = nn.ModuleList(
            build_network(network_cfg, 1, obs_dim=obs_dim, action_dim=action_dim)
            for _ in range(cfg.n_critics)
        ).to(device)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        self.value = build_network(network_cfg, 1, obs_dim=obs_dim).to(device)
        self.actor_optimizer = adam(self.policy.parameters(), cfg.actor_learning_rate, cfg)
        critic_params = [*self.critics.parameters(), *self.value.parameters()]
        self.critic_optimizer = adam(critic_params, cfg.critic_learning_rate, cfg)

    @property
    def actor(self) -> nn.Module:
        """The network `act` uses (saved in policy.pt)."""
        return self.policy

    def _target_q(self, batch: TensorBatch) -> torch.Tensor:
        with torch.no_grad():
            qs = [q(batch.observations, batch.actions) for q in self.target_critics]
            return torch.stack(qs).min(dim=0).values

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """Critic and value step, actor step, then the soft target update."""
        cfg = self.cfg
        target_q = self._target_q(batch)
        with torch.no_grad():
            y = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * self.value(
                batch.next_observations
            )
        q_loss = critic_loss([q(batch.observations, batch.actions) for q in self.critics], y)
        v = self.value(batch.observations)
        v_loss = expectile_loss(target_q - v, cfg.expectile)
        self.critic_optimizer.zero_grad(set_to_none=True)
        (q_loss + v_loss).backward()
        self.critic_optimizer.step()

        with torch.no_grad():
            weights = advantage_weights(
                target_q - self.value(batch.observations), cfg.weight_temp, cfg.max_weight
            )
        actor_loss = -(weights * self.policy.log_prob(batch.observations, batch.actions)).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()

        with torch.no_grad():
            for target, online in zip(
                self.target_critics.parameters(), self.critics.parameters(), strict=True
            ):
                target.lerp_(online, cfg.tau)
        return {
            "critic_loss": q_loss.item(),
            "value_loss": v_loss.item(),
            "actor_loss": actor_loss.item(),
        }

    @torch.no_grad()
    def act(self, observations: torch.Tensor) -> torch.Tensor:
        """Deterministic actions tanh(μ(s))."""
        return torch.tanh(self.policy.mean(observations))

    def state_dict(self) -> dict[str, Any]:
        """Networks, target networks and optimiser states, for checkpoints."""
        return {
            "policy": self.policy.state_dict(),
            "critics": self.critics.state_dict(),
            "target_critics": self.target_critics.state_dict(),
            "value": self.value.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` saved."""
        self.policy.load_state_dict(state["policy"])
        self.critics.load_state_dict(state["critics"])
        self.target_critics.load_state_dict(state["target_critics"])
        self.value.load_state_dict(state["value"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
