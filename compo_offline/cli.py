"""The `compo` command line: parse, compose the config, call `run_<cmd>`, print a summary.

Nothing else happens here. Heavy modules (torch, mujoco) are imported only inside the run
functions that need them, so `compo --help` and `compo split` start fast.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import typer

from compo_offline import datasets
from compo_offline.errors import ReportedError, UserError

app = typer.Typer(
    name="compo",
    help="Offline compositional RL on the 256 CompoSuite tasks.",
    no_args_is_help=True,
    add_completion=True,  # compo --install-completion / --show-completion (bash, zsh, fish)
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
    bool,
    typer.Option(
        "--multirun",
        "-m",
        help="Sweep with Hydra: a,b lists, range(), glob(); hydra/launcher= runs the jobs.",
    ),
]
DatasetOpt = Annotated[
    str | None,
    typer.Option(
        "--dataset", help=f"Same as dataset=... ({', '.join(datasets.NAMES)}).", show_default=False
    ),
]
SamplingOpt = Annotated[
    str | None, typer.Option("--sampling", help="Same as sampling=...", show_default=False)
]
ElementOpt = Annotated[
    str | None, typer.Option("--element", help="Same as element=...", show_default=False)
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Same as seed=...", show_default=False)]


def _algo_options() -> str:
    """The `algo=` choices: conf/algo's options, one per registered algorithm and its cp_ version.

    Read from the config group, not the registry, so that `compo --help` imports no torch;
    tests/algos checks that the two agree.
    """
    from compo_offline.resources import conf_dir

    return ", ".join(sorted(path.stem for path in (conf_dir() / "algo").glob("*.yaml")))


AlgoOpt = Annotated[
    str | None,
    typer.Option("--algo", help=f"Same as algo=...: {_algo_options()}.", show_default=False),
]

F = TypeVar("F", bound=Callable[..., Any])


def _user_errors(func: F) -> F:
    """A UserError is one line on stderr and exit code 2, a ReportedError exit code 1."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except UserError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from None
        except ReportedError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(1) from None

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


def _no_multirun(multirun: bool, command: str) -> None:
    if multirun:
        raise UserError(f"--multirun: sweeps apply to collect, train and eval, not {command}")


def _sweep(command: str, overrides: list[str], *, resume: bool = False) -> None:
    """Run a Hydra sweep of `command`; name each failed job and exit 1 if any failed."""
    from compo_offline.sweep import run_sweep

    result = run_sweep(command, overrides, resume=resume)
    for line in result.failure_lines():
        typer.echo(line, err=True)
    ok = len(result.jobs) - len(result.failed)
    typer.echo(f"{ok} of {len(result.jobs)} jobs ok; index: {result.index}")
    if result.failed:
        raise typer.Exit(1)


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

    _no_multirun(multirun, "split")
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


@app.command(
    help=f"Collect a dataset with its behaviour agent: {datasets.help_line(collectable=True)}.",
    short_help="Collect a dataset: " + ", ".join(datasets.collected_by()) + ".",
)
@_user_errors
def collect(
    overrides: Overrides = None,
    dataset: DatasetOpt = None,
    seed: SeedOpt = None,
    multirun: Multirun = False,
) -> None:
    """Collect a dataset (the help text lists them from compo_offline.datasets)."""
    from compo_offline.collect import run_collect
    from compo_offline.config import compose

    args = merge_shorthands(overrides, dataset=dataset, seed=seed)
    if multirun:
        _sweep("collect", args)
        return
    for path in run_collect(compose("collect", args)):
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
    args = merge_shorthands(
        overrides, dataset=dataset, sampling=sampling, element=element, seed=seed, algo=algo
    )
    if multirun:
        _sweep("train", args, resume=resume)
        return
    from compo_offline.config import compose
    from compo_offline.runs import run_dir
    from compo_offline.train import TrainingInterrupted, run_train

    cfg = compose("train", args)
    try:
        result = run_train(cfg, resume=resume)
    except TrainingInterrupted as stopped:
        typer.echo(
            f"{stopped.signal_name}: stopped after update {stopped.step}; checkpoint saved in "
            f"{run_dir(cfg)}; --resume continues",
            err=True,
        )
        raise typer.Exit(130 if stopped.signal_name == "SIGINT" else 143) from None
    losses = ", ".join(f"{k} {v:.4g}" for k, v in result.final_losses.items())
    typer.echo(
        f"trained {result.steps} updates ({losses or 'already complete'}) in {result.run_dir}"
    )


@app.command("eval")
@_user_errors
def evaluate(
    args: Annotated[
        list[str] | None,
        typer.Argument(
            metavar="[RUN_DIR] [OVERRIDES]...",
            help="A finished run (or run=..., or the train overrides naming it) and overrides, "
            "e.g. eval.episodes=10 eval.video=true.",
            show_default=False,
        ),
    ] = None,
    dataset: DatasetOpt = None,
    sampling: SamplingOpt = None,
    element: ElementOpt = None,
    seed: SeedOpt = None,
    algo: AlgoOpt = None,
    multirun: Multirun = False,
) -> None:
    """Evaluate a trained agent online on its train and zero-shot tasks (writes RUN_DIR/eval/).

    `policy=scripted tasks=[...]` evaluates the scripted expert instead.
    """
    overrides = [a for a in args or [] if "=" in a or a.startswith("~")]
    folders = [a for a in args or [] if a not in overrides]
    if len(folders) > 1:
        raise UserError(f"one RUN_DIR at most, got {', '.join(folders)}; overrides are key=value")
    merged = merge_shorthands(overrides, run=folders[0] if folders else None, dataset=dataset,
                              sampling=sampling, element=element, seed=seed, algo=algo)  # fmt: skip
    if multirun:
        _sweep("eval", merged)
        return
    from compo_offline.config import compose
    from compo_offline.evaluate import run_eval

    result = run_eval(compose("eval", merged))
    for group, stats in result.summary["groups"].items():
        typer.echo(
            f"{group}: {stats['tasks']} tasks, {stats['episodes']} episodes, "
            f"mean return {stats['return']:.4g}, mean success {stats['success']:.3f}"
        )
    for path in (result.episodes_csv, result.summary_json, *result.videos):
        typer.echo(str(path))


@app.command()
@_user_errors
def report(
    args: Annotated[
        list[str] | None,
        typer.Argument(
            metavar="[RUNS_DIR] [OVERRIDES]...",
            help="The run tree (default: paths.runs) and overrides, e.g. out=tables.",
            show_default=False,
        ),
    ] = None,
    multirun: Multirun = False,
) -> None:
    """Write paper-style result tables (CSV, Markdown, LaTeX) and a figure of evaluated runs."""
    from compo_offline.config import compose
    from compo_offline.report import markdown_table, run_report

    _no_multirun(multirun, "report")
    overrides = [a for a in args or [] if "=" in a or a.startswith("~")]
    folders = [a for a in args or [] if a not in overrides]
    if len(folders) > 1:
        raise UserError(f"one RUNS_DIR at most, got {', '.join(folders)}; overrides are key=value")
    result = run_report(
        compose("report", merge_shorthands(overrides, runs=folders[0] if folders else None))
    )
    for line in result.warnings:
        typer.echo(f"warning: {line}", err=True)
    typer.echo(markdown_table(result.rows))
    for line in result.missing:
        typer.echo(line)
    for path in result.written:
        typer.echo(str(path))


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
        str, typer.Option("--dataset", help=", ".join(datasets.NAMES) + " (or a folder name).")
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
    import sys

    from compo_offline.data.export import run_data_export

    tasks = parse_task_selection(selection)
    # the loading bar on a terminal only: stdout is the written path, for scripts
    written = run_data_export(root, dataset, tasks, fmt, out, progress=sys.stderr.isatty())
    typer.echo(str(written))


@app.command()
@_user_errors
def demo(overrides: Overrides = None, seed: SeedOpt = None, multirun: Multirun = False) -> None:
    """Run the whole pipeline small: split, collect, train, eval, report, in a few minutes."""
    from compo_offline.config import compose
    from compo_offline.demo import run_demo

    _no_multirun(multirun, "demo")
    run_demo(compose("demo", merge_shorthands(overrides, seed=seed)), echo=typer.echo)


@app.command("config")
@_user_errors
def show_config(
    command: Annotated[str, typer.Argument(help="split, collect, train, eval, report or demo.")],
    overrides: Overrides = None,
    hydra: Annotated[
        bool,
        typer.Option(
            "--hydra", help="Also print hydra.launcher (shown anyway when an override sets hydra)."
        ),
    ] = False,
) -> None:
    """Print the composed config of COMMAND with the given overrides, and a sweep's launcher."""
    from compo_offline.config import compose, launcher_yaml, to_yaml

    overrides = overrides or []
    typer.echo(to_yaml(compose(command, overrides)), nl=False)
    if hydra or any(o.lstrip("+~").startswith(("hydra.", "hydra/")) for o in overrides):
        typer.echo(launcher_yaml(command, overrides), nl=False)


def main() -> None:
    """Entry point of the `compo` console script."""
    app()
