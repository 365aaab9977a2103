"""A non-editable install carries conf/ and splits/: build the wheel and run `compo` from it."""

from __future__ import annotations

import ast
import importlib.util
import os
import re
import subprocess
import sys
import zipfile
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    repo = Path(__file__).resolve().parent.parent
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
            str(repo),
        ],
        check=True,
        capture_output=True,
    )
    (built,) = out.glob("compo_offline-*.whl")
    return built


def test_what_minaris_hdf5_storage_imports_is_declared() -> None:
    # minari 0.5.3 imports PIL there without requiring it; d3rlpy then says "minari is not
    # installed" where Pillow is missing
    spec = importlib.util.find_spec("minari.dataset._storages.hdf5_storage")
    assert spec is not None and spec.origin is not None
    tree = ast.parse(Path(spec.origin).read_text())
    modules = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    modules |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 0}
    top = {str(m).partition(".")[0] for m in modules} - set(sys.stdlib_module_names) - {"minari"}
    needed = {d.lower() for m in top for d in packages_distributions()[m]}
    pyproject = (Path(__file__).parent.parent / "pyproject.toml").read_text()
    block = re.search(r"^dependencies = \[(.*?)^\]", pyproject, re.DOTALL | re.MULTILINE)
    assert block is not None
    declared = {name.lower() for name in re.findall(r'^\s*"([\w.-]+)', block[1], re.MULTILINE)}
    assert "pillow" in needed and needed <= declared


def test_wheel_holds_configs_splits_and_the_console_script(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        entry_points = next(n for n in names if n.endswith("entry_points.txt"))
        assert "compo = compo_offline.cli:main" in archive.read(entry_points).decode()
    for member in ("conf/train.yaml", "conf/algo/cp_iql.yaml", "splits/uniform/split_0.json",
                   "splits/restricted/Trashcan_split_9.json"):  # fmt: skip
        assert f"compo_offline/{member}" in names
    splits = [n for n in names if n.startswith("compo_offline/splits/")]
    assert sum("/published/" not in n for n in splits) == 340
    published = [n for n in splits if "/published/" in n]
    assert len(published) == 61 and "compo_offline/splits/published/LICENSE" in published


def test_compo_runs_from_the_unpacked_wheel(wheel: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as archive:
        archive.extractall(site)
    env = {**os.environ, "PYTHONPATH": str(site)}
    shipped = site / "compo_offline/splits/compositional/split_3.json"

    def compo(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "compo_offline", *args],
            cwd=tmp_path, env=env, capture_output=True, text=True, check=False,
        )  # fmt: skip

    located = subprocess.run(
        [sys.executable, "-c", "import compo_offline.resources as r; print(r.conf_dir())"],
        cwd=tmp_path, env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert Path(located.stdout.strip()) == site / "compo_offline/conf"
    checked = compo("split", "--check", str(shipped))
    assert checked.returncode == 0, checked.stderr
    assert checked.stdout.startswith(f"ok  {shipped}: compositional")
    config = compo("config", "train", "algo=cp_bc")
    assert config.returncode == 0, config.stderr
    assert "name: compositional" in config.stdout
