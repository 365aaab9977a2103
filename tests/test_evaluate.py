"""`compo eval`: the protocol against a one-env-at-a-time reference, files, resume and refusals."""

from __future__ import annotations

import csv
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from compo_offline.cli import app
from compo_offline.config import ConfigError, compose
from compo_offline.envs import make
from compo_offline.evaluate import (
    COLUMNS,
    EvalError,
    read_episodes,
    rollout_episodes,
    rollout_window,
    run_eval,
)
from compo_offline.runs import RunError
from compo_offline.tasks import Task
from compo_offline.train import run_train
from tests.data.synthetic_data import write_task

pytestmark = pytest.mark.sim

TASKS = [Task.parse(n) for n in ("IIWA_Box_None_Push", "Jaco_Plate_GoalWall_Shelf",
                                 "Panda_Hollowbox_ObjectWall_Trashcan")]  # fmt: skip
HORIZON = 30


def scripted(obs: np.ndarray) -> np.ndarray:
    """A deterministic row-wise policy: the same action for an observation, batched or not."""
    return np.sin(3.0 * obs[:, :8].astype(np.float64) + np.arange(8))


def reference(env, episode: int, seed: int, reset_on_terminate: bool) -> tuple:
    """The protocol by hand on one env: (return, success, steps) of one window."""
    obs, _ = env.reset(seed=seed + episode)
    total, success, steps = 0.0, False, 0
    for _ in range(HORIZON):
        action = scripted(obs[None])[0].astype(np.float32)  # the pool sends float32 actions
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        success |= reward == 1.0
        steps += 1
        if terminated or truncated:
            if not reset_on_terminate:
                break
            obs, _ = env.reset()
    return total, success, steps


def test_batched_rollouts_equal_a_serial_reference() -> None:
    skip = {(TASKS[1].name, 0)}
    rounds = list(rollout_episodes(lambda _: scripted, TASKS[:2], episodes=2, seed=5, horizon=HORIZON,
                                   skip=skip))  # fmt: skip
    assert [[(e.task, e.episode, e.env_seed) for e in r] for r in rounds] == [
        [(TASKS[0], 0, 5)],
        [(TASKS[0], 1, 6), (TASKS[1], 1, 6)],
    ]
    envs = [make(task, horizon=HORIZON) for task in TASKS[:2]]
    for episode in (e for r in rounds for e in r):
        env = envs[TASKS.index(episode.task)]
        expected = reference(env, episode.episode, 5, True)
        assert (episode.episode_return, episode.success, episode.steps) == expected
        # no early termination in these windows, so the other protocol agrees (masking: below)
        assert reference(env, episode.episode, 5, False) == expected
    assert all(e.episode_return > 0 for r in rounds for e in r)


class ScriptedPool:
    """A pool whose rewards and terminations are given arrays, auto-resetting like VectorEnv."""

    def __init__(self, rewards: np.ndarray, terminated: np.ndarray) -> None:
        self.rewards, self.terminated, self.t = rewards, terminated, 0

    @property
    def num_envs(self) -> int:
        return self.rewards.shape[1]

    def reset(self, seed=None):
        self.t = 0
        return np.zeros((self.num_envs, 1)), [{} for _ in range(self.num_envs)]

    def step(self, actions):
        t, self.t = self.t, self.t + 1
        n = self.num_envs
        return np.zeros((n, 1)), self.rewards[t], self.terminated[t], np.zeros(n, bool), [{}] * n


def test_the_window_masks_envs_after_termination_or_runs_through() -> None:
    rewards = np.array([[0.5, 0.1, 0.2], [1.0, 0.2, 0.3], [0.25, 1.0, 0.4], [0.5, 0.3, 0.5]])
    terminated = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 1, 0]], dtype=bool)
    zero = lambda obs: np.zeros((len(obs), 1))  # noqa: E731
    masked = rollout_window(zero, ScriptedPool(rewards, terminated), seed=0, horizon=4,
                            reset_on_terminate=False)  # fmt: skip
    assert masked.returns.tolist() == [1.5, 0.1 + 0.2 + 1.0 + 0.3, 0.2 + 0.3 + 0.4 + 0.5]
    assert masked.successes.tolist() == [True, True, False]
    assert masked.steps.tolist() == [2, 4, 4]
    full = rollout_window(zero, ScriptedPool(rewards, terminated), seed=0, horizon=4)
    assert full.returns.tolist() == rewards.sum(axis=0).tolist()
    assert full.steps.tolist() == [4, 4, 4]
    # every env ended: the window stops early
    ended = rollout_window(zero, ScriptedPool(rewards, np.ones((4, 3), bool)), seed=0, horizon=4,
                           reset_on_terminate=False)  # fmt: skip
    assert ended.steps.tolist() == [1, 1, 1]


# --- run_eval on a tiny trained run ----------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 2-update BC run whose split has one expert, one train and one test task."""
    root = tmp_path_factory.mktemp("eval")
    for i, task in enumerate(TASKS[:2]):
        write_task(root / "data", "expert", task, count=4, first_seed=10 * i)
    split = root / "split.json"
    lists = {"train": TASKS[:2], "test": TASKS[2:], "expert": TASKS[:1]}
    split.write_text(json.dumps({k: [t.to_list() for t in v] for k, v in lists.items()}))
    cfg = compose("train", [f"data.root={root / 'data'}", f"paths.runs={root / 'runs'}",
                            f"split={split}", "train.steps=2", "train.batch_per_task=8"])  # fmt: skip
    return run_train(cfg, progress=False).run_dir


def eval_config(run: Path, *extra: str):
    return compose("eval", [f"run={run}", f"env.horizon={HORIZON}", "device=cpu", *extra])


SETTINGS = ("episodes=2", "eval.seed=3")  # episodes= is short for eval.episodes


@pytest.fixture(scope="module")
def evaluated(trained: Path, tmp_path_factory: pytest.TempPathFactory):
    """A copy of the trained run, evaluated: 2 episodes per task from env seed 3."""
    run = tmp_path_factory.mktemp("evaluated") / "run"
    shutil.copytree(trained, run)
    return run_eval(eval_config(run, *SETTINGS), progress=False)


def test_run_eval_writes_episodes_and_a_summary(evaluated) -> None:
    run = evaluated.run_dir
    assert evaluated.episodes_csv == run / "eval" / "episodes.csv"
    with evaluated.episodes_csv.open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    assert [(r["task"], r["group"], r["episode"], r["env_seed"], r["steps"]) for r in rows] == [
        (t.name, g, str(k), str(3 + k), str(HORIZON))
        for k in range(2)
        for t, g in zip(TASKS, ("expert", "train", "test"), strict=True)
    ]
    assert all(r["success"] in ("0", "1") and repr(float(r["return"])) == r["return"] for r in rows)

    summary = json.loads(evaluated.summary_json.read_text())
    assert summary == evaluated.summary
    assert {k: summary[k] for k in ("run", "episodes", "seed", "reset_on_terminate")} == {
        "run": str(run), "episodes": 2, "seed": 3, "reset_on_terminate": True,
    }  # fmt: skip
    assert list(summary["groups"]) == ["train", "expert", "test"]
    settings = json.loads((run / "eval" / "settings.json").read_text())
    assert settings["mujoco"] == importlib.metadata.version("mujoco")
    for group, stats in summary["groups"].items():
        mine = [r for r in rows if r["group"] == group]
        assert stats["tasks"] == 1 and stats["episodes"] == 2
        assert stats["return"] == pytest.approx(np.mean([float(r["return"]) for r in mine]), 1e-12)
        assert stats["success"] == np.mean([int(r["success"]) for r in mine])


def test_an_interrupted_evaluation_resumes_to_the_same_file(evaluated, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(evaluated.run_dir, run)
    episodes = run / "eval" / "episodes.csv"
    full = episodes.read_bytes()
    lines = full.splitlines(keepends=True)
    episodes.write_bytes(b"".join(lines[:-3]) + lines[-3][:10])  # 2 rows lost, 1 torn
    assert len(read_episodes(episodes)) == 3
    again = run_eval(eval_config(run, *SETTINGS), progress=False)
    assert episodes.read_bytes() == full
    assert again.summary == {**evaluated.summary, "run": str(run)}
    with pytest.raises(EvalError, match=r"other settings \(seed 3 → 4\); delete .*eval"):
        run_eval(eval_config(run, "eval.seed=4"), progress=False)


def test_refusals(trained: Path, tmp_path: Path) -> None:
    with pytest.raises(EvalError, match="does not exist; train it first"):
        run_eval(eval_config(tmp_path / "missing"), progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(EvalError, match="is empty"):
        run_eval(eval_config(tmp_path / "empty"), progress=False)
    with pytest.raises(RunError, match="takes 93-dim observations but the env gives 77"):
        run_eval(eval_config(trained, "env.task_id_obs=false"), progress=False)

    unfinished = tmp_path / "unfinished"
    shutil.copytree(trained, unfinished)
    (unfinished / "policy.pt").unlink()
    with pytest.raises(RunError, match=r"no policy\.pt in .*the run has not finished"):
        run_eval(eval_config(unfinished), progress=False)

    broken = tmp_path / "broken"
    shutil.copytree(trained, broken)
    state = torch.load(broken / "policy.pt", weights_only=True)
    first = next(iter(state["actor"]))
    state["actor"][first] = state["actor"][first][:, :5]
    torch.save(state, broken / "policy.pt")
    with pytest.raises(RunError, match="actor's weights do not fit its config's network"):
        run_eval(eval_config(broken), progress=False)
    assert not (broken / "eval").exists() and not (trained / "eval").exists()


def test_cli_eval_prints_one_line_per_group_and_the_paths(evaluated, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(evaluated.run_dir, run)  # complete: the command only summarizes
    args = ["eval", str(run), f"env.horizon={HORIZON}", "device=cpu", *SETTINGS]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines[:3]] == ["train", "expert", "test"]
    assert "1 tasks, 2 episodes, mean return" in lines[0]
    assert lines[3:] == [str(run / "eval" / "episodes.csv"), str(run / "eval" / "summary.json")]
    assert json.loads((run / "eval" / "summary.json").read_text())["run"] == str(run)
    twice = CliRunner().invoke(app, [*args, f"run={tmp_path}"])
    assert twice.exit_code == 2 and "conflicts with the override run=" in twice.output


def test_a_renderer_that_cannot_start_is_one_line_naming_mujoco_gl(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import mujoco

    from compo_offline.evaluate import check_rendering

    def fail(*args, **kwargs):
        raise mujoco.FatalError("an OpenGL platform library has not been loaded")

    monkeypatch.setattr(mujoco, "Renderer", fail)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    with pytest.raises(
        EvalError, match=r"MUJOCO_GL=egl \(FatalError\); set MUJOCO_GL to one of egl, osmesa, glfw"
    ) as err:
        check_rendering()
    assert "\n" not in str(err.value)


def test_cli_eval_prints_no_robosuite_startup_notes(trained: Path, tmp_path: Path) -> None:
    """The main process and both spawned workers build envs; none prints robosuite's notes."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    args = [sys.executable, "-m", "compo_offline", "eval", str(run), f"env.horizon={HORIZON}",
            "device=cpu", "eval.workers=2"]  # fmt: skip
    result = subprocess.run(args, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
    assert "robosuite" not in result.stderr, result.stderr


@pytest.mark.slow
def test_video_writes_a_gif_of_episode_0_per_task(evaluated, tmp_path: Path) -> None:
    """In a fresh process: MuJoCo picks its GL backend when first imported (osmesa here)."""
    run = tmp_path / "run"
    shutil.copytree(evaluated.run_dir, run)
    shutil.rmtree(run / "eval")
    args = [sys.executable, "-m", "compo_offline", "eval", str(run), f"env.horizon={HORIZON}",
            "device=cpu", "eval.video=true", "eval.video_size=64", "eval.video_every=10"]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
    result = subprocess.run(args, capture_output=True, text=True, env=env, check=False)
    if "offscreen rendering failed" in result.stderr:
        pytest.skip(result.stderr.strip().splitlines()[-1])
    assert result.returncode == 0, result.stderr
    from PIL import Image

    for task in TASKS:
        path = run / "eval" / "videos" / f"{task.name}.gif"
        assert str(path) in result.stdout
        with Image.open(path) as gif:
            assert (gif.n_frames, gif.size, gif.info["duration"]) == (
                1 + HORIZON // 10,
                (64, 64),
                500,
            )


def test_settings_of_an_evaluation_that_wrote_no_episode_do_not_block(
    trained: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    with pytest.raises(ConfigError, match=r"env\.horizon=0 is out of range"):
        run_eval(compose("eval", [f"run={run}", "env.horizon=0"]), progress=False)
    assert not (run / "eval").exists()
    (run / "eval").mkdir()  # as left by an evaluation that failed before its first episode
    (run / "eval" / "settings.json").write_text(json.dumps({"seed": 9, "horizon": 7}))
    result = run_eval(eval_config(run), progress=False)
    assert json.loads((run / "eval" / "settings.json").read_text())["horizon"] == HORIZON
    assert result.summary["groups"]
