"""Multi-task PPO-clip (Schulman et al., 2017, arXiv:1707.06347) as CompoSuite-spinningup runs it.

Policy loss: -mean_tasks mean_t min(r_t A_t, clip(r_t, 1 ± ε) A_t), r_t = π/π_old(a_t|s_t);
value loss: mean_tasks mean_t (V(s_t) - R_t)²; GAE-λ advantages (Schulman et al., 2016).

One actor and one separate critic of the same structure serve every task. The MPI original runs
one process per task and averages gradients, so each task weighs the same: here every loss is the
mean over tasks of the task's own mean, and advantages are normalised over all tasks together.
Spread over ranks (`distributed.py`), each rank's loss is the sum of its tasks' means divided by
the number of tasks of all ranks, and the gradients and statistics are summed over the ranks:
the same losses and steps as one process holding every task. Policy steps are full-batch with
the original's early stop once the mean approx-KL passes 1.5 × target_kl, then full-batch value
steps. The Gaussian policy has a fixed, non-learned log-std (spec §7.2).

`train_epochs` is the training loop, rollout → GAE → update, one epoch per item it yields.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from compo_offline.behaviour.distributed import Ranks
from compo_offline.behaviour.grouped import GroupedBatch
from compo_offline.behaviour.recording import Recorder, step_info
from compo_offline.config import PPOConfig
from compo_offline.envs.vector import VectorEnv, single_torch_thread
from compo_offline.networks import build_network
from compo_offline.networks.heads import FixedStdGaussian
from compo_offline.tasks import HORIZON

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


def task_means(values: torch.Tensor, task: torch.Tensor, num_tasks: int) -> torch.Tensor:
    """(num_tasks,) each task's mean of `values` over its rows (every task has rows)."""
    sums = torch.zeros(num_tasks, dtype=values.dtype, device=values.device)
    counts = torch.bincount(task, minlength=num_tasks).to(values.dtype)
    return sums.index_add(0, task, values) / counts


def ppo_clip_losses(
    log_probs: torch.Tensor,
    old_log_probs: torch.Tensor,
    advantages: torch.Tensor,
    task: torch.Tensor,
    num_tasks: int,
    clip_ratio: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per task: the clipped surrogate loss, approx-KL E[log π_old - log π] and clip fraction."""
    ratio = torch.exp(log_probs - old_log_probs)
    clipped = torch.clamp(ratio, 1 - clip_ratio, 1 + clip_ratio) * advantages
    loss = -task_means(torch.min(ratio * advantages, clipped), task, num_tasks)
    with torch.no_grad():
        kl = task_means(old_log_probs - log_probs, task, num_tasks)
        clip_frac = task_means(((ratio - 1).abs() > clip_ratio).float(), task, num_tasks)
    return loss, kl, clip_frac


def value_losses(
    values: torch.Tensor, returns: torch.Tensor, task: torch.Tensor, num_tasks: int
) -> torch.Tensor:
    """Per task: the mean squared error of V(s) to the rewards-to-go."""
    return task_means((values - returns) ** 2, task, num_tasks)


# --- agent -----------------------------------------------------------------------------------


@dataclass
class PPOBuffer:
    """One epoch of on-policy rows of this rank's tasks; `task` is each row's task index."""

    observations: torch.Tensor  # (N, obs_dim)
    actions: torch.Tensor  # (N, action_dim) sampled (unclipped) actions
    log_probs: torch.Tensor  # (N,) log π_old(a|s)
    advantages: torch.Tensor  # (N,) raw GAE-λ advantages
    returns: torch.Tensor  # (N,) discounted rewards-to-go, bootstrapped
    task: torch.Tensor  # (N,) long, 0 .. num_tasks - 1, every one present
    num_tasks: int

    def to(self, device: torch.device) -> PPOBuffer:
        """The same rows on `device`."""
        tensors = [f.name for f in dataclasses.fields(self) if f.name != "num_tasks"]
        return dataclasses.replace(self, **{k: getattr(self, k).to(device) for k in tensors})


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
        # The head holds the std as a buffer, not a parameter: it is fixed.
        self.policy = FixedStdGaussian(self.actor, fixed_log_std(cfg, action_dim)).to(self.device)
        self.pi_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.pi_lr)
        self.v_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.vf_lr)

    def tensor(self, obs: npt.ArrayLike | torch.Tensor) -> torch.Tensor:
        """Observations as float32 on the agent's device."""
        if isinstance(obs, torch.Tensor):
            return obs.to(self.device, torch.float32)
        return torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)

    def batch(self, obs: npt.ArrayLike | torch.Tensor) -> GroupedBatch:
        """Observations on the agent's device, grouped for repeated network calls."""
        return GroupedBatch(self.tensor(obs))

    @torch.no_grad()
    def explore(
        self, batch: GroupedBatch, noise: npt.NDArray[np.floating[Any]]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Actions mean + std · noise (unclipped) and their log-probabilities."""
        mean = batch(self.actor)
        action = mean + self.policy.log_std.exp() * torch.as_tensor(noise, device=self.device)
        log_prob = self.policy.log_prob(mean, action)
        return action.cpu().numpy(), log_prob.cpu().numpy()

    @torch.no_grad()
    def value(self, obs: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """V(obs) for a batch."""
        return self.batch(obs)(self.critic).squeeze(-1).cpu().numpy()

    @torch.no_grad()
    def act(self, obs: npt.ArrayLike, deterministic: bool = False) -> npt.NDArray[np.float32]:
        """The policy's mean for a batch, or a sample (global RNG), clipped to [-1, 1]."""
        mean = self.batch(obs)(self.actor)
        if not deterministic:
            mean = mean + self.policy.log_std.exp() * torch.randn_like(mean)
        return np.clip(mean.cpu().numpy(), -1.0, 1.0)

    def update(self, buffer: PPOBuffer, ranks: Ranks | None = None) -> dict[str, float]:
        """Full-batch policy steps (KL early stop), then full-batch value steps, over `ranks`."""
        cfg, ranks = self.cfg, ranks or Ranks()
        b = buffer.to(self.device)
        f64 = torch.float64
        counts = ranks.sum(torch.tensor([b.num_tasks, len(b.task)], dtype=f64, device=self.device))
        total_tasks = int(counts[0])
        # Normalised over all rows of all tasks together, like the MPI original's statistics.
        adv64 = b.advantages.to(f64)
        moments = ranks.sum(torch.stack([adv64.sum(), (adv64**2).sum()]))
        mean = moments[0] / counts[1]
        std = torch.sqrt(torch.clamp(moments[1] / counts[1] - mean**2, min=0.0))
        adv = ((adv64 - mean) / (std + 1e-8)).to(b.advantages.dtype)
        batch = GroupedBatch(b.observations)  # one routing for every call below

        pi_stats: list[torch.Tensor] = []
        pi_iters = 0
        for i in range(cfg.train_pi_iters + 1):
            log_probs = self.policy.log_prob(batch(self.actor), b.actions)
            loss, kl, clip_frac = ppo_clip_losses(
                log_probs, b.log_probs, adv, b.task, b.num_tasks, cfg.clip_ratio
            )
            stats = ranks.sum(torch.stack([loss.sum(), kl.sum(), clip_frac.sum()]).detach())
            pi_stats.append(stats / total_tasks)
            if i == cfg.train_pi_iters or float(pi_stats[-1][1]) > 1.5 * cfg.target_kl:
                break  # the policy moved far enough from the one that collected the data
            self.pi_optimizer.zero_grad()
            (loss.sum() / total_tasks).backward()
            ranks.sum_gradients(self.actor)
            self.pi_optimizer.step()
            pi_iters += 1

        v_losses: list[float] = []
        for i in range(cfg.train_v_iters + 1):
            values = batch(self.critic).squeeze(-1)
            loss_v = value_losses(values, b.returns, b.task, b.num_tasks).sum() / total_tasks
            if i in (0, cfg.train_v_iters):
                v_losses.append(float(ranks.sum(loss_v.detach())))
            if i == cfg.train_v_iters:
                break
            self.v_optimizer.zero_grad()
            loss_v.backward()
            ranks.sum_gradients(self.critic)
            self.v_optimizer.step()
        first, last = pi_stats[0].tolist(), pi_stats[-1].tolist()
        return {
            "loss_pi": first[0],
            "loss_v": v_losses[0],
            "delta_loss_pi": last[0] - first[0],
            "delta_loss_v": v_losses[-1] - v_losses[0],
            "approx_kl": last[1],
            "clip_frac": last[2],
            "pi_iters": float(pi_iters),
        }

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers and the fixed log-std."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "pi_optimizer": self.pi_optimizer.state_dict(),
            "v_optimizer": self.v_optimizer.state_dict(),
            "log_std": self.policy.log_std.cpu().tolist(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` saved."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.pi_optimizer.load_state_dict(state["pi_optimizer"])
        self.v_optimizer.load_state_dict(state["v_optimizer"])
        self.policy.log_std.copy_(torch.tensor(state["log_std"], dtype=torch.float32))


# --- the training loop -----------------------------------------------------------------------


def steps_per_task(cfg: PPOConfig | DictConfig, num_tasks: int, minimum: int = HORIZON) -> int:
    """Each task's steps per epoch: its share of `steps_per_epoch` (never more than `steps`
    in all), at least `minimum` (one full episode)."""
    return max(min(cfg.steps_per_epoch, cfg.steps) // num_tasks, minimum)


def exploration_noise(
    seed: int, task_ids: Sequence[int], epoch: int, steps: int, action_dim: int
) -> npt.NDArray[np.float32]:
    """(steps, envs, action_dim) standard normal noise of one epoch.

    Drawn per task from (seed, task id, epoch) alone, so a task's actions do not depend on the
    tasks beside it, on the rank that runs it, or on where a run was resumed. The envs of one
    task (equal ids) take consecutive columns of its draw.
    """
    ids, first, copies = np.unique(np.asarray(task_ids), return_index=True, return_counts=True)
    noise = np.empty((steps, len(task_ids), action_dim), np.float32)
    for task_id, start, k in zip(ids, first, copies, strict=True):
        rng = np.random.default_rng([seed, int(task_id), epoch])
        noise[:, start : start + k] = rng.standard_normal((steps, k, action_dim))
    return noise


@dataclass(frozen=True)
class Epoch:
    """A finished epoch: its index, the seconds of its two phases and the update's stats."""

    index: int
    rollout_s: float
    update_s: float
    losses: dict[str, float]


def train_epochs(
    pool: VectorEnv,
    agent: MultiTaskPPO,
    steps: int,
    *,
    task_ids: Sequence[int],
    seed: int,
    first_epoch: int = 0,
    recorders: Sequence[Recorder] | None = None,
    ranks: Ranks | None = None,
) -> Iterator[Epoch]:
    """Train PPO on `pool`, `steps` steps per env each epoch; yields every finished epoch.

    `task_ids[e]` is the run-wide index of env e's task (the envs of a task are consecutive);
    it seeds the env (with `first_epoch`) and the task's exploration noise. `recorders[e]` sees
    env e's transitions as executed (clipped). Episodes run on across epoch cuts (bootstrapped
    there), so recorded episodes stay whole. The caller stops by leaving the loop.
    """
    cfg, n = agent.cfg, pool.num_envs
    ids = list(task_ids)
    if len(ids) != n or any(a > b for a, b in itertools.pairwise(ids)):
        raise ValueError(f"task_ids must give each of the {n} envs its task, ascending")
    local, copies = np.unique(ids, return_inverse=True)[1], Counter(ids)
    task = torch.as_tensor(local).repeat_interleave(steps)
    # env e: the run-wide index of its place among all envs (each task has `copies` envs)
    base = seed + 10_007 * first_epoch
    env_seeds = [base + i * copies[i] + j for i in copies for j in range(copies[i])]
    obs, _ = pool.reset(seed=env_seeds)
    action_shape = pool.single_action_space.shape
    for epoch in itertools.count(first_epoch):
        start = time.perf_counter()
        noise = exploration_noise(seed, ids, epoch, steps, action_shape[0])
        obs_buf = np.zeros((steps, n, *obs.shape[1:]), np.float32)
        act_buf = np.zeros((steps, n, *action_shape), np.float32)
        logp_buf, rew_buf = np.zeros((steps, n)), np.zeros((steps, n))
        next_val, boundary = np.zeros((steps, n)), np.zeros((steps, n), dtype=bool)
        truncated_rows: list[tuple[int, int, np.ndarray]] = []
        # rollout
        batch = agent.batch(obs)
        with single_torch_thread():  # the env workers need the cores while they step
            for t in range(steps):
                action, log_prob = agent.explore(batch, noise[t])
                executed = np.clip(action, -1.0, 1.0)
                next_obs, rewards, terminated, truncated, infos = pool.step(executed)
                obs_buf[t], act_buf[t], logp_buf[t] = obs, action, log_prob
                rew_buf[t] = rewards
                boundary[t] = terminated | truncated
                for e in np.flatnonzero(truncated & ~terminated):  # would have gone on
                    truncated_rows.append((t, int(e), infos[e]["final_observation"]))
                for e, recorder in enumerate(recorders or ()):
                    recorder.record(obs[e], executed[e], float(rewards[e]), bool(terminated[e]),
                                    bool(truncated[e]), step_info(infos[e]))  # fmt: skip
                obs = next_obs
                batch = batch.regrouped(agent.tensor(obs))
        # V of every visited state in one pass after the rollout, not one critic call per step:
        # the parameters are the rollout's, and each step's policy call halves
        values = agent.value(obs_buf.reshape(steps * n, -1))
        val_buf = values.reshape(steps, n).astype(np.float64)
        rollout_s = time.perf_counter() - start
        # GAE: V(s_{t+1}) inside episodes, V(final obs) at truncations, V(next obs) at the cut
        next_val[:-1] = val_buf[1:]
        next_val[boundary] = 0.0
        if truncated_rows:
            final_values = agent.value(np.stack([row[2] for row in truncated_rows]))
            for (t, e, _), v in zip(truncated_rows, final_values, strict=True):
                next_val[t, e] = v
        cut = ~boundary[-1]
        next_val[-1, cut] = agent.value(obs)[cut]
        boundary[-1] = True
        adv, ret = np.zeros((steps, n)), np.zeros((steps, n))
        for e in range(n):
            columns = (rew_buf[:, e], val_buf[:, e], next_val[:, e], boundary[:, e])
            adv[:, e], ret[:, e] = gae(*columns, cfg.gamma, cfg.gae_lambda)
        buffer = PPOBuffer(
            observations=_env_major(obs_buf),
            actions=_env_major(act_buf),
            log_probs=_env_major(logp_buf),
            advantages=_env_major(adv),
            returns=_env_major(ret),
            task=task,
            num_tasks=len(copies),
        )
        # update
        losses = agent.update(buffer, ranks)
        yield Epoch(epoch, rollout_s, time.perf_counter() - start - rollout_s, losses)


def _env_major(array: np.ndarray) -> torch.Tensor:
    """(T, n, ...) → (n·T, ...) float32 rows, each env's rows contiguous (so each task's)."""
    flat = array.swapaxes(0, 1).reshape(array.shape[0] * array.shape[1], *array.shape[2:])
    return torch.from_numpy(np.ascontiguousarray(flat, dtype=np.float32))
