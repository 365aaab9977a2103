"""Small file helpers shared by every writer in the project."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Final

from compo_offline.errors import UserError

LOCK_FILE: Final = ".lock"


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write `text` to `path` through a temporary file in the same folder, then rename.

    A reader never sees a half-written file: either the old content or the new one.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give the file normal permissions
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes, read in 4 MiB pieces."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


class FolderInUse(UserError):
    """Another process writes into the folder (it holds the folder's lock)."""


class FolderLock:
    """An exclusive lock on a folder for as long as one process writes into it.

    `fcntl.flock` on `<folder>/.lock`, which holds the owner's pid for the error message; the
    kernel releases the lock when its holder exits, however it dies, so a stale lock is
    impossible. The file itself stays (deleting it would let two processes lock two files).
    """

    def __init__(self, folder: str | os.PathLike[str], what: str) -> None:
        import fcntl

        self.path = path = Path(folder) / LOCK_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fd: int | None = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 32, 0).decode(errors="replace").strip() or "unknown"
            self.release()
            raise FolderInUse(
                f"{what} {path.parent} is in use by another compo process (pid {holder}); "
                "wait for it to end or stop it"
            ) from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self, *, remove: bool = False) -> None:
        """Give the lock up (closing the file does); safe to call more than once.

        `remove=True` deletes the lock file too: only for a folder whose work is complete, where
        a process that locks a stale copy of the file finds nothing left to write.
        """
        if self._fd is not None:
            if remove:
                self.path.unlink(missing_ok=True)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
