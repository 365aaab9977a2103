"""Every registered algorithm through the shared harness, plus each loss against a hand computation."""

from __future__ import annotations

import copy
import math
from contextlib import nullcontext

import pytest
import torch

from compo_offline.algos import algorithms, display_names
from compo_offline.algos.awac import awac_weights
from compo_offline.algos.base import twin_critic_loss
from compo_offline.algos.cql import (
    conservative_gaps,
    sac_actor_loss,
    sampled_logsumexp,
    temperature_loss,
)
from compo_offline.algos.iql import advantage_weights, expectile_loss
from compo_offline.algos.td3bc import smoothed_target_action, td3bc_actor_loss
from compo_offline.networks.heads import squashed_log_prob
from compo_offline.report import ALGO_NAMES
from tests.algos.harness import (
    check_algorithm,
    check_learns,
    make_algorithm,
    registered_names,
    synthetic_batch,
)

SMALL_MLP = ("network.hidden_sizes=[64,64]",)
FAST = (*SMALL_MLP, "algo.actor_learning_rate=1e-3", "algo.critic_learning_rate=1e-3")


def test_the_registry_holds_every_algorithm_with_a_yaml_and_a_label() -> None:
    from compo_offline.resources import conf_dir

    assert list(algorithms()) == ["awac", "bc", "cql", "iql", "td3bc"]
    assert {p.stem for p in (conf_dir() / "algo").glob("*.yaml")} == set(registered_names())
    names = display_names()
    assert names == ALGO_NAMES  # the report's table, which must not import torch
    assert [names[k] for k in ("bc", "cp_iql", "td3bc", "cp_cql", "awac")] == [
        "BC", "CP-IQL", "TD3+BC", "CP-CQL", "AWAC"
    ]  # fmt: skip


@pytest.mark.parametrize("algo", registered_names())
def test_harness(algo: str) -> None:
    check_algorithm(algo)


@pytest.mark.parametrize(
    ("algo", "steps", "overrides"),
    [
        ("bc", 150, SMALL_MLP),
        ("cp_bc", 150, ()),
        ("iql", 200, SMALL_MLP),
        ("td3bc", 200, FAST),
        ("cql", 200, (*FAST, "algo.n_action_samples=4")),
        ("awac", 200, FAST),
    ],
)
def test_each_algorithm_learns_a_one_step_task(
    algo: str, steps: int, overrides: tuple[str, ...]
) -> None:
    start, end = check_learns(algo, steps, overrides)
    assert end < 0.5 * start, (start, end)


# --- losses by hand --------------------------------------------------------------------------


def test_twin_critic_loss_sums_the_critics() -> None:
    target = torch.tensor([[1.0], [2.0]])
    q = torch.tensor([[[0.0], [2.0]], [[1.0], [4.0]]])
    assert twin_critic_loss(q, target).item() == pytest.approx((1 + 0) / 2 + (0 + 4) / 2)


def test_expectile_loss_formula() -> None:
    diff = torch.tensor([[-2.0], [0.5], [1.0], [-0.1]])
    tau = 0.7
    expected = ((1 - tau) * 4 + tau * 0.25 + tau * 1 + (1 - tau) * 0.01) / 4
    assert expectile_loss(diff, tau).item() == pytest.approx(expected)


def test_advantage_weights_are_clipped() -> None:
    weights = advantage_weights(torch.tensor([[0.0], [1.0], [10.0]]), 3.0, 100.0)
    assert weights.flatten().tolist() == pytest.approx([1.0, math.exp(3.0), 100.0])


def test_iql_update_matches_the_written_out_losses() -> None:
    agent = make_algorithm("iql")
    batch = synthetic_batch(32, seed=5)
    with torch.no_grad():
        tq = agent.target_critics(batch.observations, batch.actions).min(0).values
        v = agent.value(batch.observations)
        y = batch.rewards + 0.99 * (1 - batch.terminals) * agent.value(batch.next_observations)
        q = agent.critics(batch.observations, batch.actions)
        q_loss = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()
        u = tq - v
        v_loss = (torch.where(u < 0, 0.3, 0.7) * u**2).mean()
    info = agent.update(batch)
    assert info["critic_loss"] == pytest.approx(q_loss.item(), rel=1e-6)
    assert info["value_loss"] == pytest.approx(v_loss.item(), rel=1e-6)


def test_td3bc_target_smoothing_and_actor_loss() -> None:
    smoothed = smoothed_target_action(
        torch.tensor([[0.9, -0.2, 0.0]]), torch.tensor([[1.0, -5.0, 0.5]]), sigma=0.2, clip=0.5
    )
    assert smoothed.flatten().tolist() == pytest.approx([1.0, -0.7, 0.1])
    q = torch.tensor([[1.0], [-3.0]])
    loss, bc = td3bc_actor_loss(q, torch.tensor([[0.5], [0.0]]), torch.tensor([[0.0], [1.0]]), 2.5)
    # λ = 2.5 / mean|Q| = 1.25; −λ·mean(Q) = 1.25; BC = (0.25 + 1) / 2
    assert (loss.item(), bc.item()) == pytest.approx((1.25 + 0.625, 0.625))


def test_td3bc_update_by_hand_and_the_policy_delay() -> None:
    agent = make_algorithm("td3bc", overrides=SMALL_MLP)
    batch = synthetic_batch(16, seed=2)
    torch.manual_seed(4)
    with torch.no_grad():
        target_action = agent.target_policy(batch.next_observations)
        noise = torch.randn(target_action.shape)
        next_action = (target_action + (0.2 * noise).clamp(-0.5, 0.5)).clamp(-1, 1)
        next_q = agent.target_critics(batch.next_observations, next_action).min(0).values
        y = batch.rewards + 0.99 * (1 - batch.terminals) * next_q
        q = agent.critics(batch.observations, batch.actions)
        expected = sum(((q[i] - y) ** 2).mean() for i in range(2)).item()
    torch.manual_seed(4)
    policies = [[p.clone() for p in agent.policy.parameters()]]
    targets = [[p.clone() for p in agent.target_critics.parameters()]]
    infos = []
    for _ in range(4):
        infos.append(agent.update(batch))
        policies.append([p.clone() for p in agent.policy.parameters()])
        targets.append([p.clone() for p in agent.target_critics.parameters()])
    assert infos[0]["critic_loss"] == pytest.approx(expected, rel=1e-6)

    def moved(states: list, i: int) -> bool:
        return not all(torch.equal(a, b) for a, b in zip(states[i], states[i + 1], strict=True))

    # the actor and the targets learn on the 1st and 3rd updates only (d3rlpy's delay 2)
    assert [moved(policies, i) for i in range(4)] == [True, False, True, False]
    assert [moved(targets, i) for i in range(4)] == [True, False, True, False]
    assert infos[1]["actor_loss"] == infos[0]["actor_loss"]  # the last actor update's


def test_conservative_gaps_by_hand() -> None:
    sampled_q = torch.tensor([[[1.0, 0.0], [2.0, 3.0]]])  # 1 critic, 2 samples, 2 states
    log_probs = torch.tensor([[0.0, 0.0], [math.log(2.0), 0.0]])
    data_q = torch.tensor([[[0.5], [1.0]]])
    lse = math.log(math.exp(1.0) + math.exp(2.0) / 2) + math.log(1 + math.exp(3.0))
    assert sampled_logsumexp(sampled_q, log_probs).tolist() == pytest.approx([lse])
    gaps = conservative_gaps(torch.tensor([lse]), data_q, weight=5.0, threshold=10.0)
    assert gaps.tolist() == pytest.approx([5.0 * ((lse - 1.5) / 2 - 10.0)])


@pytest.mark.parametrize("alpha_learning_rate", [0.0, 1e-2])
def test_cql_chunks_of_states_give_the_whole_batch_update(alpha_learning_rate: float) -> None:
    """Chunked backward of the conservative term (1 state a chunk) = the whole batch at once."""
    overrides = (
        *SMALL_MLP,
        "algo.n_action_samples=3",
        f"algo.alpha_learning_rate={alpha_learning_rate}",
    )
    batch = synthetic_batch(5, seed=2)
    agents, infos = [], []
    for chunk_rows in (0, 9):  # 9 rows = one state of 3 sets × 3 samples
        agent = make_algorithm(
            "cql", overrides=(*overrides, f"algo.conservative_chunk_rows={chunk_rows}")
        )
        torch.manual_seed(4)
        infos.append([agent.update(batch) for _ in range(2)])
        agents.append(agent)
    for whole, chunked in zip(*infos, strict=True):
        assert chunked == pytest.approx(whole, rel=1e-5)
    for whole, chunked in zip(
        agents[0].critics.parameters(), agents[1].critics.parameters(), strict=True
    ):
        torch.testing.assert_close(chunked, whole, rtol=1e-4, atol=2e-5)  # lr 3e-4 a step
    assert (agents[1].log_alpha.value.item() != 0.0) == (alpha_learning_rate > 0)


def test_sac_actor_and_temperature_losses_by_hand() -> None:
    log_prob, q_min = torch.tensor([[-1.0], [2.0]]), torch.tensor([[3.0], [1.0]])
    assert sac_actor_loss(log_prob, q_min, torch.tensor(0.5)).item() == pytest.approx(
        ((0.5 * -1 - 3) + (0.5 * 2 - 1)) / 2
    )
    log_temp = torch.tensor(math.log(2.0))
    assert temperature_loss(log_temp, log_prob, action_dim=3).item() == pytest.approx(
        -2.0 * ((-1 - 3) + (2 - 3)) / 2
    )


def test_cql_update_by_hand_state_by_state() -> None:
    """The batched conservative term against a loop over states, samples and critics."""
    agent = make_algorithm("cql", overrides=(*SMALL_MLP, "algo.n_action_samples=2"))
    batch = synthetic_batch(3, seed=6)
    obs, next_obs, n, size, dim = batch.observations, batch.next_observations, 2, 3, 8
    torch.manual_seed(9)
    with torch.no_grad():
        mu, log_std = agent.policy.mean_and_log_std(torch.cat([obs, next_obs]))
        u = mu + log_std.exp() * torch.randn(n, 2 * size, dim)
        uniform = torch.rand(n * size, dim) * 2 - 1
        next_q = agent.target_critics(next_obs, torch.tanh(mu[size:])).min(0).values
        y = batch.rewards + 0.99 * (1 - batch.terminals) * next_q
        td = twin_critic_loss(agent.critics(obs, batch.actions), y).item()
        conservative = 0.0
        for i in range(2):
            gaps = []
            for b in range(size):
                values = []
                for j in range(n):
                    for row in (b, size + b):  # a sample at s, then one at s'
                        action = torch.tanh(u[j, row])
                        log_p = squashed_log_prob(u[j, row], mu[row], log_std[row]).item()
                        values.append(
                            agent.critics.member(i, obs[b : b + 1], action[None]).item() - log_p
                        )
                for j in range(n):
                    q = agent.critics.member(i, obs[b : b + 1], uniform[j * size + b][None]).item()
                    values.append(q - dim * math.log(0.5))
                data = agent.critics.member(i, obs[b : b + 1], batch.actions[b : b + 1]).item()
                gaps.append(math.log(sum(math.exp(v) for v in values)) - data)
            conservative += 5.0 * (sum(gaps) / size - 10.0)
    torch.manual_seed(9)
    info = agent.update(batch)
    assert info["critic_loss"] == pytest.approx(td, rel=1e-5)
    assert info["conservative_loss"] == pytest.approx(conservative, rel=1e-4)
    assert info["alpha"] == 1.0  # the Lagrangian alpha is off by default
    assert info["temperature"] < 1.0  # the temperature learns (d3rlpy: lr 1e-4)


def test_awac_weights_by_hand() -> None:
    weights = awac_weights(torch.tensor([[0.0], [math.log(2.0)]]), lam=1.0)
    assert weights.flatten().tolist() == pytest.approx([2 / 3, 4 / 3])


def test_awac_update_by_hand() -> None:
    agent = make_algorithm("awac", overrides=SMALL_MLP)
    hand = copy.deepcopy(agent)
    batch = synthetic_batch(8, seed=3)
    obs, actions = batch.observations, batch.actions
    torch.manual_seed(2)
    target_noise, v_noise = torch.randn(8, 8), torch.randn(8, 8)
    with torch.no_grad():
        mu = hand.policy.mean(batch.next_observations)
        log_std = hand.policy.log_std()
        u = mu + log_std.exp() * target_noise
        soft = hand.target_critics(batch.next_observations, torch.tanh(u)).min(0).values
        y = batch.rewards + 0.99 * (1 - batch.terminals) * (
            soft - squashed_log_prob(u, mu, log_std)
        )
    q = hand.critics(obs, actions)
    critic_loss = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()
    hand.critic_optimizer.zero_grad()
    critic_loss.backward()
    hand.critic_optimizer.step()
    with torch.no_grad():
        loc, std = torch.tanh(hand.policy.mean(obs)), hand.policy.log_std().exp()
        v = hand.critics(obs, (loc + std * v_noise).clamp(-1, 1)).min(0).values
        advantage = (hand.critics(obs, actions).min(0).values - v).flatten().tolist()
        total = sum(math.exp(x) for x in advantage)
        log_probs = (
            -((actions - loc) ** 2) / (2 * std**2) - std.log() - 0.5 * math.log(2 * math.pi)
        ).sum(1)
        actor_loss = -sum(
            8 * math.exp(x) / total * lp for x, lp in zip(advantage, log_probs, strict=True)
        )
    torch.manual_seed(2)
    info = agent.update(batch)
    assert info["critic_loss"] == pytest.approx(critic_loss.item(), rel=1e-6)
    assert info["actor_loss"] == pytest.approx(float(actor_loss), rel=1e-5)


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
