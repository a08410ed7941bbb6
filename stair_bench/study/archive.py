"""The rows published before the study ran as code, as an archived ledger.

Those rows (a report's `rows.json` format, `harness/published.py`) were measured at several
commits, one training seed each (the default, 0), and keep only counts per task (and per
offset m). Each becomes an archived record per (row, task group): its counts, the commits and
the source text it was published with. They are read beside new rows, labelled, never pooled
with them, and no seed-level statistic is computed from them (one seed has no spread).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from stair_bench.harness.published import load_rows
from stair_bench.study.cells import LEDGER_FORMAT

PER_TASK_PROFILES = ("state", "state-steps5000")  # one policy per task (their published rows' design)


def archive_records(path: str | Path, version: int = 0) -> list[dict[str, Any]]:
    """Archived ledger records of a published-rows file."""
    load_rows(path)  # validated as the report reads it
    doc = json.loads(Path(path).read_text())
    cells: dict[str, dict[str, Any]] = {}
    for row in doc["rows"]:
        profile, policy, data, protocol = row["profile"], row["policy"], row["data"], row["protocol"]
        per_task = profile.startswith("state") and profile != "state-mixture"
        groups = [[t] for t in row["tasks"]] if per_task else [list(row["tasks"])]
        for group in groups:
            name = f"{policy}/{data}"
            cid = f"v{version}:{profile}:{name}:{'+'.join(group)}:seed0"
            rec = cells.setdefault(cid, {
                "format": LEDGER_FORMAT, "archived": True, "benchmark_version": version,
                "cell": {"id": cid, "row": name, "policy": policy, "data": data, "profile": profile,
                         "tasks": group, "seed": 0},
                "counts": {}, "sources": {}, "commits": [],
            })  # fmt: skip
            body = rec["counts"].setdefault(protocol, {})
            for task in group:
                t = row["tasks"][task]
                body[task] = {"level": t["level"], "m": t["m"]} if protocol == "recovery" else \
                    {"level": t["level"], "k": t["k"], "n": t["n"]}  # fmt: skip
            rec["sources"][protocol] = row.get("source", "")
            rec["commits"] = sorted(set(rec["commits"]) | set(re.findall(r"\b[0-9a-f]{7,40}\b", row.get("source", ""))))
            if row.get("no_handover"):
                rec["no_handover"] = row["no_handover"]
    return list(cells.values())
