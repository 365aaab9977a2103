"""The `compo` command line: parse, compose the config, call `run_<cmd>`, print a summary.

Nothing else happens here. Heavy modules (torch, mujoco) are imported only inside the run
functions that need them, so `compo --help` and `compo split` start fast.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import typer

from compo_offline.errors import UserError

app = typer.Typer(
    name="compo",
    help="Offline compositional RL on the 256 CompoSuite tasks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

Overrides = Annotated[
    list[str] | None,
    typer.Argument(
        help="Hydra overrides, e.g. sampling=restricted element=IIWA seed=3.", show_default=False
    ),
]
Multirun = Annotated[
    bool, typer.Option("--multirun", "-m", help="Sweep over comma-separated override values.")
]
DatasetOpt = Annotated[
    str | None, typer.Option("--dataset", help="Same as dataset=...", show_default=False)
]
SamplingOpt = Annotated[
    str | None, typer.Option("--sampling", help="Same as sampling=...", show_default=False)
]
ElementOpt = Annotated[
    str | None, typer.Option("--element", help="Same as element=...", show_default=False)
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Same as seed=...", show_default=False)]
AlgoOpt = Annotated[str | None, typer.Option("--algo", help="Same as algo=...", show_default=False)]

F = TypeVar("F", bound=Callable[..., Any])


def _user_errors(func: F) -> F:
    """Turn a UserError into one line on stderr and exit code 2, without a traceback."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except UserError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def merge_shorthands(overrides: list[str] | None, **options: object) -> list[str]:
    """Append `key=value` for each option given; contradicting an override is an error."""
    from compo_offline.config import ConfigError

    merged = list(overrides or [])
    for key, value in options.items():
        if value is None:
            continue
        given = [o.partition("=")[2] for o in merged if o.partition("=")[0].lstrip("+") == key]
        if any(v != str(value) for v in given):
            raise ConfigError(
                f"--{key.replace('_', '-')} {value} conflicts with the override {key}={given[0]}; "
                "give one of them"
            )
        if not given:
            merged.append(f"{key}={value}")
    return merged


def _no_multirun(multirun: bool) -> None:
    if multirun:
        raise UserError("--multirun: sweeps are not implemented yet; run one job per command")


@app.command()
@_user_errors
def split(
    overrides: Overrides = None,
    check: Annotated[
        bool, typer.Option("--check", help="Validate the given published-format files instead.")
    ] = False,
    sampling: SamplingOpt = None,
    element: ElementOpt = None,
    seed: SeedOpt = None,
    out: Annotated[
        str | None, typer.Option("--out", help="Same as out=...", show_default=False)
    ] = None,
    multirun: Multirun = False,
) -> None:
    """Write train / zero-shot task lists, or check split files with --check FILE...

    Without sampling=, every family; without element=, every element; without seed=, seeds 0-9.
    """
    from compo_offline.splits import SplitError, check_split_file

    _no_multirun(multirun)
    if check:
        if not overrides:
            raise UserError("--check needs one or more split files: compo split --check FILE...")
        failed = 0
        for file in overrides:
            try:
                typer.echo(check_split_file(file).summary())
            except SplitError as err:
                typer.echo(f"FAIL {err}", err=True)
                failed += 1
        if failed:
            typer.echo(f"{failed} of {len(overrides)} split files failed the checks", err=True)
            raise typer.Exit(1)
        return

    from compo_offline.config import compose
    from compo_offline.splits import run_split

    args = merge_shorthands(overrides, sampling=sampling, element=element, seed=seed, out=out)
    for written in run_split(compose("split", args)):
        typer.echo(str(written))


def _not_implemented(command: str) -> None:
    typer.echo(f"compo {command}: not implemented yet", err=True)
    raise typer.Exit(1)


def _config_command(name: str, summary: str) -> None:
    """Register a config-driven command whose run function does not exist yet."""

    @_user_errors
    def command(
        overrides: Overrides = None,
        dataset: DatasetOpt = None,
        sampling: SamplingOpt = None,
        element: ElementOpt = None,
        seed: SeedOpt = None,
        algo: AlgoOpt = None,
        multirun: Multirun = False,
    ) -> None:
        from compo_offline.config import compose

        _no_multirun(multirun)
        args = merge_shorthands(
            overrides, dataset=dataset, sampling=sampling, element=element, seed=seed, algo=algo
        )
        compose(name, args)  # bad overrides still get their one-line error
        _not_implemented(name)

    command.__doc__ = summary
    app.command(name)(command)


@app.command()
@_user_errors
def collect(
    overrides: Overrides = None,
    dataset: DatasetOpt = None,
    seed: SeedOpt = None,
    multirun: Multirun = False,
) -> None:
    """Collect an offline dataset with behaviour agents (warmstart so far: per-task SAC)."""
    from compo_offline.collect import run_collect
    from compo_offline.config import compose

    _no_multirun(multirun)
    for path in run_collect(
        compose("collect", merge_shorthands(overrides, dataset=dataset, seed=seed))
    ):
        typer.echo(str(path))


@app.command()
@_user_errors
def train(
    overrides: Overrides = None,
    dataset: DatasetOpt = None,
    sampling: SamplingOpt = None,
    element: ElementOpt = None,
    seed: SeedOpt = None,
    algo: AlgoOpt = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run's last checkpoint up to train.steps.")
    ] = False,
    multirun: Multirun = False,
) -> None:
    """Train an offline agent (bc, iql, cp_bc, cp_iql) on the train tasks of a split."""
    from compo_offline.config import compose
    from compo_offline.train import run_train

    _no_multirun(multirun)
    args = merge_shorthands(
        overrides, dataset=dataset, sampling=sampling, element=element, seed=seed, algo=algo
    )
    result = run_train(compose("train", args), resume=resume)
    losses = ", ".join(f"{k} {v:.4g}" for k, v in result.final_losses.items())
    typer.echo(
        f"trained {result.steps} updates ({losses or 'already complete'}) in {result.run_dir}"
    )


_config_command(
    "eval", "Evaluate a trained agent online on train and zero-shot tasks (not implemented yet)."
)
_config_command("report", "Write paper-style result tables and plots (not implemented yet).")


data_app = typer.Typer(
    name="data",
    help="Inspect, verify and export datasets: info, verify, export.",
    no_args_is_help=True,
)
app.add_typer(data_app)

DataPath = Annotated[
    str,
    typer.Argument(
        help="A dataset root, one dataset's folder or a data.hdf5 file.", show_default=False
    ),
]


@data_app.command("info")
@_user_errors
def data_info(
    path: DataPath,
    tasks: Annotated[bool, typer.Option("--tasks", help="Also print one line per task.")] = False,
) -> None:
    """Tasks, rows, episodes, success rate and returns of each dataset at PATH."""
    from compo_offline.data.info import format_info, run_data_info

    for line in format_info(run_data_info(path), per_task=tasks):
        typer.echo(line)


@data_app.command("verify")
@_user_errors
def data_verify(
    path: DataPath,
    expect_rows: Annotated[
        int | None,
        typer.Option("--expect-rows", help="Warn about files with another row count."),
    ] = None,
    strict: Annotated[bool, typer.Option("--strict", help="Treat warnings as errors.")] = False,
) -> None:
    """Check every data file at PATH: one line per problem, exit 1 on any error."""
    from compo_offline.data.verify import verify_path

    result = verify_path(path, expect_rows=expect_rows, strict=strict)
    for problem in result.problems:
        typer.echo(problem.line())
    typer.echo(result.summary())
    if result.errors:
        raise typer.Exit(1)


def parse_task_selection(args: list[str] | None) -> list[str] | None:
    """The task names of a `tasks=[A,B]` argument (also `tasks=A,B`); None when not given."""
    tasks = None
    for arg in args or []:
        key, sep, value = arg.partition("=")
        if key != "tasks" or not sep:
            raise UserError(
                f"unknown argument {arg!r}; valid: tasks=[Robot_Object_Obstacle_Objective,...]"
            )
        inner = value.strip().removeprefix("[").removesuffix("]")
        tasks = [name.strip().strip("'\"") for name in inner.split(",") if name.strip()]
    return tasks


@data_app.command("export")
@_user_errors
def data_export(
    root: DataPath,
    dataset: Annotated[
        str, typer.Option("--dataset", help="expert, medium, warmstart, random, medium-replay.")
    ],
    fmt: Annotated[str, typer.Option("--format", help="minari or npz.")],
    out: Annotated[str, typer.Option("--out", help="The .npz file, or the Minari datasets root.")],
    selection: Annotated[
        list[str] | None,
        typer.Argument(
            help="tasks=[A,B]: the tasks to export (default: all found).", show_default=False
        ),
    ] = None,
) -> None:
    """Export tasks of a dataset as a Minari dataset or a D4RL-style .npz with next_observations."""
    from compo_offline.data.export import run_data_export

    written = run_data_export(root, dataset, parse_task_selection(selection), fmt, out)
    typer.echo(str(written))


@app.command()
@_user_errors
def demo(overrides: Overrides = None, seed: SeedOpt = None) -> None:
    """Run the whole pipeline, small: every stage that exists, saying which were skipped."""
    from compo_offline.config import compose
    from compo_offline.demo import run_demo

    for stage in run_demo(compose("demo", merge_shorthands(overrides, seed=seed))):
        typer.echo(stage.line())


@app.command("config")
@_user_errors
def show_config(
    command: Annotated[str, typer.Argument(help="split, collect, train, eval, report or demo.")],
    overrides: Overrides = None,
) -> None:
    """Print the composed config of COMMAND with the given overrides."""
    from compo_offline.config import compose, to_yaml

    typer.echo(to_yaml(compose(command, overrides or [])), nl=False)


def main() -> None:
    """Entry point of the `compo` console script."""
    app()
