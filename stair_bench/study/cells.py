"""One cell, start to finish: train its policy (or resume it), evaluate every protocol the row
asks for, and return the ledger record. The same function runs under every executor, in a
process of its own, with the cell's torch threads, so a cell's outcomes do not depend on which
executor ran it or what ran before it in that process.
"""

from __future__ import annotations

import datetime
import json
import time
from pathlib import Path
from typing import Any

from stair_bench.provenance import BENCHMARK_VERSION, commit, machine, torch_threads, versions
from stair_bench.study.spec import Cell

LEDGER_FORMAT = 1


def data_needs(cells: list[Cell]) -> list[tuple[str, str, str]]:
    """(task, data condition, profile) of every demo file the cells train on, each once."""
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import data_style

    seen: dict[tuple[str, str, str], None] = {}
    for c in cells:
        name = get_profile(c.profile).data_name
        for t in c.tasks:  # a DART style's labels and its executed actions are one file
            seen.setdefault((t, data_style(c.data), name), None)
    return list(seen)


def prepare_data(cells: list[Cell], data_dir: Path, progress: bool = True) -> float:
    """Generate (or complete) every demo file the cells need, once, before any cell runs: two
    rows on one data condition share its files, and no two cells race to write one. Returns
    the seconds it took."""
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import ensure_data

    t0 = time.perf_counter()
    by_profile: dict[str, Any] = {}
    for c in cells:
        by_profile.setdefault(get_profile(c.profile).data_name, get_profile(c.profile))
    for task, data, name in data_needs(cells):
        ensure_data([task], data, by_profile[name], data_dir / name, progress)
    return time.perf_counter() - t0


def run_cell(cell: Cell, out: str | Path, data_dir: str | Path | None = None) -> dict[str, Any]:
    """Train and evaluate `cell` under `out` (runs in out/runs, demos in out/data unless
    `data_dir`); returns its ledger record. Idempotent: a trained run resumes or is reused,
    and an evaluation already written for this run and protocol is read, not rolled out again."""
    from stair_bench.harness.checkpoint import pick_device
    from stair_bench.harness.evaluate import evaluate
    from stair_bench.harness.train import train

    out = Path(out)
    data_dir = Path(data_dir) if data_dir is not None else out / "data"
    dev = pick_device(cell.device)
    wall: dict[str, float] = {}
    with torch_threads(cell.threads):
        t0 = time.perf_counter()
        run = train(cell.policy, cell.data, list(cell.tasks), cell.profile, out / "runs", data_dir, cell.device,
                    cell.seed, progress=False, threads=cell.threads)  # fmt: skip
        wall["train_process"] = time.perf_counter() - t0
        config = json.loads((run / "config.json").read_text())
        weights = weights_digest(run)
        outcomes: dict[str, dict] = {}
        no_handover = 0
        for name, protocol in cell.protocols:
            t0 = time.perf_counter()
            path = _reusable(run, name, protocol, cell.threads, cell.batch)
            if path is None:
                path = evaluate(run, protocol.trials, cell.device, progress=False, workers=1, protocol=name,
                                offsets=protocol.offsets or (0,), threads=cell.threads, batch=cell.batch)  # fmt: skip
            res = json.loads(path.read_text())
            wall[name] = time.perf_counter() - t0
            outcomes[name] = columns(res["trials"], name)
            no_handover += sum(1 for t in res["trials"] if t.get("handover_failed"))
            train_wall = res.get("compute", {}).get("train_wall_s")
            trained = {"train_steps": res.get("train_steps"), "encoder": res.get("encoder")}
    from stair_bench.harness.run import config_hash

    record = {
        "format": LEDGER_FORMAT,
        "cell": cell.to_dict(),
        "spec_hash": cell.spec_hash,
        "config_hash": config_hash(config),
        "run": run.name,
        **trained,
        "weights_digest": weights,
        "benchmark_version": BENCHMARK_VERSION,
        **commit(),
        "versions": versions(),
        "threads": {"train": cell.threads, "eval": cell.threads},
        "machine": machine(dev.type),
        "outcomes": outcomes,
        "no_handover": no_handover,
        "wall_s": {
            "train": None if train_wall is None else round(train_wall, 2),
            **{k: round(v, 2) for k, v in wall.items()},
        },
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return record


def weights_digest(run: Path) -> str:
    """A hash of the trained weights (every tensor of the checkpoint's model, in key order): two
    runs of one cell that agree here trained bit for bit the same policy."""
    import hashlib

    import torch

    from stair_bench.harness.checkpoint import checkpoint_file, read_checkpoint

    state = read_checkpoint(checkpoint_file(run), "cpu")["model"]
    h = hashlib.sha256()
    for key in sorted(state):
        value = state[key]
        h.update(key.encode())
        if isinstance(value, torch.Tensor):
            h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def _reusable(run: Path, protocol: str, spec, threads: int, batch: int = 1) -> Path | None:
    """The run's results file for `protocol` if it was written for this run's checkpoint with
    the trials, offsets and threads the cell asks for (a cell that died between protocols)."""
    from stair_bench.harness.checkpoint import checkpoint_file, read_checkpoint

    path = run / ("results.json" if protocol == "full" else "results_recovery.json")
    try:
        res = json.loads(path.read_text())
        state = read_checkpoint(checkpoint_file(run), "cpu")
    except Exception:  # missing or unreadable (any way): roll it out again
        return None
    from stair_bench.harness.evaluate import eval_seeds
    from stair_bench.harness.recovery import recovery_seeds

    trials = res.get("trials", [])
    want = sorted(spec.offsets) if protocol == "recovery" else [None]
    seeds = recovery_seeds(spec.trials) if protocol == "recovery" else eval_seeds(spec.trials)
    tasks = sorted({t.get("task") for t in trials})
    expected = sorted((t, s, m) for t in tasks for s in seeds for m in want)
    got = sorted((t.get("task"), t.get("seed"), t.get("m")) for t in trials)
    ok = (
        res.get("protocol") == protocol
        and res.get("execution") == "receding"
        and res.get("train_steps") == state.get("step")
        and res.get("compute", {}).get("eval", {}).get("threads") == threads
        and res.get("compute", {}).get("eval", {}).get("batch", 1) == batch
        and got == expected
    )
    return path if ok else None


def _round(x: Any) -> Any:
    return [round(float(v), 4) for v in x] if isinstance(x, list) else x


def columns(trials: list[dict], protocol: str) -> dict[str, dict[str, Any]]:
    """A protocol's trials as columns per task: what the ledger keeps of each trial (its
    evaluation seed, success, steps, the key conditions it reached; for recovery the offset m,
    its direction and whether the demonstrator reached the hand-over at all)."""
    by_task: dict[str, list[dict]] = {}
    for t in trials:
        by_task.setdefault(t["task"], []).append(t)
    out: dict[str, dict[str, Any]] = {}
    for task, ts in by_task.items():
        col: dict[str, Any] = {
            "level": ts[0]["level"],
            "seed": [int(t["seed"]) for t in ts],
            "success": [int(bool(t["success"])) for t in ts],
            "steps": [int(t["steps"]) for t in ts],
        }
        if protocol == "recovery":
            col["m"] = [t["m"] for t in ts]
            col["direction"] = [_round(t.get("direction")) for t in ts]
            col["handover_failed"] = [int(bool(t.get("handover_failed"))) for t in ts]
        keys = list(dict.fromkeys(k for t in ts for k in t.get("reached") or {}))
        if keys:
            col["reached"] = {k: [int(bool((t.get("reached") or {}).get(k))) for t in ts] for k in keys}
        out[task] = col
    return out
