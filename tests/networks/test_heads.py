"""Policy heads against torch.distributions, the batched critics against the MLPs they replace."""

from __future__ import annotations

import math

import torch
from omegaconf import OmegaConf

from compo_offline.networks.ensemble import EnsembleMLP, build_critics
from compo_offline.networks.heads import (
    FixedStdGaussian,
    StateIndependentGaussian,
    TanhGaussian,
    deterministic_tanh,
)
from compo_offline.networks.mlp import MLP

MLP_CFG = OmegaConf.create({"name": "mlp", "hidden_sizes": [16, 16], "activation": "relu"})


def test_state_independent_gaussian_log_prob_and_initial_std() -> None:
    mean = torch.nn.Linear(3, 2)
    policy = StateIndependentGaussian(mean, 2, -5.0, 2.0)
    assert policy.log_std().flatten().tolist() == [-1.5, -1.5]
    obs, act = torch.randn(4, 3), torch.rand(4, 2) * 2 - 1
    loc, std = torch.tanh(mean(obs)), math.exp(-1.5)
    expected = (
        -((act - loc) ** 2) / (2 * std**2) - math.log(std) - 0.5 * math.log(2 * math.pi)
    ).sum(1, keepdim=True)
    torch.testing.assert_close(policy.log_prob(obs, act), expected)
    torch.testing.assert_close(policy(obs), loc)


def test_tanh_gaussian_matches_a_transformed_normal() -> None:
    torch.manual_seed(0)
    head = TanhGaussian(torch.nn.Linear(3, 4), 2)
    obs, noise = torch.randn(5, 3), torch.randn(5, 2)
    action, log_prob = head.rsample(obs, noise)
    mu, log_std = head.mean_and_log_std(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, log_std.exp()), [torch.distributions.TanhTransform()]
    )
    torch.testing.assert_close(action, torch.tanh(mu + log_std.exp() * noise))
    torch.testing.assert_close(
        log_prob, dist.log_prob(action).sum(-1, keepdim=True), atol=1e-4, rtol=1e-4
    )
    torch.testing.assert_close(head(obs), torch.tanh(mu))
    samples, many = head.rsample(obs, torch.randn(7, 5, 2))  # n samples per state
    assert samples.shape == (7, 5, 2) and many.shape == (7, 5, 1)


def test_fixed_std_gaussian_log_prob_and_its_buffer() -> None:
    head = FixedStdGaussian(torch.nn.Linear(3, 2), torch.tensor([0.0, -0.5]))
    obs = torch.randn(4, 3)
    action, mean = head.sample(obs, torch.Generator().manual_seed(1))
    expected = torch.distributions.Normal(mean, head.log_std.exp()).log_prob(action).sum(-1)
    torch.testing.assert_close(head.log_prob(mean, action), expected)
    assert "log_std" in head.state_dict() and not any(p is head.log_std for p in head.parameters())


def test_deterministic_tanh_keeps_the_body_s_parameter_names() -> None:
    head = deterministic_tanh(MLP_CFG, 2, obs_dim=3)
    body = MLP(3, 2, [16, 16])
    assert head.state_dict().keys() == body.state_dict().keys()
    assert head(torch.randn(4, 3)).abs().max() <= 1


def test_batched_critics_equal_the_mlps_they_start_from() -> None:
    torch.manual_seed(3)
    critics = build_critics(MLP_CFG, 2, obs_dim=5, action_dim=2)
    torch.manual_seed(3)
    separate = [MLP(5, 1, [16, 16], action_dim=2) for _ in range(2)]
    assert isinstance(critics, EnsembleMLP)
    obs, act = torch.randn(6, 5, requires_grad=True), torch.randn(6, 2)
    out = critics(obs, act)
    expected = torch.stack([m(obs, act) for m in separate])
    torch.testing.assert_close(out, expected)
    for i in range(2):
        torch.testing.assert_close(critics.member(i, obs, act), expected[i])
    grad = torch.autograd.grad(out.sum(), obs)[0]
    torch.testing.assert_close(grad, torch.autograd.grad(expected.sum(), obs)[0])
