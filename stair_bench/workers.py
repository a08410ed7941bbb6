"""Worker processes shared by `generate` and `eval`: a capped count, and a dead worker told.

`multiprocessing.Pool` waits forever for a job whose worker was killed (an OOM kill, kill -9);
`concurrent.futures.ProcessPoolExecutor` breaks instead, and `results` turns that into one
line naming the worker and its exit code. Workers are spawned, not forked: a forked child
would inherit the parent's GL and torch state.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from stair_bench.errors import StairBenchError


class WorkerDiedError(StairBenchError):
    """A worker process ended without finishing its job."""


def die_with_parent() -> None:
    """Ask the kernel to end this process when its parent dies (Linux; elsewhere nothing): a
    worker whose driver was killed with -9 would otherwise run on, orphaned."""
    if sys.platform != "linux":
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent was gone before the call
        os._exit(1)


def _child_init(initializer: Callable[..., None] | None, initargs: tuple) -> None:
    die_with_parent()
    if initializer is not None:
        initializer(*initargs)


def cap_workers(requested: int, jobs: int, what: str) -> int:
    """`requested` capped at the jobs there are and the cores this process may use (a note on
    stderr when capped): more processes than either only add start-up time and memory."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    usable = max(1, min(requested, jobs, cores))
    if usable < requested:
        print(f"{what}: --workers {requested} capped at {usable} ({jobs} jobs, {cores} cores)", file=sys.stderr)
    return usable


def results(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    what: str,
    kept: Callable[[], str],
    ordered: bool = True,
    initializer: Callable[..., None] | None = None,
    initargs: tuple = (),
) -> Iterator[tuple[int, Any]]:
    """(job index, fn(job)) for every job: in job order (`ordered`) or as they finish. With one
    worker the jobs run here. A worker that dies raises WorkerDiedError, whose line ends with
    `kept()`: what the caller has kept of the finished jobs at that moment."""
    if workers <= 1:
        for i, job in enumerate(jobs):
            yield i, fn(job)
        return
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_child_init,
                               initargs=(initializer, initargs))  # fmt: skip
    futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
    processes = list(getattr(pool, "_processes", {}).values())  # started by the first submits
    clean = False
    try:
        if ordered:
            for future, i in futures.items():
                yield i, future.result()
        else:
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    yield futures[future], future.result()
        clean = True
    except BrokenProcessPool as e:
        who = _who_died(processes, e)
        raise WorkerDiedError(
            f"{what}: {who} (killed, or out of memory); {kept()}. Run the same command again to continue, "
            "with fewer --workers if memory is short"
        ) from None
    finally:
        if clean:
            pool.shutdown(wait=True)
        else:  # an error, Ctrl-C or a consumer that stopped early: do not wait for queued jobs
            pool.shutdown(wait=False, cancel_futures=True)
            for p in processes:
                if p.is_alive():
                    p.terminate()


def _who_died(processes: list, error: BaseException) -> str:
    """The worker(s) that ended on their own (not the siblings the pool then terminated)."""
    if error.__cause__ is not None and "unpickl" in str(error.__cause__).lower():
        return f"a worker's result could not be read back ({error.__cause__})"
    # The pool's own thread reaps its workers too; a poll that loses that race reads None for a
    # process already gone, so read again until every code is in (or a few seconds pass).
    deadline = time.monotonic() + 5.0
    for p in processes:
        p.join(timeout=1.0)
    while any(p.exitcode is None for p in processes) and time.monotonic() < deadline:
        time.sleep(0.05)
    dead = [p for p in processes if p.exitcode not in (None, 0, -15)]
    if not dead:
        return "a worker died"
    return "worker " + ", ".join(f"PID {p.pid} (exit code {p.exitcode})" for p in dead) + " died"
