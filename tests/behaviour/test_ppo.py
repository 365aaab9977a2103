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
    exploration_noise,
    gae,
    ppo_clip_losses,
    task_means,
    train_epochs,
    value_losses,
)
from compo_offline.behaviour.recording import Recorder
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
        log_probs = agent.policy.log_prob(agent.actor(obs), actions)
    return PPOBuffer(
        observations=obs,
        actions=actions,
        log_probs=log_probs,
        advantages=torch.randn(n, generator=g),
        returns=torch.randn(n, generator=g),
        task=torch.tensor([0] * (n // 4) + [1] * (n - n // 4)),
        num_tasks=2,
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
    loss, kl, clip_frac = ppo_clip_losses(logp, old, adv, task, 1, clip_ratio=0.2)
    ratio = [float(np.exp(a - b)) for a, b in zip(logp.tolist(), old.tolist(), strict=True)]
    terms = [
        min(q * a, min(max(q, 0.8), 1.2) * a) for q, a in zip(ratio, adv.tolist(), strict=True)
    ]
    assert loss.item() == pytest.approx(-np.mean(terms), rel=1e-6)
    assert kl.item() == pytest.approx(np.mean((old - logp).tolist()), rel=1e-6)
    assert clip_frac.item() == pytest.approx(np.mean([abs(q - 1) > 0.2 for q in ratio]))


def test_tasks_weigh_the_same_whatever_their_rows() -> None:
    task = torch.tensor([0, 1, 1, 1, 1])  # task 1 has 4x the rows of task 0
    means = task_means(torch.tensor([1.0, 0, 0, 0, 0]), task, 2)
    assert means.tolist() == [1.0, 0.0]
    values, returns = torch.tensor([2.0, 0, 0, 0, 0]), torch.zeros(5)
    assert value_losses(values, returns, task, 2).tolist() == [4.0, 0.0]
    logp, old = torch.zeros(5), torch.zeros(5)
    adv = torch.tensor([1.0, -1.0, -1.0, -1.0, -1.0])
    loss, _, _ = ppo_clip_losses(logp, old, adv, task, 2, clip_ratio=0.2)
    assert loss.mean().item() == pytest.approx(0.0)  # -(1 + (-1)) / 2, not -(1 - 4) / 5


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
        3,
    )
    assert all(np.isfinite(v) for v in agent.update(buf).values())
    mean = agent.act(obs.numpy(), deterministic=True)
    assert mean.shape == (12, ACTION_DIM) and np.abs(mean).max() <= 1


def test_fixed_log_std_has_no_gradient_and_the_gripper_is_minus_half() -> None:
    behaviour = compose("collect").behaviour
    net = MLPNetworkConfig(hidden_sizes=[8])
    agent = MultiTaskPPO(behaviour, net, TOY_OBS, ACTION_DIM, "cpu", seed=0)
    assert agent.policy.log_std.tolist() == [behaviour.log_std_init] * 7 + [-0.5]
    assert not agent.policy.log_std.requires_grad
    assert all(p is not agent.policy.log_std for p in agent.actor.parameters())
    mean = agent.actor(torch.randn(4, TOY_OBS))
    agent.policy.log_prob(mean, torch.zeros(4, ACTION_DIM)).sum().backward()
    assert agent.policy.log_std.grad is None


def test_save_load_gives_the_same_actions_and_updates() -> None:
    agent = toy_agent()
    agent.update(toy_buffer(agent))
    clone = toy_agent(seed=99)
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))
    obs = np.random.default_rng(0).normal(size=(5, TOY_OBS)).astype(np.float32)
    np.testing.assert_array_equal(agent.act(obs, deterministic=True), clone.act(obs, True))
    noise = np.random.default_rng(1).normal(size=(5, TOY_ACT))
    for a, b in zip(agent.explore(agent.batch(obs), noise), clone.explore(clone.batch(obs), noise),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    assert agent.update(toy_buffer(agent, seed=2)) == clone.update(toy_buffer(clone, seed=2))


def test_a_tasks_noise_depends_on_the_task_and_epoch_only() -> None:
    both = exploration_noise(0, [3, 3, 8], epoch=5, steps=4, action_dim=2)
    assert both.shape == (4, 3, 2)
    alone = exploration_noise(0, [8], epoch=5, steps=4, action_dim=2)
    np.testing.assert_array_equal(both[:, 2], alone[:, 0])  # whoever steps beside it
    np.testing.assert_array_equal(both[:, :2], exploration_noise(0, [3, 3], 5, 4, 2))
    assert not np.array_equal(both[:, 0], both[:, 1])  # a task's envs draw their own
    assert not np.array_equal(alone, exploration_noise(0, [8], epoch=6, steps=4, action_dim=2))


def run_toy(
    pool: VectorEnv, seed: int, epochs: int = 2
) -> tuple[list[dict[str, float]], list[tuple], list[tuple[PPOBuffer, torch.nn.Module]]]:
    """Epochs of 10 steps per env; the losses, the transitions seen (with the final observation
    of a step that ended an episode), the buffers of each update."""
    transitions: list[tuple] = []
    finals: list[list[Any]] = []
    pool_step = pool.step

    def step(actions: np.ndarray) -> Any:
        out = pool_step(actions)
        finals.append([_as_list(info.get("final_observation")) for info in out[4]])
        return out

    buffers: list[tuple[PPOBuffer, torch.nn.Module]] = []
    agent = toy_agent(seed)
    update = agent.update

    def spy(buffer: PPOBuffer, ranks: Any = None) -> dict[str, float]:
        buffers.append((buffer, copy.deepcopy(agent.critic)))  # the critic that valued the rows
        return update(buffer, ranks)

    class Spy(Recorder):
        def record(self, obs, action, reward, terminated, truncated, info):  # type: ignore[no-untyped-def]
            final = finals[-1][self.env]
            transitions.append(
                (self.env, obs.tolist(), action.tolist(), reward, terminated, truncated, final)
            )
            super().record(obs, action, reward, terminated, truncated, info)

    recorders = []
    for e in range(pool.num_envs):
        recorder = Spy(lambda episode: None)
        recorder.env = e  # type: ignore[attr-defined]
        recorders.append(recorder)
    agent.update = spy  # type: ignore[method-assign]
    pool.step = step  # type: ignore[method-assign]
    history = []
    ids = list(range(pool.num_envs))
    for epoch in train_epochs(pool, agent, 10, task_ids=ids, seed=seed, recorders=recorders):
        history.append(epoch.losses)
        if epoch.index + 1 == epochs:
            break
    pool.step = pool_step  # type: ignore[method-assign]
    return history, transitions, buffers


def _as_list(array: np.ndarray | None) -> list[float] | None:
    return None if array is None else array.tolist()


def test_train_epochs_records_bootstraps_and_repeats() -> None:
    tasks = [t.name for t in all_tasks()[:2]]
    with VectorEnv(tasks, num_workers=1, env_fn=ToyEnv) as pool:
        history, transitions, buffers = run_toy(pool, seed=3)
        again = run_toy(pool, seed=3)  # train_epochs reseeds the pool
    assert len(transitions) == 2 * 2 * 10  # epochs x envs x steps per env
    assert [sum(t[0] == i for t in transitions) for i in range(2)] == [20, 20]
    assert all(max(abs(x) for x in t[2]) <= 1 for t in transitions)  # executed = clipped
    assert len(history) == 2 and all(np.isfinite(v) for h in history for v in h.values())

    # Epoch 0, rows env-major: a truncation bootstraps from V(final obs), a termination does not.
    (buf, critic), gamma = buffers[0], small_cfg().gamma
    assert buf.num_tasks == 2 and buf.task.tolist() == [0] * 10 + [1] * 10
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
    assert again[0] == history
