"""`compo train`: offline training of BC, IQL, CP-BC and CP-IQL from the dataset store.

`run_train(cfg)` reads the split, loads the train tasks (the compositional mix reads the
split's expert tasks from the expert dataset), trains for `train.steps` updates on batches of
#tasks × `train.batch_per_task` transitions and writes everything to the run directory, a pure
function of the config (`compo_offline.runs`):

    <paths.runs>/<dataset>/<sampling>[-<element>]/<algo>/seed_<n>[-split_<k>]/
        config.yaml  split.json  meta.json  metrics.csv  checkpoint.pt  policy.pt

Checkpoints hold the networks, optimisers, target networks, the sampler's and torch's RNG states
and the step, so `resume=True` continues bit for bit (on CPU). Ctrl-C (SIGINT) and SIGTERM (what
Slurm sends before a time limit) finish the update in progress, save a checkpoint and stop; a
second signal stops at once, and a resume starts from the last checkpoint saved.
"""

from __future__ import annotations

import json
import math
import platform
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from compo_offline.algos import TensorBatch, build_algorithm
from compo_offline.config import differences, to_yaml
from compo_offline.errors import UserError
from compo_offline.io import FolderLock, atomic_write_text, write_errors_reported
from compo_offline.networks.compositional import shared_routing
from compo_offline.runs import (
    CHECKPOINT,
    CONFIG,
    META,
    METRICS,
    POLICY,
    SPLIT,
    MetricsCSV,
    Policy,
    load_torch,
    resolve_device,
    run_dir,
    save_policy,
    save_torch,
)
from compo_offline.splits import Split, resolve_split
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task
from compo_offline.threads import use_threads

RATE = "updates_per_s"  # the metrics column of the updates per second since the last row


class TrainingError(UserError):
    """A run that cannot start or continue: existing run, changed config, diverged losses."""


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped a run after a whole update; its checkpoint is saved."""

    def __init__(self, signal_name: str, step: int) -> None:
        super().__init__(f"{signal_name}: stopped after update {step}, checkpoint saved")
        self.signal_name = signal_name
        self.step = step


@dataclass(frozen=True)
class TrainResult:
    """Where a run went and how far it got."""

    run_dir: Path
    steps: int
    final_losses: dict[str, float]


# --- split and data -------------------------------------------------------------------------


def missing_data_message(missing: dict[Task, str], total: int, root: str) -> str:
    """One short line for train tasks without data: how many, the first few, where, the fix."""
    datasets = list(dict.fromkeys(missing.values()))
    shown = ", ".join(
        f"{task} ({dataset})" if len(datasets) > 1 else str(task)
        for task, dataset in list(missing.items())[:3]
    )
    collect = " or ".join(f"compo collect --dataset {d}" for d in datasets)
    return (
        f"{len(missing)} of {total} train tasks have no {'/'.join(datasets)} data under "
        f"{Path(root).absolute()} ({shown}{', ...' if len(missing) > 3 else ''}); run `{collect}`, "
        "or extract the published archives there, or set data.root="
    )


# --- the run's files ---------------------------------------------------------------------------


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for package in ("compo-offline", "torch", "numpy", "h5py", "robosuite", "mujoco"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def _comparable(cfg: Any) -> dict[str, Any]:
    """The config as plain data, without the keys a resume may change."""
    plain = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    assert isinstance(plain, dict)
    plain.get("train", {}).pop("steps", None)
    return {str(k): v for k, v in plain.items()}


def _prepare_run_dir(cfg: Any, directory: Path, split: Split, resume: bool) -> None:
    """Refuse to overwrite a run or to resume with another config; write the run files.

    A run without a checkpoint (killed before its first) holds nothing to keep: it starts over.
    """
    saved = directory / CONFIG
    if saved.exists() and (resume or (directory / CHECKPOINT).exists()):
        if not resume:
            state = "a finished" if (directory / POLICY).exists() else "an unfinished"
            raise TrainingError(
                f"{directory} holds {state} run; pass --resume to continue it up to "
                "train.steps, or choose another seed or paths.runs"
            )
        changed = differences(_comparable(OmegaConf.load(saved)), _comparable(cfg))
        if changed:
            raise TrainingError(
                f"cannot resume {directory}: its config differs in {', '.join(changed)} "
                "(only train.steps may change)"
            )
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_text(saved, to_yaml(cfg))
    atomic_write_text(directory / SPLIT, split.to_json())
    meta = {"git_commit": _git_commit(), "versions": _versions()}
    atomic_write_text(directory / META, json.dumps(meta, indent=2) + "\n")


# --- checkpoints ---------------------------------------------------------------------------------


def _save_checkpoint(directory: Path, agent: Any, sampler: Any, step: int) -> None:
    state = {
        "step": step,
        "agent": agent.state_dict(),
        # plain data only: torch.load(weights_only=True) refuses numpy RNG objects
        "sampler_rng": json.dumps(sampler.rng_state()),
        "torch_rng": torch.get_rng_state(),
    }
    save_torch(state, directory / CHECKPOINT)


def _load_checkpoint(directory: Path, agent: Any, sampler: Any, device: torch.device) -> int:
    state = load_torch(directory / CHECKPOINT, device)
    agent.load_state_dict(state["agent"])
    sampler.set_rng_state(json.loads(state["sampler_rng"]))
    torch.set_rng_state(state["torch_rng"].cpu())
    return int(state["step"])


class _Evaluator:
    """`train.eval_every`: a window on the first `train.eval_tasks` train tasks; the pool stays."""

    KEYS = ("eval_return", "eval_success")

    def __init__(self, cfg: Any, tasks: Any, agent: Any, device: torch.device) -> None:
        from compo_offline.envs import VectorEnv

        chosen = list(tasks)[: cfg.train.eval_tasks]
        kwargs = {"horizon": cfg.env.horizon, "reward_shaping": cfg.env.reward_shaping}
        self._pool = VectorEnv(chosen, num_workers=min(2, len(chosen)), env_kwargs=kwargs)
        self._policy = Policy(agent, device)
        self._horizon = cfg.env.horizon
        self._seed = cfg.seed

    def evaluate(self, step: int) -> dict[str, float]:
        """Mean return and success over the tasks, one window each."""
        from compo_offline.envs.vector import single_torch_thread
        from compo_offline.evaluate import rollout_window

        seed = self._seed + step
        with single_torch_thread():
            result = rollout_window(self._policy.act, self._pool, seed=seed, horizon=self._horizon)
        return {
            "eval_return": float(result.returns.mean()),
            "eval_success": float(result.successes.mean()),
        }

    def close(self) -> None:
        """Stop the env workers."""
        self._pool.close()


# --- training ------------------------------------------------------------------------------------


class _StopRequest:
    """The signal that asked the run to stop, if any (set by the handler, read between updates)."""

    def __init__(self) -> None:
        self.signal_name: str | None = None


@contextmanager
def _stop_between_updates() -> Iterator[_StopRequest]:
    """Turn SIGINT and SIGTERM into a request the loop honours after a whole update.

    An interrupt landing inside an update would leave the sampler, optimisers and networks at
    different steps, and a checkpoint of that state could not resume bit for bit. The first
    signal restores the previous handlers, so a second one stops at once (without a checkpoint).
    Outside the main thread signals cannot be caught; there the defaults stay.
    """
    request = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    caught = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.getsignal(sig) for sig in caught}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    def handler(signum: int, _frame: Any) -> None:
        request.signal_name = signal.Signals(signum).name
        restore()

    for sig in caught:
        signal.signal(sig, handler)
    try:
        yield request
    finally:
        restore()


def _check_batch_memory(batch_size: int, opts: Any) -> None:
    """Refuse a batch that cannot fit in memory: the sampler's arrays plus their tensors."""
    from compo_offline.data.replay import available_memory

    observation = OBS_DIM * np.dtype(opts.obs_dtype).itemsize
    row = 2 * observation + 4 * (2 * OBS_DIM + ACTION_DIM + 3)
    needed, available = 2 * batch_size * row, available_memory()
    if available is not None and needed > available:
        raise TrainingError(
            f"train.batch_per_task={opts.batch_per_task}: a batch of {batch_size:,} rows needs "
            f"about {needed / 2**30:.1f} GiB of memory, {available / 2**30:.1f} GiB is available; "
            "lower train.batch_per_task"
        )


def update_step(agent: Any, batches: Any, autocast: Any = None) -> dict[str, float]:
    """One step as `compo train` runs it: a batch from `batches` (a `TensorSampler`), then the
    update, inside `autocast` when given; every compositional network of the update routes the
    batch's tasks once."""
    batch = TensorBatch(**batches.sample())
    with autocast or nullcontext(), shared_routing(batch.observations, batch.next_observations):
        return agent.update(batch)


def run_train(cfg: Any, *, resume: bool = False, progress: bool = True) -> TrainResult:
    """Train the configured agent; see the module docstring for what the run directory holds."""
    from compo_offline.data import find_task_file

    split = resolve_split(cfg)
    directory = run_dir(cfg)
    # Any split with an `expert` list is the compositional mix, a published file included.
    expert = list(split.expert or ())
    expert_dataset = (cfg.sampling.expert_dataset or "expert") if expert else cfg.dataset.name
    missing: dict[Task, str] = {}
    for task in split.train:
        dataset = expert_dataset if task in expert else cfg.dataset.name
        try:
            find_task_file(cfg.data.root, dataset, task)
        except UserError:
            missing[task] = dataset
    if missing:
        raise TrainingError(missing_data_message(missing, len(split.train), cfg.data.root))
    if resume and not (directory / CHECKPOINT).exists() and not (directory / CONFIG).exists():
        raise TrainingError(f"nothing to resume: {directory} holds no run; train without --resume")
    device = resolve_device(cfg.device)
    # one process trains a run at a time; a full disk is one line
    with FolderLock(directory, "run directory"), write_errors_reported(directory):
        return _train(cfg, split, directory, device, expert, expert_dataset, resume, progress)


def _train(
    cfg: Any,
    split: Split,
    directory: Path,
    device: torch.device,
    expert: list[Task],
    expert_dataset: str,
    resume: bool,
    progress: bool,
) -> TrainResult:
    from tqdm import tqdm

    from compo_offline.data import Sampler, TensorSampler, load_tasks

    opts = cfg.train
    resume = resume and (directory / CHECKPOINT).exists()  # killed before its first: start over
    _check_batch_memory(len(split.train) * opts.batch_per_task, opts)
    _prepare_run_dir(cfg, directory, split, resume)
    use_threads(opts.threads)
    replay = load_tasks(
        cfg.data.root,
        cfg.dataset.name,
        split.train,
        expert_tasks=expert,
        expert_dataset=expert_dataset,
        obs_dtype=opts.obs_dtype,
        cache_dir=opts.cache_dir,
        progress=progress,
    )
    if replay.observations.shape[1] != OBS_DIM:
        raise TrainingError(
            f"observations have {replay.observations.shape[1]} dims; training needs {OBS_DIM}"
        )
    batch_size = len(replay.tasks) * opts.batch_per_task
    sampler = Sampler(replay, batch_size=batch_size, balanced=opts.balanced, seed=cfg.seed)
    batches = TensorSampler(sampler, device)
    torch.manual_seed(cfg.seed)
    agent = build_algorithm(cfg, OBS_DIM, ACTION_DIM, device, compile_networks=opts.compile)
    step = _load_checkpoint(directory, agent, sampler, device) if resume else 0
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if opts.bf16 else nullcontext()

    evaluator = _Evaluator(cfg, split.train, agent, device) if opts.eval_every else None
    metrics: MetricsCSV | None = None
    losses: dict[str, float] = {}
    bar = tqdm(total=opts.steps, initial=step, disable=not progress, unit="upd", dynamic_ncols=True)
    window_start, window_steps = time.perf_counter(), 0
    # A KeyboardInterrupt inside an update (a second Ctrl-C) saves nothing: its state is torn.
    with _stop_between_updates() as stop:
        try:
            while step < opts.steps:
                losses = update_step(agent, batches, autocast)
                bad = {k: v for k, v in losses.items() if not math.isfinite(v)}
                if bad:
                    raise TrainingError(
                        f"training diverged at step {step + 1}: "
                        + ", ".join(f"{k} = {v}" for k, v in bad.items())
                        + f"; the last good checkpoint is kept in {directory / CHECKPOINT}"
                    )
                step += 1
                window_steps += 1
                bar.update(1)
                if metrics is None:
                    columns = ["step", *losses, *(_Evaluator.KEYS if evaluator else ()), RATE]
                    kept = step - 1 if resume else None
                    metrics = MetricsCSV(directory / METRICS, columns, keep_through=kept)
                if evaluator is not None and step % opts.eval_every == 0:
                    losses = {**losses, **evaluator.evaluate(step)}
                if step % opts.log_every == 0 or step == opts.steps:
                    rate = window_steps / max(time.perf_counter() - window_start, 1e-9)
                    cells = {k: f"{v:.6g}" for k, v in losses.items()}
                    metrics.append({"step": step, **cells, RATE: f"{rate:.2f}"})
                    bar.set_postfix(
                        {**{k: f"{v:.4g}" for k, v in losses.items()}, "upd/s": f"{rate:.1f}"}
                    )
                    window_start, window_steps = time.perf_counter(), 0
                if stop.signal_name and step < opts.steps:
                    _save_checkpoint(directory, agent, sampler, step)
                    raise TrainingInterrupted(stop.signal_name, step)
                if step % opts.checkpoint_every == 0:
                    _save_checkpoint(directory, agent, sampler, step)
        finally:
            bar.close()
            if evaluator is not None:
                evaluator.close()
    _save_checkpoint(directory, agent, sampler, step)
    save_policy(directory, cfg, agent)
    return TrainResult(directory, step, losses)
