"""Multi-task PPO: GAE, the clipped loss, task weighting, updates, reloads and the driver."""

from __future__ import annotations

import copy
from typing import Any

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.spaces import Box

from compo_offline.behaviour.ppo import (
    MultiTaskPPO,
    PPOBuffer,
    gae,
    gaussian_log_prob,
    ppo_clip_loss,
    task_mean,
    train_ppo,
    value_loss,
)
from compo_offline.config import MLPNetworkConfig, PPOConfig, compose
from compo_offline.envs.vector import VectorEnv
from compo_offline.tasks import ACTION_DIM, OBS_DIM, all_tasks, observation_layout

TOY_OBS, TOY_ACT, TOY_HORIZON = 3, 2, 7


class ToyEnv(gymnasium.Env):
    """Track a random target with the first action; ends at x > 0.8 after step 3 or at step 7."""

    observation_space = Box(-np.inf, np.inf, (TOY_OBS,), np.float32)
    action_space = Box(-1.0, 1.0, (TOY_ACT,), np.float32)

    def __init__(self, task: Any) -> None:
        self.x, self.t = 0.0, 0

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.t / TOY_HORIZON, 1.0], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-1, 1)), 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = -float((action[0] - self.x) ** 2)
        self.t += 1
        terminated = self.t >= 3 and self.x > 0.8
        self.x = float(self.np_random.uniform(-1, 1))
        return self._obs(), reward, terminated, self.t >= TOY_HORIZON, {"success": reward > -0.1}


def small_cfg(**overrides: Any) -> PPOConfig:
    return PPOConfig(
        **{"steps_per_epoch": 20, "train_pi_iters": 5, "train_v_iters": 5, **overrides}
    )


def toy_agent(seed: int = 0) -> MultiTaskPPO:
    net = MLPNetworkConfig(hidden_sizes=[16], activation="relu")  # PPO's tanh replaces relu
    return MultiTaskPPO(small_cfg(), net, TOY_OBS, TOY_ACT, "cpu", seed=seed)


def toy_buffer(agent: MultiTaskPPO, n: int = 40, seed: int = 1) -> PPOBuffer:
    """Rows with the log-probabilities of `agent`'s own policy, as collection would give."""
    g = torch.Generator().manual_seed(seed)
    obs, actions = torch.randn(n, TOY_OBS, generator=g), torch.randn(n, TOY_ACT, generator=g)
    with torch.no_grad():
        log_probs = gaussian_log_prob(agent.actor(obs), agent.log_std, actions)
    return PPOBuffer(
        observations=obs,
        actions=actions,
        log_probs=log_probs,
        advantages=torch.randn(n, generator=g),
        returns=torch.randn(n, generator=g),
        task=torch.tensor([0] * (n // 4) + [1] * (n - n // 4)),
    )


def test_gae_matches_the_formula_with_truncation_termination_and_cut() -> None:
    g, lam = 0.9, 0.8
    r = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    v = np.array([0.5, 0.4, 0.3, 0.2, 0.1, 0.7])
    v_final, v_cut = 2.5, 1.5  # V(final obs) after the truncation at t=2; V(next obs) at the cut
    next_v = np.array([v[1], v[2], v_final, v[4], 0.0, v_cut])  # 0 after the termination at t=4
    ends = np.array([False, False, True, False, True, True])
    adv, ret = gae(r, v, next_v, ends, g, lam)

    d = [r[0] + g * v[1] - v[0], r[1] + g * v[2] - v[1], r[2] + g * v_final - v[2]]
    d += [r[3] + g * v[4] - v[3], r[4] - v[4], r[5] + g * v_cut - v[5]]
    gl = g * lam
    expected_adv = [d[0] + gl * d[1] + gl**2 * d[2], d[1] + gl * d[2], d[2], d[3] + gl * d[4]]
    expected_adv += [d[4], d[5]]
    expected_ret = [
        r[0] + g * r[1] + g**2 * r[2] + g**3 * v_final,
        r[1] + g * r[2] + g**2 * v_final,
        r[2] + g * v_final,
        r[3] + g * r[4],
        r[4],
        r[5] + g * v_cut,
    ]
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-12)
    np.testing.assert_allclose(ret, expected_ret, rtol=1e-12)


def test_clipped_loss_and_kl_match_the_formulas() -> None:
    logp = torch.tensor([-1.0, -0.5, -2.0, -1.2])
    old = torch.tensor([-1.1, -1.0, -1.5, -1.2])
    adv = torch.tensor([1.0, -2.0, 0.5, 3.0])
    task = torch.zeros(4, dtype=torch.long)
    loss, info = ppo_clip_loss(logp, old, adv, task, 1, clip_ratio=0.2)
    ratio = [float(np.exp(a - b)) for a, b in zip(logp.tolist(), old.tolist(), strict=True)]
    terms = [
        min(q * a, min(max(q, 0.8), 1.2) * a) for q, a in zip(ratio, adv.tolist(), strict=True)
    ]
    assert loss.item() == pytest.approx(-np.mean(terms), rel=1e-6)
    assert info["approx_kl"] == pytest.approx(np.mean((old - logp).tolist()), rel=1e-6)
    assert info["clip_frac"] == pytest.approx(np.mean([abs(q - 1) > 0.2 for q in ratio]))


def test_tasks_weigh_the_same_whatever_their_rows() -> None:
    task = torch.tensor([0, 1, 1, 1, 1])  # task 1 has 4x the rows of task 0
    assert task_mean(torch.tensor([1.0, 0, 0, 0, 0]), task, 2).item() == pytest.approx(0.5)
    values, returns = torch.tensor([2.0, 0, 0, 0, 0]), torch.zeros(5)
    assert value_loss(values, returns, task, 2).item() == pytest.approx(2.0)  # (4 + 0) / 2
    logp, old = torch.zeros(5), torch.zeros(5)
    adv = torch.tensor([1.0, -1.0, -1.0, -1.0, -1.0])
    loss, _ = ppo_clip_loss(logp, old, adv, task, 2, clip_ratio=0.2)
    assert loss.item() == pytest.approx(0.0)  # -(1 + (-1)) / 2, not -(1 - 4) / 5


def test_update_is_finite_moves_parameters_and_repeats_under_a_seed() -> None:
    agent = toy_agent()
    before = [p.detach().clone() for p in [*agent.actor.parameters(), *agent.critic.parameters()]]
    stats = agent.update(toy_buffer(agent))
    assert all(np.isfinite(v) for v in stats.values()) and stats["pi_iters"] >= 1
    after = [*agent.actor.parameters(), *agent.critic.parameters()]
    assert all(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    same = toy_agent()
    assert same.update(toy_buffer(same)) == stats


def test_compositional_update_on_a_mixed_task_buffer() -> None:
    cfg = compose("collect", ["network=compositional"])
    ppo = PPOConfig(**{**vars(small_cfg()), "train_pi_iters": 2, "train_v_iters": 2})
    agent = MultiTaskPPO(ppo, cfg.network, OBS_DIM, ACTION_DIM, "cpu", seed=0)
    layout, tasks = observation_layout(True), all_tasks()
    obs = torch.randn(12, OBS_DIM)
    obs[:, layout.task_id_slice] = torch.tensor(
        [layout.encode_task(tasks[i * 20]) for i in range(12)]
    )
    buf = PPOBuffer(
        obs,
        torch.randn(12, ACTION_DIM),
        -8 + torch.randn(12),
        torch.randn(12),
        torch.randn(12),
        torch.arange(12) % 3,
    )
    assert all(np.isfinite(v) for v in agent.update(buf).values())
    mean = agent.act(obs.numpy(), deterministic=True)
    assert mean.shape == (12, ACTION_DIM) and np.abs(mean).max() <= 1


def test_fixed_log_std_has_no_gradient_and_the_gripper_is_minus_half() -> None:
    behaviour = compose("collect").behaviour
    net = MLPNetworkConfig(hidden_sizes=[8])
    agent = MultiTaskPPO(behaviour, net, TOY_OBS, ACTION_DIM, "cpu", seed=0)
    assert agent.log_std.tolist() == [behaviour.log_std_init] * 7 + [-0.5]
    assert not agent.log_std.requires_grad
    assert all(p is not agent.log_std for p in agent.actor.parameters())
    mean = agent.actor(torch.randn(4, TOY_OBS))
    gaussian_log_prob(mean, agent.log_std, torch.zeros(4, ACTION_DIM)).sum().backward()
    assert agent.log_std.grad is None


def test_save_load_gives_the_same_actions_and_updates() -> None:
    agent = toy_agent()
    agent.update(toy_buffer(agent))
    clone = toy_agent(seed=99)
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))
    obs = np.random.default_rng(0).normal(size=(5, TOY_OBS)).astype(np.float32)
    np.testing.assert_array_equal(agent.act(obs, deterministic=True), clone.act(obs, True))
    np.testing.assert_array_equal(agent.act(obs), clone.act(obs))  # the sampling RNG travels
    assert agent.update(toy_buffer(agent, seed=2)) == clone.update(toy_buffer(clone, seed=2))


def _as_list(array: np.ndarray | None) -> list[float] | None:
    return None if array is None else array.tolist()


def run_toy(
    pool: VectorEnv, seed: int
) -> tuple[
    list[dict[str, Any]],
    list[tuple],
    list[tuple[int, dict]],
    list[tuple[PPOBuffer, torch.nn.Module]],
]:
    """Two epochs of 10 steps per task; what the callbacks saw and the buffers of each update."""
    transitions: list[tuple] = []
    epochs: list[tuple[int, dict]] = []
    buffers: list[tuple[PPOBuffer, torch.nn.Module]] = []
    agent = toy_agent(seed)
    update = agent.update

    def spy(buffer: PPOBuffer) -> dict[str, float]:
        buffers.append((buffer, copy.deepcopy(agent.critic)))  # the critic that valued the rows
        return update(buffer)

    agent.update = spy  # type: ignore[method-assign]
    history = train_ppo(
        pool,
        agent,
        small_cfg(),
        epochs=2,
        seed=seed,
        min_steps_per_task=10,
        on_transition=lambda i, o, a, r, te, tr, info: transitions.append(
            (i, o.tolist(), a.tolist(), r, te, tr, _as_list(info.get("final_observation")))
        ),
        on_epoch=lambda e, stats: epochs.append((e, stats)),
        progress=False,
    )
    return history, transitions, epochs, buffers


def test_train_ppo_calls_back_bootstraps_and_repeats() -> None:
    tasks = [t.name for t in all_tasks()[:2]]
    with VectorEnv(tasks, num_workers=1, env_fn=ToyEnv) as pool:
        history, transitions, epochs, buffers = run_toy(pool, seed=3)
        again = run_toy(pool, seed=3)  # train_ppo reseeds the pool
    assert len(transitions) == 2 * 2 * 10  # epochs x tasks x steps per task
    assert [sum(t[0] == i for t in transitions) for i in range(2)] == [20, 20]
    assert all(max(abs(x) for x in t[2]) <= 1 for t in transitions)  # executed = clipped
    assert [e for e, _ in epochs] == [0, 1] and history[-1]["steps"] == 40
    for _, stats in epochs:
        assert len(stats["tasks"]) == 2
        for task_stats in stats["tasks"]:
            assert task_stats["episodes"] >= 1  # 10 steps, episodes of at most 7
            assert 0 <= task_stats["success_rate"] <= 1 and task_stats["mean_return"] <= 0

    # Epoch 0, rows task-major: a truncation bootstraps from V(final obs), a termination does not.
    (buf, critic), gamma = buffers[0], small_cfg().gamma
    truncations = 0
    for k, (i, obs, _, r, term, trunc, final) in enumerate(transitions[:20]):
        row = i * 10 + k // 2
        assert buf.observations[row].tolist() == pytest.approx(obs)
        with torch.no_grad():
            v = critic(torch.tensor([obs])).item()
            bootstrap = trunc and not term  # a termination on the last step wins
            v_final = critic(torch.tensor([final])).item() if bootstrap else 0.0
        if term or trunc:
            truncations += bootstrap
            assert buf.returns[row].item() == pytest.approx(r + gamma * v_final, abs=1e-5)
            assert buf.advantages[row].item() == pytest.approx(r + gamma * v_final - v, abs=1e-5)
    assert truncations >= 1

    assert again[1] == transitions
    assert [h["loss_pi"] for h in again[0]] == [h["loss_pi"] for h in history]
