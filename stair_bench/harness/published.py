"""Published rows: a study's outcomes as counts, so rows evaluated elsewhere (an earlier machine,
another lab, the project's own study in `assets/results/`) enter `report` and its claims
beside new runs without their checkpoints.

A row is what the claims and tables need of it and nothing they would have to invent: per task
(and per offset m for the recovery protocol) its level, successes and trials, with where and
when it was measured. `report` writes `rows.json` in this format for every cell it reads;
`report RUNS --with FILE` reads one back. A cell present in RUNS is taken from its runs; the
file fills in the rest. Published cells carry no partial credit, compute or probe, and the
report says which cells are published.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError

ROWS_FORMAT = 1
LEVELS = ("easy", "middle", "hard")
MAX_TRIALS = 1_000_000  # per task (and m): more is a damaged file, not a study


def _m_key(m: float) -> str:
    """An offset as a key, exactly: "2" for 2 and 2.0, "0.5" for 0.5."""
    m = float(m)
    return str(int(m)) if m.is_integer() else repr(m)


def _counts(trials: list[dict], by_m: bool) -> dict[str, Any]:
    counts: dict[tuple, list[int]] = {}  # (task, level, m key or None) -> [successes, trials]
    for t in trials:
        kn = counts.setdefault((t["task"], t["level"], _m_key(t["m"]) if by_m else None), [0, 0])
        kn[0] += bool(t["success"])
        kn[1] += 1
    out: dict[str, Any] = {}
    for (task, level, m), (k, n) in counts.items():
        row = out.setdefault(task, {"level": level, **({"m": {}} if by_m else {})})
        if by_m:
            row["m"][m] = [k, n]
        else:
            row.update(k=k, n=n)
    return out


def rows_record(cells: dict[str, dict], recovery: dict[str, dict]) -> dict[str, Any]:
    """Every cell of a report as counts (the `rows.json` a report writes)."""
    rows = []
    for protocol, group in (("full", cells), ("recovery", recovery)):
        for key, c in sorted(group.items()):
            profile, name = key.split(":", 1)
            policy, data = name.split("/", 1)
            rows.append({"profile": profile, "policy": policy, "data": data, "protocol": protocol,
                         "source": c.get("published") or ", ".join(sorted(c["runs"])),
                         "tasks": _counts(c["trials"], protocol == "recovery")})  # fmt: skip
            if c.get("no_handover"):  # seeds that gave no trial: kept, so a reader sees them
                rows[-1]["no_handover"] = c["no_handover"]
    return {"format": ROWS_FORMAT, "rows": rows}


def _count(value: Any, where: str) -> tuple[int, int]:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 2
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in value)
        or not 0 <= value[0] <= value[1] <= MAX_TRIALS
    ):
        raise ConfigError(
            f"{where}: {json.dumps(value)} is not [successes, trials] with 0 <= successes <= trials <= {MAX_TRIALS:,}"
        )
    return value[0], value[1]


def _trials(task: str, level: str, k: int, n: int, extra: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"task": task, "level": level, "success": i < k, "steps": 0, "published": True, **extra} for i in range(n)]


def load_rows(path: str | Path) -> tuple[dict[str, dict], dict[str, dict]]:
    """(full cells, recovery cells) of a published-rows file, keyed as `report.collect` keys
    them, each trial a record with task, level and success (and m)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such published-rows file") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ConfigError(f"{path}: not a published-rows file ({e}); write one with `stair-bench report`") from None
    if not isinstance(doc, dict) or doc.get("format") != ROWS_FORMAT or not isinstance(doc.get("rows"), list):
        raise ConfigError(f"{path}: not a published-rows file (format {ROWS_FORMAT}, as `report` writes rows.json)")
    full: dict[str, dict] = {}
    recovery: dict[str, dict] = {}
    for i, row in enumerate(doc["rows"]):
        where = f"{path}: row {i}"
        try:
            key = f"{row['profile']}:{row['policy']}/{row['data']}"
            protocol, tasks = row["protocol"], row["tasks"]
            if protocol not in ("full", "recovery") or not isinstance(tasks, dict):
                raise TypeError("protocol must be full or recovery, tasks a mapping")
            trials: list[dict] = []
            for task, t in tasks.items():
                if t["level"] not in LEVELS:
                    raise ConfigError(f"{where}, {task}: level {json.dumps(t['level'])} is not one of {list(LEVELS)}")
                if protocol == "full":
                    trials += _trials(task, t["level"], *_count([t["k"], t["n"]], f"{where}, {task}"), {})
                    continue
                seen: set[str] = set()
                for m, kn in t["m"].items():
                    mv = float(m)
                    if not (math.isfinite(mv) and mv >= 0) or _m_key(mv) in seen:
                        raise ConfigError(f"{where}, {task}: offset m={m!r} is negative, not finite or given twice")
                    seen.add(_m_key(mv))
                    trials += _trials(task, t["level"], *_count(kn, f"{where}, {task}, m={m}"),
                                      {"m": int(mv) if mv.is_integer() else mv})  # fmt: skip
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(f"{where}: incomplete ({type(e).__name__}: {e})") from None
        group = full if protocol == "full" else recovery
        if key in group:
            raise ConfigError(f"{where}: {key} ({protocol}) appears twice")
        missed = row.get("no_handover", 0)
        if not isinstance(missed, int) or isinstance(missed, bool) or missed < 0:
            raise ConfigError(f"{where}: no_handover {json.dumps(missed)} is not a count of seeds")
        group[key] = {"trials": trials, "runs": [], "data_files": set(), "train_steps": {None}, "compute": [],
                      "encoder": None, "published": f"{row.get('source', '?')} (via {path.name})",
                      "no_handover": missed}  # fmt: skip
    return full, recovery


def merge(runs: dict[str, dict], published: dict[str, dict]) -> dict[str, dict]:
    """The runs' cells, and each published cell the runs do not have. A cell is taken whole:
    a run cell of one task replaces a published cell of six (rows are compared whole)."""
    return {**{k: v for k, v in published.items() if k not in runs}, **runs}


def load_all(paths: tuple[str | Path, ...]) -> tuple[dict[str, dict], dict[str, dict]]:
    """(full, recovery) cells of several published-rows files; a cell in two is an error."""
    full: dict[str, dict] = {}
    recovery: dict[str, dict] = {}
    for path in paths:
        for group, new in zip((full, recovery), load_rows(path), strict=True):
            twice = sorted(set(group) & set(new))
            if twice:
                raise ConfigError(f"{path}: {twice[0]} is also in an earlier --with file; give each cell once")
            group.update(new)
    return full, recovery
