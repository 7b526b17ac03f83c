"""One command at a time per output folder: an advisory lock on OUT/.stereocal.lock (fcntl.flock) that ingest,
train and calibrate hold while they write there.

Two ingests into one --out would otherwise both exit 0 with only the second's shards left. The lock is the
kernel's: it goes with the process that held it, however that process ends (a crash or SIGKILL leaves no stale
lock, at most the file, which the next command takes over). The file holds the owner's command and pid for the
error message, and is removed when its command ends.
"""

from __future__ import annotations

import errno
import fcntl
import os
from contextlib import contextmanager
from pathlib import Path

LOCK_NAME = ".stereocal.lock"


class LockError(OSError):
    """The output folder is in use by another command."""


@contextmanager
def out_lock(out: Path, command: str):
    """Hold OUT's lock for the block; LockError naming the holder where another command has it. OUT is created if
    needed (and removed again on the way out when it is still empty); the lock file goes at the end."""
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    fd = _locked(path)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pipeline {command} (pid {os.getpid()})\n".encode(), 0)
        yield path
    finally:
        path.unlink(missing_ok=True)   # before the lock goes: whoever opens the name next makes a new file
        os.close(fd)
        if created and not any(out.iterdir()):
            out.rmdir()


def _locked(path: Path) -> int:
    """An fd of `path` holding its flock. A file its holder unlinked while we opened it is not the lock any more
    (the next one is a new file under the name): we try again on the name."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another command"
            os.close(fd)
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise LockError(f"{path.parent}: in use by {holder} (lock {path}): wait for it to finish, or give "
                            "another output folder") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)
