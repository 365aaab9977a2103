"""The multi-task PPO run behind the expert, medium and medium-replay datasets.

One run trains one agent on a task set, in `<paths.runs>/behaviour/ppo/<task-set label>/seed_<n>/`:

    config.yaml    behaviour, env, seed and task settings (a resume must match; steps may grow)
    checkpoint.pt  agent, RNG and per-task progress after the last finished epoch
    progress.json  per task: success, the epoch at which it first reached each target, its best
    snapshots/epoch_<k>.pt   the actor that collected epoch k, kept while a task points to it
    replay/        per task, every transition until it first reached the medium target, in the
                   store's format (`replay/medium-replay-subsampled/<Task>/data.hdf5`)
    metrics.csv    one row per epoch

A task's success is its rate over the last `success_window` finished training episodes, i.e. of
the stochastic policy that collection runs too; a target counts as reached once that window is
full and its rate is at least the target. The snapshot of a target is the newest policy of that
window. A resume restarts the episodes in progress at the checkpoint, so replay rows recorded
after it are dropped and never stored twice.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from compo_offline.behaviour.ppo import (
    MultiTaskPPO,
    build_actor,
    fixed_log_std,
    steps_per_task,
    train_ppo,
)
from compo_offline.config import differences
from compo_offline.data import DatasetWriter
from compo_offline.data.layout import task_dir
from compo_offline.errors import UserError
from compo_offline.io import FolderLock, atomic_write_text
from compo_offline.runs import ppo_run_dir, resolve_device
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task, task_set_label
from compo_offline.threads import use_threads

CONFIG: Final = "config.yaml"
CHECKPOINT: Final = "checkpoint.pt"
PROGRESS: Final = "progress.json"
SNAPSHOTS: Final = "snapshots"
REPLAY: Final = "replay"
METRICS: Final = "metrics.csv"
REPLAY_DATASET: Final = "medium-replay"
REPLAY_TARGET: Final = "medium"  # the replay of a task ends when it first reaches this target
ACTIONS: Final = "sampled from the Gaussian policy (fixed std), clipped to [-1, 1] as executed"
METRIC_KEYS: Final = (
    "epoch", "steps", "seconds", "mean_return", "success", "approx_kl", "pi_iters", "loss_pi",
    "loss_v", "reached",
)  # fmt: skip


class BehaviourRunError(UserError):
    """A PPO run that cannot be used: changed config, missing tasks, not a run directory."""


@dataclass(frozen=True)
class Snapshot:
    """The policy a task's dataset is collected from, and how well it did in training."""

    path: Path
    epoch: int
    success: float
    threshold_reached: bool | None  # None: a snapshot file given directly, success not measured


def load_snapshot(path: Path, device: torch.device | str = "cpu") -> tuple[nn.Module, torch.Tensor]:
    """The actor and fixed log-std saved in a snapshot file."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError) as err:
        raise BehaviourRunError(f"cannot read {path}: {str(err).splitlines()[0]}") from None
    if not isinstance(state, dict) or not {"ppo", "actor"} <= set(state):
        raise BehaviourRunError(
            f"{path} is not a PPO snapshot (snapshots/epoch_<k>.pt of a PPO run directory)"
        )
    cfg = OmegaConf.create(state["ppo"])
    assert isinstance(cfg, DictConfig)
    actor = build_actor(cfg, cfg.network, OBS_DIM, ACTION_DIM).to(device)
    actor.load_state_dict(state["actor"])
    actor.eval()
    return actor, fixed_log_std(cfg, ACTION_DIM).to(device)


def choose_snapshot(run: Path, task: Task, target: str) -> Snapshot:
    """The snapshot at which `task` first reached `target`, else its best one."""
    progress = json.loads((run / PROGRESS).read_text())
    state = progress["tasks"].get(task.name)
    if state is None:
        raise BehaviourRunError(f"the PPO run {run} was not trained on {task.name}")
    reached = state["targets"].get(target)
    chosen, hit = (reached, True) if reached is not None else (state["best"], False)
    if chosen is None:
        raise BehaviourRunError(f"the PPO run {run} has no snapshot for {task.name} yet")
    path = run / SNAPSHOTS / _snapshot_name(chosen["epoch"])
    return Snapshot(path, chosen["epoch"], chosen["success"], hit)


def replay_file(run: Path, task: Task) -> Path:
    """The task's transitions until its medium target (complete once the task reached it)."""
    return task_dir(run / REPLAY, REPLAY_DATASET, task) / "data.hdf5"


def replay_state(run: Path, task: Task) -> dict[str, Any]:
    """Rows seen, whether the medium target was reached, and at which success."""
    progress = json.loads((run / PROGRESS).read_text())
    state = progress["tasks"][task.name]
    return {**state["replay"], "reached": state["targets"].get(REPLAY_TARGET)}


def _snapshot_name(epoch: int) -> str:
    return f"epoch_{epoch:06d}.pt"


@dataclass
class _TaskState:
    """Training progress of one task (JSON in the checkpoint and progress.json)."""

    episodes: int = 0
    outcomes: list[bool] = field(default_factory=list)  # the last `success_window` successes
    targets: dict[str, dict[str, float]] = field(default_factory=dict)  # first {epoch, success}
    best: dict[str, float] | None = None  # highest windowed success, newest on ties
    replay: dict[str, Any] = field(
        default_factory=lambda: {"rows": 0, "episodes": 0, "closed": False}
    )

    def success(self) -> float:
        return float(np.mean(self.outcomes)) if self.outcomes else math.nan


class PPORun:
    """Trains, resumes or reuses the PPO run of a config and task set."""

    def __init__(self, cfg: Any, tasks: list[Task]) -> None:
        self.cfg, self.tasks = cfg, tasks
        self.behaviour = cfg.behaviour  # its ranges are the schema's (config.validate)
        self.dir = ppo_run_dir(cfg, tasks)
        self.seed = 0 if cfg.seed is None else int(cfg.seed)
        self.horizon = int(cfg.env.horizon)
        self.per_task = steps_per_task(self.behaviour, len(tasks), self.horizon)
        self.epochs = max(1, self.behaviour.steps // (self.per_task * len(tasks)))
        self.targets = dict(sorted(self.behaviour.success_targets.items(), key=lambda kv: kv[1]))
        self.record = bool(self.behaviour.record_replay) and REPLAY_TARGET in self.targets
        self.state = {t.name: _TaskState() for t in tasks}
        self.epochs_done, self.steps, self.finished = 0, 0, False
        self._saved_config()

    def _settings(self) -> dict[str, Any]:
        behaviour = OmegaConf.to_container(self.behaviour, resolve=True)
        assert isinstance(behaviour, dict)
        for key in ("checkpoint", "threads"):  # where it collects from, how fast: same run
            behaviour.pop(key, None)
        env = OmegaConf.to_container(self.cfg.env, resolve=True)
        return {
            "behaviour": behaviour,
            "env": env,
            "seed": self.seed,
            "tasks": [t.name for t in self.tasks],
        }

    def _saved_config(self) -> None:
        saved, settings = self.dir / CONFIG, self._settings()
        if saved.exists():
            old = OmegaConf.to_container(OmegaConf.load(saved))
            changed = [k for k in differences(old, settings) if k != "behaviour.steps"]
            if changed:
                raise BehaviourRunError(
                    f"the PPO run {self.dir} was trained with other settings "
                    f"({', '.join(changed)}); use the same ones, another paths.runs or seed, "
                    "or delete it"
                )
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(saved, OmegaConf.to_yaml(OmegaConf.create(settings)))

    # --- checkpoint and progress files -----------------------------------------------------

    def _load(self, agent: MultiTaskPPO) -> None:
        path = self.dir / CHECKPOINT
        if not path.exists():
            return
        state = torch.load(path, map_location=agent.device, weights_only=True)
        agent.load_state_dict(state["agent"])
        self.epochs_done, self.steps = int(state["epochs_done"]), int(state["steps"])
        self.finished = bool(state["finished"])
        self.state = {k: _TaskState(**v) for k, v in json.loads(state["tasks"]).items()}
        self._repair_replays()

    def _save(self, agent: MultiTaskPPO) -> None:
        state = {
            "agent": agent.state_dict(),
            "epochs_done": self.epochs_done,
            "steps": self.steps,
            "finished": self.finished,
            "tasks": json.dumps({k: vars(v) for k, v in self.state.items()}),
        }
        tmp = self.dir / f".{CHECKPOINT}.tmp"
        torch.save(state, tmp)
        tmp.replace(self.dir / CHECKPOINT)
        summary = {
            "epochs_done": self.epochs_done,
            "epochs": self.epochs,
            "steps": self.steps,
            "finished": self.finished,
            "success_targets": self.targets,
            "success_window": int(self.behaviour.success_window),
            "tasks": {
                name: {
                    "episodes": s.episodes,
                    "success": s.success() if s.outcomes else None,
                    "targets": s.targets,
                    "best": s.best,
                    "replay": s.replay,
                }
                for name, s in self.state.items()
            },
        }
        atomic_write_text(self.dir / PROGRESS, json.dumps(summary, indent=1) + "\n")

    def _save_snapshot(self, epoch: int, actor_state: dict[str, Any]) -> None:
        ppo = OmegaConf.to_container(self.behaviour, resolve=True)
        path = self.dir / SNAPSHOTS / _snapshot_name(epoch)
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save({"epoch": epoch, "ppo": ppo, "actor": actor_state}, tmp)
        tmp.replace(path)

    def _drop_unused_snapshots(self) -> None:
        used = {
            _snapshot_name(int(point["epoch"]))
            for s in self.state.values()
            for point in [*s.targets.values(), s.best]
            if point is not None
        }
        for path in (self.dir / SNAPSHOTS).glob("epoch_*.pt"):
            if path.name not in used:
                path.unlink()

    # --- replay ----------------------------------------------------------------------------

    def _writer(self, task: Task) -> DatasetWriter:
        policy = {"kind": "ppo", "run": str(self.dir), "actions": ACTIONS}
        return DatasetWriter(
            self.dir / REPLAY, REPLAY_DATASET, task, policy=policy, config=self._settings()
        )

    def _repair_replays(self) -> None:
        """Back to the checkpoint: drop rows recorded after it, finish replays it had closed."""
        for task in self.tasks:
            replay = self.state[task.name].replay
            if replay_file(self.dir, task).exists() or not (replay["rows"] or replay["closed"]):
                continue
            with self._writer(task) as writer:
                writer.truncate(replay["rows"], replay["episodes"])
                if replay["closed"] and replay["episodes"]:
                    writer.finish()

    def _write_replays(self, episodes: dict[int, list[dict[str, np.ndarray]]]) -> None:
        for i, batch in episodes.items():
            if not batch:
                continue
            task = self.tasks[i]
            replay = self.state[task.name].replay
            with self._writer(task) as writer:
                for arrays in batch:
                    writer.add_episode(**arrays)
                replay["rows"], replay["episodes"] = writer.rows, writer.episodes
            batch.clear()

    def _finish_replays(self, names: list[str]) -> None:
        for task in self.tasks:
            replay = self.state[task.name].replay
            if task.name in names and replay["episodes"]:
                with self._writer(task) as writer:
                    writer.finish()

    # --- training --------------------------------------------------------------------------

    def all_reached(self) -> bool:
        """Every task reached every target."""
        return all(len(s.targets) == len(self.targets) for s in self.state.values())

    def train(self, *, progress: bool = True) -> Path:
        """Train until `behaviour.steps` or every target (resuming a checkpoint); the run dir."""
        with FolderLock(self.dir, "PPO run directory"):  # one process trains a run at a time
            return self._train(progress)

    def _train(self, progress: bool) -> Path:
        from tqdm import tqdm

        from compo_offline.envs import VectorEnv

        use_threads(self.behaviour.threads)  # the env workers wait while the update runs
        device = resolve_device(self.cfg.device)
        agent = MultiTaskPPO(
            self.behaviour, self.behaviour.network, OBS_DIM, ACTION_DIM, device, self.seed
        )
        self._load(agent)
        stop_early = bool(self.behaviour.stop_when_reached) and self.all_reached()
        if self.finished and (self.epochs_done >= self.epochs or stop_early):
            return self.dir
        n = len(self.tasks)
        if self.record:
            from compo_offline.collect import check_free_disk

            check_free_disk(self.dir, (self.epochs - self.epochs_done) * self.per_task * n)
        self._trim_metrics()
        window = int(self.behaviour.success_window)
        collecting = copy.deepcopy(agent.actor.state_dict())  # the actor of the coming epoch
        rows: list[list[tuple[Any, ...]]] = [[] for _ in range(n)]
        episode_success = np.zeros(n, dtype=bool)
        finished_eps: dict[int, list[dict[str, np.ndarray]]] = {i: [] for i in range(n)}
        bar = tqdm(
            total=self.epochs * self.per_task * n,
            initial=self.steps,
            desc=f"ppo {task_set_label(self.tasks)}",
            unit="step",
            disable=not progress,
            dynamic_ncols=True,
        )

        def on_transition(
            i: int, obs: np.ndarray, action: np.ndarray, reward: float, terminated: bool,
            truncated: bool, info: dict[str, Any],
        ) -> None:  # fmt: skip
            done = terminated or truncated
            success = bool((info.get("final_info", info) if done else info).get("success", False))
            episode_success[i] |= success
            state = self.state[self.tasks[i].name]
            if self.record and not state.replay["closed"]:
                timeout = truncated and not terminated
                rows[i].append((obs.copy(), action, reward, terminated, timeout, success))
                if done:
                    finished_eps[i].append(_episode_arrays(rows[i]))
            if i == n - 1:
                bar.update(n)
            if done:
                state.episodes += 1
                state.outcomes = [*state.outcomes, bool(episode_success[i])][-window:]
                episode_success[i], rows[i] = False, []

        def on_epoch(local_epoch: int, stats: dict[str, Any]) -> bool:
            nonlocal collecting
            epoch = self.epochs_done
            self._write_replays(finished_eps)
            closing, snapshot_used = [], False
            for i, task in enumerate(self.tasks):
                state = self.state[task.name]
                if not state.outcomes:
                    continue
                rate = state.success()
                point = {"epoch": epoch, "success": rate}
                for name, target in self.targets.items():
                    full = len(state.outcomes) >= window
                    if name not in state.targets and full and rate >= target:
                        state.targets[name] = point
                        snapshot_used = True
                if state.best is None or rate >= state.best["success"]:
                    state.best, snapshot_used = point, True
                if REPLAY_TARGET in state.targets and not state.replay["closed"]:
                    state.replay["closed"] = True
                    closing.append(task.name)
                    rows[i] = []  # the episode in progress runs past the target
            if snapshot_used:
                self._save_snapshot(epoch, collecting)
            self.epochs_done, self.steps = epoch + 1, self.steps + self.per_task * n
            done = self.epochs_done >= self.epochs or (
                bool(self.behaviour.stop_when_reached) and self.all_reached()
            )
            if done:
                closing += self._close_all_replays()
                self.finished = True
            self._save(agent)
            self._finish_replays(closing)
            self._drop_unused_snapshots()
            self._append_metrics(epoch, stats)
            collecting = copy.deepcopy(agent.actor.state_dict())
            reached = sum(len(s.targets) == len(self.targets) for s in self.state.values())
            bar.set_postfix(epoch=self.epochs_done, success=f"{_mean_success(stats):.2f}",
                            reached=f"{reached}/{n}")  # fmt: skip
            return done

        with VectorEnv(
            self.tasks,
            num_workers=max(1, min(int(self.cfg.workers), n)),
            env_kwargs={"horizon": self.horizon, "reward_shaping": self.cfg.env.reward_shaping},
        ) as pool:
            train_ppo(
                pool,
                agent,
                self.behaviour,
                epochs=self.epochs - self.epochs_done,
                seed=self.seed + 10_007 * self.epochs_done,
                min_steps_per_task=self.horizon,
                on_transition=on_transition,
                on_epoch=on_epoch,
                progress=False,
            )
        bar.close()
        return self.dir

    def _close_all_replays(self) -> list[str]:
        names = [name for name, s in self.state.items() if not s.replay["closed"]]
        for name in names:
            self.state[name].replay["closed"] = True
        return names

    def _trim_metrics(self) -> None:
        """Drop metrics rows of epochs after the checkpoint (redone on resume)."""
        path = self.dir / METRICS
        if not path.exists():
            return
        with path.open() as f:
            kept = [r for r in csv.DictReader(f) if int(r["epoch"]) < self.epochs_done]
        lines = [",".join(METRIC_KEYS)] + [",".join(r[k] for k in METRIC_KEYS) for r in kept]
        atomic_write_text(path, "\n".join(lines) + "\n")

    def _append_metrics(self, epoch: int, stats: dict[str, Any]) -> None:
        path = self.dir / METRICS
        returns = [t["mean_return"] for t in stats["tasks"] if t["episodes"]]
        reached = sum(len(s.targets) == len(self.targets) for s in self.state.values())
        row = {
            "epoch": epoch,
            "steps": self.steps,
            "seconds": f"{stats['seconds']:.3f}",
            "mean_return": f"{np.mean(returns):.4f}" if returns else "nan",
            "success": f"{_mean_success(stats):.4f}",
            "approx_kl": f"{stats['approx_kl']:.6f}",
            "pi_iters": int(stats["pi_iters"]),
            "loss_pi": f"{stats['loss_pi']:.6g}",
            "loss_v": f"{stats['loss_v']:.6g}",
            "reached": reached,
        }
        new = not path.exists()
        with path.open("a") as f:
            if new:
                f.write(",".join(METRIC_KEYS) + "\n")
            f.write(",".join(str(row[k]) for k in METRIC_KEYS) + "\n")


def _mean_success(stats: dict[str, Any]) -> float:
    rates = [t["success_rate"] for t in stats["tasks"] if t["episodes"]]
    return float(np.mean(rates)) if rates else math.nan


def _episode_arrays(rows: list[tuple[np.ndarray, ...]]) -> dict[str, np.ndarray]:
    obs, actions, rewards, terminals, timeouts, successes = zip(*rows, strict=True)
    return {
        "observations": np.asarray(obs, np.float32),
        "actions": np.asarray(actions, np.float32),
        "rewards": np.asarray(rewards, np.float32),
        "terminals": np.asarray(terminals, bool),
        "timeouts": np.asarray(timeouts, bool),
        "successes": np.asarray(successes, bool),
    }
