"""Small file helpers shared by every writer in the project."""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Final

from compo_offline.errors import UserError

LOCK_FILE: Final = ".lock"


class DiskFull(UserError):
    """A write failed, or would fail, for lack of disk space; nothing half-written is left."""


class UnwritableFolder(UserError):
    """An output folder that cannot be created or written."""


_NO_SPACE: Final = (errno.ENOSPC, errno.EDQUOT)
_NOT_WRITABLE: Final = (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR)


def format_size(size: float) -> str:
    """Bytes as `12.3 GB`, or `45.6 MB` below a gigabyte."""
    return f"{size / 1e9:.1f} GB" if size >= 1e9 else f"{size / 1e6:.1f} MB"


def free_bytes(path: str | os.PathLike[str]) -> int:
    """Free bytes on the file system of `path` (of its nearest existing parent)."""
    folder = Path(path).absolute()
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return shutil.disk_usage(folder).free


def check_free_space(path: str | os.PathLike[str], needed: int, what: str) -> None:
    """Refuse before writing `what` (about `needed` bytes) under `path` if it cannot fit."""
    free = free_bytes(path)
    if needed > free:
        raise DiskFull(
            f"not enough free disk under {path}: {what} need about {format_size(needed)}, "
            f"{format_size(free)} is free"
        )


@contextmanager
def write_errors_reported(path: str | os.PathLike[str]) -> Iterator[None]:
    """Turn a write inside the block that fails for lack of space or permission into one line."""
    try:
        yield
    except OSError as err:
        if err.errno in _NO_SPACE:
            raise DiskFull(
                f"no space left on device writing {path}; {format_size(free_bytes(path))} free"
            ) from None
        if err.errno in _NOT_WRITABLE:
            where = err.filename if err.filename is not None else path
            raise UnwritableFolder(f"cannot write {where}: {err.strerror}") from None
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write `text` to `path` through a temporary file in the same folder, then rename.

    A reader never sees a half-written file: either the old content or the new one.
    """
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes | memoryview) -> Path:
    """`atomic_write_text` for bytes; a full disk or read-only folder is one line, no temporary."""
    target = Path(path)
    with write_errors_reported(target):
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        try:
            _write_fd(fd, data)
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600: give normal permissions
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return target


def _write_fd(fd: int, data: bytes | memoryview) -> None:
    with os.fdopen(fd, "wb") as f:
        f.write(data)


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

        self.path = path = make_folder(folder, what) / LOCK_FILE
        with write_errors_reported(path):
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


def make_folder(path: str | os.PathLike[str], what: str) -> Path:
    """Create `path` (and its parents) for writing `what`, or say in one line why not."""
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UnwritableFolder(f"cannot write {what} {folder}: {err.strerror or err}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        read_only = bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
        reason = "read-only file system" if read_only else "permission denied"
        raise UnwritableFolder(f"cannot write {what} {folder}: {reason}")
    return folder
