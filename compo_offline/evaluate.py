"""`compo eval`: roll a trained policy out on its run's tasks with the paper's protocol.

Protocol (the paper's code): an episode is one window of `env.horizon` steps of the
deterministic policy. When Push terminates early (the object is lifted) the env is reset at once
and keeps running inside the window; the return is the sum of the window's rewards and the
episode succeeds if any step's reward is exactly 1. `eval.reset_on_terminate=false` ends the
episode at termination instead. Episode k of every task starts from env seed `eval.seed + k`.

All tasks of a round (one episode index) step together in one `VectorEnv` with one batched
policy call per step. `run_eval(cfg)` evaluates the run's train tasks (group `train`; the expert
tasks of a compositional split are group `expert`) and its zero-shot tasks (group `test`):

    <run_dir>/eval/
        episodes.csv   one row per task × episode, appended and flushed after every round
        settings.json  what the rows depend on (seed, horizon, policy, MuJoCo version); a restart
                       with other settings is refused
        summary.json   per group: mean over tasks of the per-task mean return and success
        videos/<Task>.gif   with eval.video=true: episode 0, every eval.video_every-th step

`policy=scripted tasks=[...]` evaluates the scripted expert instead (deterministic unless
`behaviour.noise` > 0), writing the same files under `<paths.runs>/scripted/<task-set label>/`;
a split file as `tasks=` keeps its groups, a list of tasks is group `tasks`.

A restart keeps the complete rows of episodes.csv and rolls out only the missing episodes;
raising `eval.episodes` adds episodes to an evaluation.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Final, Protocol

import gymnasium
import numpy as np

from compo_offline.envs import VectorEnv
from compo_offline.envs.vector import make_env, single_torch_thread
from compo_offline.errors import UserError
from compo_offline.io import atomic_write_text, sha256_file
from compo_offline.runs import (
    EPISODES,
    EVAL_DIR,
    POLICY,
    SETTINGS,
    SPLIT,
    SUMMARY,
    VIDEOS,
    eval_target,
    load_policy,
    scripted_eval_dir,
)
from compo_offline.splits import Split, load_task_list
from compo_offline.tasks import Task

COLUMNS: Final = ("task", "group", "episode", "return", "success", "steps", "env_seed")
GROUPS: Final = ("train", "expert", "test")
GL_BACKENDS: Final = ("egl", "osmesa", "glfw")
FRAME: Final = "frame"  # info key of a rendered frame (the video recorder's envs only)

Act = Callable[[np.ndarray], np.ndarray]


class EvalError(UserError):
    """An evaluation that cannot start: no finished run, a policy that does not fit, settings."""


class _Pool(Protocol):
    """What a rollout needs of a `VectorEnv` (tests substitute scripted pools)."""

    @property
    def num_envs(self) -> int: ...

    def reset(self, seed: Any = None) -> tuple[np.ndarray, list[dict[str, Any]]]: ...

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, list[dict]]: ...


# --- one window over a pool --------------------------------------------------------------------


@dataclass(frozen=True)
class WindowResult:
    """Per-env return, success, steps and recorded frames of one evaluation window."""

    returns: np.ndarray  # (n,) float64
    successes: np.ndarray  # (n,) bool
    steps: np.ndarray  # (n,) int64: steps counted (the window, or up to termination)
    frames: list[list[np.ndarray]] = field(default_factory=list)  # per env; empty unless recorded


def rollout_window(
    act: Act,
    pool: _Pool,
    *,
    seed: int | Sequence[int],
    horizon: int,
    reset_on_terminate: bool = True,
) -> WindowResult:
    """Run every env of `pool` for one window of `horizon` steps under `act` (batched).

    `seed` is `pool.reset`'s: an int gives env i seed + i, a list one seed per env. The pool
    resets a finished env in the same step; with `reset_on_terminate=False` the rewards after an
    env's termination (or truncation) are ignored, and the window ends when every env has ended.
    """
    obs, infos = pool.reset(seed=seed)
    n = pool.num_envs
    returns = np.zeros(n)
    successes = np.zeros(n, dtype=bool)
    steps = np.zeros(n, dtype=np.int64)
    alive = np.ones(n, dtype=bool)
    frames: list[list[np.ndarray]] = [[] for _ in range(n)]
    _collect_frames(frames, infos, alive)
    for _ in range(horizon):
        obs, rewards, terminated, truncated, infos = pool.step(act(obs))
        returns += np.where(alive, rewards, 0.0)
        successes |= alive & (rewards == 1.0)
        steps += alive
        _collect_frames(frames, infos, alive)
        if not reset_on_terminate:
            alive &= ~(terminated | truncated)
            if not alive.any():
                break
    return WindowResult(returns, successes, steps, frames)


def _collect_frames(
    frames: list[list[np.ndarray]], infos: list[dict[str, Any]], alive: np.ndarray
) -> None:
    for i, info in enumerate(infos):
        # on an auto-reset step the finished episode's info is nested in final_info
        frame = info.get(FRAME, info.get("final_info", {}).get(FRAME))
        if frame is not None and alive[i]:
            frames[i].append(frame)


# --- episodes over many tasks ------------------------------------------------------------------


@dataclass(frozen=True)
class VideoOptions:
    """Frames of episode 0: `size`×`size` pixels, one every `every` steps."""

    size: int = 128
    every: int = 5


@dataclass(frozen=True)
class Episode:
    """One evaluated episode of one task."""

    task: Task
    episode: int
    env_seed: int
    episode_return: float
    success: bool
    steps: int
    frames: tuple[np.ndarray, ...] = field(default=(), repr=False, compare=False)


def rollout_episodes(
    policy_for: Callable[[list[Task]], Act],
    tasks: Iterable[str | Task],
    *,
    episodes: int,
    seed: int,
    horizon: int,
    env_kwargs: Mapping[str, Any] | None = None,
    workers: int = 2,
    reset_on_terminate: bool = True,
    tasks_per_pool: int | None = None,
    skip: Iterable[tuple[str, int]] = (),
    video: VideoOptions | None = None,
) -> Iterator[list[Episode]]:
    """Evaluate `episodes` episodes of every task; yield the new episodes of each round.

    `policy_for(pool_tasks)` gives the batched policy of a pool's tasks (a trained policy
    ignores them; the scripted expert needs them). The tasks go into pools of `tasks_per_pool`
    (None: all at once) of `workers` processes; a round rolls episode k out on every env of a
    pool with env seed `seed + k`, and yields the episodes not in `skip` ((task name, k) pairs).
    Rounds whose episodes are all skipped are not run, so a pool's batch is the same whatever
    was skipped, and so are its actions.
    """
    parsed = [Task.parse(t) for t in tasks]
    skipped = set(skip)
    size = tasks_per_pool or len(parsed)
    kwargs: dict[str, Any] = {**(env_kwargs or {}), "horizon": horizon}
    env_fn: Callable[..., gymnasium.Env] = make_env
    if video is not None:
        env_fn = recording_env
        kwargs.update(record_seed=seed, every=video.every, size=video.size)
    for lo in range(0, len(parsed), size):
        chunk = parsed[lo : lo + size]
        rounds = [k for k in range(episodes) if any((t.name, k) not in skipped for t in chunk)]
        if not rounds:
            continue
        act = policy_for(chunk)
        with VectorEnv(chunk, num_workers=workers, env_fn=env_fn, env_kwargs=kwargs) as pool:
            for k in rounds:
                window = rollout_window(
                    act,
                    pool,
                    seed=[seed + k] * len(chunk),
                    horizon=horizon,
                    reset_on_terminate=reset_on_terminate,
                )
                yield [
                    Episode(
                        task=task,
                        episode=k,
                        env_seed=seed + k,
                        episode_return=float(window.returns[i]),
                        success=bool(window.successes[i]),
                        steps=int(window.steps[i]),
                        frames=tuple(window.frames[i]),
                    )
                    for i, task in enumerate(chunk)
                    if (task.name, k) not in skipped
                ]


# --- videos --------------------------------------------------------------------------------------


class _FrameRecorder(gymnasium.Wrapper):
    """Puts a frame into the infos of the window that starts with reset(seed=record_seed).

    It renders with its own renderer, without multisampling, shadows and reflections: with
    software rendering (osmesa) that is much faster than the env's `render()` (not benchmarked).
    """

    def __init__(
        self, env: gymnasium.Env, record_seed: int, every: int, size: int, camera: str
    ) -> None:
        super().__init__(env)
        self._record_seed, self._every, self._size, self._camera = record_seed, every, size, camera
        self._recording, self._t = False, 0
        self._renderer: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:  # a new window; an unseeded reset is the pool's auto-reset inside it
            self._recording, self._t = seed == self._record_seed, 0
            if self._recording:
                info = {**info, FRAME: self._frame()}
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        if self._recording and self._t % self._every == 0:
            info = {**info, FRAME: self._frame()}
        return obs, reward, terminated, truncated, info

    def _frame(self) -> np.ndarray:
        import mujoco

        env: Any = self.env.unwrapped  # a CompoSuiteEnv: model and data
        if self._renderer is None:
            env.model.vis.quality.offsamples = 0  # read when the offscreen buffer is made
            self._renderer = mujoco.Renderer(env.model, self._size, self._size)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._renderer.update_scene(env.data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()


def recording_env(
    task: Task, *, record_seed: int, every: int, size: int, camera: str = "frontview", **kwargs: Any
) -> gymnasium.Env:
    """A `VectorEnv` env factory: the task's env, rendering `size`² frames of one window."""
    return _FrameRecorder(make_env(task, **kwargs), record_seed, every, size, camera)


def check_rendering() -> None:
    """Fail with one line naming MUJOCO_GL when offscreen rendering cannot start here."""
    backend = os.environ.get("MUJOCO_GL")
    try:
        import mujoco

        with mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8) as renderer:
            renderer.render()
    except Exception as err:  # each GL backend fails its own way (EGLError, FatalError, ...)
        raise EvalError(
            f"offscreen rendering failed with MUJOCO_GL={backend} ({type(err).__name__}); "
            f"set MUJOCO_GL to one of {', '.join(GL_BACKENDS)} that works on this machine "
            "(egl needs a GPU driver, osmesa the libOSMesa library, glfw a display)"
        ) from None


def write_gif(path: Path, frames: Sequence[np.ndarray], frame_ms: float) -> Path:
    """Write `frames` (H, W, 3 uint8) as a looping GIF, atomically."""
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    images[0].save(
        tmp,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(frame_ms),
        loop=0,
    )
    tmp.replace(path)
    return path


# --- the run's evaluation ----------------------------------------------------------------------


@dataclass(frozen=True)
class EvalResult:
    """Where an evaluation went and what it found."""

    run_dir: Path
    episodes_csv: Path
    summary_json: Path
    videos: tuple[Path, ...]
    summary: dict[str, Any]


def task_groups(split: Split) -> list[tuple[Task, str]]:
    """The split's tasks in order with their group: train (or expert), then test."""
    expert = set(split.expert or ())
    train = [(t, "expert" if t in expert else "train") for t in split.train]
    return train + [(t, "test") for t in split.test]


def run_eval(cfg: Any, *, progress: bool = True) -> EvalResult:
    """Evaluate the run's policy (or the scripted expert) on its tasks; files as said above."""
    _check_options(cfg.eval)
    if cfg.policy is not None:
        return _run_scripted_eval(cfg, progress)
    if cfg.tasks is not None:
        raise EvalError(
            "tasks= applies to policy=scripted; a trained run is evaluated on its split's tasks"
        )
    directory = eval_target(cfg)
    if not directory.is_dir() or not any(directory.iterdir()):
        state = "is empty" if directory.is_dir() else "does not exist"
        raise EvalError(
            f"run directory {directory} {state}; train it first (compo train with the same "
            "overrides) or name a finished run: compo eval RUN_DIR"
        )
    if not (directory / SPLIT).is_file():
        raise EvalError(f"no {SPLIT} in {directory}: not a run directory of compo train")
    groups = task_groups(load_task_list(directory / SPLIT))
    policy = load_policy(directory, device=cfg.device, env=cfg.env)
    settings = {"policy_sha256": sha256_file(directory / POLICY)}
    return _evaluate(cfg, lambda _: policy.act, groups, directory, settings, progress)


def _run_scripted_eval(cfg: Any, progress: bool) -> EvalResult:
    """policy=scripted: the scripted expert on `tasks=` (a split file keeps its groups)."""
    from compo_offline.behaviour.scripted import ScriptedExpert
    from compo_offline.collect import SPLIT_GROUPS, resolve_tasks

    if cfg.run is not None:
        raise EvalError("policy=scripted evaluates the scripted expert, not a run: drop run=")
    if cfg.tasks is None:
        raise EvalError("policy=scripted needs tasks=: all, train, test, [A,B,...] or a split file")
    spec = cfg.tasks
    if isinstance(spec, str) and spec != "all" and Path(spec).is_file():
        groups = task_groups(load_task_list(spec))
    else:
        group = spec if spec in SPLIT_GROUPS else "tasks"
        groups = [(t, group) for t in resolve_tasks(spec, cfg)]
    tasks = [t for t, _ in groups]
    noise, seed = float(cfg.behaviour.noise), int(cfg.eval.seed)
    ScriptedExpert(tasks[:1], noise=noise)  # bad settings fail before any file is written
    settings = {"policy": "scripted", "noise": noise}
    directory = scripted_eval_dir(cfg, tasks)

    def policy_for(pool_tasks: list[Task]) -> Act:
        return ScriptedExpert(pool_tasks, noise=noise, seed=seed).act

    return _evaluate(cfg, policy_for, groups, directory, settings, progress)


def _evaluate(
    cfg: Any,
    policy_for: Callable[[list[Task]], Act],
    groups: list[tuple[Task, str]],
    directory: Path,
    policy_settings: dict[str, Any],
    progress: bool,
) -> EvalResult:
    """Roll out the episodes `directory/eval/` still lacks, then write its summary."""
    from tqdm import tqdm

    opts = cfg.eval
    out = directory / EVAL_DIR
    settings = {
        "seed": opts.seed,
        "reset_on_terminate": opts.reset_on_terminate,
        "horizon": cfg.env.horizon,
        "task_id_obs": cfg.env.task_id_obs,
        "reward_shaping": cfg.env.reward_shaping,
        **policy_settings,
        "mujoco": metadata.version("mujoco"),  # contacts, hence returns, depend on it
    }
    if opts.video:
        check_rendering()
    rows = _prepare_eval_dir(out, settings)
    group_of = {t.name: g for t, g in groups}
    wanted = {(t.name, k) for t, _ in groups for k in range(opts.episodes)}
    done = {key for key in rows if key in wanted}

    csv_path, videos = out / EPISODES, []
    video = VideoOptions(opts.video_size, opts.video_every) if opts.video else None
    bar = tqdm(total=len(wanted), initial=len(done), disable=not progress, unit="ep",
               dynamic_ncols=True)  # fmt: skip
    with bar, csv_path.open("a", newline="") as f, single_torch_thread():
        writer = csv.writer(f)
        if f.tell() == 0:
            writer.writerow(COLUMNS)
        for batch in rollout_episodes(
            policy_for,
            [t for t, _ in groups],
            episodes=opts.episodes,
            seed=opts.seed,
            horizon=cfg.env.horizon,
            env_kwargs={
                "task_id_obs": cfg.env.task_id_obs,
                "reward_shaping": cfg.env.reward_shaping,
            },
            workers=opts.workers,
            reset_on_terminate=opts.reset_on_terminate,
            tasks_per_pool=opts.tasks_per_pool,
            skip=done,
            video=video,
        ):
            for ep in batch:
                row = [ep.task.name, group_of[ep.task.name], ep.episode, repr(ep.episode_return),
                       int(ep.success), ep.steps, ep.env_seed]  # fmt: skip
                writer.writerow(row)
                rows[(ep.task.name, ep.episode)] = [str(v) for v in row]
            f.flush()
            os.fsync(f.fileno())
            bar.update(len(batch))
            videos += _write_videos(out / VIDEOS, batch, opts.video_every)

    summary = summarize(
        [rows[key] for key in sorted(wanted)],
        run=directory,
        episodes=opts.episodes,
        seed=opts.seed,
        reset_on_terminate=opts.reset_on_terminate,
    )
    summary_path = atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2) + "\n")
    return EvalResult(directory, csv_path, summary_path, tuple(videos), summary)


def summarize(
    rows: Iterable[Sequence[str]],
    *,
    run: Path,
    episodes: int,
    seed: int,
    reset_on_terminate: bool,
) -> dict[str, Any]:
    """summary.json's content from episodes.csv rows.

    Per group: its tasks, episodes, and the mean over tasks of each task's mean return and
    success (tasks weigh the same, whatever their number of episodes).
    """
    per_task: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for task, group, _, ret, success, *_ in rows:
        per_task.setdefault(group, {}).setdefault(task, []).append((float(ret), float(success)))
    stats = {}
    for group in [g for g in GROUPS if g in per_task] + sorted(set(per_task) - set(GROUPS)):
        means = np.array([np.mean(v, axis=0) for v in per_task[group].values()])
        stats[group] = {
            "tasks": len(means),
            "episodes": sum(len(v) for v in per_task[group].values()),
            "return": float(means[:, 0].mean()),
            "success": float(means[:, 1].mean()),
        }
    return {
        "run": str(run),
        "episodes": episodes,
        "seed": seed,
        "reset_on_terminate": reset_on_terminate,
        "groups": stats,
    }


def _write_videos(folder: Path, batch: list[Episode], every: int) -> list[Path]:
    from compo_offline.envs.composuite import CompoSuiteEnv

    frame_ms = 1000 * every / CompoSuiteEnv.metadata["render_fps"]
    return [
        write_gif(folder / f"{ep.task.name}.gif", ep.frames, frame_ms) for ep in batch if ep.frames
    ]


def _check_options(opts: Any) -> None:
    minimum = {"episodes": 1, "seed": 0, "workers": 1, "video_size": 16, "video_every": 1}
    for key, low in minimum.items():
        if opts[key] < low:
            raise EvalError(f"eval.{key} must be >= {low}, got {opts[key]}")
    if opts.tasks_per_pool is not None and opts.tasks_per_pool < 1:
        raise EvalError(f"eval.tasks_per_pool must be >= 1 or null, got {opts.tasks_per_pool}")


def _prepare_eval_dir(out: Path, settings: dict[str, Any]) -> dict[tuple[str, int], list[str]]:
    """Check or write settings.json; the complete rows of episodes.csv by (task, episode).

    Settings without an episodes.csv belong to an evaluation that failed before its first
    episode: there is nothing to keep, so they are replaced.
    """
    csv_path, settings_path = out / EPISODES, out / SETTINGS
    if settings_path.is_file() and csv_path.exists():
        old = {"reward_shaping": True, **json.loads(settings_path.read_text())}  # older files
        changed = [f"{k} {old.get(k)!r} → {v!r}" for k, v in settings.items() if old.get(k) != v]
        if changed:
            raise EvalError(
                f"{out} holds an evaluation with other settings ({'; '.join(changed)}); "
                f"delete {out} or evaluate with the same settings"
            )
    elif csv_path.exists():
        raise EvalError(f"{csv_path} has no {SETTINGS} beside it; delete {out} to evaluate anew")
    else:
        atomic_write_text(settings_path, json.dumps(settings, indent=2) + "\n")
    return read_episodes(csv_path) if csv_path.exists() else {}


def read_episodes(path: Path) -> dict[tuple[str, int], list[str]]:
    """The complete rows of an episodes.csv by (task, episode); a torn last line is cut off."""
    data = path.read_bytes()
    complete = data[: data.rfind(b"\n") + 1]
    if len(complete) != len(data):  # interrupted mid-row: drop the partial line on disk too
        with path.open("r+b") as f:
            f.truncate(len(complete))
    lines = list(csv.reader(complete.decode().splitlines()))
    if lines and tuple(lines[0]) != COLUMNS:
        raise EvalError(f"{path} does not start with the header {','.join(COLUMNS)}; delete it")
    rows: dict[tuple[str, int], list[str]] = {}
    for number, row in enumerate(lines[1:], start=2):
        try:
            if len(row) != len(COLUMNS):
                raise ValueError
            float(row[3]), int(row[4]), int(row[5]), int(row[6])
            key = (row[0], int(row[2]))
        except ValueError:
            raise EvalError(f"{path}: line {number} is not an episode row; delete it") from None
        rows.setdefault(key, row)
    return rows
