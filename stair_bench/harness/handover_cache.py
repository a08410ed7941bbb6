"""The recovery protocol's start states, kept on disk (issue 19's cost).

A recovery trial's start, the scripted plan run to its hand-over and the held object then moved
by m capture ranges through the servo, depends on the task, the seed and m alone: not on the
policy, the row or the worker. Computing it costs 0.2-7 s (the plan's transport, the servo's
IK), as much as the trial itself on some tasks, so it is computed once per machine and restored
after, for every row of a study.

An entry is the MuJoCo integration state after the perturbation plus what the trial records of
it. Its key covers everything that could change that state: the platform's, the tasks', the
demonstrators' and the protocol's source, the platform's assets, the versions of the libraries
the plan runs through, the Menagerie model and the machine. Any edit to that code therefore
starts a new cache (a miss costs compute, never a wrong start). A damaged or unreadable entry
is recomputed and rewritten.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pathlib
import platform
from typing import Any

import numpy as np

from stair_bench.paths import asset_path, atomic_write, cache_dir

CACHE_VERSION = 1


@functools.cache
def code_key() -> str:
    """A hash of what a hand-over is computed from: source, assets, library versions, model."""
    from importlib.metadata import PackageNotFoundError, version

    from stair_bench.robot import menagerie_model_id

    h = hashlib.sha256(f"v{CACHE_VERSION}".encode())
    package = pathlib.Path(__file__).resolve().parents[1]
    # the platform (top-level modules), the scenes and the plans, and the protocol itself; not
    # the policies, the harness's other modules or the published results
    files = [*sorted(package.glob("*.py")), *sorted(package.glob("tasks/**/*.py")),
             *sorted(package.glob("demos/**/*.py")), package / "harness" / "recovery.py",
             pathlib.Path(__file__).resolve(), asset_path("platform.toml")]  # fmt: skip
    for path in files:
        h.update(str(path.relative_to(path.parents[1])).encode())
        h.update(path.read_bytes())

    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "absent"

    # the libraries the plan's physics, IK (mink's QP through qpsolvers/daqp), rotations and
    # seeding go through, and the machine (float results may differ across architectures)
    libraries = [installed(n) for n in ("mujoco", "mink", "numpy", "scipy", "qpsolvers", "daqp", "gymnasium")]
    for part in (*libraries, menagerie_model_id(), platform.machine(), platform.python_version()):
        h.update(part.encode())
    return h.hexdigest()[:16]


def entry_path(task: str, seed: int, m: float) -> pathlib.Path:
    return cache_dir() / "handovers" / code_key() / task / f"{seed}-m{float(m)!r}.npz"  # repr: m exactly


def load(task: str, seed: int, m: float) -> tuple[np.ndarray | None, dict[str, Any]] | None:
    """(state, record) of trial (task, seed, m), state None where the plan failed before its
    hand-over (record["handover_failed"] says why); None when not cached or unreadable."""
    path = entry_path(task, seed, m)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            record = json.loads(str(f["record"]))
            state = f["state"] if "state" in f.files else None
    except Exception:
        return None
    if not isinstance(record, dict) or (state is None and "handover_failed" not in record):
        return None
    if "m" in record:
        record["m"] = m  # as the caller gave it (int or float), whoever wrote the entry
    return state, record


def save(task: str, seed: int, m: float, state: np.ndarray | None, record: dict[str, Any]) -> None:
    arrays = {"record": np.array(json.dumps(record))}
    if state is not None:
        arrays["state"] = np.asarray(state, np.float64)

    def write(tmp: pathlib.Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(entry_path(task, seed, m), write)
