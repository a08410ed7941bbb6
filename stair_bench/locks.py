"""One writer per output: an exclusive lock beside a dataset file, a run folder or a report.

A lock is `fcntl.flock` on `<output>.lock` (a run folder's `.lock` inside it), with the
holder's PID written in it. The kernel drops a flock when its process dies, however it dies
(kill -9, an OOM kill), so a lock left by a dead process is simply taken over; a live holder
makes the second writer stop in one line that names it. Locks are advisory: they guard
stair-bench against itself (two `generate`s on one file, `eval` of a run while it trains).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from stair_bench.errors import StairBenchError


class LockedError(StairBenchError):
    """Another live process is writing the same output."""


def lock_path(output: Path) -> Path:
    output = Path(output)
    return output / ".lock" if output.is_dir() else output.with_name(output.name + ".lock")


class Lock:
    """A held output lock. `check()` before each change: the lock file on disk must still be
    the one this process holds (a deleted or replaced lock file lets a second writer in)."""

    def __init__(self, path: Path, fd: int, output: Path) -> None:
        self.path, self.fd, self.output = path, fd, output

    def ours(self) -> bool:
        try:
            return os.stat(self.path).st_ino == os.fstat(self.fd).st_ino
        except FileNotFoundError:
            return False

    def check(self) -> None:
        if not self.ours():
            raise LockLostError(
                f"{self.path} was removed or replaced while this process held it, so another writer may be "
                f"writing {self.output}: stopped before changing it further; once nothing else writes it, "
                "run the command again"
            )

    def __fspath__(self) -> str:
        return str(self.path)


class LockLostError(StairBenchError):
    """The lock file of an output this process writes was removed or replaced under it."""


@contextlib.contextmanager
def exclusive(output: str | os.PathLike, what: str = "") -> Iterator[Lock]:
    """Hold `output`'s lock for the block; LockedError at once if a live process holds it."""
    path = lock_path(Path(output))
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(10):  # the file may be removed between our open and our flock: take the one on disk
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise LockedError(
                f"{output} is being written by {holder}, so {what or 'this command'} cannot write it now; wait "
                "for that one to finish or stop it, then run again"
            ) from None
        lock = Lock(path, fd, Path(output))
        if lock.ours():
            break
        os.close(fd)
    else:
        raise LockedError(f"{path} keeps being removed while this process takes it; is another tool deleting it?")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"PID {os.getpid()} on {socket.gethostname()}".encode(), 0)
        yield lock
    finally:
        os.close(fd)  # releases the flock; the file stays (removing it would race a new holder)


def wait_for(output: str | os.PathLike) -> None:
    """Block until no process holds `output`'s lock (another run generating the data a run needs)."""
    path = lock_path(Path(output))
    if not path.exists():
        return
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    finally:
        os.close(fd)
