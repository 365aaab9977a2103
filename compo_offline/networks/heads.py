"""Policy heads: how a body network's outputs become actions and action densities.

- `deterministic_tanh`: a = tanh(f(s)) (BC, TD3+BC).
- `StateIndependentGaussian`: N(tanh(μ(s)), σ²), one learned σ for all states (IQL, AWAC).
- `TanhGaussian`: tanh(N(μ(s), σ(s)²)), the squashed Gaussian of SAC and CQL.
- `FixedStdGaussian`: N(μ(s), σ²) with σ fixed (PPO's behaviour policy).

Every head's `forward(obs)` is its deterministic action; the bodies come from `build_network`.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from compo_offline.networks import build_network

LOG_2PI = math.log(2 * math.pi)


def deterministic_tanh(cfg: Any, action_dim: int, *, obs_dim: int) -> nn.Module:
    """a = tanh(f(s)): the `network` config's body with a tanh output, no parameters of its own."""
    return build_network(cfg, action_dim, obs_dim=obs_dim, output_activation="tanh")


class StateIndependentGaussian(nn.Module):
    """N(tanh(μ(s)), σ²) with log σ = lo + (hi − lo)·sigmoid(θ), θ a learned vector from 0.

    d3rlpy's `use_std_parameter` policies: IQL (1.1.1) uses [-5, 2], AWAC (2.8.1) [-6, 0].
    """

    def __init__(
        self, mean: nn.Module, action_dim: int, log_std_min: float, log_std_max: float
    ) -> None:
        super().__init__()
        self.mean = mean
        self.log_std_param = nn.Parameter(torch.zeros(1, action_dim))
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def log_std(self) -> torch.Tensor:
        """The log-std vector, (1, action_dim)."""
        span = self.log_std_max - self.log_std_min
        return self.log_std_min + span * torch.sigmoid(self.log_std_param)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(μ(s))."""
        return torch.tanh(self.mean(observations))

    def distribution(self, observations: torch.Tensor) -> torch.distributions.Normal:
        """N(tanh(μ(s)), σ²) per action dim (unvalidated: a diverged run reports a NaN loss)."""
        return torch.distributions.Normal(
            self(observations), self.log_std().exp(), validate_args=False
        )

    def log_prob(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log N(a; tanh(μ(s)), σ²), summed over action dims: (B, 1)."""
        return self.distribution(observations).log_prob(actions).sum(dim=-1, keepdim=True)


class TanhGaussian(nn.Module):
    """tanh(N(μ(s), σ(s)²)): one body gives μ and log σ, clamped to [lo, hi] (SAC, CQL)."""

    def __init__(
        self, net: nn.Module, action_dim: int, log_std_min: float = -20.0, log_std_max: float = 2.0
    ) -> None:
        super().__init__()
        self.net = net  # 2 × action_dim outputs: μ, then log σ
        self.action_dim = action_dim
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def mean_and_log_std(self, observations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """μ(s) and the clamped log σ(s), each (B, action_dim)."""
        mu, log_std = self.net(observations).split(self.action_dim, dim=-1)
        return mu, log_std.clamp(self.log_std_min, self.log_std_max)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(μ(s))."""
        return torch.tanh(self.net(observations)[..., : self.action_dim])

    def rsample(
        self, observations: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised tanh(μ + σ·ε) for standard-normal `noise` and its log-density.

        `noise` is (B, action_dim) or (n, B, action_dim) for n samples per state; the log-density
        has the shape of `noise` with the last dim 1.
        """
        mu, log_std = self.mean_and_log_std(observations)
        u = mu + log_std.exp() * noise
        return torch.tanh(u), squashed_log_prob(u, mu, log_std)


def squashed_log_prob(u: torch.Tensor, mu: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(u; μ, σ) − Σ log(1 − tanh(u)²); the latter as 2(log 2 − u − softplus(−2u)), stable."""
    z = (u - mu) / log_std.exp()
    gaussian = -0.5 * z**2 - log_std - 0.5 * LOG_2PI
    correction = 2 * (math.log(2) - u - F.softplus(-2 * u))
    return (gaussian - correction).sum(dim=-1, keepdim=True)


class FixedStdGaussian(nn.Module):
    """N(μ(s), σ²) with a fixed log σ vector (a buffer: saved, never learned)."""

    log_std: torch.Tensor

    def __init__(self, mean: nn.Module, log_std: torch.Tensor) -> None:
        super().__init__()
        self.mean = mean
        self.register_buffer("log_std", log_std.clone())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """The deterministic action μ(s)."""
        return self.mean(observations)

    def sample(
        self, observations: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """An action μ(s) + σ·ε and the mean μ(s) it was drawn around."""
        mean = self(observations)
        # drawn where the generator lives (a CPU generator for a CUDA policy), then moved
        where = generator.device if generator is not None else mean.device
        noise = torch.randn(mean.shape, generator=generator, device=where).to(mean.device)
        return mean + self.log_std.exp() * noise, mean

    def log_prob(self, mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log N(a; μ, σ²) summed over action dims, (B,), for means from `forward`."""
        z = (actions - mean) * torch.exp(-self.log_std)
        return (-0.5 * z**2 - self.log_std - 0.5 * LOG_2PI).sum(-1)
