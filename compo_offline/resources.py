"""Where the shipped configs (`conf/`) and split lists (`splits/`) live.

The paper's own 60 lists ship in `splits/published/`, with their licence notice.

A wheel carries both inside the package; a source checkout (editable install) keeps them at
the repository root, next to the package folder.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def _shipped(name: str) -> Path:
    for candidate in (_PACKAGE / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"the project's {name}/ folder is missing (looked in {_PACKAGE})")


def conf_dir() -> Path:
    """The Hydra config folder."""
    return _shipped("conf")


def splits_dir() -> Path:
    """The committed split lists (seeds 0-9 of every family and element)."""
    return _shipped("splits")


def published_splits_dir() -> Path:
    """The paper's 60 lists, in its folders `default/`, `compositional/`, `holdout/` (MIT)."""
    return splits_dir() / "published"
