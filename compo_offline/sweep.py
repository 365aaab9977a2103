"""`compo <collect|train|eval> -m`: Hydra sweeps over the same `run_<cmd>` as a single run.

Hydra's compose API cannot sweep, so this module hands a job function to Hydra's own multirun
machinery, which expands the sweep (comma lists, `range()`, `glob()`, `hydra.sweeper.params` of an
`experiment=` preset) and runs the jobs through the chosen `hydra/launcher` (basic, joblib,
submitit_local, submitit_slurm). Each job turns Hydra's config into the typed config, calls the
run function and records itself in `<sweep dir>/jobs/<num>.json`: a failed job is recorded and
returns, so the other jobs go on. The sweep folder is `hydra.sweep.dir` of
`conf/hydra/default.yaml`, `<paths.runs>/sweeps/<command>/<timestamp>/` (Hydra's per-job folders,
`.submitit/`), and `index.jsonl` there merges the job records, one line per job, once the
launcher returns.

On Slurm (`hydra/launcher=slurm` or `submitit_slurm`) the sweep also watches its jobs: a job still
PENDING after `COMPO_PENDING_NOTICE_S` seconds (default 120) is named once with Slurm's reason (a
job asking more CPUs or memory than any node has waits forever), Ctrl-C cancels the submitted
jobs, and a cluster without accounting (where every `sacct` poll of submitit fails) is said once;
job states then come from the jobs' result files.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Final

from omegaconf import DictConfig

from compo_offline.config import (
    ConfigError,
    check_debug,
    register_schemas,
    typed_config,
    unknown_key,
)
from compo_offline.errors import UserError
from compo_offline.io import atomic_write_text
from compo_offline.resources import conf_dir

SWEEP_COMMANDS: Final = ("collect", "train", "eval")
JOBS: Final = "jobs"  # one record per job, written by the job itself
INDEX: Final = "index.jsonl"  # all records, merged at the end of the sweep

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SweepResult:
    """The sweep folder, its merged index and one record per job (sorted by job number)."""

    sweep_dir: Path
    index: Path
    jobs: list[dict[str, Any]]

    @property
    def failed(self) -> list[dict[str, Any]]:
        """The records of the jobs that did not end ok (failed, or never finished)."""
        return [job for job in self.jobs if job["status"] != "ok"]

    def failure_lines(self) -> list[str]:
        """One line per failed job: its number, the overrides that set it apart, the error."""
        sets = [set(job["overrides"]) for job in self.jobs]
        common = set.intersection(*sets) if len(sets) > 1 else set()
        return [
            f"job {job['job']} failed ({' '.join(o for o in job['overrides'] if o not in common)})"
            f": {job['error']}"
            for job in self.failed
        ]


def _now() -> str:
    return datetime.now().isoformat(timespec="seconds")


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or "(no message)"
    return text if isinstance(err, UserError) else f"{type(err).__name__}: {text}"


def _run(command: str, cfg: DictConfig, resume: bool) -> None:
    if command == "train":
        from compo_offline.train import run_train

        run_train(cfg, resume=resume, progress=False)
    elif command == "collect":
        from compo_offline.collect import run_collect

        run_collect(cfg, progress=False)
    else:
        from compo_offline.evaluate import run_eval

        run_eval(cfg, progress=False)


def _output(command: str, cfg: DictConfig) -> Path:
    """Where the job writes: its run directory, or the dataset folder for collect."""
    from compo_offline.runs import eval_target, run_dir

    if command == "train":
        return run_dir(cfg)
    if command == "eval":
        return eval_target(cfg)
    return Path(cfg.data.root) / cfg.dataset.folder


def _quoted(value: str) -> str:
    """`value` as a quoted Hydra override value: spaces, commas and quotes stay literal."""
    # Hydra's grammar: in a quoted value a quote is escaped by a backslash, and backslashes
    # that precede a quote or end the value are doubled
    body = re.sub(r"(\\*)'", lambda m: 2 * m[1] + "\\'", value)
    body = re.sub(r"(\\+)$", lambda m: 2 * m[1], body)
    return f"'{body}'"


def _job(command: str, resume: bool, raw: DictConfig) -> dict[str, Any]:
    """One sweep job (Hydra's task function): run it, record how it ended, never raise."""
    from hydra.core.hydra_config import HydraConfig

    job = HydraConfig.get()
    record: dict[str, Any] = {
        "job": int(job.job.num),
        "overrides": list(job.overrides.task),
        "status": "running",
        "error": None,
        "output": None,
        "start": _now(),
        "end": None,
    }
    path = Path(job.sweep.dir) / JOBS / f"{record['job']}.json"
    atomic_write_text(path, json.dumps(record) + "\n")
    try:
        cfg = typed_config(command, raw)
        record["output"] = str(_output(command, cfg))
        _run(command, cfg, resume)
        record["status"] = "ok"
    except Exception as err:  # a failed job must not stop the sweep: record it and go on
        record.update(status="failed", error=_one_line(err))
        log.error("job %d failed: %s", record["job"], record["error"],
                  exc_info=not isinstance(err, UserError))  # fmt: skip
    record["end"] = _now()
    atomic_write_text(path, json.dumps(record) + "\n")
    return record


def _merge(sweep_dir: Path) -> SweepResult:
    """Read the job records; a job that never wrote its end counts as failed."""
    jobs = []
    for path in (sweep_dir / JOBS).glob("*.json"):
        job = json.loads(path.read_text())
        if job["status"] == "running":
            job.update(status="failed", error="the job did not finish (killed or timed out)")
        jobs.append(job)
    jobs.sort(key=lambda job: job["job"])
    index = atomic_write_text(sweep_dir / INDEX, "".join(json.dumps(job) + "\n" for job in jobs))
    return SweepResult(sweep_dir, index, jobs)


def _check_jobs(command: str, hydra: Any, master: DictConfig) -> None:
    """Expand the sweep as Hydra's basic sweeper will and type-check every job's config.

    A bad value is one line before any job starts, not one failure per job.
    """
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    params = master.hydra.sweeper.get("params") or {}
    arguments = [*(f"{k}={v}" for k, v in params.items()), *master.hydra.overrides.task]
    parser = OverridesParser.create(config_loader=hydra.config_loader)
    parsed = parser.parse_overrides(arguments)
    jobs = BasicSweeper.split_arguments(parsed, None)[0]
    if not jobs:
        empty = [o.input_line for o in parsed if o.is_sweep_override()]
        raise ConfigError(
            f"the sweep {' '.join(e for e in empty if e)} expands to no job; "
            "give each swept key at least one value"
        )
    common = set.intersection(*(set(job) for job in jobs)) if len(jobs) > 1 else set()
    for number, job in enumerate(jobs):
        try:
            typed_config(command, hydra.config_loader.load_sweep_config(master, list(job)))
        except ConfigError as err:
            own = " ".join(o for o in job if o not in common)
            raise ConfigError(f"job {number} ({own}): {err}") from None


# --- Slurm -------------------------------------------------------------------------------------

PENDING_NOTICE_ENV: Final = "COMPO_PENDING_NOTICE_S"
_PENDING_NOTICE_S: Final = 120.0
_SQUEUE_POLL_S: Final = 5.0


def pending_notices(
    squeue: str, pending_since: dict[str, float], now: float, after_s: float
) -> list[str]:
    """Lines for jobs PENDING longer than `after_s`, from `squeue -h -o %i|%T|%r` output.

    `pending_since` maps each job id to when it was first seen pending (updated in place); a job
    is named once, the first time it is past `after_s`.
    """
    lines = []
    for row in squeue.splitlines():
        job, _, rest = row.strip().partition("|")
        state, _, reason = rest.partition("|")
        if state != "PENDING":
            pending_since.pop(job, None)
            continue
        since = pending_since.setdefault(job, now)
        if since >= 0 and now - since >= after_s:
            pending_since[job] = -1.0  # named: not again
            lines.append(
                f"Slurm job {job} is still PENDING after {now - since:.0f} s, reason: {reason}. "
                "If no node has the CPUs, memory or GPUs it asks for, it waits forever: lower "
                "hydra.launcher.cpus_per_task / mem_gb / gpus_per_node or pick another "
                "hydra.launcher.partition (compo config <command> hydra/launcher=slurm shows them)"
            )
    return lines


def _pending_notice_s() -> float:
    value = os.environ.get(PENDING_NOTICE_ENV, str(_PENDING_NOTICE_S))
    try:
        seconds = float(value)
    except ValueError:
        seconds = -1.0
    if not seconds > 0:
        raise UserError(f"{PENDING_NOTICE_ENV}={value!r}: give a number of seconds > 0")
    return seconds


def _warn(message: str) -> None:
    # stderr directly: Hydra's multirun points the root logger at stdout once it starts
    print(f"warning: {message}", file=sys.stderr, flush=True)


def _slurm_command(*args: str) -> subprocess.CompletedProcess[str]:
    """Run a Slurm client quietly; a missing one is a failed call, not a crash."""
    try:
        return subprocess.run(args, capture_output=True, text=True, check=False)
    except OSError as err:
        return subprocess.CompletedProcess(args, 127, "", f"{args[0]}: {err.strerror}")


def _slurm_watcher_class() -> type:
    """submitit's Slurm watcher, told once that sacct fails instead of trying it every poll."""
    from submitit.slurm.slurm import SlurmInfoWatcher

    class SweepWatcher(SlurmInfoWatcher):
        def __init__(self, delay_s: int) -> None:
            super().__init__(delay_s=delay_s)
            self.submitted: list[str] = []
            probe = _slurm_command("sacct", "-n", "-X", "-j", "1")
            self.accounting = probe.returncode == 0
            if not self.accounting:
                reason = (probe.stderr.strip().splitlines() or ["no message"])[0]
                _warn(f"sacct fails ({reason}): job states come from the jobs' files")

        def register_job(self, job_id: str) -> None:
            super().register_job(job_id)
            self.submitted.append(job_id)

        def _make_command(self) -> list[str] | None:
            return super()._make_command() if self.accounting else None

    return SweepWatcher


@contextlib.contextmanager
def _watch_slurm() -> Iterator[None]:
    """Watch the jobs a Slurm sweep submits: pending notices, cancel on Ctrl-C, quiet sacct."""
    from submitit.core.utils import FailedJobError
    from submitit.slurm.slurm import SlurmJob

    after_s = _pending_notice_s()
    before = SlurmJob.watcher
    watcher = _slurm_watcher_class()(delay_s=before._delay_s)
    SlurmJob.watcher = watcher
    stop = threading.Event()

    def pending() -> None:
        since: dict[str, float] = {}
        while not stop.wait(min(_SQUEUE_POLL_S, after_s)):
            if not watcher.submitted:
                continue
            queue = _slurm_command(
                "squeue", "-h", "-o", "%i|%T|%r", "-j", ",".join(watcher.submitted)
            )
            for line in pending_notices(queue.stdout, since, time.monotonic(), after_s):
                _warn(line)

    thread = threading.Thread(target=pending, name="slurm-pending", daemon=True)
    thread.start()
    try:
        yield
    except FailedJobError as err:  # sbatch refused, e.g. more memory than any node has
        lines = [line for line in str(err).splitlines() if line.strip()]
        raise UserError(f"Slurm refused the jobs: {'; '.join(lines)}") from None
    except KeyboardInterrupt:
        if watcher.submitted:
            cancel = _slurm_command("scancel", *watcher.submitted)
            done = "cancelled" if cancel.returncode == 0 else f"could not cancel ({cancel.stderr})"
            _warn(f"{done} Slurm jobs {' '.join(watcher.submitted)}")
        raise
    finally:
        stop.set()
        thread.join()
        SlurmJob.watcher = before


def run_sweep(command: str, overrides: list[str], *, resume: bool = False) -> SweepResult:
    """Run the sweep of `command` the overrides describe; see the module docstring."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from hydra.types import RunMode
    from omegaconf.errors import OmegaConfBaseException

    if command not in SWEEP_COMMANDS:
        raise ConfigError(f"sweeps apply to {', '.join(SWEEP_COMMANDS)}, not {command}")
    for override in overrides:
        if "=" not in override and not override.startswith("~"):
            raise ConfigError(f"not an override: {override!r}; write key=value, e.g. seed=0,1")
    check_debug(command, overrides)
    args = [*overrides, "hydra.mode=MULTIRUN"]
    task = functools.partial(_job, command, resume)
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    register_schemas(command)
    with initialize_config_dir(config_dir=str(conf_dir()), job_name=command, version_base="1.3"):
        hydra = GlobalHydra.instance().hydra
        assert hydra is not None
        try:
            # composed once up front: bad overrides fail before any job, and it names the folder
            master = hydra.compose_config(command, args, run_mode=RunMode.MULTIRUN)
            sweep_dir = Path(str(master.hydra.sweep.dir))
            _check_jobs(command, hydra, master)
            if sweep_dir.exists():  # another sweep of this command started in the same second
                raise ConfigError(f"sweep folder {sweep_dir} exists already; start again")
            # the launch composes again, seconds later: it must find the same folder
            pinned = [*args, f"hydra.sweep.dir={_quoted(str(sweep_dir))}"]
            on_slurm = "SlurmLauncher" in str(master.hydra.launcher.get("_target_"))
            try:  # a job whose config Hydra cannot build fails the launch: merge what ran
                with _watch_slurm() if on_slurm else contextlib.nullcontext():
                    hydra.multirun(config_name=command, task_function=task, overrides=pinned)
            finally:
                result = _merge(sweep_dir)
        except (HydraException, OmegaConfBaseException) as err:
            message = str(err).partition("Config search path")[0]  # the rest lists folders
            launcher_key = re.match(r"Could not override '(hydra\.launcher\.[^']+)'", message)
            if launcher_key:  # name the launchers that have the key
                raise unknown_key(command, overrides, launcher_key[1]) from None
            raise ConfigError(f"bad sweep: {' '.join(message.split())}") from None
    return result
