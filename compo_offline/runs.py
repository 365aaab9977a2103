"""Run directories: where every run's files lie, the device it runs on, and its files on disk.

The one module that knows the layout below `paths.runs` (Hydra's own sweep folders are in
`conf/hydra/default.yaml`):

    <dataset>/<sampling>[-<element>]/<algo>/seed_<n>[-split_<k>]/   compo train, then compo eval
        config.yaml  split.json  meta.json  metrics.csv  checkpoint.pt  policy.pt
        eval/  episodes.csv  settings.json  summary.json  videos/<Task>.gif
    scripted/<task-set label>[-noise_<σ>]/eval/                     compo eval policy=scripted
    behaviour/ppo/<task-set label>/seed_<n>/                        the PPO behaviour run
    sweeps/<command>/<YYYY-mm-dd_HH-MM-SS>/                         compo <command> -m

A run directory is a pure function of the config, so `compo report` is a walk over the tree
(`train_runs`). Here too: the device choice, atomic `torch.save`, saving and loading trained
policies with the checks a user needs, and the metrics CSV that a resume trims. torch is
imported inside the functions that use it: `compo report` and `compo --help` never load it.
"""

from __future__ import annotations

import csv
import io
import pickle
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from compo_offline.errors import UserError
from compo_offline.io import atomic_write_bytes, atomic_write_text
from compo_offline.tasks import ACTION_DIM, OBS_DIM, Task, observation_layout, task_set_label

if TYPE_CHECKING:
    import numpy as np
    import torch

# The files of a training run directory.
CONFIG: Final = "config.yaml"
SPLIT: Final = "split.json"
META: Final = "meta.json"
METRICS: Final = "metrics.csv"
CHECKPOINT: Final = "checkpoint.pt"
POLICY: Final = "policy.pt"
# An evaluation's files, in <run>/eval/.
EVAL_DIR: Final = "eval"
EPISODES: Final = "episodes.csv"
SETTINGS: Final = "settings.json"
SUMMARY: Final = "summary.json"
VIDEOS: Final = "videos"

_SEED_DIR: Final = re.compile(r"seed_(\d+)(?:-split_\d+)?")


class RunError(UserError):
    """A run's file that cannot be used: missing, unreadable, or not fitting its use."""


class DeviceError(UserError):
    """A device this machine lacks (`device=cuda` on a CPU-only torch, a missing GPU index)."""


# --- layout ------------------------------------------------------------------------------------


def sampling_label(cfg: Any) -> str:
    """`uniform`, `restricted-IIWA`, ...; for `split=`, `custom-<file stem>` or `published-...`."""
    from compo_offline.splits import canonical_family, split_source

    if cfg.split is not None:
        return split_source(cfg.split)[1]
    family = canonical_family(cfg.sampling.name)
    return f"{family}-{cfg.element}" if cfg.element is not None else family


def run_dir(cfg: Any) -> Path:
    """The run directory of a training config."""
    from compo_offline.algos import algo_label

    seed = f"seed_{cfg.seed}"
    if cfg.split is None and cfg.split_seed != cfg.seed:
        seed += f"-split_{cfg.split_seed}"
    return Path(cfg.paths.runs) / cfg.dataset.name / sampling_label(cfg) / algo_label(cfg) / seed


def eval_target(cfg: Any) -> Path:
    """The run `compo eval` evaluates: `run=` when given, else the one the train overrides name."""
    return Path(cfg.run) if cfg.run is not None else run_dir(cfg)


def scripted_eval_dir(cfg: Any, tasks: Sequence[Task]) -> Path:
    """`<paths.runs>/scripted/<task-set label>[-noise_<σ>]`: where policy=scripted writes eval/."""
    noise = float(cfg.behaviour.noise)
    suffix = f"-noise_{noise:g}" if noise > 0 else ""
    return Path(cfg.paths.runs) / "scripted" / f"{task_set_label(tasks)}{suffix}"


def ppo_run_dir(cfg: Any, tasks: Sequence[Task]) -> Path:
    """`<paths.runs>/behaviour/ppo/<task-set label>/seed_<n>`: the PPO behaviour run."""
    seed = 0 if cfg.seed is None else int(cfg.seed)
    return Path(cfg.paths.runs) / "behaviour" / "ppo" / task_set_label(tasks) / f"seed_{seed}"


@dataclass(frozen=True)
class TrainRun:
    """A training run directory found below a run tree, named by its path."""

    path: Path
    where: str  # the path relative to the tree, for messages
    dataset: str
    sampling: str  # uniform, restricted-IIWA, custom-<stem>, ...
    algo: str  # bc, cp_iql, ...
    seed: str  # the seed folder without `seed_`: 0, or 1-split_4
    seed_number: int


def train_runs(root: str | Path) -> list[TrainRun]:
    """Every `<dataset>/<sampling>/<algo>/seed_<n>[-split_<k>]/` below `root` with a config.yaml.

    Other folders holding a config.yaml (sweeps, the PPO run's `behaviour/`) are not training
    runs: their last folder is not named seed_<n>, or they hold no run config.
    """
    tree = Path(root)
    found = []
    for directory in sorted(c.parent for c in tree.rglob(CONFIG) if c.is_file()):
        match = _SEED_DIR.fullmatch(directory.name)
        if match is None:
            continue
        *_, dataset, sampling, algo, _ = directory.resolve().parts
        where = directory.relative_to(tree).as_posix()
        seed = directory.name.removeprefix("seed_")
        found.append(TrainRun(directory, where, dataset, sampling, algo, seed, int(match[1])))
    return found


# --- device --------------------------------------------------------------------------------------


def resolve_device(name: str) -> torch.device:
    """`auto` is CUDA when available, else CPU; a device this machine lacks is a DeviceError."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (device.index or 0) >= count:
            build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
            raise DeviceError(
                f"device={name}: torch ({build}) sees {count} CUDA device(s); valid here: "
                + ", ".join(["auto", "cpu", *(f"cuda:{i}" for i in range(count))])
            )
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise DeviceError(f"device={name}: MPS is not available here; valid here: auto, cpu")
    return device


# --- torch files ---------------------------------------------------------------------------------


def save_torch(state: Mapping[str, Any], path: Path) -> Path:
    """torch.save through memory, then an atomic write: a full disk is one line, no temporary."""
    import torch

    buffer = io.BytesIO()
    torch.save(state, buffer)
    return atomic_write_bytes(path, buffer.getbuffer())


def load_torch(path: Path, device: torch.device | str = "cpu") -> Any:
    """torch.load of plain tensors and data; a torn or foreign file is a RunError."""
    import torch

    try:
        return torch.load(path, map_location=device, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError) as err:
        raise RunError(f"cannot read {path}: {str(err).splitlines()[0]}") from None


# --- policies ------------------------------------------------------------------------------------


class Policy:
    """A trained actor: `act(observations) -> actions` on numpy arrays, deterministic."""

    def __init__(self, agent: Any, device: torch.device) -> None:
        self._agent = agent
        self.device = device

    def act(self, observations: np.ndarray) -> np.ndarray:
        """(B, 93) or (93,) float observations → actions in [-1, 1]."""
        import numpy as np
        import torch

        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
        single = obs.ndim == 1
        actions = self._agent.act(obs.unsqueeze(0) if single else obs).cpu().numpy()
        return actions[0] if single else actions


def save_policy(directory: Path, cfg: Any, agent: Any) -> Path:
    """`policy.pt`: the resolved config, the observation and action sizes and the actor."""
    from compo_offline.config import to_yaml

    state = {
        "config": to_yaml(cfg),
        "obs_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "actor": agent.actor.state_dict(),
    }
    return save_torch(state, directory / POLICY)


def load_policy(directory: str | Path, device: str = "cpu", env: Any = None) -> Policy:
    """The policy of a finished run directory (its policy.pt) on `device`.

    With `env` (an `env` config node) the policy must take the observations that env gives.
    Each way it can fail is one RunError line: no policy.pt yet, an unreadable file, other
    observations, weights that do not fit the network of the config saved with them.
    """
    from omegaconf import OmegaConf

    from compo_offline.algos import build_algorithm

    path = Path(directory) / POLICY
    if not path.is_file():
        raise RunError(
            f"no {POLICY} in {directory}: the run has not finished (compo train --resume)"
        )
    target = resolve_device(device)
    state = load_torch(path, target)
    if env is not None:
        expected = observation_layout(env.task_id_obs).dim
        if state["obs_dim"] != expected:
            raise RunError(
                f"{path} takes {state['obs_dim']}-dim observations but the env gives {expected} "
                f"(env.task_id_obs={env.task_id_obs}); evaluate with the run's env settings"
            )
    cfg = OmegaConf.create(state["config"])
    agent = build_algorithm(cfg, state["obs_dim"], state["action_dim"], target)
    try:
        agent.actor.load_state_dict(state["actor"])
    except RuntimeError as err:  # missing keys or other shapes
        first = str(err).splitlines()[0]
        raise RunError(
            f"{path}: the actor's weights do not fit its config's network ({first})"
        ) from None
    return Policy(agent, target)


# --- metrics -------------------------------------------------------------------------------------


class MetricsCSV:
    """A metrics file with one row per log point; its first column counts (step, epoch...).

    Opening it writes the header; `keep_through=k` (a resume from a checkpoint at k) keeps the
    rows up to k and drops the later ones, which the resumed run writes again. Without it the
    file starts anew. Rows are appended one at a time, so a killed run keeps what it logged.
    """

    def __init__(
        self, path: Path, columns: Sequence[str], *, keep_through: int | None = None
    ) -> None:
        self.path = path
        self.columns = tuple(columns)
        kept: list[list[str]] = []
        if keep_through is not None and path.exists():
            with path.open(newline="") as f:
                kept = [r for r in list(csv.reader(f))[1:] if r and int(r[0]) <= keep_through]
        atomic_write_text(path, _csv_lines([list(self.columns), *kept]))

    def append(self, row: Mapping[str, object]) -> None:
        """Write one row; a column the row lacks stays empty."""
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow([row.get(column, "") for column in self.columns])


def _csv_lines(rows: Iterable[Sequence[object]]) -> str:
    buffer = io.StringIO(newline="")
    csv.writer(buffer).writerows(rows)
    return buffer.getvalue()
