"""`compo collect`: behaviour agents write offline datasets through the store's writer.

- warmstart: one SAC agent per task runs `transitions_per_task` environment steps, and every
  transition it sees is the dataset (composuite.md §7.2, paper.md).
- expert / medium: one multi-task PPO run over the task set (`behaviour/ppo_run.py`) saves, per
  task, the policy at which it first reached the dataset's success target; that policy's
  stochastic actions collect the task's rows. A task that never reached it is collected from its
  best snapshot, with `threshold_reached: false` in meta.json and a warning.
- medium-replay: the PPO run's transitions of a task until it reached the medium target,
  subsampled by whole trajectories to the budget (`data/subsample.py`).

The last, unfinished episode of a task is cut with a timeout at its final row, so each task holds
exactly the budget. Actions are stored as executed: sampled, clipped to [-1, 1].

A finished task (its data.hdf5 exists) is skipped; an interrupted one starts over (the SAC replay
buffer and the samplers are not checkpointed), so no row of the interrupted attempt is kept or
duplicated. The PPO run itself resumes from its checkpoint and is reused by the other datasets.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np

from compo_offline.behaviour.recording import Recorder, check_free_disk
from compo_offline.datasets import collected_by
from compo_offline.errors import ReportedError, UserError
from compo_offline.io import DiskFull
from compo_offline.procs import describe_exit
from compo_offline.splits import load_task_list, resolve_split
from compo_offline.tasks import Task, all_tasks, parse_tasks

COLLECTORS: Final = collected_by()  # dataset -> behaviour kind (compo_offline.datasets)
PER_TASK: Final = ("warmstart", "scripted")  # datasets whose tasks are collected independently
SCRIPTED_POOL: Final = 16  # tasks stepped together (and writers open at once) by the expert
ACTIONS: Final = "the expert's, plus N(0, noise²) per entry, clipped to [-1, 1] as executed"


class CollectionError(UserError):
    """A collection that cannot start: unknown dataset, tasks, no disk space, no agent."""


class WorkerDied(ReportedError):
    """A collection worker died without a report (killed, out of memory); names its task."""


SPLIT_GROUPS: Final = ("train", "test")  # tasks= a group of the configured split


def resolve_tasks(spec: Any, cfg: Any = None) -> list[Task]:
    """`tasks=`: `all`, a list of task names, a split file (every task it lists), or `train` /
    `test`: those tasks of the split `cfg` names (split=, or sampling × element × split_seed)."""
    if spec == "all":
        return all_tasks()
    if spec in SPLIT_GROUPS:
        if cfg is None:
            raise CollectionError(f"tasks={spec} needs a config naming a split")
        return list(getattr(resolve_split(cfg), spec))
    if isinstance(spec, str):
        if not Path(spec).is_file():
            raise CollectionError(
                f"tasks={spec!r}: not 'all', 'train', 'test', a list [A,B] or a split file"
            )
        split = load_task_list(spec)
        return list(dict.fromkeys([*split.train, *split.test]))
    tasks = parse_tasks(list(spec))
    if not tasks:
        raise CollectionError("tasks=[] names no task")
    repeated = sorted({t.name for t in tasks if tasks.count(t) > 1})
    if repeated:  # as export and training refuse them
        raise CollectionError(f"tasks given more than once: {', '.join(repeated)}")
    return tasks


def shard_tasks(tasks: list[Task], shard: int, shards: int) -> list[Task]:
    """Every `shards`-th task from `shard` on: the share of one job of a per-task sweep."""
    if shards < 1 or not 0 <= shard < shards:
        raise CollectionError(
            f"shard={shard} shards={shards}: need shards >= 1, 0 <= shard < shards"
        )
    return tasks[shard::shards]


def _config_dict(node: Any) -> dict[str, Any]:
    from omegaconf import OmegaConf

    container = OmegaConf.to_container(node, resolve=True)
    assert isinstance(container, dict)
    return {str(k): v for k, v in container.items()}


def _bar(task: Task, budget: int, progress: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=budget, desc=task.name, unit="step", disable=not progress, dynamic_ncols=True)


def _record_task(
    cfg: Any,
    task: Task,
    policy: dict[str, Any],
    config: dict[str, Any],
    drive: Callable[[Any, Recorder], None],
    progress: bool,
) -> Path:
    """Open the env and the task's writer, let `drive(env, recorder)` step it, finish the file."""
    from compo_offline.data import DatasetWriter
    from compo_offline.envs import make

    env = make(task, horizon=cfg.env.horizon, reward_shaping=cfg.env.reward_shaping)
    bar = _bar(task, int(cfg.transitions_per_task), progress)
    with DatasetWriter(
        cfg.data.root, cfg.dataset.name, task, policy=policy, config=config, fresh=True
    ) as writer:
        recorder = Recorder(_adder(writer), bar)
        try:
            drive(env, recorder)
            recorder.finish()
            path = writer.finish()
        except DiskFull:
            writer.discard()  # a task collected again starts over (fresh): nothing to keep
            raise
    bar.close()
    env.close()
    return path


def collect_warmstart_task(cfg: Any, task: Task, seed: int, progress: bool = True) -> Path:
    """Train one SAC agent on `task` and record every transition it sees."""
    from omegaconf import OmegaConf

    from compo_offline.behaviour.sac import train_sac
    from compo_offline.threads import use_threads

    # Batches of 100 are too small to split over threads (BENCHMARKS.md, bench_threads.py).
    use_threads(1 if cfg.behaviour.threads is None else cfg.behaviour.threads)
    sac_cfg = OmegaConf.merge(cfg.behaviour, {"steps": int(cfg.transitions_per_task)})
    policy = {
        "kind": "sac",
        "seed": seed,
        "actions": "sampled (uniform for the first start_steps), clipped to [-1, 1] as executed",
    }

    def drive(env: Any, recorder: Recorder) -> None:
        train_sac(
            env,
            sac_cfg,
            seed=seed,
            on_transition=lambda o, a, r, te, tr, _, info: recorder.record(o, a, r, te, tr, info),
            progress=False,
        )

    return _record_task(cfg, task, policy, _config_dict(sac_cfg), drive, progress)


def collect_snapshot_task(
    cfg: Any, task: Task, seed: int, snapshot: Any, policy: dict[str, Any], progress: bool = True
) -> Path:
    """Roll out a PPO snapshot's stochastic policy on `task` for the budget and write the rows."""
    import torch

    from compo_offline.behaviour.ppo_run import load_snapshot

    torch.set_num_threads(1)  # one observation per step: threads only add overhead
    policy_head = load_snapshot(snapshot.path)
    generator = torch.Generator().manual_seed(seed)

    def drive(env: Any, recorder: Recorder) -> None:
        obs, _ = env.reset(seed=seed)
        for _ in range(int(cfg.transitions_per_task)):
            with torch.no_grad():
                sample, _ = policy_head.sample(torch.from_numpy(obs[None]), generator)
            action = np.clip(sample[0].numpy(), -1.0, 1.0)
            next_obs, reward, terminated, truncated, info = env.step(action)
            recorder.record(obs, action, float(reward), terminated, truncated, info)
            obs = env.reset()[0] if terminated or truncated else next_obs

    return _record_task(cfg, task, policy, _config_dict(cfg.behaviour), drive, progress)


def collect_replay_task(
    cfg: Any, task: Task, seed: int, run: Path, policy: dict[str, Any], progress: bool = True
) -> Path:
    """medium-replay: the PPO run's trajectories of `task`, subsampled to the budget."""
    from compo_offline.behaviour.ppo_run import replay_file
    from compo_offline.data import DatasetWriter
    from compo_offline.data.subsample import episode_bounds, subsample_episodes, write_subsample

    source = replay_file(run, task)
    if not source.exists():
        raise CollectionError(
            f"the PPO run {run} holds no replay of {task.name} (trained with "
            "behaviour.record_replay=false, or not finished); medium-replay needs it"
        )
    bounds = episode_bounds(source)
    lengths = bounds[:, 1] - bounds[:, 0]
    budget = int(cfg.transitions_per_task)
    picks = subsample_episodes(lengths, budget, np.random.default_rng(seed))
    policy = {**policy, "rows_seen": int(lengths.sum()), "subsampled": int(lengths.sum()) > budget}
    with DatasetWriter(
        cfg.data.root, "medium-replay", task, policy=policy,
        config=_config_dict(cfg.behaviour), fresh=True,
    ) as writer:  # fmt: skip
        bar = _bar(task, sum(keep for _, keep in picks), progress)
        write_subsample(source, writer, bounds, picks, bar)
        return writer.finish()


def collect_scripted_tasks(
    cfg: Any, jobs: list[tuple[Task, int]], progress: bool = True
) -> list[Path]:
    """The scripted expert on several tasks at once through one `VectorEnv` (`workers=`).

    Task i's envs are seeded with its own seed, and so is its expert's action noise, so a task's
    rows do not depend on which tasks are collected beside it.
    """
    from tqdm import tqdm

    from compo_offline.behaviour.scripted import ScriptedExpert
    from compo_offline.data import DatasetWriter
    from compo_offline.envs import VectorEnv

    budget, noise = int(cfg.transitions_per_task), float(cfg.behaviour.noise)
    paths: list[Path] = []
    for lo in range(0, len(jobs), SCRIPTED_POOL):
        chunk = jobs[lo : lo + SCRIPTED_POOL]
        tasks = [task for task, _ in chunk]
        experts = [ScriptedExpert([task], noise=noise, seed=seed) for task, seed in chunk]
        bar = tqdm(total=budget * len(chunk), desc=f"scripted {len(chunk)} tasks", unit="step",
                   disable=not progress, dynamic_ncols=True)  # fmt: skip
        workers = max(1, min(int(cfg.workers), len(chunk)))
        with contextlib.ExitStack() as stack:
            writers = [
                stack.enter_context(DatasetWriter(
                    cfg.data.root, cfg.dataset.name, task, fresh=True,
                    config=_config_dict(cfg.behaviour),
                    policy={"kind": "scripted", "noise": noise, "seed": seed, "actions": ACTIONS},
                ))
                for task, seed in chunk
            ]  # fmt: skip
            recorders = [Recorder(_adder(writer)) for writer in writers]
            env_kwargs = {"horizon": cfg.env.horizon, "reward_shaping": cfg.env.reward_shaping}
            pool = stack.enter_context(VectorEnv(tasks, num_workers=workers, env_kwargs=env_kwargs))
            try:
                obs, _ = pool.reset(seed=[seed for _, seed in chunk])
                for _ in range(budget):
                    actions = np.concatenate([e.act(obs[i : i + 1]) for i, e in enumerate(experts)])
                    next_obs, rewards, terminated, truncated, infos = pool.step(actions)
                    for i, recorder in enumerate(recorders):
                        info = infos[i].get("final_info", infos[i])
                        recorder.record(obs[i], actions[i], float(rewards[i]), bool(terminated[i]),
                                        bool(truncated[i]), info)  # fmt: skip
                    obs = next_obs
                    bar.update(len(chunk))
                    if terminated.any() or truncated.any():
                        episodes = sum(r.episodes for r in recorders)
                        successes = sum(r.successes for r in recorders)
                        bar.set_postfix(episodes=episodes, success=f"{successes / episodes:.0%}")
                for recorder, writer in zip(recorders, writers, strict=True):
                    recorder.finish()
                    paths.append(writer.finish())
            except DiskFull:  # as `_record_task`: these tasks start over, keep no partial rows
                for writer in writers:
                    if not writer.path.exists():
                        writer.discard()
                raise
        bar.close()
    return paths


def _adder(writer: Any) -> Callable[[dict[str, np.ndarray]], None]:
    """A recorder's `on_episode` that adds the episode to `writer`."""
    return lambda episode: writer.add_episode(**episode)


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def _ppo_source(cfg: Any, tasks: list[Task], progress: bool) -> Path:
    """The PPO run directory (trained or resumed here unless given) or a snapshot file."""
    from compo_offline.behaviour.ppo_run import PROGRESS, PPORun, load_snapshot

    given = cfg.behaviour.checkpoint
    if given is None:
        return PPORun(cfg, tasks).train(progress=progress)
    path = Path(given)
    if path.is_dir() and (path / PROGRESS).is_file():
        return path
    if path.is_file() and path.suffix == ".pt":
        load_snapshot(path)  # a file that is not a snapshot fails here, before any worker starts
        return path
    raise CollectionError(
        f"behaviour.checkpoint={given}: not a PPO run directory (with {PROGRESS}) "
        "or a snapshot file (snapshots/epoch_<k>.pt)"
    )


def _ppo_jobs(
    cfg: Any, jobs: list[tuple[Task, int]], source: Path
) -> list[tuple[Callable[..., Path], tuple[Any, ...]]]:
    """(function, args) per task for expert, medium or medium-replay from a PPO source."""
    from compo_offline.behaviour.ppo_run import (
        ACTIONS,
        REPLAY_TARGET,
        Snapshot,
        choose_snapshot,
        replay_state,
    )

    dataset = cfg.dataset.name
    targets = cfg.behaviour.success_targets
    target_name = REPLAY_TARGET if dataset == "medium-replay" else dataset
    if target_name not in targets:
        raise CollectionError(
            f"behaviour.success_targets has no {target_name!r} target; has {', '.join(targets)}"
        )
    target = float(targets[target_name])
    out: list[tuple[Callable[..., Path], tuple[Any, ...]]] = []
    for task, seed in jobs:
        policy: dict[str, Any] = {"kind": "ppo", "seed": seed, "target_success": target}
        if dataset == "medium-replay":
            if source.is_file():
                raise CollectionError("medium-replay needs a PPO run directory, not a snapshot")
            state = replay_state(source, task)
            reached = state["reached"]
            policy |= {
                "run": str(source),
                "threshold_reached": reached is not None,
                "success": None if reached is None else reached["success"],
                "actions": ACTIONS,
            }
            if reached is None:
                _warn(
                    f"{task.name} never reached {target:.0%} success in the PPO run; its "
                    "medium-replay holds the whole run (threshold_reached: false)"
                )
            out.append((collect_replay_task, (cfg, task, seed, source, policy)))
            continue
        if source.is_file():
            snapshot = Snapshot(source, -1, float("nan"), None)
            _warn(f"{task.name}: the success of {source} is not measured (threshold_reached: null)")
        else:
            snapshot = choose_snapshot(source, task, dataset)
            if not snapshot.threshold_reached:
                _warn(
                    f"{task.name} never reached {dataset} success {target:.0%} "
                    f"(best {snapshot.success:.0%} at epoch {snapshot.epoch}); collected from "
                    "its best snapshot (threshold_reached: false)"
                )
        policy |= {
            "snapshot": str(snapshot.path),
            "epoch": snapshot.epoch,
            "threshold_reached": snapshot.threshold_reached,
            "success": None if np.isnan(snapshot.success) else snapshot.success,
            "actions": ACTIONS,
        }
        out.append((collect_snapshot_task, (cfg, task, seed, snapshot, policy)))
    return out


def run_collect(cfg: Any, *, progress: bool = True) -> list[Path]:
    """Collect `cfg.dataset` for `cfg.tasks`; returns every task's data file (new or existing)."""
    from compo_offline.data import task_dir

    dataset = cfg.dataset.name
    if dataset not in COLLECTORS:
        raise CollectionError(
            f"dataset={dataset} has no behaviour agent here; collectable: {', '.join(COLLECTORS)}"
        )
    if cfg.behaviour.kind != COLLECTORS[dataset]:
        raise CollectionError(f"dataset={dataset} is collected by behaviour={COLLECTORS[dataset]}")
    if dataset == "warmstart" and cfg.behaviour.checkpoint is not None:
        raise CollectionError(
            "behaviour.checkpoint is not supported for warmstart: SAC data is its own training"
        )
    tasks = shard_tasks(resolve_tasks(cfg.tasks, cfg), int(cfg.shard), int(cfg.shards))
    if cfg.shards > 1 and dataset not in PER_TASK and cfg.behaviour.checkpoint is None:
        raise CollectionError(
            f"shards={cfg.shards} for dataset={dataset} needs behaviour.checkpoint=<PPO run>: "
            "the multi-task PPO run trains as one job; shard the collection from it"
        )
    root = Path(cfg.data.root)
    files = {t: task_dir(root, cfg.dataset.folder, t) / "data.hdf5" for t in tasks}
    todo = [t for t in tasks if not files[t].exists()]
    if not todo:
        return [files[t] for t in tasks]
    check_free_disk(root, len(todo) * int(cfg.transitions_per_task))
    seed = 0 if cfg.seed is None else int(cfg.seed)
    index = {t: i for i, t in enumerate(all_tasks())}
    # a task's seed depends on the task, not on which other tasks are collected with it
    seeded = [(task, seed + 10_000 * index[task]) for task in todo]
    if dataset == "scripted":
        collect_scripted_tasks(cfg, seeded, progress)
        return [files[t] for t in tasks]
    if dataset == "warmstart":
        jobs = [(collect_warmstart_task, (cfg, task, s)) for task, s in seeded]
    else:
        from compo_offline.behaviour.distributed import launch_from_env

        source = _ppo_source(cfg, tasks, progress)
        launch = launch_from_env()
        if launch is not None:  # the ranks that trained the run collect a share of tasks each
            tasks = tasks[launch.rank :: launch.world_size]
            seeded = [(task, s) for task, s in seeded if task in tasks]
        jobs = _ppo_jobs(cfg, seeded, source)
    in_process = cfg.workers <= 1 or len(jobs) <= 1 or dataset == "medium-replay"
    if in_process:
        for function, args in jobs:
            function(*args, progress=progress)
    else:
        _collect_in_processes(cfg.workers, jobs, progress)
    return [files[t] for t in tasks]


def _collect_in_processes(
    workers: int, jobs: list[tuple[Callable[..., Path], tuple[Any, ...]]], progress: bool
) -> None:
    """One process per task, `workers=` at a time; a bar over the tasks.

    Each job's process is its own, so a death names its task and signal. After a failure no
    new task starts and the running ones finish (stopping them would waste their work); then
    the first failure is raised. Ctrl-C reaches only this process (the jobs ignore it), which
    stops them.
    """
    import multiprocessing as mp
    import os
    from multiprocessing.connection import wait

    from tqdm import tqdm

    context = mp.get_context("spawn")  # MuJoCo is not fork-safe
    pending = list(jobs)
    running: dict[Any, tuple[Any, Any, Task]] = {}  # sentinel -> (process, pipe, task)
    failure: BaseException | None = None
    bar = tqdm(total=len(jobs), unit="task", disable=not progress)
    try:
        while pending or running:
            while pending and failure is None and len(running) < workers:
                function, args = pending.pop(0)
                receiver, sender = context.Pipe(duplex=False)
                process = context.Process(
                    target=_run_job, args=(sender, os.getpid(), function, args), daemon=True
                )
                process.start()
                sender.close()
                running[process.sentinel] = (process, receiver, args[1])
            if not running:
                break
            for sentinel in wait(list(running)):
                process, receiver, task = running.pop(sentinel)
                try:
                    outcome = receiver.recv()
                except EOFError:  # no report: the process died
                    outcome = _DIED
                process.join()
                receiver.close()
                if outcome is _DIED:
                    outcome = WorkerDied(
                        f"the worker collecting {task} (pid {process.pid}) died: "
                        f"{describe_exit(process.exitcode)}; its task restarts on the next run"
                    )
                if isinstance(outcome, BaseException) and failure is None:
                    failure = outcome
                bar.update(1)
    finally:
        bar.close()
        for process, _, _ in running.values():  # interrupted: stop the others
            process.terminate()
            process.join()
    if failure is not None:
        raise failure


_DIED: Final = "died"  # a job process that ended without a report


def _run_job(
    sender: Any, parent: int, function: Callable[..., Path], args: tuple[Any, ...]
) -> None:
    """A job process: run one task's collection, report None or the exception to the parent."""
    import signal
    import traceback

    from compo_offline.procs import exit_with_parent

    exit_with_parent(parent)
    # Ctrl-C reaches the whole process group; the parent decides when its jobs stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        function(*args, progress=False)
        outcome: BaseException | None = None
    except UserError as err:  # the parent raises it: one line
        outcome = err if _round_trips(err) else UserError(str(err))
    except Exception:
        outcome = RuntimeError(
            f"collecting {args[1]} raised in its worker:\n{traceback.format_exc()}"
        )
    sender.send(outcome)


def _round_trips(err: BaseException) -> bool:
    """Whether an exception survives pickling (one whose __init__ takes other arguments not)."""
    import pickle

    try:
        pickle.loads(pickle.dumps(err))
    except Exception:
        return False
    return True
