"""Config composition: every group option composes, the schema rejects what it does not know."""

from __future__ import annotations

import pytest
from omegaconf import DictConfig, OmegaConf

from compo_offline.config import COMMANDS, ConfigError, compose
from compo_offline.resources import conf_dir

GROUPS = ("dataset", "sampling", "algo", "network", "behaviour", "env")


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (conf_dir() / group).glob("*.yaml"))


def key_paths(node: DictConfig, prefix: str = "") -> set[str]:
    paths = set()
    for key, value in node.items():
        path = f"{prefix}{key}"
        paths.add(path)
        if isinstance(value, DictConfig):
            paths |= key_paths(value, f"{path}.")
    return paths


def test_the_conf_skeleton_has_every_group() -> None:
    for group in (*GROUPS, "experiment", "debug", "hydra/launcher"):
        assert options(group), group
    for command in ("split", "collect", "train", "eval", "report"):
        assert (conf_dir() / f"{command}.yaml").is_file()


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_the_shared_keys(command: str) -> None:
    cfg = compose(command)
    for key in ("data.root", "paths.runs", "dataset", "element", "seed", "split_seed", "split",
                "algo", "network", "device"):  # fmt: skip
        assert OmegaConf.select(cfg, key, default="<missing>") != "<missing>", key
    assert cfg.data.root == "data" and cfg.paths.runs == "runs" and cfg.device == "auto"


@pytest.mark.parametrize("group", GROUPS)
def test_every_option_of_every_group_composes(group: str) -> None:
    element = ["element=IIWA"] if group == "sampling" else []
    for option in options(group):
        extra = element if option in ("restricted", "smallscale", "holdout") else []
        cfg = compose("train", [f"{group}={option}", *extra])
        assert cfg[group] is not None


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    "preset", ["debug=tiny", *(f"experiment={o}" for o in options("experiment"))]
)
def test_presets_compose_with_every_command(command: str, preset: str) -> None:
    # restricted sweeps its elements; a single run names one
    compose(command, [preset, *(["element=IIWA"] if preset == "experiment=restricted" else [])])


# The commands each debug preset is for; the others are not offered it.
DEBUG_TARGETS = {"tiny": COMMANDS, "smoke": ("collect",)}


@pytest.mark.parametrize("preset", options("debug"))
def test_debug_presets_only_override_existing_keys(preset: str) -> None:
    for command in COMMANDS:
        if command in DEBUG_TARGETS[preset]:
            assert key_paths(compose(command, [f"debug={preset}"])) == key_paths(compose(command))
        else:
            with pytest.raises(ConfigError) as err:
                compose(command, [f"debug={preset}"])
            assert str(err.value).startswith(f"debug={preset} does not apply to compo {command}")


@pytest.mark.parametrize("command", COMMANDS)
def test_each_command_is_offered_the_debug_presets_that_apply(command: str) -> None:
    from compo_offline.config import debug_options

    offered = [p for p, targets in DEBUG_TARGETS.items() if command in targets]
    assert debug_options(command) == sorted(offered)


def test_a_debug_preset_that_does_not_apply_names_what_it_sets_and_those_that_do() -> None:
    with pytest.raises(ConfigError) as err:
        compose("train", ["debug=smoke"])
    assert str(err.value) == (
        "debug=smoke does not apply to compo train: it sets tasks, transitions_per_task, which "
        "compo train does not have; debug presets here: tiny"
    )
    with pytest.raises(ConfigError, match="unknown debug 'huge'; valid: smoke, tiny"):
        compose("train", ["debug=huge"])


@pytest.mark.parametrize("algo", options("algo"))
@pytest.mark.parametrize("network", [None, "mlp", "compositional"])
def test_algorithms_and_networks_combine(algo: str, network: str | None) -> None:
    cfg = compose("train", [f"algo={algo}"] + ([f"network={network}"] if network else []))
    assert cfg.algo.kind == algo.removeprefix("cp_")
    default_network = "compositional" if algo.startswith("cp_") else "mlp"
    assert cfg.network.name == (network or default_network)


def test_values_come_from_the_spec() -> None:
    iql = compose("train", ["algo=cp_iql"])
    assert (iql.algo.expectile, iql.algo.weight_temp, iql.algo.max_weight) == (0.7, 3.0, 100.0)
    assert (iql.algo.actor_learning_rate, iql.algo.steps) == (3e-4, 300_000)
    assert [m.hidden for m in iql.network.modules.values()] == [
        [32],
        [32, 32],
        [64, 64, 64],
        [64, 64, 64],
    ]
    assert [m.interface_depth for m in iql.network.modules.values()] == [-1, 1, 2, 3]
    table = compose("train", ["experiment=iql_table_lr"])
    assert table.algo.actor_learning_rate == table.algo.critic_learning_rate == 4e-3
    cp_table = compose("train", ["algo=cp_iql", "experiment=iql_table_lr"])
    assert (cp_table.network.name, cp_table.algo.actor_learning_rate) == ("compositional", 4e-3)
    bc = compose("train", ["algo=bc"])
    assert (bc.algo.learning_rate, bc.algo.steps, bc.network.hidden_sizes) == (
        1e-3,
        50_000,
        [256, 256],
    )


def test_split_seed_follows_seed_unless_given() -> None:
    assert compose("train", ["seed=4"]).split_seed == 4
    assert compose("train", ["seed=4", "split_seed=7"]).split_seed == 7
    split = compose("split")
    assert split.seed is None and split.sampling is None and split.out == "splits"


def test_published_folder_names_are_sampling_aliases() -> None:
    assert compose("train", ["sampling=default"]).sampling.name == "uniform"
    assert compose("train", ["sampling=holdout", "element=Plate"]).sampling.name == "restricted"


def test_datasets_map_to_store_folders() -> None:
    assert compose("train", ["dataset=medium-replay"]).dataset.folder == "medium-replay-subsampled"
    assert compose("train", ["dataset=warmstart"]).dataset.folder == "warmstart"
    assert compose("train", ["dataset=random"]).dataset.folder == "random"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["algo=sac"], "unknown algo 'sac'; valid: awac, bc, cp_awac, cp_bc, cp_cql, cp_iql, cp_td3bc, cql, iql, td3bc"),
        (["dataset=replay"], "unknown dataset 'replay'; valid: expert, medium, medium-replay, random, scripted, warmstart"),
        (["seeed=1"], "unknown config key 'seeed'; valid: "),
        (["+seeed=1"], "unknown config key 'seeed'; valid: "),
        (["algo.lr=1"], "unknown config key 'algo.lr' in algo; valid: kind, learning_rate"),
        (["+algo.lr=1"], "unknown config key 'algo.lr' in algo; valid: kind, learning_rate"),
        (["seed=abc"], "seed: Value 'abc' of type 'str' could not be converted to Integer"),
        (["seed=-2"], "seed must be >= 0 and <= 4294967295 (2**32 - 1), got -2"),
        (["seed"], "not an override: 'seed'"),
        (["sampling=restricted"], "sampling=restricted needs element="),
        (["element=IIWA"], "element=IIWA applies only to sampling=restricted or smallscale, not uniform"),
        (["sampling=smallscale", "element=Pnada"], "unknown element 'Pnada'"),
        (["device=gpu"], "device='gpu'; valid: auto, cpu, cuda"),
        (["algo.kind=sac"], "algo.kind='sac' is not known; valid: awac, bc, cql, iql, td3bc"),
        (["network=compositional", "+network.modules.gripper={hidden: [1]}"], "network.modules must be exactly"),
    ],
)  # fmt: skip
def test_bad_configs_give_one_line_errors(overrides: list[str], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        compose("train", overrides)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_unknown_command() -> None:
    with pytest.raises(ConfigError, match="no config for command 'fit'"):
        compose("fit")


@pytest.mark.parametrize(("launcher", "target"), [("local", "joblib"), ("slurm", "submitit")])
def test_launcher_configs_compose(launcher: str, target: str) -> None:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = hydra_compose("train", [f"hydra/launcher={launcher}"], return_hydra_config=True)
    assert target in cfg.hydra.launcher._target_.lower()


@pytest.mark.parametrize(
    ("command", "override", "message"),
    [
        ("train", "seed=99999999999999999999", "seed must be >= 0 and <= 4294967295"),
        ("train", "train.steps=0", "train.steps=0 is out of range; valid: >= 1"),
        ("train", "train.steps=-5", "train.steps=-5 is out of range; valid: >= 1"),
        ("train", "train.log_every=0", "train.log_every=0 is out of range; valid: >= 1"),
        ("train", "train.checkpoint_every=0", "train.checkpoint_every=0 is out of range"),
        ("train", "train.eval_every=-1", "train.eval_every=-1 is out of range; valid: null or >= 1"),
        ("train", "algo.learning_rate=-1", "algo.learning_rate=-1.0 is out of range; valid: a finite number > 0"),
        ("train", "algo.learning_rate=nan", "algo.learning_rate=nan is out of range"),
        ("train", "algo=iql algo.expectile=2", "algo.expectile=2.0 is out of range; valid: strictly between 0 and 1"),
        ("train", "algo=td3bc algo.policy_delay=0", "algo.policy_delay=0 is out of range; valid: >= 1"),
        ("train", "algo=cql algo.n_action_samples=0", "algo.n_action_samples=0 is out of range; valid: >= 1"),
        ("train", "algo=cp_cql algo.conservative_chunk_rows=-1", "algo.conservative_chunk_rows=-1 is out of range; valid: >= 0"),
        ("train", "algo=cql algo.alpha_learning_rate=-1e-4", "algo.alpha_learning_rate=-0.0001 is out of range; valid: a finite number >= 0"),
        ("train", "algo=awac algo.lam=0", "algo.lam=0.0 is out of range; valid: a finite number > 0"),
        ("train", "algo=td3bc algo.target_noise=-0.1", "algo.target_noise=-0.1 is out of range"),
        ("train", "network.hidden_sizes=[-1]", "network.hidden_sizes=[-1] is out of range; valid: a non-empty list"),
        ("train", "network.hidden_sizes=[]", "network.hidden_sizes=[] is out of range"),
        ("train", "network.activation=foo", "network.activation='foo' is out of range; valid: relu, tanh, identity"),
        ("train", "network=compositional network.modules.robot.hidden=[0]", "network.modules.robot.hidden=[0] is out of range"),
        ("train", "env.horizon=0", "env.horizon=0 is out of range; valid: >= 1"),
        ("collect", "transitions_per_task=0", "transitions_per_task=0 is out of range; valid: >= 1"),
        ("collect", "transitions_per_task=-5", "transitions_per_task=-5 is out of range"),
        ("collect", "workers=0", "workers=0 is out of range; valid: >= 1"),
        ("collect", "workers=-1", "workers=-1 is out of range"),
        ("collect", "dataset=warmstart behaviour.batch_size=0", "behaviour.batch_size=0 is out of range"),
        ("eval", "env.horizon=0", "env.horizon=0 is out of range"),
        ("collect", "env.controller=osc", "env.controller='osc' is out of range; valid: joint"),
    ],
)  # fmt: skip
def test_values_out_of_range_are_one_line_errors(command: str, override: str, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        compose(command, override.split())
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_the_schema_knows_the_networks_activations() -> None:
    from compo_offline.config import ACTIVATIONS
    from compo_offline.networks.compositional import ACTIVATIONS as BUILT

    assert set(ACTIVATIONS) == set(BUILT)


def test_the_paths_group_holds_the_data_and_run_folders() -> None:
    assert compose("train", ["paths=default"]) == compose("train")
    moved = compose("collect", ["data.root=/d", "paths.runs=/r"])
    assert (moved.data.root, moved.paths.runs) == ("/d", "/r")
    with pytest.raises(ConfigError, match="unknown paths 'cluster'; valid: default"):
        compose("train", ["paths=cluster"])


@pytest.mark.parametrize("command", ["collect", "train", "eval"])
def test_hydra_folders_lie_below_paths_runs(command: str) -> None:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(conf_dir()), job_name=command, version_base="1.3"):
        cfg = hydra_compose(command, ["paths.runs=/r"], return_hydra_config=True)
    sweep, run = str(cfg.hydra.sweep.dir), str(cfg.hydra.run.dir)
    assert sweep.startswith(f"/r/sweeps/{command}/20") and run.startswith(f"/r/hydra/{command}/")
    assert cfg.hydra.job.chdir is False
