"""Shared fixtures: the repository paths, the published split lists and a CLI runner."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def published_splits() -> Path:
    """The paper's 60 published lists (test data in ../shared/, never copied into the project)."""
    root = Path(os.environ.get("COMPO_SHARED", REPO.parent / "shared")) / "published-splits"
    if not root.is_dir():
        pytest.skip(f"published split lists not found at {root}")
    return root


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()
