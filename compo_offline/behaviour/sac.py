"""Soft Actor-Critic (Haarnoja et al., 2018) as OpenAI Spinning Up implements it.

Critics: L_Q = Σ_i E[(Q_i(s, a) − y)²], y = r + γ(1 − d)·(min_i Q̄_i(s', ã') − α·log π(ã'|s')),
ã' ~ π(·|s'). Actor: L_π = E[α·log π(ã|s) − min_i Q_i(s, ã)] with the reparameterised
ã = tanh(μ(s) + σ(s)·ε). Fixed α, targets Q̄ follow Q by Polyak averaging. The per-task SAC run
is the behaviour agent of the "warmstart" data: every transition it sees is the dataset.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from compo_offline.algos.base import (
    TensorBatch,
    frozen,
    gradient_step,
    polyak_update,
    twin_critic_loss,
)
from compo_offline.networks.heads import TanhGaussian
from compo_offline.networks.mlp import MLP

GAMMA = 0.99  # SACConfig has no discount: Spinning Up's default

Transition = Callable[[np.ndarray, np.ndarray, float, bool, bool, np.ndarray, dict[str, Any]], None]


def actor_loss(log_prob: torch.Tensor, q_min: torch.Tensor, alpha: float) -> torch.Tensor:
    """mean(α·log π(ã|s) − min_i Q_i(s, ã))."""
    return (alpha * log_prob - q_min).mean()


class SAC:
    """SAC with fixed entropy coefficient over MLPs; actions live in [-1, 1]."""

    def __init__(
        self, cfg: Any, obs_dim: int, action_dim: int, device: torch.device | str, seed: int
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        torch.manual_seed(seed)  # the networks' initial weights
        hidden = list(cfg.hidden_sizes)
        # π(·|s) = tanh(N(μ(s), σ(s))), μ and log σ ∈ [-20, 2] from one MLP
        self.actor = TanhGaussian(MLP(obs_dim, 2 * action_dim, hidden), action_dim).to(self.device)
        self.critics = nn.ModuleList(
            MLP(obs_dim, 1, hidden, action_dim=action_dim) for _ in range(2)
        ).to(self.device)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.learning_rate)
        self.critic_optimizer = torch.optim.Adam(self.critics.parameters(), lr=cfg.learning_rate)
        # An own generator: exploration noise does not depend on (or disturb) the global RNG.
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def _sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (obs.shape[0], self.actor.action_dim)
        noise = torch.randn(shape, generator=self.generator, device=self.device)
        return self.actor.rsample(obs, noise)

    def update(self, batch: TensorBatch) -> dict[str, float]:
        """Critic step, actor step against the updated critics, then the Polyak update."""
        cfg = self.cfg
        with torch.no_grad():
            next_action, next_log_prob = self._sample(batch.next_observations)
            next_q = (
                torch.stack([q(batch.next_observations, next_action) for q in self.target_critics])
                .min(dim=0)
                .values
            )
            y = batch.rewards + GAMMA * (1.0 - batch.terminals) * (
                next_q - cfg.alpha * next_log_prob
            )
        q = torch.stack([q(batch.observations, batch.actions) for q in self.critics])
        q_loss = twin_critic_loss(q, y)
        gradient_step(self.critic_optimizer, q_loss)

        # Critics frozen so the actor's loss does not leave gradients on them.
        with frozen(self.critics):
            action, log_prob = self._sample(batch.observations)
            q_min = (
                torch.stack([q(batch.observations, action) for q in self.critics]).min(dim=0).values
            )
            pi_loss = actor_loss(log_prob, q_min, cfg.alpha)
            gradient_step(self.actor_optimizer, pi_loss)
        polyak_update(self.target_critics, self.critics, 1.0 - cfg.polyak)
        return {
            "critic_loss": q_loss.item(),
            "actor_loss": pi_loss.item(),
            "entropy": -log_prob.mean().item(),
        }

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions in [-1, 1] for one observation (obs_dim,) or a batch (B, obs_dim)."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        single = x.ndim == 1
        x = x.unsqueeze(0) if single else x
        action = self.actor(x) if deterministic else self._sample(x)[0]
        out = action.cpu().numpy()
        return out[0] if single else out

    def state_dict(self) -> dict[str, Any]:
        """Networks, targets, optimiser states and the noise generator's state (a list of ints)."""
        return {
            "actor": self.actor.state_dict(),
            "critics": self.critics.state_dict(),
            "target_critics": self.target_critics.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "generator": self.generator.get_state().tolist(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` saved."""
        self.actor.load_state_dict(state["actor"])
        self.critics.load_state_dict(state["critics"])
        self.target_critics.load_state_dict(state["target_critics"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.generator.set_state(torch.tensor(state["generator"], dtype=torch.uint8))


class ReplayBuffer:
    """A FIFO of transitions in preallocated numpy arrays (float32; terminals as 0/1)."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int) -> None:
        self.observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, action_dim), dtype=np.float32)
        self.rewards = np.zeros((capacity, 1), dtype=np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.terminals = np.zeros((capacity, 1), dtype=np.float32)
        self.capacity, self.size, self.pointer = capacity, 0, 0

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
    ) -> None:
        """Store one transition, overwriting the oldest when full."""
        i = self.pointer
        self.observations[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_observations[i] = next_obs
        self.terminals[i] = float(terminated)
        self.pointer = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(
        self, batch_size: int, rng: np.random.Generator, device: torch.device
    ) -> TensorBatch:
        """A uniform minibatch (with replacement, as Spinning Up) as tensors on `device`."""
        idx = rng.integers(0, self.size, size=batch_size)

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(array[idx], device=device)

        return TensorBatch(
            tensor(self.observations),
            tensor(self.actions),
            tensor(self.rewards),
            tensor(self.next_observations),
            tensor(self.terminals),
        )


@dataclass
class SACRun:
    """What `train_sac` returns: the agent, its replay buffer and one entry per finished episode."""

    agent: SAC
    buffer: ReplayBuffer
    episode_returns: list[float] = field(default_factory=list)
    episode_ends: list[int] = field(default_factory=list)  # env steps taken when it ended


def train_sac(
    env: gymnasium.Env,
    cfg: Any,
    *,
    seed: int,
    on_transition: Transition | None = None,
    progress: bool = True,
    device: torch.device | str = "cpu",
) -> SACRun:
    """Run `cfg.steps` environment steps of SAC on one env with Spinning Up's schedule.

    Uniform random actions for the first `start_steps`, then the stochastic policy; from step
    `update_after` on, every `update_every` steps, as many updates as steps. Time-limit truncation
    bootstraps, termination does not; either resets. `on_transition(obs, action, reward,
    terminated, truncated, next_obs, info)` sees every transition with the action as executed.
    """
    np.random.seed(seed)
    rng = np.random.default_rng(seed)
    space = env.action_space
    assert isinstance(space, gymnasium.spaces.Box) and space.shape is not None
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    obs_space = env.observation_space
    assert obs_space.shape is not None
    agent = SAC(cfg, obs_space.shape[0], space.shape[0], device, seed)
    buffer = ReplayBuffer(obs_space.shape[0], space.shape[0], min(cfg.replay_size, cfg.steps))
    run = SACRun(agent, buffer)
    space.seed(seed)
    obs, _ = env.reset(seed=seed)
    episode_return = 0.0
    for t in tqdm(range(cfg.steps), desc="sac", disable=not progress):
        if t < cfg.start_steps:
            # Uniform over the env's box, expressed in the policy's [-1, 1] coordinates.
            action = 2 * (space.sample() - low) / (high - low) - 1
        else:
            action = agent.act(obs)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        env_action = low + (action + 1) * 0.5 * (high - low)
        next_obs, reward, terminated, truncated, info = env.step(env_action)
        buffer.add(obs, action, float(reward), next_obs, bool(terminated))
        if on_transition is not None:
            on_transition(
                obs, env_action, float(reward), bool(terminated), bool(truncated), next_obs, info
            )
        episode_return += float(reward)
        obs = next_obs
        if terminated or truncated:
            run.episode_returns.append(episode_return)
            run.episode_ends.append(t + 1)
            episode_return = 0.0
            obs, _ = env.reset()
        if t >= cfg.update_after and t % cfg.update_every == 0:
            for _ in range(cfg.update_every):
                agent.update(buffer.sample(cfg.batch_size, rng, agent.device))
    return run
