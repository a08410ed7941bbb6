"""What a study's cells will cost on this machine, for `study run --dry-run`.

A cell's cost is taken, in this order, from measured cells: ledger records of the same policy,
profile and task on a CPU of the same model (their train and evaluation seconds, scaled by the
trials asked); or from `bench` figures of this machine at the cell's threads (training
samples/s and rollout steps/s of the preset at the profile's size, measured once and cached):
training steps x batch / samples/s, and every trial at its full horizon (an upper bound for the
rollouts: a success ends a trial early).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

from stair_bench.provenance import cpu_model
from stair_bench.study.spec import Cell

HANDOVER_S = 4.0  # seconds of scripted plan to reach one recovery seed's hand-over (once per seed)


def _trials(cell_protocols: dict[str, Any]) -> dict[str, int]:
    return {n: p["trials"] * max(1, len(p.get("offsets", []))) for n, p in cell_protocols.items()}


def from_ledger(cell: Cell, records: list[dict[str, Any]]) -> float | None:
    """Median seconds of measured cells like this one (same CPU model), scaled to its trials."""
    ask = _trials(cell.to_dict()["protocols"])
    seen = []
    for r in records:
        c = r.get("cell", {})
        if r.get("archived") or r.get("machine", {}).get("cpu") != cpu_model():
            continue
        if (c.get("policy"), c.get("profile"), c.get("tasks")) != (cell.policy, cell.profile, list(cell.tasks)):
            continue
        wall, had = r.get("wall_s", {}), _trials(c.get("protocols", {}))
        total = float(wall.get("train") or wall.get("train_process") or 0.0)
        for name, n in ask.items():
            if name in wall and had.get(name):
                total += float(wall[name]) * n / had[name]
        seen.append(total)
    return statistics.median(seen) if seen else None


def bench_figures(policy: str, profile: str, threads: int) -> dict[str, float]:
    """Training samples/s and rollout steps/s of a preset at a profile's size on this machine,
    at `threads` torch threads: measured by `bench --policies` once, then read from the cache."""
    from stair_bench import __version__
    from stair_bench.bench import bench_policies
    from stair_bench.paths import cache_dir
    from stair_bench.provenance import torch_threads

    path = cache_dir() / "study_costs.json"
    key = f"{__version__}|{cpu_model()}|{threads}|{profile}|{Path(policy).stem}"
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        cached = {}
    if key not in cached:
        with torch_threads(threads):
            res = bench_policies((policy,), profile.split("-steps")[0], steps=6, rollout_steps=48)
        name = policy
        cached[key] = {"samples_per_s": res[f"{name}_train_samples_per_s"],
                       "rollout_steps_per_s": res[f"{name}_rollout_steps_per_s"]}  # fmt: skip
        from stair_bench.paths import atomic_write

        atomic_write(path, lambda tmp: tmp.write_text(json.dumps(cached, indent=1)))
    return cached[key]


def from_bench(cell: Cell) -> float:
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.recovery import recovery_horizon
    from stair_bench.tasks import get_task

    prof = get_profile(cell.profile)
    fig = bench_figures(cell.policy, cell.profile, cell.threads)
    seconds = prof.steps * prof.batch_size / fig["samples_per_s"]
    for name, p in cell.protocols:
        for task in cell.tasks:
            if name == "full":
                horizon = get_task(task).max_episode_steps
                if prof.max_steps is not None:
                    horizon = min(horizon, prof.max_steps)
                seconds += p.trials * horizon / fig["rollout_steps_per_s"]
            else:
                per_seed = HANDOVER_S + len(p.offsets) * recovery_horizon(task) / fig["rollout_steps_per_s"]
                seconds += p.trials * per_seed
    return seconds


def estimate(cells: list[Cell], records: list[dict[str, Any]]) -> tuple[dict[str, float], str]:
    """Seconds per cell id, and where the figures came from."""
    out, measured = {}, 0
    for c in cells:
        s = from_ledger(c, records)
        if s is not None:
            measured += 1
        else:
            s = from_bench(c)
        out[c.id] = s
    source = f"{measured} of {len(cells)} cells from measured cells on this CPU, the rest from bench figures " \
             "(rollouts at their full horizon: an upper bound)"  # fmt: skip
    return out, source
