"""The ledger: one JSON Lines record per finished cell, the only source of published numbers.

A record holds the cell (row, profile, tasks, training seed, protocols, threads, device), its
run's config hash, the benchmark version, the commit, the package builds, the machine, every
trial's outcome with its evaluation seed (columns per protocol and task, `cells.columns`) and
the wall times. Records are appended whole by the driver alone, one line and an fsync each, so
a kill leaves at most a torn last line, which a reader skips and the next append ends.

Archived records (`"archived": true`) are rows measured before the study ran as code: counts
per task, one training seed each, with the commit they were measured at. They are read beside
new rows, labelled, and never pooled with them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError
from stair_bench.study.cells import LEDGER_FORMAT

#: the fields that decide what a record says: two records of one cell that differ in any of
#: these are two different measurements, and a merge refuses them
OUTCOME_FIELDS = ("cell", "spec_hash", "config_hash", "benchmark_version", "outcomes", "counts", "archived")


def cell_id(record: dict[str, Any]) -> str:
    return record["cell"]["id"]


def read(path: str | Path) -> list[dict[str, Any]]:
    """Every record of a ledger, checked; a torn last line (a kill mid-append: the start of a
    record) is skipped. Anything else that is not a record is an error, never skipped."""
    path = Path(path)
    if path.exists() and not path.is_dir() and not path.is_file():
        raise ConfigError(f"{path}: not a regular file (a pipe or a device); give a ledger file")
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such ledger; `stair-bench study run` writes one") from None
    except IsADirectoryError:
        raise ConfigError(f"{path} is a folder; give a ledger file (ledger.jsonl)") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a ledger (not UTF-8 text)") from None
    lines = text.split("\n")
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as e:
            if i == len(lines) - 1 and _torn(line):  # the append that a kill interrupted
                continue
            reason = "nested too deeply" if isinstance(e, RecursionError) else str(e)
            raise ConfigError(
                f"{path}: line {i + 1} is not a ledger record ({reason}); the ledger is damaged"
            ) from None
        check(record, f"{path}: line {i + 1}")
        records.append(record)
    return records


def _torn(line: str) -> bool:
    """Whether a last line is the start of a record cut short (records begin `{"`)."""
    return line.startswith('{"') and len(line) > 2


def check(record: Any, where: str) -> None:
    """A one-line error naming what a record lacks or holds of the wrong type: a report counts
    only what trials record, and never meets a field it cannot read."""
    if not isinstance(record, dict) or record.get("format") != LEDGER_FORMAT:
        raise ConfigError(f"{where}: not a ledger record of format {LEDGER_FORMAT}")
    cell = record.get("cell")
    names = ("id", "row", "profile", "policy", "data")
    if not isinstance(cell, dict) or not all(k in cell for k in (*names, "tasks", "seed")):
        raise ConfigError(f"{where}: its cell lacks one of {', '.join((*names, 'tasks', 'seed'))}")
    if not (
        _is_int(cell["seed"])
        and all(isinstance(cell[k], str) and cell[k] for k in names)
        and isinstance(cell["tasks"], list)
        and cell["tasks"]
        and all(isinstance(t, str) for t in cell["tasks"])
    ):
        raise ConfigError(
            f"{where}: its cell's seed must be an integer, {', '.join(names)} text, tasks a list of names"
        )
    if not _is_int(record.get("benchmark_version")):
        raise ConfigError(f"{where}: benchmark_version must be an integer")
    body = record.get("counts") if record.get("archived") else record.get("outcomes")
    if not isinstance(body, dict):
        raise ConfigError(f"{where}: no {'counts' if record.get('archived') else 'outcomes'}")
    for protocol, tasks in body.items():
        if protocol not in ("full", "recovery") or not isinstance(tasks, dict):
            raise ConfigError(f"{where}: protocol {protocol!r} is not full or recovery")
        for task, col in tasks.items():
            if task not in cell["tasks"]:
                raise ConfigError(f"{where}: {protocol} has trials of {task!r}, not one of its cell's tasks")
            _check_column(col, protocol, bool(record.get("archived")), f"{where}, {protocol} {task}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_offset(m: Any) -> bool:
    return isinstance(m, (int, float)) and not isinstance(m, bool) and 0 <= m <= 100


def _check_column(col: Any, protocol: str, archived: bool, where: str) -> None:
    from stair_bench.harness.published import LEVELS

    if not isinstance(col, dict) or col.get("level") not in LEVELS:
        raise ConfigError(f"{where}: level must be one of {list(LEVELS)}")
    if archived:
        if protocol == "recovery":
            by_m = col.get("m")
            if not isinstance(by_m, dict) or not by_m:
                raise ConfigError(f"{where}: m must map offsets to [successes, trials]")
            for key in by_m:
                try:
                    ok = _is_offset(float(key))
                except ValueError:
                    ok = False
                if not ok:
                    raise ConfigError(f"{where}: offset {key!r} is not a number from 0 to 100")
            counts = list(by_m.values())
        else:
            counts = [[col.get("k"), col.get("n")]]
        for kn in counts:
            if not (isinstance(kn, list) and len(kn) == 2 and all(_is_int(v) for v in kn) and 0 <= kn[0] <= kn[1]):
                raise ConfigError(f"{where}: {kn!r} is not [successes, trials]")
        return
    n = len(col.get("success", []) or [])
    if not n:
        raise ConfigError(f"{where}: no trials")
    need = ["seed", "success", "steps", *(["m", "handover_failed"] if protocol == "recovery" else [])]
    for key in need:
        if not isinstance(col.get(key), list) or len(col[key]) != n:
            raise ConfigError(f"{where}: column {key!r} is missing or not {n} long")
    reached = col.get("reached", {})
    if not isinstance(reached, dict) or any(not isinstance(v, list) or len(v) != n for v in reached.values()):
        raise ConfigError(f"{where}: reached must map each key condition to {n} values")
    if any(v not in (0, 1) or isinstance(v, bool) for v in col["success"] + col.get("handover_failed", [])):
        raise ConfigError(f"{where}: success and handover_failed must be 0 or 1 per trial")
    if not all(_is_int(v) for v in col["seed"] + col["steps"]):
        raise ConfigError(f"{where}: evaluation seeds and steps must be integers")
    if protocol == "recovery" and not all(_is_offset(m) for m in col["m"]):
        raise ConfigError(f"{where}: offsets m must be numbers from 0 to 100")


def append(path: str | Path, record: dict[str, Any]) -> None:
    """Append one record as one line, flushed to disk before returning. A torn last line left by
    a kill (a record half-written: its cell runs again) is cut off first, so every line of a
    ledger is a whole record."""
    path = Path(path)
    check(record, "a new record")
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, separators=(",", ":"), sort_keys=True) + "\n"
    with open(path, "ab") as f:
        _cut_torn_tail(path, f)
        f.write(line.encode())
        f.flush()
        os.fsync(f.fileno())


def _cut_torn_tail(path: Path, f) -> None:
    size = f.tell()
    if not size:
        return
    with open(path, "rb") as r:
        text = r.read()  # a ledger is a few MB: read whole, so the cut always finds its line
    if text.endswith(b"\n"):
        return
    keep = text.rfind(b"\n") + 1
    try:  # a whole record whose newline was stripped (an editor, a hand edit): end it, keep it
        check(json.loads(text[keep:]), "")
        f.write(b"\n")
        return
    except (ValueError, RecursionError, ConfigError):
        pass
    if not _torn(text[keep:].decode("utf-8", "replace")):  # not the start of a record: not ours to cut
        raise ConfigError(f"{path}: its last line is not a ledger record; give a ledger (or a new file) to --ledger")
    f.truncate(keep)
    f.seek(keep)


def _outcome(record: dict[str, Any]) -> dict[str, Any]:
    out = {k: record.get(k) for k in OUTCOME_FIELDS}
    out["cell"] = {k: v for k, v in (record.get("cell") or {}).items() if k != "study"}  # one cell in two studies
    return out


def same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return _outcome(a) == _outcome(b)


def _origin(r: dict[str, Any]) -> str:
    if r.get("archived"):
        return f"archived, commits {', '.join(r.get('commits', [])) or '?'}"
    return f"commit {str(r.get('commit', '?'))[:10]} on {(r.get('machine') or {}).get('cpu', '?')}"


def index(records: list[dict[str, Any]], where: str = "") -> dict[str, dict[str, Any]]:
    """Records by cell id; the same record twice counts once, two different records of one cell
    are refused (naming both)."""
    out: dict[str, dict[str, Any]] = {}
    for r in records:
        key = cell_id(r)
        if key in out and not same(out[key], r):
            a, b = out[key], r
            if a.get("spec_hash") != b.get("spec_hash"):
                specs = "; ".join(f"threads {r['cell'].get('threads')}, {r['cell'].get('protocols')}" for r in (a, b))
                raise ConfigError(
                    f"{where}cell {key} was run to two specs ({specs}): they belong to two studies; keep their "
                    "ledgers apart"
                )
            raise ConfigError(
                f"{where}cell {key} has two different records ({_origin(a)}; and {_origin(b)}); keep one: "
                "they are two measurements of one cell"
            )
        out.setdefault(key, r)
    return out


def merge(paths: list[str | Path], out: str | Path) -> tuple[int, int]:
    """Join ledgers into `out` (written whole, by rename): (records written, duplicates dropped).
    Two different records of one cell stop the merge before anything is written."""
    from stair_bench.locks import exclusive
    from stair_bench.paths import atomic_write

    if not paths:
        raise ConfigError("give the ledgers to merge")
    resolved = [Path(p).resolve() for p in paths]
    if len(set(resolved)) != len(resolved):
        raise ConfigError("a ledger is given twice; give each once")
    out = Path(out)
    if out.exists() and out.resolve() not in resolved:
        raise ConfigError(
            f"{out} exists and is not among the ledgers merged; give it as an input too, or another --out"
        )
    with exclusive(out, "stair-bench study merge"):  # a `study run` appending to it waits its turn
        records = [r for p in paths for r in read(p)]
        merged = index(records)
        text = "".join(json.dumps(r, separators=(",", ":"), sort_keys=True) + "\n" for r in merged.values())
        atomic_write(out, lambda tmp: tmp.write_text(text))
    return len(merged), len(records) - len(merged)


def trials(record: dict[str, Any], protocol: str) -> list[dict[str, Any]]:
    """A record's trials of one protocol as the report's trial dicts (task, level, seed,
    success, steps, reached; m and handover_failed for recovery). Archived records give their
    counts as trials without seeds (`published`)."""
    if record.get("archived"):
        out = []
        for task, col in (record.get("counts") or {}).get(protocol, {}).items():
            pairs = col["m"].items() if protocol == "recovery" else [(None, [col["k"], col["n"]])]
            for m, (k, n) in pairs:
                extra = {} if m is None else {"m": int(float(m)) if float(m).is_integer() else float(m)}
                out += [{"task": task, "level": col["level"], "success": i < k, "steps": 0, "published": True,
                         **extra} for i in range(n)]  # fmt: skip
        return out
    out = []
    for task, col in (record.get("outcomes") or {}).get(protocol, {}).items():
        reached = col.get("reached", {})
        for i in range(len(col["success"])):
            t = {"task": task, "level": col["level"], "seed": col["seed"][i], "success": bool(col["success"][i]),
                 "steps": col["steps"][i]}  # fmt: skip
            if reached:
                t["reached"] = {k: bool(v[i]) for k, v in reached.items()}
            if protocol == "recovery":
                t["m"] = col["m"][i]
                t["protocol"] = "recovery"
                if col.get("handover_failed", [0] * (i + 1))[i]:
                    t["handover_failed"] = True
            out.append(t)
    return out
