"""The multi-task PPO run behind the expert, medium and medium-replay datasets.

One run trains one agent on a task set, in `<paths.runs>/behaviour/ppo/<task-set label>/seed_<n>/`:

    config.yaml    behaviour, env, seed and task settings (a resume must match; steps may grow)
    checkpoint.pt  agent and per-task progress after the last finished epoch
    progress.json  per task: success, the epoch at which it first reached each target, its best;
                   the world size of the last launch
    snapshots/epoch_<k>.pt   the actor that collected epoch k, kept while a task points to it
    replay/        per task, every transition until it first reached the medium target, in the
                   store's format (`replay/medium-replay-subsampled/<Task>/data.hdf5`)
    metrics.csv    one row per epoch
    task_metrics.csv  one row per epoch and task: its episodes, mean return and success

A task's success is its rate over the last `success_window` finished training episodes, i.e. of
the stochastic policy that collection runs too; a target counts as reached once that window is
full and its rate is at least the target. The snapshot of a target is the newest policy of that
window. A resume restarts the episodes in progress at the checkpoint, so replay rows recorded
after it are dropped and never stored twice.

Over several ranks (`distributed.py`) each rank steps its share of the tasks and writes their
replays; rank 0 writes everything else. The exploration noise and env seeds of a task depend on
the task alone, so a run may resume with another world size.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import pickle
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from compo_offline.behaviour.distributed import Ranks, ranks_of_launch
from compo_offline.behaviour.ppo import (
    Epoch,
    MultiTaskPPO,
    build_actor,
    fixed_log_std,
    steps_per_task,
    train_epochs,
)
from compo_offline.behaviour.recording import Episode, Recorder, check_free_disk
from compo_offline.config import differences
from compo_offline.data import DatasetWriter
from compo_offline.data.layout import task_dir
from compo_offline.errors import UserError
from compo_offline.io import FolderLock, atomic_write_text
from compo_offline.networks.heads import FixedStdGaussian
from compo_offline.runs import MetricsCSV, ppo_run_dir, resolve_device
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task, task_set_label
from compo_offline.threads import use_threads

CONFIG: Final = "config.yaml"
CHECKPOINT: Final = "checkpoint.pt"
PROGRESS: Final = "progress.json"
SNAPSHOTS: Final = "snapshots"
REPLAY: Final = "replay"
METRICS: Final = "metrics.csv"
TASK_METRICS: Final = "task_metrics.csv"
REPLAY_DATASET: Final = "medium-replay"
REPLAY_TARGET: Final = "medium"  # the replay of a task ends when it first reaches this target
ACTIONS: Final = "sampled from the Gaussian policy (fixed std), clipped to [-1, 1] as executed"
METRIC_KEYS: Final = (
    "epoch", "steps", "seconds", "mean_return", "success", "approx_kl", "pi_iters", "loss_pi",
    "loss_v", "reached", "rollout_s", "update_s",
)  # fmt: skip
TASK_METRIC_KEYS: Final = ("epoch", "steps", "task", "episodes", "mean_return", "success")


class BehaviourRunError(UserError):
    """A PPO run that cannot be used: changed config, missing tasks, not a run directory."""


@dataclass(frozen=True)
class Snapshot:
    """The policy a task's dataset is collected from, and how well it did in training."""

    path: Path
    epoch: int
    success: float
    threshold_reached: bool | None  # None: a snapshot file given directly, success not measured


def load_snapshot(path: Path, device: torch.device | str = "cpu") -> FixedStdGaussian:
    """The policy saved in a snapshot file: its actor under the run's fixed log-std."""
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
    return FixedStdGaussian(actor, fixed_log_std(cfg, ACTION_DIM)).to(device)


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
        self.envs_per_task = int(self.behaviour.envs_per_task)
        per_task = steps_per_task(self.behaviour, len(tasks), self.horizon)
        self.steps_per_env = -(-per_task // self.envs_per_task)
        self.per_task = self.steps_per_env * self.envs_per_task  # each task's rows per epoch
        self.epochs = max(1, self.behaviour.steps // (self.per_task * len(tasks)))
        self.targets = dict(sorted(self.behaviour.success_targets.items(), key=lambda kv: kv[1]))
        self.record = bool(self.behaviour.record_replay) and REPLAY_TARGET in self.targets
        self.state = {t.name: _TaskState() for t in tasks}
        self.epochs_done, self.steps, self.finished = 0, 0, False
        self.world_size = 1
        self._epoch_returns: dict[str, tuple[int, float]] = {}  # episodes, mean return
        self._metrics: list[MetricsCSV] = []  # metrics.csv and task_metrics.csv (rank 0)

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

    def _check_config(self) -> None:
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
            "world_size": self.world_size,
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

    def _repair_replays(self, tasks: list[Task]) -> None:
        """Back to the checkpoint: drop rows recorded after it, finish replays it had closed."""
        for task in tasks:
            replay = self.state[task.name].replay
            if replay_file(self.dir, task).exists() or not (replay["rows"] or replay["closed"]):
                continue
            with self._writer(task) as writer:
                writer.truncate(replay["rows"], replay["episodes"])
                if replay["closed"] and replay["episodes"]:
                    writer.finish()

    def _write_replay(self, task: Task, episodes: list[Episode]) -> None:
        replay = self.state[task.name].replay
        if not episodes or replay["closed"]:
            return
        with self._writer(task) as writer:
            for arrays in episodes:
                writer.add_episode(**arrays)
            replay["rows"], replay["episodes"] = writer.rows, writer.episodes

    def _finish_replay(self, task: Task) -> None:
        if self.state[task.name].replay["episodes"]:
            with self._writer(task) as writer:
                writer.finish()

    # --- training --------------------------------------------------------------------------

    def all_reached(self) -> bool:
        """Every task reached every target."""
        return all(len(s.targets) == len(self.targets) for s in self.state.values())

    def _complete(self) -> bool:
        stop_early = bool(self.behaviour.stop_when_reached) and self.all_reached()
        return self.epochs_done >= self.epochs or stop_early

    def train(self, *, progress: bool = True) -> Path:
        """Train until `behaviour.steps` or every target (resuming a checkpoint); the run dir.

        Under torchrun or srun every rank calls this with the same config.
        """
        device = resolve_device(self.cfg.device)
        with ranks_of_launch(device) as ranks, contextlib.ExitStack() as lock:
            error: UserError | None = None
            if ranks.is_main:  # one launch trains a run at a time
                try:
                    lock.enter_context(FolderLock(self.dir, "PPO run directory"))
                    self._check_config()
                except UserError as err:
                    error = err
            message = ranks.from_main(None if error is None else str(error))
            if error is not None:
                raise error
            if message is not None:  # the other ranks stop with rank 0's reason
                raise BehaviourRunError(message)
            self._train(ranks, progress and ranks.is_main)
        return self.dir

    def _train(self, ranks: Ranks, progress: bool) -> None:
        from tqdm import tqdm

        from compo_offline.envs import VectorEnv

        use_threads(self.behaviour.threads)  # the env workers wait while the update runs
        agent = MultiTaskPPO(
            self.behaviour, self.behaviour.network, OBS_DIM, ACTION_DIM, ranks.device, self.seed
        )
        self._load(agent)
        ranks.check_same({"actor": agent.actor, "critic": agent.critic}, "at the start")
        self.world_size = ranks.world_size
        if self.finished and self._complete():
            return
        index = {t.name: i for i, t in enumerate(self.tasks)}
        if ranks.world_size > len(self.tasks):
            raise BehaviourRunError(
                f"{ranks.world_size} ranks for {len(self.tasks)} tasks: each rank needs a task; "
                f"launch at most {len(self.tasks)}"
            )
        mine = ranks.share(self.tasks)
        self._repair_replays(mine)
        n = len(self.tasks)
        if ranks.is_main:
            if self.record:
                check_free_disk(self.dir, (self.epochs - self.epochs_done) * self.per_task * n)
            # rows of epochs after the checkpoint are dropped: the resumed run redoes them
            kept = self.epochs_done - 1
            self._metrics = [
                MetricsCSV(self.dir / name, keys, keep_through=kept)
                for name, keys in ((METRICS, METRIC_KEYS), (TASK_METRICS, TASK_METRIC_KEYS))
            ]
        k = self.envs_per_task
        pending: list[list[Episode]] = [[] for _ in mine]  # finished episodes of this epoch
        recorders = [Recorder(pending[i].append) for i in range(len(mine)) for _ in range(k)]
        collecting = copy.deepcopy(agent.actor.state_dict())  # the actor of the coming epoch
        bar = tqdm(
            total=self.epochs * self.per_task * n,
            initial=self.steps,
            desc=f"ppo {task_set_label(self.tasks)}",
            unit="step",
            disable=not progress,
            dynamic_ncols=True,
        )
        with VectorEnv(
            [task for task in mine for _ in range(k)],
            num_workers=max(1, min(int(self.cfg.workers), len(mine) * k)),
            env_kwargs={"horizon": self.horizon, "reward_shaping": self.cfg.env.reward_shaping},
        ) as pool:
            epochs = train_epochs(
                pool,
                agent,
                self.steps_per_env,
                task_ids=[index[task.name] for task in mine for _ in range(k)],
                seed=self.seed,
                first_epoch=self.epochs_done,
                recorders=recorders,
                ranks=ranks,
            )
            for epoch in epochs:
                done = self._end_epoch(ranks, agent, epoch, mine, pending, collecting)
                collecting = copy.deepcopy(agent.actor.state_dict())
                bar.update(self.per_task * n)
                line = self._summary()
                bar.set_postfix_str(line, refresh=False)
                if progress:
                    bar.write(f"epoch {epoch.index + 1}/{self.epochs} {line}", file=sys.stderr)
                if done:
                    break
        bar.close()

    def _end_epoch(
        self,
        ranks: Ranks,
        agent: MultiTaskPPO,
        result: Epoch,
        mine: list[Task],
        pending: list[list[Episode]],
        collecting: dict[str, Any],
    ) -> bool:
        """Replays, success windows, targets, snapshot and checkpoint of a finished epoch."""
        epoch, window = result.index, int(self.behaviour.success_window)
        reports = {}
        for task, episodes in zip(mine, pending, strict=True):
            if self.record:
                self._write_replay(task, episodes)
            outcomes = [(float(e["rewards"].sum()), bool(e["successes"].any())) for e in episodes]
            reports[task.name] = {"outcomes": outcomes, "replay": self.state[task.name].replay}
            episodes.clear()
        merged = {name: r for part in ranks.gather(reports) for name, r in part.items()}
        closing, snapshot_used = [], False
        for task in self.tasks:
            state, report = self.state[task.name], merged[task.name]
            state.replay = report["replay"]
            outcomes = report["outcomes"]
            state.episodes += len(outcomes)
            state.outcomes = [*state.outcomes, *(ok for _, ok in outcomes)][-window:]
            mean = float(np.mean([r for r, _ in outcomes])) if outcomes else math.nan
            self._epoch_returns[task.name] = (len(outcomes), mean)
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
        self.epochs_done, self.steps = epoch + 1, self.steps + self.per_task * len(self.tasks)
        done = self._complete()
        if done:
            for name, s in self.state.items():
                if not s.replay["closed"]:
                    s.replay["closed"] = True
                    closing.append(name)
            self.finished = True
        if ranks.is_main:
            if snapshot_used:
                self._save_snapshot(epoch, collecting)
            self._save(agent)
            self._drop_unused_snapshots()
            self._append_metrics(result)
        ranks.barrier()  # a replay is finished only once the checkpoint has it closed
        for task in mine:
            if task.name in closing:
                self._finish_replay(task)
        return done

    def _summary(self) -> str:
        """Per task: windowed success and this epoch's mean return; targets reached."""
        names = _short_names(self.tasks)
        parts = []
        for task in self.tasks:
            state = self.state[task.name]
            success = f"{state.success():.0%}" if state.outcomes else "-"
            parts.append(f"{names[task.name]} {success} {self._epoch_returns[task.name][1]:.1f}")
        reached = sum(len(s.targets) == len(self.targets) for s in self.state.values())
        shown = parts if len(parts) <= 8 else [*parts[:8], f"... {len(parts) - 8} more"]
        return f"steps {self.steps} reached {reached}/{len(self.tasks)} | " + ", ".join(shown)

    def _append_metrics(self, result: Epoch) -> None:
        returns = [r for c, r in self._epoch_returns.values() if c]
        successes = [s.success() for s in self.state.values() if s.outcomes]
        reached = sum(len(s.targets) == len(self.targets) for s in self.state.values())
        losses = result.losses
        row = {
            "epoch": result.index,
            "steps": self.steps,
            "seconds": f"{result.rollout_s + result.update_s:.3f}",
            "mean_return": f"{np.mean(returns):.4f}" if returns else "nan",
            "success": f"{np.mean(successes):.4f}" if successes else "nan",
            "approx_kl": f"{losses['approx_kl']:.6f}",
            "pi_iters": int(losses["pi_iters"]),
            "loss_pi": f"{losses['loss_pi']:.6g}",
            "loss_v": f"{losses['loss_v']:.6g}",
            "reached": reached,
            "rollout_s": f"{result.rollout_s:.3f}",
            "update_s": f"{result.update_s:.3f}",
        }
        metrics, task_metrics = self._metrics
        metrics.append(row)
        for name, (count, mean) in self._epoch_returns.items():
            task_metrics.append(
                {
                    "epoch": result.index,
                    "steps": self.steps,
                    "task": name,
                    "episodes": count,
                    "mean_return": f"{mean:.4f}",
                    "success": f"{self.state[name].success():.4f}",
                }
            )


def _short_names(tasks: list[Task]) -> dict[str, str]:
    """Each task's name without the elements every task of the set shares."""
    varying = [len({t.elements[a] for t in tasks}) > 1 for a in range(4)]
    if not any(varying):
        return {t.name: t.objective for t in tasks}
    return {
        t.name: "_".join(e for e, v in zip(t.elements, varying, strict=True) if v) for t in tasks
    }
