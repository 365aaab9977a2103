"""BC, IQL and their compositional versions through the shared harness, plus their formulas."""

from __future__ import annotations

import math
from contextlib import nullcontext

import pytest
import torch

from compo_offline.algos.iql import GaussianPolicy, advantage_weights, critic_loss, expectile_loss
from tests.algos.harness import check_algorithm, make_algorithm, synthetic_batch


@pytest.mark.parametrize("algo", ["bc", "iql", "cp_bc", "cp_iql"])
def test_harness(algo: str) -> None:
    check_algorithm(algo)


@pytest.mark.parametrize("algo", ["bc", "cp_bc"])
def test_bc_learns_a_known_function(algo: str) -> None:
    batch = synthetic_batch(128, seed=3)
    weights = torch.randn(93, 8, generator=torch.Generator().manual_seed(0)) * 0.1
    batch.actions = torch.tanh(batch.observations @ weights)
    agent = make_algorithm(algo)
    start = agent.update(batch)["loss"]
    for _ in range(150):
        loss = agent.update(batch)["loss"]
    assert loss < 0.2 * start


def test_expectile_loss_formula() -> None:
    diff = torch.tensor([[-2.0], [0.5], [1.0], [-0.1]])
    tau = 0.7
    expected = ((1 - tau) * 4 + tau * 0.25 + tau * 1 + (1 - tau) * 0.01) / 4
    assert expectile_loss(diff, tau).item() == pytest.approx(expected)


def test_critic_loss_sums_the_critics() -> None:
    target = torch.tensor([[1.0], [2.0]])
    q1, q2 = torch.tensor([[0.0], [2.0]]), torch.tensor([[1.0], [4.0]])
    assert critic_loss([q1, q2], target).item() == pytest.approx((1 + 0) / 2 + (0 + 4) / 2)


def test_advantage_weights_are_clipped() -> None:
    weights = advantage_weights(torch.tensor([[0.0], [1.0], [10.0]]), 3.0, 100.0)
    assert weights.flatten().tolist() == pytest.approx([1.0, math.exp(3.0), 100.0])


def test_gaussian_policy_log_prob_and_initial_std() -> None:
    mean = torch.nn.Linear(3, 2)
    policy = GaussianPolicy(mean, 2)
    assert policy.log_std().flatten().tolist() == pytest.approx([-1.5, -1.5])
    obs, act = torch.randn(4, 3), torch.rand(4, 2) * 2 - 1
    loc, std = torch.tanh(mean(obs)), math.exp(-1.5)
    expected = (
        -((act - loc) ** 2) / (2 * std**2) - math.log(std) - 0.5 * math.log(2 * math.pi)
    ).sum(1, keepdim=True)
    torch.testing.assert_close(policy.log_prob(obs, act), expected)


def test_iql_update_matches_the_written_out_losses() -> None:
    agent = make_algorithm("iql")
    batch = synthetic_batch(32, seed=5)
    with torch.no_grad():
        tq = torch.min(*(q(batch.observations, batch.actions) for q in agent.target_critics))
        v = agent.value(batch.observations)
        y = batch.rewards + 0.99 * (1 - batch.terminals) * agent.value(batch.next_observations)
        q_loss = sum(
            ((q(batch.observations, batch.actions) - y) ** 2).mean() for q in agent.critics
        )
        u = tq - v
        v_loss = (torch.where(u < 0, 0.3, 0.7) * u**2).mean()
    info = agent.update(batch)
    assert info["critic_loss"] == pytest.approx(q_loss.item(), rel=1e-6)
    assert info["value_loss"] == pytest.approx(v_loss.item(), rel=1e-6)


def _learn(algo: str, context, steps: int = 150) -> tuple[float, float]:
    batch = synthetic_batch(128, seed=3)
    weights = torch.randn(93, 8, generator=torch.Generator().manual_seed(0)) * 0.1
    batch.actions = torch.tanh(batch.observations @ weights)
    agent = make_algorithm(algo)
    losses = []
    for _ in range(steps + 1):
        with context():  # per update, as run_train does: autocast caches cast weights inside
            losses.append(agent.update(batch)["loss"])
    return losses[0], losses[-1]


def test_bf16_autocast_learns_like_fp32() -> None:
    _, fp32 = _learn("cp_bc", nullcontext)
    start, bf16 = _learn("cp_bc", lambda: torch.autocast("cpu", dtype=torch.bfloat16))
    assert bf16 < 0.2 * start
    assert bf16 == pytest.approx(fp32, rel=0.5)


@pytest.mark.slow
def test_compiled_networks_learn_like_eager() -> None:
    from compo_offline.algos import build_algorithm
    from compo_offline.config import compose

    batch = synthetic_batch(128, seed=3)
    losses = []
    for compiled in (False, True):
        torch.manual_seed(0)
        agent = build_algorithm(
            compose("train", ["algo=bc"]), 93, 8, torch.device("cpu"), compile_networks=compiled
        )
        losses.append([agent.update(batch)["loss"] for _ in range(20)])
    assert losses[1] == pytest.approx(losses[0], rel=1e-4)
