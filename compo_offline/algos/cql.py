"""Conservative Q-learning (Kumar et al., 2020), continuous actions, as d3rlpy 2.8.1's CQL.

Critics: L_Q = Σ_i E[(Q_i(s, a) − y)²] + α·Σ_i w·(E_s[log Σ_j exp v_ij(s)] − E[Q_i(s, a)] − t),
y = r + γ(1 − d)·min_i Q̄_i(s', tanh(μ(s'))) (d3rlpy's deterministic backup), where the v_ij(s)
are 3N importance-weighted values: Q_i(s, a_j) − log π(a_j|s) for N actions of π at s and N of
π at s', and Q_i(s, u_j) − log 0.5^|A| for N uniform actions u_j (w: conservative_weight, t:
alpha_threshold; all evaluated at s, as d3rlpy does). Actor (SAC):
L_π = E[β·log π(ã|s) − min_i Q_i(s, ã)], ã ~ π(·|s) = tanh(N(μ(s), σ(s)²)); temperature
L_β = −E[β·(log π(ã|s) − |A|)] on log β. The Lagrangian α (alpha_learning_rate > 0) learns
L_α = −α·mean_i(conservative term_i); d3rlpy 2.8.1 turns it on (1e-4), here it is off by
default (α stays initial_alpha). Targets Q̄ follow Q by Polyak averaging.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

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
from compo_offline.networks import build_network
from compo_offline.networks.ensemble import critics_and_targets
from compo_offline.networks.heads import TanhGaussian, squashed_log_prob


@dataclass
class CQLConfig:
    kind: str = "cql"
    actor_learning_rate: float = 1e-4
    critic_learning_rate: float = 3e-4
    temp_learning_rate: float = 1e-4  # SAC temperature β; 0 keeps β at initial_temperature
    alpha_learning_rate: float = 0.0  # Lagrangian α; 0: fixed at initial_alpha (d3rlpy: 1e-4)
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    adam_eps: float = 1e-8
    gamma: float = 0.99
    tau: float = 0.005  # soft target update rate
    n_critics: int = 2
    initial_temperature: float = 1.0
    initial_alpha: float = 1.0
    alpha_threshold: float = 10.0  # t, subtracted from the conservative gap
    conservative_weight: float = 5.0  # w
    n_action_samples: int = 10  # N actions per state for each of the three sets
    # rows (states × 3N) per chunk of the conservative term's forward and backward; 0: the whole
    # batch at once (best on a GPU). Chunks keep its activations in cache: same gradient.
    conservative_chunk_rows: int = 4096
    steps: int = 300_000  # gradient updates


ALPHA_MAX = 1e6  # d3rlpy clips α = exp(log α) to [0, 1e6]


def sampled_logsumexp(sampled_q: torch.Tensor, log_probs: torch.Tensor) -> torch.Tensor:
    """Σ_s logsumexp_j(Q_ij(s, a_j) − log p_j) per critic: (n_critics,).

    `sampled_q` (n_critics, M, B) are the critics at M sampled actions per state, `log_probs`
    (M, B) their log-densities. Summed over states, so chunks of states add up.
    """
    return torch.logsumexp(sampled_q - log_probs, dim=1).sum(dim=1)


def conservative_gaps(
    sampled_lse: torch.Tensor, data_q: torch.Tensor, weight: float, threshold: float
) -> torch.Tensor:
    """w·(E_s[logsumexp_j(…)] − E[Q_i(s, a)] − t) per critic: (n_critics,).

    `sampled_lse` is `sampled_logsumexp` over the whole batch, `data_q` (n_critics, B, 1) the
    critics at the dataset actions.
    """
    size = data_q.shape[1]
    return weight * ((sampled_lse - data_q.squeeze(-1).sum(dim=1)) / size - threshold)


def sac_actor_loss(
    log_prob: torch.Tensor, q_min: torch.Tensor, temperature: torch.Tensor
) -> torch.Tensor:
    """E[β·log π(ã|s) − min_i Q_i(s, ã)]."""
    return (temperature * log_prob - q_min).mean()


def temperature_loss(
    log_temp: torch.Tensor, log_prob: torch.Tensor, action_dim: int
) -> torch.Tensor:
    """−E[β·(log π(ã|s) − |A|)] on log β: d3rlpy's SAC, target entropy −|A|."""
    return -(log_temp.exp() * (log_prob.detach() - action_dim)).mean()


@register("cql", config=CQLConfig, label="CQL")
class CQL(AgentBase):
    """CQL over any network (`network=compositional` gives CP-CQL)."""

    policy: TanhGaussian
    checkpointed = (
        "policy",
        "critics",
        "target_critics",
        "log_temp",
        "log_alpha",
        "actor_optimizer",
        "critic_optimizer",
        "temp_optimizer",
        "alpha_optimizer",
    )

    def __init__(
        self, cfg: Any, network_cfg: Any, obs_dim: int, action_dim: int, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.action_dim = action_dim
        body = build_network(network_cfg, 2 * action_dim, obs_dim=obs_dim)
        self.policy = TanhGaussian(body, action_dim).to(device)
        self.critics, self.target_critics = critics_and_targets(
            network_cfg, cfg.n_critics, obs_dim=obs_dim, action_dim=action_dim, device=device
        )
        self.log_temp = LogScalar(cfg.initial_temperature).to(device)
        self.log_alpha = LogScalar(cfg.initial_alpha).to(device)
        self.actor_optimizer = adam(self.policy.parameters(), cfg.actor_learning_rate, cfg)
        self.critic_optimizer = adam(self.critics.parameters(), cfg.critic_learning_rate, cfg)
        # a learning rate of 0 leaves the optimiser without steps: the value stays fixed
        self.temp_optimizer = adam(self.log_temp.parameters(), cfg.temp_learning_rate, cfg)
        self.alpha_optimizer = adam(self.log_alpha.parameters(), cfg.alpha_learning_rate, cfg)

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """Critic step (and α), actor step (and β), then the soft target update."""
        cfg = self.cfg
        obs, n, size = batch.observations, cfg.n_action_samples, batch.observations.shape[0]
        with torch.no_grad():
            # one policy pass over s and s': the conservative samples and the backup action
            mu, log_std = self.policy.mean_and_log_std(torch.cat([obs, batch.next_observations]))
            u = mu + log_std.exp() * torch.randn(n, 2 * size, self.action_dim, device=obs.device)
            sampled, sampled_log_prob = torch.tanh(u), squashed_log_prob(u, mu, log_std)
            next_action = torch.tanh(mu[size:])
            next_q = self.target_critics(batch.next_observations, next_action).min(dim=0).values
            y = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * next_q
            uniform = torch.rand(n * size, self.action_dim, device=obs.device) * 2 - 1
            uniform_log_prob = torch.full((n, size), self.action_dim * math.log(0.5)).to(obs)
            # (set m, state b): m = 2j at s, 2j + 1 at s' for sample j, then the uniform ones
            actions = torch.cat([sampled.reshape(2 * n, size, -1), uniform.view(n, size, -1)])
            log_probs = torch.cat([sampled_log_prob.reshape(2 * n, size), uniform_log_prob])
        sampled_lse = self._sampled_part_backward(obs, actions, log_probs)
        data_q = self.critics(obs, batch.actions)
        td_loss = twin_critic_loss(data_q, y)
        gaps = conservative_gaps(
            sampled_lse, data_q.detach(), cfg.conservative_weight, cfg.alpha_threshold
        )
        if cfg.alpha_learning_rate > 0:
            gradient_step(self.alpha_optimizer, -(self._alpha() * gaps).mean())
        alpha = self._alpha().detach()
        for param in self.critics.parameters():  # the sampled part went backward at weight 1
            if param.grad is not None:
                param.grad.mul_(alpha)
        data_part = -cfg.conservative_weight * alpha * data_q.mean(dim=(1, 2)).sum()
        (td_loss + data_part).backward()
        self.critic_optimizer.step()
        conservative = (alpha * gaps).sum()

        noise = torch.randn(size, self.action_dim, device=obs.device)
        action, log_prob = self.policy.rsample(obs, noise)
        if cfg.temp_learning_rate > 0:
            loss = temperature_loss(self.log_temp.value, log_prob, self.action_dim)
            gradient_step(self.temp_optimizer, loss)
        temperature = self.log_temp.value.detach().exp()
        with frozen(self.critics):
            q_min = self.critics(obs, action).min(dim=0).values
        actor_loss = sac_actor_loss(log_prob, q_min, temperature)
        gradient_step(self.actor_optimizer, actor_loss)
        polyak_update(self.target_critics, self.critics, cfg.tau)
        return {
            "critic_loss": td_loss.item(),
            "conservative_loss": conservative.item(),
            "actor_loss": actor_loss.item(),
            "temperature": temperature.item(),
            "alpha": self._alpha().item(),
        }

    def _sampled_part_backward(
        self, obs: torch.Tensor, actions: torch.Tensor, log_probs: torch.Tensor
    ) -> torch.Tensor:
        """Zero the critics' gradients, then backward w·E_s[logsumexp] chunk by chunk of states.

        Every sampled action is valued at s, as d3rlpy does. Returns the detached
        `sampled_logsumexp` of the whole batch. Its 3N·B activation rows are 3N times the
        batch's; in chunks of `conservative_chunk_rows` they stay in cache, which halves the
        step's time on CPU at batch 8,192 (BENCHMARKS.md, "The algorithm family").
        """
        sets, size = actions.shape[:2]
        chunk_rows = self.cfg.conservative_chunk_rows
        states = size if chunk_rows <= 0 else max(1, chunk_rows // sets)
        self.critic_optimizer.zero_grad(set_to_none=True)
        total = torch.zeros(len(self.critics), device=obs.device)
        for start in range(0, size, states):
            chunk = slice(start, start + states)
            sampled_q = self.critics.forward_action_sets(obs[chunk], actions[:, chunk])
            lse = sampled_logsumexp(sampled_q.squeeze(-1), log_probs[:, chunk])
            (self.cfg.conservative_weight / size * lse.sum()).backward()
            total += lse.detach()
        return total

    def _alpha(self) -> torch.Tensor:
        return self.log_alpha.value.exp().clamp(0.0, ALPHA_MAX)


class LogScalar(nn.Module):
    """One learned positive scalar, kept as its log (a module: optimisers and checkpoints)."""

    def __init__(self, initial: float) -> None:
        super().__init__()
        self.value = nn.Parameter(torch.tensor(math.log(initial)))
