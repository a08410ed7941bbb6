"""`stair-bench study report LEDGER... --out DIR [--publish]`: every table, figure and claim
from ledgers alone.

The report leads with the seed-level view (`seedstats`): each row's success with an interval
over training seeds and trials, every seed's rate per task, and each claim's verdict from a
permutation test over training seeds. The pooled per-trial report (`harness/report.py`: the
paper-style tables, figures and per-trial claims) follows as the secondary view. Archived rows
(measured before the study ran as code, one seed each) are shown apart, under profiles named
`v<version>-<profile>`, and never pooled with new rows.

`--publish` rewrites `assets/results/` (the ledgers, the report and its figures) and the
README's results summary between its markers; nothing else publishes.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from stair_bench.errors import ConfigError
from stair_bench.paths import staged_folder
from stair_bench.provenance import BENCHMARK_VERSION
from stair_bench.study import ledger, seedstats

README_BEGIN = "<!-- study-results:begin (written by `stair-bench study report --publish`) -->"
README_END = "<!-- study-results:end -->"


def load(paths: list[str | Path]) -> list[dict[str, Any]]:
    resolved = [Path(p).resolve() for p in paths]
    if len(set(resolved)) != len(resolved):
        raise ConfigError("a ledger is given twice; give each once")
    records = [r for p in paths for r in ledger.read(p)]
    return list(ledger.index(records).values())


def is_current(record: dict[str, Any]) -> bool:
    return not record.get("archived") and record.get("benchmark_version") == BENCHMARK_VERSION


def _profile(record: dict[str, Any]) -> str:
    p = record["cell"]["profile"]
    return p if is_current(record) else f"v{record.get('benchmark_version', '?')}-{p}"


def pooled_cells(records: list[dict[str, Any]], keep_profiles: bool = False) -> tuple[dict[str, dict], dict[str, dict]]:
    """(full, recovery) cells as `harness/report.py` pools them, "profile:policy/data"; records
    of another benchmark version under `v<version>-<profile>` unless `keep_profiles`."""
    from stair_bench.harness.recovery import policy_trials

    out: tuple[dict[str, dict], dict[str, dict]] = ({}, {})
    for r in records:
        c = r["cell"]
        key = f"{_profile(r)}:{Path(c['policy']).stem}/{c['data']}"
        for protocol, group in zip(("full", "recovery"), out, strict=True):
            trials = ledger.trials(r, protocol)
            if not trials:
                continue
            kept, missed = policy_trials(trials) if protocol == "recovery" else (trials, 0)
            cell = group.setdefault(key, {"trials": [], "runs": [], "data_files": set(), "train_steps": set(),
                                          "compute": [], "encoder": None, "no_handover": 0})  # fmt: skip
            cell["trials"] += kept
            cell["no_handover"] += missed + int(r.get("no_handover", 0) if r.get("archived") else 0)
            cell["runs"].append(c["id"])
            cell["train_steps"].add(r.get("train_steps"))
            cell["encoder"] = r.get("encoder")
            if r.get("archived"):
                cell["published"] = f"archived ledger (v{r.get('benchmark_version')}), commits " + \
                    ", ".join(sorted(set(cell.get("commits", [])) | set(r.get("commits", []))))  # fmt: skip
                cell["commits"] = sorted(set(cell.get("commits", [])) | set(r.get("commits", [])))
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def rows_table(rows: dict[str, seedstats.Row]) -> tuple[list[str], dict[str, Any]]:
    lines = ["| row | tasks | seeds per task | success [95% CI] | IQM [95% CI] | easy | middle | hard |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    summary = {}
    for name, row in sorted(rows.items()):
        s = seedstats.row_summary(row)
        levels = {}
        for lv in ("easy", "middle", "hard"):
            tasks = [t for t in row.tasks if row.level[t] == lv]
            levels[lv] = _pct(row.rate(tasks)) if tasks else "-"
        iqm = f"{_pct(s['iqm'])} [{_pct(s['iqm_lo'])}, {_pct(s['iqm_hi'])}]" if "iqm" in s else "-"
        seeds = "-".join(str(k) for k in s["seeds"])
        lines.append(f"| {name} | {s['tasks']} | {seeds} | {_pct(s['rate'])} [{_pct(s['lo'])}, {_pct(s['hi'])}] | "
                     f"{iqm} | {levels['easy']} | {levels['middle']} | {levels['hard']} |")  # fmt: skip
        summary[name] = s
    return lines, summary


def per_task_table(rows: dict[str, seedstats.Row]) -> list[str]:
    """Per task and row: the mean over seeds, and every seed's successes."""
    tasks = sorted({t for r in rows.values() for t in r.tasks}, key=_task_order)
    names = sorted(rows)
    lines = ["| task | " + " | ".join(names) + " |", "|" + "---|" * (1 + len(names))]
    for t in tasks:
        cells = []
        for n in names:
            r = rows[n]
            if t not in r.tasks:
                cells.append("-")
                continue
            ks = ", ".join(str(int(s.sum())) for s in r.success[t])
            cells.append(f"{_pct(r.seed_rates(t).mean())} ({ks} of {len(r.success[t][0])})")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return lines


def _task_order(task: str) -> int:
    from stair_bench.tasks import paper_tasks

    names = [t.name for t in paper_tasks()]
    return names.index(task) if task in names else len(names)


def seed_claims(rows: dict[str, seedstats.Row]) -> list[dict[str, Any]]:
    """Every claim of `harness/claims.py` whose two rows are in the ledger, per profile, at the
    level of training seeds."""
    from stair_bench.harness.claims import RATE_CLAIMS

    out = []
    profiles = sorted({k.split(":", 1)[0] for k in rows})
    for profile in profiles:
        named = {k.split(":", 1)[1].split("@")[0]: v for k, v in rows.items() if k.startswith(profile + ":")}
        for name, a, b in RATE_CLAIMS:
            if a in named and b in named:
                row = seedstats.seed_claim(name, named[a], named[b])
                if row:
                    out.append({"profile": profile, **row})
    return out


def format_seed_claims(claims: list[dict[str, Any]]) -> list[str]:
    if not claims:
        return ["No claim has both of its rows in the ledger yet."]
    lines = ["| profile | claim | a | b | a - b [95% CI] | P(a > b) | p (seeds) | verdict | per-trial (Fisher) |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in claims:
        ci = f"{100 * c['difference']:+.0f} [{100 * c['lo']:+.0f}, {100 * c['hi']:+.0f}]"
        ci += " paired" if c["paired"] else ""
        poi = "-" if c["poi"] is None else f"{c['poi']:.2f}"
        seeds = "/".join("-".join(map(str, s)) for s in c["seeds"])
        lines.append(f"| {c['profile']} | {c['claim']} | {_pct(c['a'])} | {_pct(c['b'])} | {ci} | {poi} | "
                     f"{c['p']:.3g} (seeds {seeds}) | **{c['verdict']}** | {c['trials']}, p = {c['fisher_p']:.3g}: "
                     f"{c['fisher_verdict']} |")  # fmt: skip
    return lines


def recovery_rows(records: list[dict[str, Any]]) -> dict[str, dict[str, seedstats.Row]]:
    """m -> rows of the recovery outcomes at that offset (seeds whose hand-over failed left out)."""
    out: dict[str, dict[str, seedstats.Row]] = {}
    for r in records:
        if not is_current(r):
            continue
        c = r["cell"]
        for task, col in r["outcomes"].get("recovery", {}).items():
            by_m: dict[str, tuple[list, list]] = {}
            for i, m in enumerate(col["m"]):
                if col.get("handover_failed", [0] * len(col["m"]))[i]:
                    continue
                seeds, succ = by_m.setdefault(str(m), ([], []))
                seeds.append(col["seed"][i])
                succ.append(col["success"][i])
            for m, (seeds, succ) in by_m.items():
                out.setdefault(m, {}).setdefault(f"{c['profile']}:{c['row']}", seedstats.Row()).add(
                    task, col["level"], "+".join(c["tasks"]), int(c["seed"]), seeds, succ
                )
    return out


def recovery_table(by_m: dict[str, dict[str, seedstats.Row]]) -> list[str]:
    if not by_m:
        return []
    ms = sorted(by_m, key=float)
    names = sorted({n for rows in by_m.values() for n in rows})
    lines = ["| row | " + " | ".join(f"m = {m}" for m in ms) + " |", "|" + "---|" * (1 + len(ms))]
    for n in names:
        cells = []
        for m in ms:
            row = by_m[m].get(n)
            if row is None:
                cells.append("-")
                continue
            s = seedstats.row_summary(row, reps=2000)
            cells.append(f"{_pct(s['rate'])} [{_pct(s['lo'])}, {_pct(s['hi'])}]")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def plot_rows(rows: dict[str, seedstats.Row], summary: dict[str, Any], out: Path) -> None:
    """Each row's success (mean over tasks) with its seed-level interval, and every policy
    (task, seed) as a dot: the spread the interval is made of."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(rows)
    fig, ax = plt.subplots(figsize=(max(5, 1.1 * len(names) + 2), 4))
    for i, n in enumerate(names):
        s = summary[n]
        ax.bar(i, s["rate"], color="tab:blue", alpha=0.35, width=0.6)
        ax.errorbar(i, s["rate"], yerr=[[s["rate"] - s["lo"]], [s["hi"] - s["rate"]]], color="k", capsize=4)
        dots = [v for t in rows[n].tasks for v in rows[n].seed_rates(t)]
        ax.scatter(i + 0.18 * (2 * (np.arange(len(dots)) % 5) / 4 - 1) * 0.8, dots, s=8, color="tab:orange", zorder=3)
    ax.set_xticks(range(len(names)), [n.replace(":", "\n") for n in names], fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success")
    ax.set_title("Success per row: mean over tasks, 95% interval over seeds and trials\n"
                 "dots: one trained policy's rate on one task", fontsize=8)  # fmt: skip
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def archived_rows(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per archived row ("v<version>-<profile>:row"): full-protocol counts, tasks, commits."""
    by_row: dict[str, dict[str, Any]] = {}
    for r in records:
        if is_current(r):
            continue
        key = f"v{r.get('benchmark_version')}-{r['cell']['profile']}:{r['cell']['row']}"
        b = by_row.setdefault(key, {"k": 0, "n": 0, "tasks": 0, "commits": set(), "recovery": False})
        full = ledger.trials(r, "full")  # counts of an archived record, trials of an older version's
        b["k"] += sum(bool(t["success"]) for t in full)
        b["n"] += len(full)
        b["tasks"] += len({t["task"] for t in full})
        b["recovery"] |= bool(ledger.trials(r, "recovery"))
        b["commits"] |= set(r.get("commits") or [str(r.get("commit", "?"))[:7]])
    return {k: {**b, "commits": sorted(b["commits"])} for k, b in sorted(by_row.items())}


def archived_lines(records: list[dict[str, Any]]) -> list[str]:
    by_row = archived_rows(records)
    if not by_row:
        return []
    lines = ["## Archived rows (shown apart: one training seed each, measured before the study ran as code)", "",
             "Counts only, as they were published; no seed-level interval or test is computed from them. "
             "The pooled report below gives their tables under profiles `v0-*`.", "",
             "| row | tasks | full protocol | recovery | commits |", "|---|---|---|---|---|"]  # fmt: skip
    for key, b in by_row.items():
        full = f"{b['k']}/{b['n']}" if b["n"] else "-"
        lines.append(f"| {key} | {b['tasks'] or '-'} | {full} | {'yes' if b['recovery'] else '-'} | "
                     f"{', '.join(b['commits'])} |")  # fmt: skip
    return [*lines, ""]


def study_report(paths: list[str | Path], out: str | Path, figures: bool = True) -> tuple[Path, dict[str, Any]]:
    """report.md, study.json and figures in `out` (written into a temporary folder beside it,
    then put in place), from the ledgers alone."""
    import json

    from stair_bench.harness.report import write_report

    records = load(paths)
    if not records:
        raise ConfigError("the ledgers hold no record; run cells first (`stair-bench study run`)")
    out = Path(out).resolve()
    check_out(out, paths)
    current = [r for r in records if is_current(r)]
    rows = seedstats.rows_from(current)
    prefix: list[str] = ["# stair-bench study report", "",
                         f"From {len(records)} ledger records ({len(current)} of benchmark version "
                         f"{BENCHMARK_VERSION}, {len(records) - len(current)} archived): "
                         + ", ".join(f"`{Path(p).name}`" for p in paths) + ".", ""]  # fmt: skip
    summary: dict[str, Any] = {"benchmark_version": BENCHMARK_VERSION}
    with staged_folder(out) as tmp:
        if rows:
            table, summary["rows"] = rows_table(rows)
            prefix += ["## Rows, with the training seed as the unit", "",
                       "Success: the mean over tasks of each task's mean over training seeds; 95% interval from a "
                       "bootstrap that keeps the tasks, resamples training seeds within each task group and then "
                       "trials within each seed. IQM: rliable's interquartile mean over the seeds x tasks scores.",
                       "", *table, ""]  # fmt: skip
            if figures:
                plot_rows(rows, summary["rows"], tmp / "rows.png")
                prefix += ["![Rows](rows.png)", ""]
            prefix += ["## Per task: mean over seeds (each seed's successes)", "", *per_task_table(rows), ""]
            claims = seed_claims(rows)
            summary["claims"] = claims
            prefix += ["## The paper's claims, with the training seed as the unit", "",
                       "p: a permutation test over training seeds, stratified by task group (one-sided in the "
                       "claim's direction); each direction at alpha / 2 = 0.025, so equal rows read as not "
                       "separable 95% of the time. a - b: its bootstrap interval in points (paired where both rows "
                       "ran the same evaluation seeds). P(a > b): rliable's probability of improvement. The last "
                       "column pools every trial (Fisher, one-sided at 0.05): a secondary line that ignores the "
                       "spread between training seeds. The verdict does not use the pairing of evaluation seeds "
                       "(the seeds are what it permutes); the interval does.", "", *format_seed_claims(claims),
                       ""]  # fmt: skip
            by_m = recovery_rows(current)
            if by_m:
                prefix += ["## Recovery protocol, with the training seed as the unit", "",
                           "Success by offset m (capture ranges) with its seed-then-trial bootstrap interval.", "",
                           *recovery_table(by_m), ""]  # fmt: skip
        prefix += archived_lines(records)
        summary["archived"] = archived_rows(records)
        prefix += ["---", ""]
        full, recovery = pooled_cells(records)
        write_report(full, recovery, tmp, figures, "in the ledgers (every trial pooled: the secondary view)",
                     tuple(prefix))  # fmt: skip
        (tmp / "study.json").write_text(json.dumps(summary, indent=1, default=float))
    return out / "report.md", summary


def check_out(out: Path, ledgers: list[str | Path]) -> None:
    """`--out` must be a new folder or an earlier study report (replaced whole); never a file, a
    ledger's folder or any other folder, whose contents a report must not delete."""
    from stair_bench.harness.report import check_report_out

    inside = [p for p in ledgers if out == Path(p).resolve().parent or out in Path(p).resolve().parents]
    if inside:
        raise ConfigError(f"--out {out} holds the ledger {inside[0]}; give the report a folder of its own")
    check_report_out(out, "study report", ("report.md", "study.json"))


def readme_summary(summary: dict[str, Any]) -> list[str]:
    """The README's results block: the rows and the claims, seed level."""
    lines = [README_BEGIN, ""]
    if summary.get("rows"):
        lines += ["| row | tasks | success [95% CI, seeds and trials] | seeds per task |", "|---|---|---|---|"]
        for name, s in sorted(summary["rows"].items()):
            tasks = ", ".join(s["per_task"]) if s["tasks"] < 6 else str(s["tasks"])
            lines.append(f"| {name} | {tasks} | {_pct(s['rate'])} [{_pct(s['lo'])}, {_pct(s['hi'])}] | "
                         f"{'-'.join(map(str, s['seeds']))} |")  # fmt: skip
        lines += ["", *format_seed_claims(summary.get("claims", [])), ""]
    else:
        lines += [f"No cell of benchmark version {summary.get('benchmark_version')} is in the published ledgers yet."]
    old = {k: b for k, b in (summary.get("archived") or {}).items() if b["n"]}
    if old:
        lines += ["", "Archived rows (one training seed per cell, measured before the study ran as code; "
                  "`assets/results/study/report.md` has their tables and per-trial claims):", "",
                  "| row | tasks | successes | commits |", "|---|---|---|---|",
                  *(f"| {k} | {b['tasks']} | {b['k']}/{b['n']} ({100 * b['k'] / b['n']:.0f}%) | "
                    f"{', '.join(b['commits'])} |" for k, b in old.items())]  # fmt: skip
    return [*lines, "", README_END]


def check_publish(paths: list[str | Path], root: Path | None = None) -> tuple[Path, Path, str]:
    """(README, assets/results, the README's text) where `--publish` may write, or a one-line error."""
    root = root or Path(__file__).resolve().parents[2]
    readme, results = root / "README.md", root / "assets" / "results"
    if not readme.exists() or not results.is_dir():
        raise ConfigError(f"--publish writes into a source checkout (README.md and assets/results/); {root} is not one")
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        raise ConfigError(f"{readme}: no results markers ({README_BEGIN} ... {README_END}); add them where the "
                          "results summary belongs")  # fmt: skip
    names = [Path(p).name for p in paths]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"two ledgers are named {twice[0]}; merge them first (`stair-bench study merge A B --out "
                          "C.jsonl`) and publish the merged one")  # fmt: skip
    return readme, results, text


DOCS_RESULTS_HEAD = (
    "# Results\n\nEvery table and figure of the published study, as `stair-bench study report --publish` "
    "wrote them from the ledgers in `assets/results/ledgers/` (do not edit this page: it is regenerated). "
    "How each number was measured: the study files in `studies/`, the ledger records (commit, machine, "
    "settings of every cell) and [statistics.md](statistics.md).\n\n"
)


def docs_results_page(report: str, figures: str) -> str:
    """docs/results.md: the study report, its figure links pointing at `figures` (relative to docs/)."""
    body = re.sub(r"!\[([^\]]*)\]\((?!https?:|/|\.\./)([^)]+)\)", lambda m: f"![{m[1]}]({figures}{m[2]})", report)
    body = re.sub(r"^# stair-bench study report\n+", "", body)
    return DOCS_RESULTS_HEAD + body


def publish(paths: list[str | Path], root: Path | None = None) -> Path:
    """Rewrite assets/results/ (ledgers, study report, figures), docs/results.md and the README's
    results block."""
    from stair_bench.paths import atomic_write

    readme, results, text = check_publish(paths, root)
    ledgers = results / "ledgers"
    ledgers.mkdir(exist_ok=True)
    for p in paths:
        dest = ledgers / Path(p).name
        if Path(p).resolve() != dest.resolve():
            data = Path(p).read_bytes()
            atomic_write(dest, lambda tmp, d=data: tmp.write_bytes(d))
    published = sorted(ledgers.glob("*.jsonl"))
    path, summary = study_report(list(published), results / "study")
    page = docs_results_page(path.read_text(), "../assets/results/study/")
    atomic_write(readme.parent / "docs" / "results.md", lambda tmp: tmp.write_text(page))
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    new = head + "\n".join(readme_summary(summary)) + tail
    atomic_write(readme, lambda tmp: tmp.write_text(new))
    return path
