"""Shared fixtures: repository paths, the published split lists, a CLI runner, built envs."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from typer.testing import CliRunner

if TYPE_CHECKING:
    from compo_offline.envs.composuite import CompoSuiteEnv

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def published_splits() -> Path:
    """The paper's 60 published lists, shipped with the package."""
    from compo_offline.resources import published_splits_dir

    return published_splits_dir()


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Expert data (6 synthetic episodes each) of the run-level tests' tasks."""
    from tests.data.synthetic_data import RUN_TASKS, write_task

    root = tmp_path_factory.mktemp("data")
    for i, task in enumerate(RUN_TASKS):
        write_task(root, "expert", task, count=6, first_seed=10 * i)
    return root


@pytest.fixture(scope="module")
def split_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A split of the run-level tests' tasks: the first two train, the third zero-shot."""
    from tests.data.synthetic_data import RUN_TASKS

    path = tmp_path_factory.mktemp("split") / "three.json"
    train, test = [t.to_list() for t in RUN_TASKS[:2]], [RUN_TASKS[2].to_list()]
    path.write_text(json.dumps({"train": train, "test": test}))
    return path


@pytest.fixture(scope="session")
def build_env() -> Iterator[Callable[[str], CompoSuiteEnv]]:
    """Environments are expensive to build (0.6-1.9 s): each task once per test session."""
    from compo_offline.envs import make

    built: dict[str, CompoSuiteEnv] = {}

    def build(task: str) -> CompoSuiteEnv:
        if task not in built:
            built[task] = make(task)
        return built[task]

    yield build
    for env in built.values():
        env.close()
