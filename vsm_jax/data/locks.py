"""One writer per directory: an advisory lock file (`fcntl.flock`) that a second writer of the
same directory (a training run, a collection) finds held and refuses on, naming the holder.

The kernel drops the lock when its process ends, however it ends (SIGKILL included), so a
stale lock file never blocks the next run; the file itself stays and is reused.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import sys
from pathlib import Path

LOCK_NAME = ".lock"


class DirectoryLocked(OSError):
    """The directory is being written by another process."""

    def __str__(self) -> str:
        return str(self.strerror)


def _holder(path: Path) -> str:
    try:
        text = path.read_text().strip()
    except OSError:
        return ""
    return f" ({text})" if text else ""


@contextlib.contextmanager
def directory_lock(directory: str | os.PathLike, what: str = "writing"):
    """Holds `<directory>/.lock` exclusively for the block (creating the directory); raises
    DirectoryLocked naming the directory and the holder's pid and command when another
    process holds it."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    path = d / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            raise DirectoryLocked(
                errno.EBUSY,
                f"{d} is in use by another process{_holder(path)}; wait for it to finish or "
                "use another directory",
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} {what}: {' '.join(sys.argv)[:200]}".encode())
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
