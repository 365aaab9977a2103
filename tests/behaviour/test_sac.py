"""The behaviour SAC: its update, its log-prob, exact reloads and the training driver's schedule."""

from __future__ import annotations

import copy
import math
from typing import Any

import gymnasium
import numpy as np
import pytest
import torch

from compo_offline.algos.base import TensorBatch
from compo_offline.behaviour.sac import SAC, train_sac
from compo_offline.config import SACConfig, compose
from compo_offline.networks.heads import squashed_log_prob

OBS_DIM, ACTION_DIM = 6, 3


@pytest.fixture(autouse=True)
def one_thread() -> Any:
    """Tiny networks run fastest on one thread (and do not fight other tests for cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_cfg(**overrides: Any) -> SACConfig:
    values: dict[str, Any] = {
        "steps": 240,
        "batch_size": 16,
        "replay_size": 1000,
        "start_steps": 60,
        "update_after": 40,
        "update_every": 20,
        "hidden_sizes": [32, 32],
    }
    return SACConfig(**{**values, **overrides})


def random_batch(n: int = 32, seed: int = 0) -> TensorBatch:
    g = torch.Generator().manual_seed(seed)
    return TensorBatch(
        observations=torch.randn(n, OBS_DIM, generator=g),
        actions=torch.rand(n, ACTION_DIM, generator=g) * 2 - 1,
        rewards=torch.randn(n, 1, generator=g),
        next_observations=torch.randn(n, OBS_DIM, generator=g),
        terminals=(torch.rand(n, 1, generator=g) < 0.2).float(),
    )


def test_config_is_spinning_up() -> None:
    cfg = compose("collect", ["behaviour=sac"]).behaviour
    assert (cfg.learning_rate, cfg.alpha, cfg.polyak, cfg.batch_size) == (1e-3, 0.2, 0.995, 100)
    agent = SAC(cfg, OBS_DIM, ACTION_DIM, "cpu", seed=0)
    assert agent.act(np.zeros(OBS_DIM)).shape == (ACTION_DIM,)


def test_update_is_finite_moves_parameters_and_is_seeded() -> None:
    batch = random_batch()
    agent = SAC(tiny_cfg(), OBS_DIM, ACTION_DIM, "cpu", seed=0)
    modules = [agent.actor, agent.critics, agent.target_critics]
    before = [p.detach().clone() for m in modules for p in m.parameters()]
    losses = [agent.update(batch) for _ in range(3)]
    assert set(losses[0]) == {"critic_loss", "actor_loss", "entropy"}
    assert all(math.isfinite(v) for step in losses for v in step.values())
    after = [p.detach() for m in modules for p in m.parameters()]
    assert all(not torch.equal(a, b) for a, b in zip(before, after, strict=True))

    again = SAC(tiny_cfg(), OBS_DIM, ACTION_DIM, "cpu", seed=0)
    assert [again.update(batch) for _ in range(3)] == losses
    other = SAC(tiny_cfg(), OBS_DIM, ACTION_DIM, "cpu", seed=1)
    assert other.update(batch) != losses[0]


def test_targets_follow_by_polyak_averaging() -> None:
    agent = SAC(tiny_cfg(), OBS_DIM, ACTION_DIM, "cpu", seed=0)
    target_before = [p.clone() for p in agent.target_critics.parameters()]
    agent.update(random_batch())
    for old, new, online in zip(
        target_before, agent.target_critics.parameters(), agent.critics.parameters(), strict=True
    ):
        torch.testing.assert_close(new, 0.995 * old + 0.005 * online)


def test_log_prob_matches_the_written_out_formula() -> None:
    mu = torch.tensor([[0.3, -1.2], [0.0, 2.0]])
    log_std = torch.tensor([[-0.5, 0.4], [-2.0, 0.0]])
    u = torch.tensor([[0.1, -0.7], [1.5, -3.0]])
    sigma = log_std.exp()
    expected = (
        -((u - mu) ** 2) / (2 * sigma**2)
        - torch.log(sigma)
        - 0.5 * math.log(2 * math.pi)
        - torch.log(1 - torch.tanh(u) ** 2)
    ).sum(dim=1, keepdim=True)
    torch.testing.assert_close(squashed_log_prob(u, mu, log_std), expected)

    # The actor's sampled action and log-prob agree with the same formula on its own μ, log σ.
    agent = SAC(tiny_cfg(), 2, 2, "cpu", seed=0)
    obs, noise = torch.randn(4, 2), torch.randn(4, 2)
    action, log_prob = agent.actor.rsample(obs, noise)
    mu, log_std = agent.actor.net(obs).split(2, dim=-1)
    log_std = log_std.clamp(-20, 2)
    u = mu + log_std.exp() * noise
    torch.testing.assert_close(action, torch.tanh(u))
    torch.testing.assert_close(log_prob, squashed_log_prob(u, mu, log_std))


def test_log_std_is_clipped() -> None:
    agent = SAC(tiny_cfg(), 2, 2, "cpu", seed=0)
    with torch.no_grad():
        agent.actor.net.net[-2].bias.copy_(torch.tensor([0.0, 0.0, 50.0, -50.0]))
        agent.actor.net.net[-2].weight.zero_()
    u = torch.tensor([[1.0, 1.0]])
    _, log_prob = agent.actor.rsample(torch.zeros(1, 2), u)
    expected = squashed_log_prob(
        torch.tensor([[math.exp(2.0), math.exp(-20.0)]]),
        torch.zeros(1, 2),
        torch.tensor([[2.0, -20.0]]),
    )
    torch.testing.assert_close(log_prob, expected)


def test_save_load_reproduces_actions_and_updates() -> None:
    batch = random_batch()
    agent = SAC(tiny_cfg(), OBS_DIM, ACTION_DIM, "cpu", seed=0)
    agent.update(batch)
    clone = SAC(tiny_cfg(), OBS_DIM, ACTION_DIM, "cpu", seed=99)
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM))
    np.testing.assert_array_equal(clone.act(obs, True), agent.act(obs, True))
    np.testing.assert_array_equal(clone.act(obs), agent.act(obs))  # noise generator restored
    np.testing.assert_array_equal(clone.act(obs[0]), agent.act(obs[0]))
    assert clone.update(batch) == agent.update(batch)
    assert isinstance(agent.state_dict()["generator"], list)
    actions = agent.act(obs)
    assert actions.shape == (5, ACTION_DIM) and actions.dtype == np.float32
    assert np.abs(actions).max() <= 1


class ToyEnv(gymnasium.Env):
    """A drifting point: terminates when it leaves |x| < 2, truncates after 15 steps."""

    def __init__(self) -> None:
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = gymnasium.spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.log: list[tuple[np.ndarray, bool, bool]] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, size=3)
        self.t = 0
        return self.x.copy(), {}

    def step(self, action: np.ndarray) -> Any:
        self.t += 1
        self.x = self.x + 0.3 * np.array([action[0], action[1], action[0] - action[1]])
        self.x += self.np_random.normal(scale=0.05, size=3)
        terminated = bool(np.abs(self.x).max() >= 2.0)
        truncated = not terminated and self.t >= 15
        self.log.append((np.array(action), terminated, truncated))
        return self.x.copy(), -float(np.abs(self.x).sum()), terminated, truncated, {"t": self.t}


def record(cfg: SACConfig, seed: int) -> tuple[list[tuple], Any, ToyEnv]:
    env = ToyEnv()
    seen: list[tuple] = []
    run = train_sac(
        env, cfg, seed=seed, on_transition=lambda *t: seen.append(copy.deepcopy(t)), progress=False
    )
    return seen, run, env


def test_train_sac_reports_every_transition() -> None:
    cfg = tiny_cfg()
    seen, run, env = record(cfg, seed=3)
    assert len(seen) == cfg.steps == len(env.log)
    for (_, action, reward, terminated, truncated, _, info), logged in zip(
        seen, env.log, strict=True
    ):
        np.testing.assert_array_equal(action, logged[0])  # the action as executed
        assert (terminated, truncated) == logged[1:]
        assert np.abs(action).max() <= 2.0 and isinstance(reward, float) and "t" in info
    ends = [i for i, t in enumerate(seen) if t[3] or t[4]]
    assert any(seen[i][3] for i in ends) and any(seen[i][4] for i in ends)
    for i in range(cfg.steps - 1):  # continuity within an episode, a reset after its end
        if i not in ends:
            np.testing.assert_array_equal(seen[i][5], seen[i + 1][0])
    assert len(run.episode_returns) == len(ends)
    assert run.episode_ends == [i + 1 for i in ends]
    np.testing.assert_allclose(
        run.episode_returns[0], sum(t[2] for t in seen[: ends[0] + 1]), rtol=1e-6
    )
    # Bootstrapping: only termination is terminal in the replay; actions stored in [-1, 1].
    flags = run.buffer.terminals[: cfg.steps, 0]
    np.testing.assert_array_equal(flags, [float(t[3]) for t in seen])
    np.testing.assert_allclose(
        run.buffer.actions[: cfg.steps], np.stack([t[1] for t in seen]) / 2, atol=1e-6
    )


def test_train_sac_is_reproducible_under_a_seed() -> None:
    cfg = tiny_cfg(steps=150)
    first, run_a, _ = record(cfg, seed=5)
    second, run_b, _ = record(cfg, seed=5)
    other, _, _ = record(tiny_cfg(steps=5), seed=6)
    assert run_a.episode_returns == run_b.episode_returns
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[5], b[5])
    assert not np.array_equal(first[0][1], other[0][1])
    # After start_steps the policy acts, so the learned weights also reproduce.
    obs = np.zeros((2, 3))
    np.testing.assert_array_equal(run_a.agent.act(obs, True), run_b.agent.act(obs, True))


@pytest.mark.parametrize("steps", [1, 41])
def test_train_sac_short_runs(steps: int) -> None:
    seen, run, _ = record(tiny_cfg(steps=steps), seed=0)
    assert len(seen) == steps and run.buffer.size == steps
