"""Config composition (Hydra) and the typed schema every composed config is checked against.

`compose(command, overrides)` builds the config of one subcommand from `conf/<command>.yaml`,
merges it onto the schema below (a mistyped key or a wrong type is an error, not a silent
default) and checks the values that belong together. Every failure is a `ConfigError` with a
one-line message saying what is wrong and what is valid.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError

from compo_offline.errors import UserError
from compo_offline.resources import conf_dir
from compo_offline.tasks import COMPOSITIONAL_CHAIN, HORIZON, UnknownNameError, check_element

COMMANDS: Final = ("split", "collect", "train", "eval", "report", "demo")


class ConfigError(UserError):
    """A config the user can fix: bad override, unknown key or option, inconsistent values."""


# --- schema -------------------------------------------------------------------------------------


@dataclass
class DataPaths:
    root: str = "data"  # dataset root


@dataclass
class RunPaths:
    runs: str = "runs"  # where run directories go


@dataclass
class DatasetConfig:
    name: str = "expert"  # a dataset of compo_offline/datasets.py: expert, medium, warmstart...
    folder: str | None = None  # below data.root: set from the dataset table, never given


@dataclass
class SamplingConfig:
    name: str = "uniform"  # uniform, compositional, restricted or smallscale
    expert_dataset: str | None = None  # compositional: where the expert tasks' data comes from


@dataclass
class MLPNetworkConfig:
    name: str = "mlp"
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "relu"


@dataclass
class ModuleConfig:
    hidden: list[int] = field(default_factory=list)  # layer widths of the module
    interface_depth: int = -1  # layers on the module's own input before the previous output joins


@dataclass
class CompositionalNetworkConfig:
    name: str = "compositional"
    activation: str = "relu"
    init: str = "rlkit"  # rlkit (the offline paper code) or torch (PyTorch's Linear default)
    modules: dict[str, ModuleConfig] = field(
        default_factory=dict
    )  # obstacle, object, objective, robot


@dataclass
class PPOConfig:
    kind: str = "ppo"
    steps: int = 10_000_000  # environment steps over all tasks
    steps_per_epoch: int = 16_000
    gamma: float = 0.99
    gae_lambda: float = 0.97
    clip_ratio: float = 0.2
    pi_lr: float = 1e-4
    vf_lr: float = 1e-4
    train_pi_iters: int = 128
    train_v_iters: int = 128
    target_kl: float = 0.02
    activation: str = "tanh"
    log_std_init: float = 0.0  # fixed log-std of the arm joints
    gripper_log_std: float = -0.5
    success_targets: dict[str, float] = field(default_factory=dict)  # dataset -> success rate
    success_window: int = 10  # a task's success: its last this many training episodes
    record_replay: bool = True  # keep each task's transitions until its medium target
    stop_when_reached: bool = True  # stop once every task reached every target
    envs_per_task: int = 1  # envs stepping each task, each its share of the task's epoch steps
    network: Any = None  # the actor-critic's network config (compositional)
    checkpoint: str | None = None  # collect from this agent instead of training one
    threads: int | None = None  # torch threads of the update (None: one per usable CPU)


@dataclass
class SACConfig:
    kind: str = "sac"
    steps: int = 1_000_000  # environment steps per task
    learning_rate: float = 1e-3
    alpha: float = 0.2
    polyak: float = 0.995
    batch_size: int = 100
    replay_size: int = 1_000_000
    start_steps: int = 10_000
    update_after: int = 1000
    update_every: int = 50
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])
    checkpoint: str | None = None  # collect from this agent instead of training one
    threads: int | None = None  # torch threads of the update (None: 1, batches are small)


@dataclass
class ScriptedConfig:
    kind: str = "scripted"
    noise: float = 0.0  # std of the Gaussian noise added to each action entry (then clipped)


@dataclass
class EnvConfig:
    horizon: int = HORIZON
    controller: str = "joint"  # the only one: joint-position deltas, as the datasets
    reward_shaping: bool = True  # False: reward 1 at success, else 0
    task_id_obs: bool = True


@dataclass
class SharedConfig:
    """Keys of every subcommand. Group nodes typed `Any` get the schema of their chosen option."""

    data: DataPaths = field(default_factory=DataPaths)
    paths: RunPaths = field(default_factory=RunPaths)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    sampling: SamplingConfig | None = None
    algo: Any = None
    network: Any = None
    behaviour: Any = None
    env: EnvConfig = field(default_factory=EnvConfig)
    element: str | None = None
    seed: int | None = 0
    split_seed: int | None = 0
    split: str | None = None
    device: str = "auto"


@dataclass
class SplitConfig(SharedConfig):
    out: str = "splits"  # output root of `compo split`
    layout: str = "canonical"  # folder names: canonical (ours) or published (default/, holdout/)


@dataclass
class CollectConfig(SharedConfig):
    tasks: Any = "all"  # all, a list of task names, or a split file (every task it lists)
    transitions_per_task: int = 1_000_000
    workers: int = 1  # processes collecting different tasks at once
    shards: int = 1  # split the task list into this many jobs (sweeps) ...
    shard: int = 0  # ... and collect every shards-th task from this one


@dataclass
class TrainOptions:
    steps: int = 50_000  # total gradient updates (the yaml defaults it to algo.steps)
    batch_per_task: int = 256  # batch = #train tasks × this
    balanced: bool = False  # equal rows per task in every batch instead of uniform over rows
    log_every: int = 1000  # updates between metrics.csv rows
    checkpoint_every: int = 10_000  # updates between checkpoints
    eval_every: int | None = None  # updates between online evaluations (None: off)
    eval_tasks: int = 4  # train tasks rolled out at each evaluation (one window each)
    obs_dtype: str = "float32"  # float16 halves the observations' memory
    cache_dir: str | None = None  # memory-mapped .npy cache for data larger than RAM
    bf16: bool = False  # bfloat16 autocast
    compile: bool = False  # torch.compile the networks
    threads: int | None = None  # torch threads (None: one per usable CPU, compo_offline.threads)


@dataclass
class TrainConfig(SharedConfig):
    train: TrainOptions = field(default_factory=TrainOptions)


@dataclass
class EvalOptions:
    episodes: int = 1  # episodes per task (the paper: 1; the paper's code: 10)
    seed: int = 0  # episode k of every task starts from env seed seed + k
    workers: int = 2  # env processes
    reset_on_terminate: bool = True  # Push lifted early: reset and go on to env.horizon steps
    tasks_per_pool: int | None = None  # envs built at once (None: every task; ~35 MB each)
    video: bool = False  # a GIF of episode 0 per task in eval/videos/
    video_size: int = 128  # frame width and height in pixels
    video_every: int = 5  # render every k-th step


@dataclass
class PolicyChoice:
    name: str = "scripted"


@dataclass
class EvalConfig(SharedConfig):
    run: str | None = None  # run directory (None: the one the overrides name, as in compo train)
    policy: PolicyChoice | None = None  # None: the run's trained policy; scripted: the expert
    tasks: Any = None  # with policy=scripted: all, a list of task names or a split file
    episodes: int = 1  # short for eval.episodes
    video: bool = False  # short for eval.video
    eval: EvalOptions = field(default_factory=EvalOptions)


@dataclass
class DemoOptions:
    out: str = "runs/demo"  # everything the demo writes goes below this folder
    dataset: str = "scripted"  # scripted (noisy expert episodes) | warmstart (per-task SAC)
    noise: float = 0.1  # the scripted expert's action noise
    tasks: list[str] = field(
        default_factory=lambda: ["Panda_Box_None_Push", "IIWA_Box_None_PickPlace"]
    )
    test_tasks: list[str] = field(default_factory=lambda: ["Panda_Box_None_PickPlace"])
    transitions_per_task: int = 20_000
    train_steps: int = 10_000
    episodes: int = 4  # evaluation episodes per task
    workers: int = 2  # env processes of the collection
    algos: list[str] = field(default_factory=lambda: ["bc", "iql", "cp_bc"])


@dataclass
class DemoConfig(SharedConfig):
    demo: DemoOptions = field(default_factory=DemoOptions)


@dataclass
class ReportConfig(SharedConfig):
    runs: str | None = None  # folder of run directories to collect (None: paths.runs)
    out: str | None = None  # where the tables and the figure go (None: <runs>/report)


SCHEMAS: Final[dict[str, type[SharedConfig]]] = {
    "split": SplitConfig,
    "collect": CollectConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
    "report": ReportConfig,
    "demo": DemoConfig,
}

# Group nodes whose schema depends on the chosen option: key -> (discriminator, options). The
# `algo` options are the registered algorithms' config dataclasses (`algo_schemas`).
OPTION_SCHEMAS: Final[dict[str, tuple[str, dict[str, type]]]] = {
    "network": ("name", {"mlp": MLPNetworkConfig, "compositional": CompositionalNetworkConfig}),
    "behaviour": ("kind", {"ppo": PPOConfig, "sac": SACConfig, "scripted": ScriptedConfig}),
}

# The commands whose config reads `algo`: only these import the algorithms (and torch) to type it;
# elsewhere (`compo split` must start without torch) the node stays empty.
ALGO_COMMANDS: Final = ("train", "eval")
ALGO_SCHEMA_GROUP: Final = "schema/algo"  # conf/algo/<name>.yaml: optional /schema/algo@_here_


def algo_schemas() -> dict[str, type]:
    """The config dataclass of every registered algorithm, by `algo.kind`."""
    from compo_offline.algos import algorithms

    return {name: spec.config for name, spec in algorithms().items()}


def register_schemas(command: str) -> None:
    """Put the algorithms' dataclasses in Hydra's ConfigStore when `command` reads `algo`.

    Each conf/algo YAML extends its dataclass through its defaults list, so every default is
    written once, in the dataclass, and `algo.<key>=` overrides find their keys while composing.
    """
    if command not in ALGO_COMMANDS:
        return
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for name, schema in algo_schemas().items():
        store.store(group=ALGO_SCHEMA_GROUP, name=name, node=schema)


_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?|mps)$")


# --- composition --------------------------------------------------------------------------------


def compose(command: str, overrides: Sequence[str] = ()) -> DictConfig:
    """Compose, type-check and validate the config of `command` with Hydra `overrides`."""
    if command not in COMMANDS:
        raise ConfigError(f"no config for command {command!r}; valid: {', '.join(COMMANDS)}")
    check_debug(command, overrides)
    return typed_config(command, _hydra_compose(command, list(overrides)))


def typed_config(command: str, raw: DictConfig) -> DictConfig:
    """Type-check and validate a config Hydra composed for `command` (its `hydra` node dropped)."""
    if "hydra" in raw:
        raw = raw.copy()
        with open_dict(raw):
            del raw["hydra"]
    cfg = _typed(command, raw)
    _set_dataset_folder(cfg)
    validate(cfg, command)
    return cfg


def _set_dataset_folder(cfg: DictConfig) -> None:
    """`dataset.folder` from the dataset table: the YAML names the dataset, the table its folder."""
    from compo_offline.datasets import NAMES, find_dataset

    found = find_dataset(cfg.dataset.name)
    if found is None or found.name != cfg.dataset.name:
        raise ConfigError(f"dataset.name={cfg.dataset.name!r}; valid: {', '.join(NAMES)}")
    if cfg.dataset.folder not in (None, found.folder):
        raise ConfigError(
            f"dataset.folder={cfg.dataset.folder!r}: the folder of dataset {found.name} is "
            f"{found.folder}; choose the data with dataset= and data.root="
        )
    cfg.dataset.folder = found.folder


def launcher_yaml(command: str, overrides: Sequence[str] = ()) -> str:
    """The composed `hydra.launcher` node as YAML (interpolations kept: they resolve per job)."""
    if command not in COMMANDS:
        raise ConfigError(f"no config for command {command!r}; valid: {', '.join(COMMANDS)}")
    launcher = _hydra_compose(command, list(overrides), with_hydra=True).hydra.launcher
    return OmegaConf.to_yaml(OmegaConf.create({"hydra": {"launcher": launcher}}), resolve=False)


def _hydra_compose(command: str, overrides: list[str], *, with_hydra: bool = False) -> DictConfig:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException, MissingConfigException

    for override in overrides:
        if "=" not in override and not override.startswith("~"):  # ~key deletes a key
            raise ConfigError(f"not an override: {override!r}; write key=value, e.g. seed=3")
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    register_schemas(command)
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return hydra_compose(
                config_name=command, overrides=overrides, return_hydra_config=with_hydra
            )
    except MissingConfigException as err:
        group = (err.missing_cfg_file or "").rpartition("/")[0]
        if group and err.options:
            chosen = err.missing_cfg_file.rpartition("/")[2]  # type: ignore[union-attr]
            raise ConfigError(
                f"unknown {group} {chosen!r}; valid: {', '.join(sorted(err.options))}"
            ) from None
        raise ConfigError(_one_line(str(err))) from None
    except HydraException as err:
        message = _one_line(str(err))
        unknown = re.match(r"Could not override '([^']+)'", message)
        if unknown:
            raise unknown_key(command, overrides, unknown[1]) from None
        raise ConfigError(f"bad override: {message}") from None


def unknown_key(command: str, overrides: list[str], dotted: str) -> ConfigError:
    """Name the valid keys beside an unknown one (composes again without the bad override)."""
    rest = [o for o in overrides if o.partition("=")[0].lstrip("+~") != dotted]
    if dotted.startswith(_LAUNCHER_NODE + "."):
        return _unknown_launcher_key(command, rest, dotted)
    parent = dotted.rpartition(".")[0]
    try:
        base = _hydra_compose(command, rest)
    except ConfigError:
        return ConfigError(f"unknown config key {dotted!r}")
    node = OmegaConf.select(base, parent) if parent else base
    if not isinstance(node, DictConfig):
        return ConfigError(f"unknown config key {dotted!r}: {parent!r} has no keys")
    where = f" in {parent}" if parent else ""
    return ConfigError(
        f"unknown config key {dotted!r}{where}; valid: {', '.join(map(str, node.keys()))}"
    )


_LAUNCHER_NODE: Final = "hydra.launcher"
_LAUNCHER_GROUP: Final = "hydra/launcher"
_ABSENT: Final = object()


def _unknown_launcher_key(command: str, rest: list[str], dotted: str) -> ConfigError:
    """Name the launchers that have a key the chosen launcher lacks (e.g. n_jobs: joblib)."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    key = dotted.removeprefix(_LAUNCHER_NODE + ".")
    chosen = [o.partition("=")[2] for o in rest if o.partition("=")[0] == _LAUNCHER_GROUP]
    label = chosen[-1] if chosen else "basic (Hydra's default)"
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        options = GlobalHydra.instance().config_loader().get_group_options(_LAUNCHER_GROUP)
    having = []
    for option in options:  # a launcher's keys do not depend on the other overrides
        with_option = [f"{_LAUNCHER_GROUP}={option}"]
        node = _hydra_compose(command, with_option, with_hydra=True).hydra.launcher
        if OmegaConf.select(node, key, default=_ABSENT) is not _ABSENT:
            having.append(f"{_LAUNCHER_GROUP}={option}")
    where = f"it is a key of {', '.join(having)}" if having else "no launcher has it"
    return ConfigError(f"unknown config key {dotted!r}: launcher {label} has no {key}; {where}")


def _one_line(message: str) -> str:
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    return "; ".join(line for line in lines if not line.startswith("See https://"))


def _typed(command: str, raw: DictConfig) -> DictConfig:
    schema = OmegaConf.structured(SCHEMAS[command])
    # As plain data: a `+algo.<typo>=` that Hydra forced into a schema node must fail the merge.
    plain = OmegaConf.create(OmegaConf.to_container(raw, resolve=False))
    assert isinstance(plain, DictConfig)
    raw = plain
    option_schemas = dict(OPTION_SCHEMAS)
    if command in ALGO_COMMANDS:
        option_schemas["algo"] = ("kind", algo_schemas())
    for key, (discriminator, options) in option_schemas.items():
        node = raw.get(key)
        if node is None:
            continue
        choice = node.get(discriminator) if isinstance(node, DictConfig) else None
        if choice not in options:
            raise ConfigError(
                f"{key}.{discriminator}={choice!r} is not known; valid: {', '.join(options)}"
            )
        schema[key] = OmegaConf.structured(options[choice])
    try:
        cfg = OmegaConf.merge(schema, raw)
        OmegaConf.resolve(cfg)
    except ConfigKeyError as err:
        parent, _, key = (err.full_key or "").rpartition(".")
        where = f" in {parent}" if parent else ""
        valid = _keys_at(schema, parent)
        raise ConfigError(f"unknown config key {err.full_key!r}{where}; valid: {valid}") from None
    except ValidationError as err:
        first = str(err).splitlines()[0]
        raise ConfigError(f"{err.full_key}: {first}") from None
    except OmegaConfBaseException as err:
        raise ConfigError(_one_line(str(err))) from None
    assert isinstance(cfg, DictConfig)
    return cfg


def _keys_at(schema: DictConfig, dotted: str) -> str:
    node = OmegaConf.select(schema, dotted) if dotted else schema
    return ", ".join(map(str, node.keys())) if isinstance(node, DictConfig) else "(none)"


def validate(cfg: DictConfig, command: str) -> None:
    """Check the values that the schema's types cannot: names, element needs, seeds, device."""
    from compo_offline.splits import (
        ELEMENT_FAMILIES,
        LAYOUTS,
        SplitError,
        canonical_family,
        split_source,
    )

    try:
        if cfg.split is not None:
            split_source(cfg.split)
        if command == "split" and cfg.layout not in LAYOUTS:
            raise ConfigError(f"layout={cfg.layout!r}; valid: {', '.join(LAYOUTS)}")
        if cfg.element is not None:
            check_element(cfg.element)
        if cfg.sampling is not None:
            family = canonical_family(cfg.sampling.name)
            needs_element = family in ELEMENT_FAMILIES
            # `compo split` without element= writes every element; the others need one.
            if needs_element and cfg.element is None and command != "split" and cfg.split is None:
                raise ConfigError(f"sampling={family} needs element=<one of the 16 elements>")
            if cfg.element is not None and not needs_element:
                raise ConfigError(
                    f"element={cfg.element} applies only to sampling=restricted or smallscale, "
                    f"not {family}"
                )
    except (UnknownNameError, SplitError) as err:
        raise ConfigError(str(err)) from None
    for key in ("seed", "split_seed"):
        if cfg[key] is not None and not 0 <= cfg[key] <= MAX_SEED:
            raise ConfigError(f"{key} must be >= 0 and <= {MAX_SEED} (2**32 - 1), got {cfg[key]}")
    _check_ranges(cfg)
    if not _DEVICE.match(cfg.device):
        raise ConfigError(f"device={cfg.device!r}; valid: auto, cpu, cuda, cuda:<n>, mps")
    network = cfg.get("network")
    if isinstance(network, DictConfig) and network.name == "compositional":
        modules = set(network.modules)
        if modules != set(COMPOSITIONAL_CHAIN):
            raise ConfigError(
                f"network.modules must be exactly {', '.join(COMPOSITIONAL_CHAIN)}; "
                f"got {', '.join(sorted(modules))}"
            )


# --- debug presets ------------------------------------------------------------------------------

_DEBUG_GROUP: Final = "debug"


def debug_options(command: str) -> list[str]:
    """The `debug=` presets that apply to `command`: those setting only keys its config has.

    Every command's defaults offer the group, but `smoke` sizes a collection (tasks,
    transitions_per_task): elsewhere its keys would be unknown, so it is not offered there.
    """
    base = _hydra_compose(command, [])
    return [name for name, keys in _debug_presets().items() if not _absent_keys(base, keys)]


def check_debug(command: str, overrides: Sequence[str]) -> None:
    """One line for a `debug=` preset that does not apply to `command`, naming those that do."""
    presets = _debug_presets()
    for override in overrides:
        key, _, name = override.partition("=")
        if key.lstrip("+") != _DEBUG_GROUP or name not in presets:
            continue  # another key, or no such preset: Hydra names the valid ones
        absent = _absent_keys(_hydra_compose(command, []), presets[name])
        if absent:
            valid = ", ".join(debug_options(command)) or "none"
            raise ConfigError(
                f"debug={name} does not apply to compo {command}: it sets {', '.join(absent)}, "
                f"which compo {command} does not have; debug presets here: {valid}"
            )


def _debug_presets() -> dict[str, list[str]]:
    """Each debug preset's dotted leaf keys (a preset is `# @package _global_` overrides)."""
    presets = {}
    for path in sorted((conf_dir() / _DEBUG_GROUP).glob("*.yaml")):
        node = OmegaConf.load(path)
        assert isinstance(node, DictConfig)
        plain = OmegaConf.to_container(node)
        assert isinstance(plain, dict)
        presets[path.stem] = _leaf_keys({k: v for k, v in plain.items() if k != "defaults"})
    return presets


def _leaf_keys(node: Any, prefix: str = "") -> list[str]:
    if isinstance(node, dict) and node:
        return [leaf for k, v in node.items() for leaf in _leaf_keys(v, f"{prefix}{k}.")]
    return [prefix.rstrip(".")]


def _absent_keys(base: DictConfig, keys: list[str]) -> list[str]:
    return [k for k in keys if OmegaConf.select(base, k, default=_ABSENT) is _ABSENT]


# --- value ranges -------------------------------------------------------------------------------

MAX_SEED: Final = 2**32 - 1  # numpy's and torch's seeds take offsets added to this
ACTIVATIONS: Final = ("relu", "tanh", "identity")  # networks.compositional.ACTIVATIONS


def _positive(value: Any) -> bool:
    return value >= 1


def _non_negative(value: Any) -> bool:
    return value >= 0


def _optional_positive(value: Any) -> bool:
    return value is None or value >= 1


def _positive_real(value: Any) -> bool:
    return math.isfinite(value) and value > 0


def _non_negative_real(value: Any) -> bool:
    return math.isfinite(value) and value >= 0


def _open_unit(value: Any) -> bool:
    return 0 < value < 1


def _unit(value: Any) -> bool:
    return 0 <= value <= 1


def _half_open_unit(value: Any) -> bool:
    return 0 < value <= 1


def _widths(value: Any) -> bool:
    return len(value) > 0 and all(width >= 1 for width in value)


def _activation(value: Any) -> bool:
    return value in ACTIVATIONS


def _joint(value: Any) -> bool:
    return value == "joint"


# (rule, what is valid, keys): a key a command's config lacks is skipped.
_RANGES: Final[tuple[tuple[Callable[[Any], bool], str, tuple[str, ...]], ...]] = (
    (_positive, ">= 1", (
        "train.steps", "train.log_every", "train.checkpoint_every", "train.eval_tasks",
        "train.batch_per_task", "transitions_per_task", "workers", "shards", "env.horizon",
        "algo.steps", "algo.n_critics", "behaviour.steps", "behaviour.batch_size",
        "behaviour.replay_size", "behaviour.update_every", "behaviour.steps_per_epoch",
        "behaviour.train_pi_iters", "behaviour.train_v_iters", "behaviour.success_window",
        "behaviour.envs_per_task", "algo.n_action_samples", "algo.policy_delay",
    )),
    (_non_negative, ">= 0 (0: the whole batch at once)", ("algo.conservative_chunk_rows",)),
    (_optional_positive, "null or >= 1", (
        "train.eval_every", "train.threads", "behaviour.threads",
    )),
    (_positive_real, "a finite number > 0", (
        "algo.learning_rate", "algo.actor_learning_rate", "algo.critic_learning_rate",
        "algo.adam_eps", "algo.max_weight", "behaviour.learning_rate", "behaviour.pi_lr",
        "behaviour.vf_lr", "algo.lam", "algo.initial_temperature", "algo.initial_alpha",
    )),
    (_non_negative_real, "a finite number >= 0", (
        "algo.weight_temp", "behaviour.alpha", "behaviour.start_steps", "behaviour.update_after",
        "behaviour.target_kl", "behaviour.clip_ratio", "algo.temp_learning_rate",
        "algo.alpha_learning_rate", "algo.conservative_weight", "algo.alpha", "algo.target_noise",
        "algo.target_noise_clip",
    )),
    (_open_unit, "strictly between 0 and 1", ("algo.expectile",)),
    (_half_open_unit, "> 0 and <= 1", ("algo.tau",)),
    (_unit, "between 0 and 1", (
        "algo.gamma", "behaviour.gamma", "behaviour.gae_lambda", "behaviour.polyak",
    )),
    (_widths, "a non-empty list of widths >= 1, e.g. [256, 256]", (
        "network.hidden_sizes", "behaviour.hidden_sizes",
    )),
    (_activation, ", ".join(ACTIVATIONS), ("network.activation", "behaviour.activation")),
    (_joint, "joint (joint-position deltas, the only controller)", ("env.controller",)),
)  # fmt: skip


def _check_ranges(cfg: DictConfig) -> None:
    """One line for the first value outside its valid range (see `_RANGES`)."""
    absent = object()
    for rule, valid, keys in _RANGES:
        for key in keys:
            value = OmegaConf.select(cfg, key, default=absent)
            if value is not absent and not rule(value):
                shown = list(value) if isinstance(value, ListConfig) else value
                raise ConfigError(f"{key}={shown!r} is out of range; valid: {valid}")
    network = cfg.get("network")
    if isinstance(network, DictConfig) and network.get("name") == "compositional":
        for name, module in network.modules.items():
            if not all(width >= 1 for width in module.hidden):
                raise ConfigError(
                    f"network.modules.{name}.hidden={list(module.hidden)} is out of range; "
                    "valid: widths >= 1"
                )


def differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two nested dicts (what a resume refuses)."""
    if isinstance(old, dict) and isinstance(new, dict):
        keys = sorted(set(old) | set(new))
        return [d for k in keys for d in differences(old.get(k), new.get(k), f"{prefix}{k}.")]
    return [] if old == new else [prefix.rstrip(".")]


def to_yaml(cfg: DictConfig) -> str:
    """The resolved config as YAML (what `compo config` prints and run directories store)."""
    return OmegaConf.to_yaml(cfg, resolve=True)
