"""Worker processes that never outlive the process that started them.

A worker killed with its parent cannot race a rerun on the same files or commit data nobody
asked for any more. `exit_with_parent(pid)`, called first thing in a worker, asks Linux to
SIGKILL the worker when its parent dies (`PR_SET_PDEATHSIG`); elsewhere a daemon thread polls
the parent's pid. `parent_alive()` is the check a writer makes before its commit point, for the
moment between the parent's death and the signal's delivery.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from typing import Final

_PR_SET_PDEATHSIG: Final = 1
_POLL_S: Final = 1.0

_parent: int | None = None  # the pid this process watches, once exit_with_parent ran


def exit_with_parent(parent: int) -> None:
    """End this process (SIGKILL) as soon as `parent`, the pid that started it, is gone."""
    global _parent
    _parent = parent
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    else:
        threading.Thread(target=_watch, name="parent-watch", daemon=True).start()
    if not parent_alive():  # died before the request took effect
        os._exit(1)


def parent_alive() -> bool:
    """False once the watched parent died; True in a process that watches none."""
    return _parent is None or os.getppid() == _parent


def _watch() -> None:
    while parent_alive():
        time.sleep(_POLL_S)
    os.kill(os.getpid(), signal.SIGKILL)


def describe_exit(code: int | None) -> str:
    """How a process ended, from its exit code: `exit code 3`, `killed by SIGKILL`."""
    if code is None:
        return "it closed its pipe but is still running"
    if code >= 0:
        return f"exit code {code}"
    try:
        return f"killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"killed by signal {-code}"
