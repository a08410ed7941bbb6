"""Where cells run: local processes (the default) or Ray tasks (`pip install -e ".[ray]"`).

Both run `cells.run_cell` in a fresh process per cell (spawned locally; `max_calls=1` on Ray),
with the cell's torch threads, and hand each record back to the driver, which alone writes the
ledger. A cell that fails comes back as its error, not a record; the others go on.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError, StairBenchError
from stair_bench.study.cells import run_cell
from stair_bench.study.spec import Cell
from stair_bench.workers import die_with_parent

EXECUTORS = ("local", "ray")

#: (cell, record or None, error line or None), as cells finish
Outcome = tuple[Cell, dict[str, Any] | None, str | None]


def _guarded(cell: Cell, out: str, data_dir: str) -> tuple[dict | None, str | None]:
    """The cell's record, or its error as one line; an error that is not stair-bench's own
    leaves its traceback in OUT/failed/<cell>.log (the other cells go on)."""
    try:
        return run_cell(cell, out, data_dir), None
    except StairBenchError as e:
        return None, str(e)
    except Exception as e:  # a fault: kept whole for whoever debugs it
        import traceback

        log = Path(out) / "failed" / (cell.id.replace(":", "_").replace("/", "_") + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(traceback.format_exc())
        return None, f"{type(e).__name__}: {e} (traceback in {log})"


#: BLAS and OpenMP pools of the numpy and torch a cell's process loads, pinned to its threads
#: (set before the process starts: they are read once, at import)
def _thread_env(threads: int) -> dict[str, str]:
    return {k: str(threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


def local(cells: list[Cell], out: Path, data_dir: Path, workers: int, started=None) -> Iterator[Outcome]:
    """Each cell in a spawned process of its own, `workers` at a time (Python 3.10, which cannot
    recycle a pool's processes, reuses them: cells still set their threads and seeds)."""
    fresh = {"max_tasks_per_child": 1} if sys.version_info >= (3, 11) else {}
    saved = {k: os.environ.get(k) for k in _thread_env(1)}
    os.environ.update(_thread_env(max(c.threads for c in cells)))  # inherited by the spawned workers
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=die_with_parent, **fresh)
    futures = {pool.submit(_guarded, c, str(out), str(data_dir)): c for c in cells}
    clean = False
    try:
        pending = set(futures)
        while pending:
            if started:
                started(min(workers, sum(f.running() for f in pending)))
            done, pending = wait(pending, return_when=FIRST_COMPLETED, timeout=5.0)
            for f in done:
                try:
                    record, error = f.result()
                except BrokenProcessPool:
                    raise StairBenchError(
                        f"study: the process of cell {futures[f].id} died (killed, or out of memory); the ledger "
                        "keeps every finished cell: run the same command again to continue, with fewer --workers"
                    ) from None
                yield futures[f], record, error
        clean = True
    finally:
        processes = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=clean, cancel_futures=not clean)
        if not clean:  # Ctrl-C, a kill of the driver's loop, an error: the running cells stop too
            for proc in processes:  # (their checkpoints and trial journals keep what they did)
                if proc.is_alive():
                    proc.terminate()
            for proc in processes:
                proc.join(timeout=10)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def ray(cells: list[Cell], out: Path, data_dir: Path, workers: int, address: str | None = None,
        started=None) -> Iterator[Outcome]:  # fmt: skip
    """Each cell a Ray task asking for its threads as CPUs (and a GPU where its device is cuda:
    the paper profile's by default, `config.default_device`), in a worker
    process of its own (`max_calls=1`). On a local instance (no `address`) Ray gets `workers`
    cells' worth of CPUs. The demo files reach the workers by the shared path `data_dir`, or,
    where a worker's node does not see it, through Ray's object store."""
    try:
        import ray as ray_
    except ImportError:
        raise ConfigError('--executor ray needs Ray: pip install -e ".[ray]" (or pip install ray)') from None
    threads = max(c.threads for c in cells)
    # a local instance's workers see this machine's robot model; a cluster's nodes bring their own
    env = {} if address else {k: os.environ[k] for k in ("MENAGERIE_ROOT", "MUJOCO_GL") if k in os.environ}
    env.update(_thread_env(threads))
    mine = not ray_.is_initialized()
    if mine:
        if address:
            ray_.init(address=address, runtime_env={"env_vars": env} if env else None)
        else:
            ray_.init(num_cpus=workers * threads, include_dashboard=False, log_to_driver=False,
                      runtime_env={"env_vars": env} if env else None)  # fmt: skip
    shipped = {rel: ray_.put(path.read_bytes()) for rel, path in _demo_files(cells, data_dir).items()}
    remote = ray_.remote(max_calls=1)(_ray_cell)
    refs = {}
    for c in cells:
        gpus = 1 if c.device == "cuda" else 0
        ship = {rel: shipped[rel] for rel in _demo_files([c], data_dir)}
        ref = remote.options(num_cpus=c.threads, num_gpus=gpus).remote(c, str(out), str(data_dir), ship)
        refs[ref] = c
    pending = list(refs)
    try:
        while pending:
            if started:
                started(min(len(pending), workers))
            done, pending = ray_.wait(pending, num_returns=1, timeout=5.0)
            for ref in done:
                try:
                    record, error = ray_.get(ref)
                except ray_.exceptions.RayError as e:
                    record, error = None, f"the Ray task failed ({type(e).__name__}: {str(e).splitlines()[0]})"
                yield refs[ref], record, error
    finally:
        for ref in pending:
            ray_.cancel(ref, force=True)
        if mine:
            ray_.shutdown()


def _demo_files(cells: list[Cell], data_dir: Path) -> dict[str, Path]:
    """'<data folder>/<task>/<style>.h5' -> path, for every demo file the cells train on."""
    from stair_bench.demos.generate import output_path
    from stair_bench.study.cells import data_needs

    out = {}
    for task, style, name in data_needs(cells):
        path = output_path(data_dir / name, task, style)
        out[str(path.relative_to(data_dir))] = path
    return out


def _ray_cell(cell: Cell, out: str, data_dir: str, shipped: dict) -> tuple[dict | None, str | None]:
    """A Ray task: the demo files it lacks on this node written from the object store, then
    the cell."""
    import ray as ray_

    from stair_bench.paths import atomic_write

    for rel, ref in shipped.items():
        path = Path(data_dir) / rel
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            blob = ray_.get(ref)
            atomic_write(path, lambda tmp, b=blob: tmp.write_bytes(b))
    return _guarded(cell, out, data_dir)
