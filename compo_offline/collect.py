"""`compo collect`: behaviour agents write offline datasets through the store's writer.

warmstart: one SAC agent per task runs `transitions_per_task` environment steps, and every
transition it sees is the dataset (composuite.md §7.2, paper.md). The last, unfinished episode is
cut with a timeout at its final row, so each task holds exactly the budget. Actions are stored as
executed: sampled (uniformly during SAC's first `start_steps`), clipped to [-1, 1].

A finished task (its data.hdf5 exists) is skipped; an interrupted one starts over, since SAC's
replay buffer is not checkpointed, so no transition of the interrupted run is kept or duplicated.
The datasets of the PPO agent (expert, medium, medium-replay) are not built yet.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from compo_offline.errors import UserError
from compo_offline.splits import load_task_list
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task, all_tasks, parse_tasks

BYTES_PER_ROW: Final = 400  # ~0.4 GB per 1M rows while writing (raw parts + the assembled file)
COLLECTORS: Final = {"warmstart": "sac"}


class CollectionError(UserError):
    """A collection that cannot start: unknown dataset, tasks, no disk space."""


_KEYS: Final = ("observations", "actions", "rewards", "terminals", "timeouts", "successes")


@dataclass
class _Episode:
    """The rows of the episode being recorded."""

    rows: dict[str, list[Any]] = field(default_factory=lambda: {k: [] for k in _KEYS})

    def add(self, *row: Any) -> None:
        """Append one row: observation, action, reward, terminal, timeout, success."""
        for key, value in zip(_KEYS, row, strict=True):
            self.rows[key].append(value)

    def clear(self) -> None:
        """Start the next episode."""
        self.rows = {k: [] for k in _KEYS}

    def __len__(self) -> int:
        return len(self.rows["rewards"])

    def arrays(self, cut: bool = False) -> dict[str, np.ndarray]:
        """The episode as arrays; `cut` marks its last row as a timeout (budget reached)."""
        out = {
            "observations": np.asarray(self.rows["observations"], np.float32).reshape(-1, OBS_DIM),
            "actions": np.asarray(self.rows["actions"], np.float32).reshape(-1, ACTION_DIM),
            "rewards": np.asarray(self.rows["rewards"], np.float32),
            "terminals": np.asarray(self.rows["terminals"], bool),
            "timeouts": np.asarray(self.rows["timeouts"], bool),
            "successes": np.asarray(self.rows["successes"], bool),
        }
        if cut:
            out["timeouts"][-1] = True
        return out


def resolve_tasks(spec: Any) -> list[Task]:
    """`tasks=`: `all`, a list of task names, or a split file (every task it lists)."""
    if spec == "all":
        return all_tasks()
    if isinstance(spec, str):
        if not Path(spec).is_file():
            raise CollectionError(f"tasks={spec!r}: not 'all', a list [A,B] or a split file")
        split = load_task_list(spec)
        return list(dict.fromkeys([*split.train, *split.test]))
    tasks = parse_tasks(list(spec))
    if not tasks:
        raise CollectionError("tasks=[] names no task")
    return list(dict.fromkeys(tasks))


def check_free_disk(root: Path, rows: int) -> None:
    """Stop before writing when the projected size (~0.4 GB per 1M rows) does not fit."""
    root.mkdir(parents=True, exist_ok=True)
    needed, free = rows * BYTES_PER_ROW, shutil.disk_usage(root).free
    if needed > free:
        raise CollectionError(
            f"not enough free disk under {root}: {rows:,} rows need about {needed / 1e9:.1f} GB, "
            f"{free / 1e9:.1f} GB is free"
        )


def collect_warmstart_task(cfg: Any, task: Task, seed: int, progress: bool = True) -> Path:
    """Train one SAC agent on `task` and record every transition it sees."""
    from omegaconf import OmegaConf
    from tqdm import tqdm

    from compo_offline.behaviour.sac import train_sac
    from compo_offline.data import DatasetWriter
    from compo_offline.envs import make

    budget = int(cfg.transitions_per_task)
    sac_cfg = OmegaConf.merge(cfg.behaviour, {"steps": budget})
    policy = {
        "kind": "sac",
        "seed": seed,
        "actions": "sampled (uniform for the first start_steps), clipped to [-1, 1] as executed",
    }
    container = OmegaConf.to_container(sac_cfg, resolve=True)
    assert isinstance(container, dict)
    config = {str(k): v for k, v in container.items()}
    env = make(task, horizon=cfg.env.horizon)
    episode = _Episode()
    bar = tqdm(total=budget, desc=task.name, unit="step", disable=not progress, dynamic_ncols=True)
    stats = {"episodes": 0, "successes": 0}
    with DatasetWriter(
        cfg.data.root, "warmstart", task, policy=policy, config=config, fresh=True
    ) as writer:

        def record(
            obs: np.ndarray,
            action: np.ndarray,
            reward: float,
            terminated: bool,
            truncated: bool,
            next_obs: np.ndarray,
            info: dict[str, Any],
        ) -> None:
            timeout = truncated and not terminated  # the published convention
            success = bool(info.get("success", False))
            episode.add(obs, np.clip(action, -1.0, 1.0), reward, terminated, timeout, success)
            bar.update(1)
            if terminated or truncated:
                arrays = episode.arrays()
                writer.add_episode(**arrays)
                stats["episodes"] += 1
                stats["successes"] += int(arrays["successes"].any())
                rate = stats["successes"] / stats["episodes"]
                bar.set_postfix(episodes=stats["episodes"], success=f"{rate:.0%}")
                episode.clear()

        train_sac(env, sac_cfg, seed=seed, on_transition=record, progress=False)
        if len(episode):
            writer.add_episode(**episode.arrays(cut=True))
        path = writer.finish()
    bar.close()
    env.close()
    return path


def run_collect(cfg: Any, *, progress: bool = True) -> list[Path]:
    """Collect `cfg.dataset` for `cfg.tasks`; returns every task's data file (new or existing)."""
    from compo_offline.data import task_dir

    dataset = cfg.dataset.name
    if dataset not in COLLECTORS:
        raise CollectionError(
            f"collecting dataset={dataset} is not implemented yet; "
            f"implemented: {', '.join(COLLECTORS)}"
        )
    if cfg.behaviour.kind != COLLECTORS[dataset]:
        raise CollectionError(f"dataset={dataset} is collected by behaviour={COLLECTORS[dataset]}")
    if cfg.behaviour.checkpoint is not None:
        raise CollectionError(
            "behaviour.checkpoint is not supported for warmstart: SAC data is its own training"
        )
    tasks = resolve_tasks(cfg.tasks)
    root = Path(cfg.data.root)
    files = {t: task_dir(root, cfg.dataset.folder, t) / "data.hdf5" for t in tasks}
    todo = [t for t in tasks if not files[t].exists()]
    check_free_disk(root, len(todo) * int(cfg.transitions_per_task))
    seed = 0 if cfg.seed is None else int(cfg.seed)
    index = {t: i for i, t in enumerate(all_tasks())}
    # a task's seed depends on the task, not on which other tasks are collected with it
    jobs = [(task, seed + 10_000 * index[task]) for task in todo]
    if cfg.workers <= 1 or len(jobs) <= 1:
        for task, task_seed in jobs:
            collect_warmstart_task(cfg, task, task_seed, progress)
    else:
        _collect_in_processes(cfg, jobs, progress)
    return [files[t] for t in tasks]


def _collect_in_processes(cfg: Any, jobs: list[tuple[Task, int]], progress: bool) -> None:
    """One task per worker process at a time (`workers=`); a bar over the tasks."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    context = mp.get_context("spawn")  # MuJoCo is not fork-safe
    with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=context) as pool:
        futures = {pool.submit(collect_warmstart_task, cfg, t, s, False): t for t, s in jobs}
        for future in tqdm(
            as_completed(futures), total=len(futures), unit="task", disable=not progress
        ):
            future.result()  # re-raises a worker's error
