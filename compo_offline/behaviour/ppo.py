"""Multi-task PPO-clip (Schulman et al., 2017, arXiv:1707.06347) as CompoSuite-spinningup runs it.

Policy loss: -mean_tasks mean_t min(r_t A_t, clip(r_t, 1 ± ε) A_t), r_t = π/π_old(a_t|s_t);
value loss: mean_tasks mean_t (V(s_t) - R_t)²; GAE-λ advantages (Schulman et al., 2016).

One actor and one separate critic of the same structure serve every task. The MPI original runs
one process per task and averages gradients, so each task weighs the same: here every loss is the
mean over tasks of the task's own mean, and advantages are normalised over all tasks together. The
Gaussian policy has a fixed, non-learned log-std (spec §7.2).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from compo_offline.config import PPOConfig
from compo_offline.envs.vector import VectorEnv, single_torch_thread
from compo_offline.networks import build_network
from compo_offline.tasks import HORIZON

TransitionFn = Callable[[int, np.ndarray, np.ndarray, float, bool, bool, dict[str, Any]], None]
EpochFn = Callable[[int, dict[str, Any]], bool | None]  # True stops training


@dataclass
class PPOBuffer:
    """One epoch of on-policy rows of all tasks, flattened; `task` is each row's task index."""

    observations: torch.Tensor  # (N, obs_dim)
    actions: torch.Tensor  # (N, action_dim) sampled (unclipped) actions
    log_probs: torch.Tensor  # (N,) log π_old(a|s)
    advantages: torch.Tensor  # (N,) raw GAE-λ advantages
    returns: torch.Tensor  # (N,) discounted rewards-to-go, bootstrapped
    task: torch.Tensor  # (N,) long


# --- loss functions --------------------------------------------------------------------------


def gae(
    rewards: npt.NDArray[np.float64],
    values: npt.NDArray[np.float64],
    next_values: npt.NDArray[np.float64],
    boundaries: npt.NDArray[np.bool_],
    gamma: float,
    lam: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """GAE-λ advantages and rewards-to-go of one env's (T,) sequence.

    `next_values[t]` is V(s_{t+1}) of the same episode: 0 after a termination, V(final obs) after
    a truncation, V(next obs) at the epoch cut. `boundaries[t]` marks an episode end or the cut
    after step t, where neither sum looks further ahead.
    """
    advantages = np.zeros_like(rewards, dtype=np.float64)
    returns = np.zeros_like(rewards, dtype=np.float64)
    next_adv, next_ret = 0.0, 0.0
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        if boundaries[t]:
            next_adv, next_ret = 0.0, next_values[t]
        next_adv = delta + gamma * lam * next_adv
        next_ret = rewards[t] + gamma * next_ret
        advantages[t], returns[t] = next_adv, next_ret
    return advantages, returns


def task_mean(values: torch.Tensor, task: torch.Tensor, num_tasks: int) -> torch.Tensor:
    """Mean over the tasks present of each task's mean of `values` (equal task weighting)."""
    sums = torch.zeros(num_tasks, dtype=values.dtype, device=values.device)
    sums = sums.index_add(0, task, values)
    counts = torch.bincount(task, minlength=num_tasks).to(values.dtype)
    present = counts > 0
    return (sums[present] / counts[present]).mean()


def ppo_clip_loss(
    log_probs: torch.Tensor,
    old_log_probs: torch.Tensor,
    advantages: torch.Tensor,
    task: torch.Tensor,
    num_tasks: int,
    clip_ratio: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Clipped surrogate loss and the task-mean approx-KL E[log π_old - log π] and clip fraction."""
    ratio = torch.exp(log_probs - old_log_probs)
    clipped = torch.clamp(ratio, 1 - clip_ratio, 1 + clip_ratio) * advantages
    loss = -task_mean(torch.min(ratio * advantages, clipped), task, num_tasks)
    with torch.no_grad():
        kl = task_mean(old_log_probs - log_probs, task, num_tasks)
        clip_frac = task_mean(((ratio - 1).abs() > clip_ratio).float(), task, num_tasks)
    return loss, {"approx_kl": float(kl), "clip_frac": float(clip_frac)}


def value_loss(
    values: torch.Tensor, returns: torch.Tensor, task: torch.Tensor, num_tasks: int
) -> torch.Tensor:
    """Task-mean squared error of V(s) to the rewards-to-go."""
    return task_mean((values - returns) ** 2, task, num_tasks)


def gaussian_log_prob(
    mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor
) -> torch.Tensor:
    """Log-density of `action` under the diagonal Gaussian N(mean, exp(log_std)²), summed."""
    z = (action - mean) * torch.exp(-log_std)
    return (-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


# --- agent -----------------------------------------------------------------------------------


def _ppo_network_cfg(network_cfg: Any, activation: str) -> DictConfig:
    """The network config with PPO's hidden activation and PyTorch's default init (spec §7.2)."""
    base = (
        OmegaConf.structured(network_cfg) if dataclasses.is_dataclass(network_cfg) else network_cfg
    )
    override: dict[str, Any] = {"activation": activation}
    if "init" in base:
        override["init"] = "torch"
    merged = OmegaConf.merge(base, override)
    assert isinstance(merged, DictConfig)
    return merged


def build_actor(
    cfg: PPOConfig | DictConfig, network_cfg: Any, obs_dim: int, action_dim: int
) -> nn.Module:
    """The policy mean network: PPO's activations on `network_cfg`, tanh-bounded output."""
    net_cfg = _ppo_network_cfg(network_cfg, cfg.activation)
    return build_network(net_cfg, action_dim, obs_dim=obs_dim, output_activation="tanh")


def fixed_log_std(cfg: PPOConfig | DictConfig, action_dim: int) -> torch.Tensor:
    """The fixed log-std: `log_std_init` for the arm joints, `gripper_log_std` for the last dim."""
    log_std = torch.full((action_dim,), float(cfg.log_std_init))
    log_std[-1] = float(cfg.gripper_log_std)
    return log_std


def sample_actions(
    actor: nn.Module, log_std: torch.Tensor, obs: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian samples around the actor's mean (noise drawn on the CPU) and its mean."""
    mean = actor(obs)
    noise = torch.randn(mean.shape, generator=generator).to(mean.device)
    return mean + torch.exp(log_std) * noise, mean


class MultiTaskPPO:
    """One tanh-bounded Gaussian actor with a fixed log-std and one critic for all tasks."""

    def __init__(
        self,
        cfg: PPOConfig | DictConfig,
        network_cfg: Any,
        obs_dim: int,
        action_dim: int,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        net_cfg = _ppo_network_cfg(network_cfg, cfg.activation)
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the global RNG
            torch.manual_seed(seed)
            self.actor = build_actor(cfg, network_cfg, obs_dim, action_dim).to(self.device)
            self.critic: nn.Module = build_network(net_cfg, 1, obs_dim=obs_dim).to(self.device)
        # A plain tensor, not a parameter: the std is fixed.
        self.log_std = fixed_log_std(cfg, action_dim).to(self.device)
        self.pi_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.pi_lr)
        self.v_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.vf_lr)
        self.generator = torch.Generator().manual_seed(seed)  # CPU: same samples on any device

    def _obs(self, obs: npt.ArrayLike | torch.Tensor) -> torch.Tensor:
        if isinstance(obs, torch.Tensor):
            return obs.to(self.device, torch.float32)
        return torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def explore(
        self, obs: npt.ArrayLike | torch.Tensor
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Sampled (unclipped) actions, their log-probabilities and V(obs) for a batch."""
        x = self._obs(obs)
        action, mean = sample_actions(self.actor, self.log_std, x, self.generator)
        log_prob = gaussian_log_prob(mean, self.log_std, action)
        value = self.critic(x).squeeze(-1)
        return action.cpu().numpy(), log_prob.cpu().numpy(), value.cpu().numpy()

    @torch.no_grad()
    def value(self, obs: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """V(obs) for a batch."""
        return self.critic(self._obs(obs)).squeeze(-1).cpu().numpy()

    @torch.no_grad()
    def act(self, obs: npt.ArrayLike, deterministic: bool = False) -> npt.NDArray[np.float32]:
        """Actions for a batch as the env gets them: the mean or a sample, clipped to [-1, 1]."""
        x = self._obs(obs)
        action = self.actor(x).cpu().numpy() if deterministic else self.explore(x)[0]
        return np.clip(action, -1.0, 1.0)

    def update(self, buffer: PPOBuffer) -> dict[str, float]:
        """Full-batch policy steps (KL early stop), then full-batch value steps."""
        cfg = self.cfg
        b = PPOBuffer(
            *(getattr(buffer, f.name).to(self.device) for f in dataclasses.fields(buffer))
        )
        num_tasks = int(b.task.max()) + 1
        # Normalised over all rows of all tasks together, like the MPI original's statistics.
        adv = (b.advantages - b.advantages.mean()) / (b.advantages.std(unbiased=False) + 1e-8)

        def pi_loss() -> tuple[torch.Tensor, dict[str, float]]:
            log_probs = gaussian_log_prob(self.actor(b.observations), self.log_std, b.actions)
            return ppo_clip_loss(log_probs, b.log_probs, adv, b.task, num_tasks, cfg.clip_ratio)

        def v_loss() -> torch.Tensor:
            values = self.critic(b.observations).squeeze(-1)
            return value_loss(values, b.returns, b.task, num_tasks)

        loss_pi0, info0 = pi_loss()
        loss_pi, info = loss_pi0, info0
        pi_iters = 0
        for _ in range(cfg.train_pi_iters):
            if info["approx_kl"] > 1.5 * cfg.target_kl:
                break  # the policy moved far enough from the one that collected the data
            self.pi_optimizer.zero_grad()
            loss_pi.backward()
            self.pi_optimizer.step()
            pi_iters += 1
            loss_pi, info = pi_loss()
        loss_v0 = v_loss()
        loss_v = loss_v0
        for _ in range(cfg.train_v_iters):
            self.v_optimizer.zero_grad()
            loss_v.backward()
            self.v_optimizer.step()
            loss_v = v_loss()
        return {
            "loss_pi": loss_pi0.item(),
            "loss_v": loss_v0.item(),
            "delta_loss_pi": loss_pi.item() - loss_pi0.item(),
            "delta_loss_v": loss_v.item() - loss_v0.item(),
            "approx_kl": info["approx_kl"],
            "clip_frac": info["clip_frac"],
            "pi_iters": float(pi_iters),
        }

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, the fixed log-std and the sampling RNG (as a list of ints)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "pi_optimizer": self.pi_optimizer.state_dict(),
            "v_optimizer": self.v_optimizer.state_dict(),
            "log_std": self.log_std.cpu().tolist(),
            "rng": self.generator.get_state().tolist(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` saved."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.pi_optimizer.load_state_dict(state["pi_optimizer"])
        self.v_optimizer.load_state_dict(state["v_optimizer"])
        self.log_std = torch.tensor(state["log_std"], dtype=torch.float32, device=self.device)
        self.generator.set_state(torch.tensor(state["rng"], dtype=torch.uint8))


# --- driver ----------------------------------------------------------------------------------


def _step_info(info: dict[str, Any], done: bool) -> dict[str, Any]:
    """The info of the step itself: after an auto-reset it is under `final_info`."""
    return info.get("final_info", info) if done else info


def _task_major(array: np.ndarray) -> torch.Tensor:
    """(T, n, ...) → (n·T, ...) float32 rows, each task's rows contiguous."""
    flat = array.swapaxes(0, 1).reshape(array.shape[0] * array.shape[1], *array.shape[2:])
    return torch.from_numpy(np.ascontiguousarray(flat, dtype=np.float32))


def _episode_stats(episodes: list[tuple[float, int, bool]]) -> dict[str, float]:
    """Count, mean return, mean length and success rate of (return, length, success) episodes."""
    if not episodes:
        nan = float("nan")
        return {"episodes": 0, "mean_return": nan, "mean_length": nan, "success_rate": nan}
    returns, lengths, successes = zip(*episodes, strict=True)
    return {
        "episodes": len(episodes),
        "mean_return": float(np.mean(returns)),
        "mean_length": float(np.mean(lengths)),
        "success_rate": float(np.mean(successes)),
    }


def steps_per_task(cfg: PPOConfig | DictConfig, num_tasks: int, minimum: int = HORIZON) -> int:
    """Each task's steps per epoch: its share of `steps_per_epoch` (never more than `steps`
    in all), at least `minimum` (one full episode)."""
    return max(min(cfg.steps_per_epoch, cfg.steps) // num_tasks, minimum)


def train_ppo(
    pool: VectorEnv,
    agent: MultiTaskPPO,
    cfg: PPOConfig | DictConfig,
    *,
    epochs: int | None = None,
    total_steps: int | None = None,
    seed: int = 0,
    min_steps_per_task: int = HORIZON,
    on_transition: TransitionFn | None = None,
    on_epoch: EpochFn | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run PPO on `pool` (one env per task) and return each epoch's stats.

    Each epoch every task collects `steps_per_task(cfg, n_tasks, min_steps_per_task)` steps.
    `epochs` wins over `total_steps`, which defaults to `cfg.steps` (all tasks together).
    Episodes run on across epoch cuts (bootstrapped there), so recorded episodes stay whole.
    `on_transition(task_index, obs, executed_action, reward, terminated, truncated, info)` sees
    every transition; `on_epoch(epoch, stats)` gets per-task stats of the finished episodes and
    stops training by returning True.
    """
    n = pool.num_envs
    per_task = steps_per_task(cfg, n, min_steps_per_task)
    if epochs is None:
        epochs = max(1, (cfg.steps if total_steps is None else total_steps) // (per_task * n))
    obs, _ = pool.reset(seed=seed)
    ep_return, ep_length = np.zeros(n), np.zeros(n, dtype=np.int64)
    ep_success = np.zeros(n, dtype=bool)
    history: list[dict[str, Any]] = []
    steps = 0
    for epoch in range(epochs):
        start = time.perf_counter()
        obs_buf = np.zeros((per_task, n, *obs.shape[1:]), dtype=np.float32)
        act_buf = np.zeros((per_task, n, *pool.single_action_space.shape), dtype=np.float32)
        logp_buf, val_buf, rew_buf = (np.zeros((per_task, n)) for _ in range(3))
        bufs: tuple[np.ndarray, ...] = (obs_buf, act_buf, logp_buf, val_buf, rew_buf)
        next_val, boundary = np.zeros((per_task, n)), np.zeros((per_task, n), dtype=bool)
        truncated_rows: list[tuple[int, int, np.ndarray]] = []
        finished: list[list[tuple[float, int, bool]]] = [[] for _ in range(n)]
        with single_torch_thread():  # the env workers need the cores while they step
            for t in range(per_task):
                action, log_prob, value = agent.explore(obs)
                executed = np.clip(action, -1.0, 1.0)
                next_obs, rewards, terminated, truncated, infos = pool.step(executed)
                for buf, row in zip(bufs, (obs, action, log_prob, value, rewards), strict=True):
                    buf[t] = row
                for i in range(n):
                    done = bool(terminated[i] or truncated[i])
                    if on_transition is not None:
                        on_transition(
                            i,
                            obs[i],
                            executed[i],
                            float(rewards[i]),
                            bool(terminated[i]),
                            bool(truncated[i]),
                            infos[i],
                        )
                    ep_return[i] += rewards[i]
                    ep_length[i] += 1
                    ep_success[i] |= bool(_step_info(infos[i], done).get("success", False))
                    if done:
                        boundary[t, i] = True
                        if not terminated[i]:  # a time limit: the episode would have gone on
                            truncated_rows.append((t, i, infos[i]["final_observation"]))
                        finished[i].append(
                            (float(ep_return[i]), int(ep_length[i]), bool(ep_success[i]))
                        )
                        ep_return[i], ep_length[i], ep_success[i] = 0.0, 0, False
                obs = next_obs
        steps += per_task * n
        # V(s_{t+1}) inside episodes; overridden at truncations and the cut, 0 at terminations.
        next_val[:-1] = val_buf[1:]
        next_val[boundary] = 0.0
        if truncated_rows:
            final_values = agent.value(np.stack([row[2] for row in truncated_rows]))
            for (t, i, _), v in zip(truncated_rows, final_values, strict=True):
                next_val[t, i] = v
        cut = ~boundary[-1]
        next_val[-1, cut] = agent.value(obs)[cut]
        boundary[-1] = True
        adv, ret = np.zeros((per_task, n)), np.zeros((per_task, n))
        for i in range(n):
            columns = (rew_buf[:, i], val_buf[:, i], next_val[:, i], boundary[:, i])
            adv[:, i], ret[:, i] = gae(*columns, cfg.gamma, cfg.gae_lambda)
        buffer = PPOBuffer(
            observations=_task_major(obs_buf),
            actions=_task_major(act_buf),
            log_probs=_task_major(logp_buf),
            advantages=_task_major(adv),
            returns=_task_major(ret),
            task=torch.arange(n).repeat_interleave(per_task),
        )
        losses = agent.update(buffer)
        tasks = [_episode_stats(eps) for eps in finished]
        stats = {
            "epoch": epoch,
            "steps": steps,
            "seconds": time.perf_counter() - start,
            "tasks": tasks,
            **losses,
        }
        history.append(stats)
        stop = on_epoch is not None and on_epoch(epoch, stats)
        if progress:
            done_eps = [t for t in tasks if t["episodes"]]
            mean_ret = np.mean([t["mean_return"] for t in done_eps]) if done_eps else float("nan")
            success = np.mean([t["success_rate"] for t in done_eps]) if done_eps else float("nan")
            print(
                f"epoch {epoch + 1}/{epochs} steps {steps} return {mean_ret:.2f} "
                f"success {success:.2f} kl {losses['approx_kl']:.4f} "
                f"pi_iters {losses['pi_iters']:.0f} ({stats['seconds']:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
        if stop:
            break
    return history
