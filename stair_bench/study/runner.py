"""`stair-bench study run`: plan a study's cells, skip those its ledger has, generate the demo
files once, run the rest on an executor and append each record to the ledger as it lands.

The driver alone writes the ledger, so a study may be killed at any moment: every finished
cell is in it, a cell that was training resumes from its checkpoint, and the same command
(here, or on a fresh machine given the committed ledger) goes on with the cells left.
"""

from __future__ import annotations

import fnmatch
import sys
import time
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError
from stair_bench.locks import exclusive
from stair_bench.study import executors, ledger
from stair_bench.study.cells import prepare_data
from stair_bench.study.spec import Cell, Study


def select(cells: list[Cell], only: str | None) -> list[Cell]:
    """The cells whose id matches the glob `only` (e.g. 'state:baseline/*:*:seed0'); all without."""
    if not only:
        return cells
    chosen = [c for c in cells if fnmatch.fnmatchcase(c.id, only) or only in c.id]
    if not chosen:
        raise ConfigError(f"--only {only!r} matches no cell; cells are named like {cells[0].id!r}")
    return chosen


def plan(study: Study, ledger_path: Path, only: str | None = None) -> tuple[list[Cell], list[Cell]]:
    """(cells to run, cells the ledger already has). A ledger record of a cell run to another
    spec (other trials, threads, protocols) is an error: that ledger belongs to another study."""
    cells = select(study.cells(), only)
    done = ledger.index(ledger.read(ledger_path), f"{ledger_path}: ") if ledger_path.exists() else {}
    todo, have = [], []
    for c in cells:
        r = done.get(c.id)
        if r is None:
            todo.append(c)
        elif {k: v for k, v in r["cell"].items() if k != "study"} != {
            k: v for k, v in c.to_dict().items() if k != "study"
        }:  # the spec as the record holds it, not a hash it could carry unchanged
            raise ConfigError(
                f"{ledger_path}: cell {c.id} is there, run to another spec ({r['cell'].get('protocols')}, threads "
                f"{r['cell'].get('threads')}); give this study its own --ledger, or restore the study file"
            )
        else:
            have.append(c)
    return todo, have


def run_study(
    study: Study,
    out: str | Path,
    executor: str = "local",
    workers: int = 1,
    address: str | None = None,
    only: str | None = None,
    ledger_path: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run every cell the ledger lacks; returns {"run": n, "skipped": n, "failed": [lines]}."""
    from tqdm import tqdm

    if executor not in executors.EXECUTORS:
        raise ConfigError(f"--executor must be one of {list(executors.EXECUTORS)}, got {executor!r}")
    if not 1 <= workers <= 4096:
        raise ConfigError(f"--workers must be from 1 to 4096, got {workers}")
    out = Path(out).resolve()
    path = Path(ledger_path).resolve() if ledger_path else out / "ledger.jsonl"
    out.mkdir(parents=True, exist_ok=True)
    with exclusive(path, "stair-bench study run"):
        todo, have = plan(study, path, only)
        if not todo:
            return {"run": 0, "skipped": len(have), "failed": [], "ledger": str(path)}
        data_dir = out / "data"
        prepare_data(todo, data_dir, progress)
        failed: list[str] = []
        t0 = time.perf_counter()
        bar = tqdm(total=len(todo), desc=f"study {study.name}", unit="cell", disable=not progress)
        bar.set_postfix(running=0, skipped=len(have))

        def started(n: int) -> None:
            bar.set_postfix(running=n, skipped=len(have), failed=len(failed))

        if executor == "local":
            stream = executors.local(todo, out, data_dir, workers, started)
        else:
            stream = executors.ray(todo, out, data_dir, workers, address, started)
        try:
            for cell, record, error in stream:
                if record is not None:
                    ledger.append(path, record)
                else:
                    failed.append(f"{cell.id}: {error}")
                    print(f"study: cell {cell.id} failed: {error}", file=sys.stderr)
                bar.update(1)
        finally:
            bar.close()
    return {"run": len(todo) - len(failed), "skipped": len(have), "failed": failed, "ledger": str(path),
            "wall_s": time.perf_counter() - t0}  # fmt: skip


def format_plan(study: Study, todo: list[Cell], have: list[Cell], costs: dict[str, float], source: str) -> str:
    """The dry run's table: cells per row (left, in the ledger) and their estimated hours."""
    rows: dict[str, dict[str, Any]] = {}
    for c in todo + have:
        empty = {"left": 0, "done": 0, "hours": 0.0, "seeds": set(), "groups": set()}
        r = rows.setdefault(f"{c.profile}:{c.row}", empty)
        r["seeds"].add(c.seed)
        r["groups"].add("+".join(c.tasks))
        if c in have:
            r["done"] += 1
        else:
            r["left"] += 1
            r["hours"] += costs.get(c.id, 0.0) / 3600
    lines = [f"study {study.name} ({study.path}): {len(todo) + len(have)} cells, {len(have)} in the ledger, "
             f"{len(todo)} to run", "",
             f"{'row':40s} {'groups':>6s} {'seeds':>5s} {'left':>5s} {'done':>5s} {'CPU-hours':>10s}"]  # fmt: skip
    for name, r in rows.items():
        lines.append(f"{name:40s} {len(r['groups']):6d} {len(r['seeds']):5d} {r['left']:5d} {r['done']:5d} "
                     f"{r['hours']:10.1f}")  # fmt: skip
    total = sum(r["hours"] for r in rows.values())
    lines += ["", f"total to run: {len(todo)} cells, about {total:.1f} CPU-hours ({source}); with --workers N on N "
              "cores, divide by N"]  # fmt: skip
    if todo:
        lines += ["", "cells to run:", *(f"  {c.id}  ~{costs.get(c.id, 0) / 60:.0f} min" for c in todo)]
    return "\n".join(lines)
