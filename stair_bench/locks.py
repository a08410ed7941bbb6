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


@contextlib.contextmanager
def exclusive(output: str | os.PathLike, what: str = "") -> Iterator[Path]:
    """Hold `output`'s lock for the block; LockedError at once if a live process holds it."""
    path = lock_path(Path(output))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            raise LockedError(
                f"{output} is being written by {holder}{f' ({what})' if what else ''}; wait for it to finish "
                "or stop it, then run again"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"PID {os.getpid()} on {socket.gethostname()}".encode(), 0)
        yield path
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
