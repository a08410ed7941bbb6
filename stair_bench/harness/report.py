"""`stair-bench report RUNS_DIR`: the paper's tables and figures from evaluated runs.

Every `results.json` under RUNS_DIR is one (policy, data, profile) cell; runs of the same cell
(other seeds, reruns) pool their trials. Each simulated rate is shown with its trial count and a
95% Wilson interval, beside the paper's real-robot figure (15 trials per task, 30 per level);
the paper's numbers ship with the package (`assets/paper_results.json`). The datasets the runs
trained on give the data tables and the Fig. 1 / Fig. 4-style figures.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError, StairBenchError, UnknownNameError
from stair_bench.paths import asset_path

LEVELS = ("easy", "middle", "hard")
# The paper's Table 2 rows (method/data) and its Table 1 rows for the independent base policy.
TABLE2 = ("baseline/fluent", "baseline/deliberate", "resample/fluent", "stair/fluent", "stair/deliberate")
TABLE1 = {"bc/fluent": "fluent", "bc/deliberate": "deliberate", "bc_resample/fluent": "resample"}
Z95 = 1.959964


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials (sound at 0/n and n/n, unlike the
    normal approximation, which matters at 5-15 trials per cell)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # exact at the ends (the formula leaves rounding residue of ~1e-17 there)
    return (0.0 if k == 0 else centre - half), (1.0 if k == n else centre + half)


def paper_results() -> dict[str, Any]:
    return json.loads(asset_path("paper_results.json").read_text())


def collect(runs_dir: str | Path, name: str = "results.json", required: bool = True) -> dict[str, dict[str, Any]]:
    """Cells keyed "profile:policy/data": pooled trials, runs, data files, results paths (of
    every `name` below runs_dir: results.json, or the recovery protocol's results_recovery.json)."""
    from stair_bench.harness.recovery import policy_trials

    runs_dir = Path(runs_dir)
    paths = sorted(runs_dir.rglob(name))
    if not paths and required:
        raise ConfigError(f"{runs_dir}: no results.json below it; evaluate runs first (`stair-bench run` or `eval`)")
    cells: dict[str, dict[str, Any]] = {}
    for path in paths:
        try:
            res = json.loads(path.read_text())
            check_results(res)
            key = f"{res['profile']}:{res['policy']}/{data_label(res, path.parent)}"
            trials, no_handover = policy_trials(res["trials"])
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
            reason = "not UTF-8 text" if isinstance(e, UnicodeDecodeError) else str(e)
            raise ConfigError(f"{path}: not a stair-bench results file ({reason}); rerun `stair-bench eval`") from None
        cell = cells.setdefault(
            key, {"trials": [], "runs": [], "data_files": set(), "train_steps": set(), "compute": []}
        )
        cell["trials"] += trials
        cell["no_handover"] = cell.get("no_handover", 0) + no_handover
        tasks = sorted({t["task"] for t in trials})
        cell["compute"].append({**res.get("compute", {}), "trials": len(trials), "tasks": tasks})
        cell["runs"].append(str(path.parent))
        cell.setdefault("run_tasks", []).append(tasks)
        cell["data_files"].update(res.get("data_files", []))
        cell["train_steps"].add(res.get("train_steps"))
        cell["encoder"] = res.get("encoder")
    return cells


def data_label(res: dict[str, Any], run_dir: Path) -> str:
    """A run's data condition as the report names it. A deliberate run whose demo files predate
    DEMONSTRATOR_VERSION 2 (their headers do not record it) trained on the style with random
    side-steps, published as `deliberate_random`: it must not pool with, or stand in for, the
    style that `deliberate` now names."""
    if res["data"] != "deliberate":
        return res["data"]
    try:
        files = json.loads((run_dir / "config.json").read_text()).get("data_files") or []
    except (OSError, ValueError, AttributeError):
        return res["data"]
    configs = [f.get("config") for f in files if isinstance(f, dict)]
    if configs and all(isinstance(c, dict) and "demonstrator" not in c for c in configs):
        return "deliberate_random"
    return res["data"]


def recorded_data(runs: list[str]) -> dict[str, dict]:
    """task -> what the runs' config.json recorded of the demos they trained on (with digest)."""
    out: dict[str, dict] = {}
    for run in runs:
        try:
            files = json.loads((Path(run) / "config.json").read_text()).get("data_files") or []
        except (OSError, ValueError, AttributeError):
            continue
        out.update({f["task"]: f for f in files if isinstance(f, dict) and "digest" in f and "task" in f})
    return out


def same_demos(path: Path, record: dict) -> bool:
    """Whether `path` holds the demos `record` (a run's data-file record) names, by content digest."""
    from stair_bench.data.reader import DemoFile
    from stair_bench.harness.data import content_digest

    try:
        with DemoFile(path) as f:
            groups = f.groups[: int(record.get("episodes", len(f)))]
            return content_digest(groups, record.get("actions", "actions")) == record["digest"]
    except (StairBenchError, KeyError, ValueError, OSError):
        return False


#: What every results file and trial holds, and of which type (bool is not an int here).
RUN_FIELDS = {"profile": str, "policy": str, "data": str, "trials": list}
TRIAL_FIELDS = {"task": str, "level": str, "seed": int, "success": bool, "steps": int}


def check_results(res: Any) -> None:
    """A TypeError naming the first field of a results file (or of one of its trials) that is
    missing or of the wrong type, or saying that its content does not match its digest (files
    from before digests have none): a report counts only what trials truly record."""
    from stair_bench.harness.seal import intact

    if not intact(res):
        raise TypeError("its content does not match its sha256 digest (edited or damaged)")

    def wrong(record: Any, fields: dict[str, type], where: str) -> None:
        if not isinstance(record, dict):
            raise TypeError(f"{where} is not a record")
        for name, kind in fields.items():
            value = record.get(name)
            if value is None or not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise TypeError(f"{where}: {name!r} is {json.dumps(value)}, not a {kind.__name__}")

    from stair_bench.errors import UnknownNameError
    from stair_bench.tasks import get_task

    wrong(res, RUN_FIELDS, "the run")
    for i, t in enumerate(res["trials"]):
        wrong(t, TRIAL_FIELDS, f"trial {i}")
        try:
            level = get_task(t["task"]).level
        except UnknownNameError:
            raise TypeError(f"trial {i}: 'task' is {json.dumps(t['task'])}, not a task of this benchmark") from None
        if t["level"] != level:  # a row's per-level rates count trials by this
            raise TypeError(f"trial {i}: 'level' is {json.dumps(t['level'])}, but {t['task']} is {level!r}")
    seen: dict[tuple, int] = {}
    for i, t in enumerate(res["trials"]):  # one trial per task and seed (recovery keys add the offset)
        first = seen.setdefault((t["task"], t["seed"], t.get("m")), i)
        if first != i:
            raise TypeError(f"trials {first} and {i} are both {t['task']} seed {t['seed']}: a trial counted twice")


def rate(trials: list[dict]) -> dict[str, Any]:
    k, n = sum(bool(t["success"]) for t in trials), len(trials)
    lo, hi = wilson(k, n)
    return {"k": k, "n": n, "rate": k / n if n else None, "lo": lo, "hi": hi}


def cell_rates(trials: list[dict]) -> dict[str, dict[str, Any]]:
    """Per level, per task and overall."""
    out = {lv: rate([t for t in trials if t["level"] == lv]) for lv in LEVELS}
    for task in dict.fromkeys(t["task"] for t in trials):
        out[task] = rate([t for t in trials if t["task"] == task])
    out["overall"] = rate(trials)
    return out


def row_tasks(rates: dict[str, dict[str, Any]]) -> list[str]:
    """The tasks a row's cell_rates has trials on (its keys beyond the levels and overall)."""
    return [k for k, r in rates.items() if k not in (*LEVELS, "overall") and r and r["n"]]


def bar_labels(entries: list[tuple[str, dict, dict]]) -> list[str]:
    """Legend labels for a level figure's rows. A row evaluated on fewer tasks than the widest
    pools its levels and overall over those alone, so its label says how many it covers."""
    covered = [len(row_tasks(sim)) for _, sim, _ in entries]
    widest = max(covered, default=0)
    return [
        f"{name} (sim)" if n >= widest else f"{name} (sim, {n} of {widest} tasks)"
        for (name, _, _), n in zip(entries, covered, strict=True)
    ]


def _fmt(r: dict[str, Any] | None) -> str:
    if not r or not r["n"]:
        return "-"
    return f"{100 * r['rate']:.0f}% [{100 * r['lo']:.0f}, {100 * r['hi']:.0f}] ({r['k']}/{r['n']})"


def _paper(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}%"


def _table(rows: list[tuple[str, dict, dict]], columns: list[str], first: str = "method/data") -> list[str]:
    """Markdown: one row per entry, each column 'sim [95% CI] (k/n)' then the paper's figure."""
    head = f"| {first} | " + " | ".join(f"{c} (sim) | {c} (paper)" for c in columns) + " |"
    lines = [head, "|" + "---|" * (1 + 2 * len(columns))]
    for name, sim, paper in rows:
        cells = [f"{_fmt(sim.get(c))} | {_paper(paper.get(c))}" for c in columns]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def progress_table(named: dict[str, dict], order: list[str]) -> list[str]:
    """Markdown: per task (rows) and method/data (columns), the share of trials that reached
    the alignment region, with the other key conditions' shares (trials recorded without
    `reached`, by an older version, are left out)."""
    names = [n for n in order if any("reached" in t for t in named[n]["trials"])]
    if not names:
        return []
    tasks = list(dict.fromkeys(t["task"] for n in names for t in named[n]["trials"]))
    lines = ["| task | " + " | ".join(names) + " |", "|" + "---|" * (1 + len(names))]
    for task in tasks:
        cells = []
        for n in names:
            trials = [t for t in named[n]["trials"] if t["task"] == task and "reached" in t]
            if not trials:
                cells.append("-")
                continue
            share = {k: sum(t["reached"][k] for t in trials) for k in trials[0]["reached"]}
            others = ", ".join(f"{k} {v}" for k, v in share.items() if k != "alignment")
            cells.append(f"{share.get('alignment', 0)}/{len(trials)} ({others})")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    overall = [progress(named[n]["trials"]) for n in names]
    lines.append(
        "| **overall** | "
        + " | ".join(
            f"{o['alignment']['k']}/{o['alignment']['n']} [{100 * o['alignment']['lo']:.0f}, "
            f"{100 * o['alignment']['hi']:.0f}]; conditions met {100 * o['conditions']:.0f}%"
            for o in overall
        )
        + " |"
    )
    return lines


def ends_table(named: dict[str, dict], order: list[str]) -> list[str]:
    """Markdown: how each row's failed trials ended, per task: how many let go of an object
    they had grasped (dropped it, or released it off target), how many never entered the
    alignment region; and, over every trial that entered, the median lateral error on entry
    [mm]. Only trials that record `final_conditions` count (older ones are left out)."""
    from stair_bench.tasks import get_task

    names = [n for n in order if any("final_conditions" in t for t in named[n]["trials"])]
    if not names:
        return []
    tasks = list(dict.fromkeys(t["task"] for n in names for t in named[n]["trials"]))
    lines = ["| task | " + " | ".join(names) + " |", "|" + "---|" * (1 + len(names))]
    for task in tasks:
        grasps = list(get_task(task).grasp_keys)
        cells = []
        for n in names:
            trials = [t for t in named[n]["trials"] if t["task"] == task and "final_conditions" in t]
            failed = [t for t in trials if not t["success"]]
            if not trials:
                cells.append("-")
                continue
            let_go = sum(any(t["reached"].get(g) and not t["final_conditions"].get(g) for g in grasps) for t in failed)
            never = sum(t["entry_pose_error"] is None for t in failed)
            entry = [1000 * math.hypot(*t["entry_pose_error"][:2]) for t in trials if t["entry_pose_error"]]
            median = f"{statistics.median(entry):.1f} mm" if entry else "-"
            cells.append(f"{len(failed)} failed: let go {let_go}, never entered {never}; entry {median}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines


def progress(trials: list[dict]) -> dict[str, Any]:
    """Partial credit pooled over tasks: the alignment region's reach rate (with its Wilson
    interval) and the mean share of a task's key conditions a trial ever met. Both move long
    before success does, so they can tell apart rows that all sit at zero success."""
    trials = [t for t in trials if "reached" in t]
    met = [[bool(v) for k, v in t["reached"].items() if k != "alignment"] for t in trials]
    shares = [sum(m) / len(m) for m in met if m]
    return {
        "alignment": rate([{"success": t["reached"].get("alignment", False)} for t in trials]),
        "conditions": sum(shares) / len(shares) if shares else 0.0,
    }


def dataset_rows(files: list[str], resample: tuple[int, float] | None) -> list[dict[str, Any]]:
    from stair_bench.data.stats import file_stats

    return [file_stats(f, resample) for f in sorted(files) if Path(f).exists()]


def resample_setting() -> tuple[int, float]:
    from stair_bench.policy.registry import load_preset

    rs = load_preset("resample").resample
    return rs.radius, rs.lambda_


def plot_losses(cells: dict[str, dict], out: Path, title: str) -> bool:
    """The training loss of every run (its log.jsonl), smoothed over 50 logged points, against
    the step: whether training reached a plateau. False where no run logged a loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from stair_bench.paths import atomic_write

    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = 0
    for name, cell in sorted(cells.items()):
        for run, tasks in zip(cell["runs"], cell.get("run_tasks", [[]] * len(cell["runs"])), strict=True):
            log = Path(run) / "log.jsonl"
            if not log.exists():
                continue
            rows = []
            for line in log.read_text(errors="replace").splitlines():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:  # a torn last line (a run killed mid-write): skipped
                    continue
            rows = [r for r in rows if isinstance(r, dict) and isinstance(r.get("loss"), (int, float))]
            rows = [r for r in rows if math.isfinite(r["loss"]) and isinstance(r.get("step"), int)]
            if len(rows) < 2:
                continue
            steps, loss = np.array([r["step"] for r in rows]), np.array([r["loss"] for r in rows])
            k = min(50, len(loss))
            smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
            label = run_label(name, cell, tasks)
            ax.plot(steps[k - 1 :], smooth, label=label if drawn < 12 else None)
            drawn += 1
    if drawn:
        ax.set(xlabel="training step", ylabel="loss (running mean of 50 logs)", title=title, yscale="log")
        ax.legend(fontsize=7)
        fig.tight_layout()
        atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return bool(drawn)


def _minutes(seconds: float | None, estimated: bool = False) -> str:
    return "-" if seconds is None else f"{'~' if estimated else ''}{seconds / 60:.0f} min"


def run_label(name: str, cell: dict, tasks: list[str]) -> str:
    """A run's name in a figure or table: its cell, and its task where a cell pools one run per
    task (the per-task state profile)."""
    return f"{name} ({tasks[0]})" if len(cell["runs"]) > 1 and len(tasks) == 1 else name


def compute_lines(named: dict[str, dict]) -> list[str]:
    """Per cell and run: training samples and wall time, evaluation trials and rollout time;
    a cell of several runs gets a total line."""
    out = ["| row | training samples | training wall | eval trials | eval rollouts (worker time) | workers |",
           "|---|---|---|---|---|---|"]  # fmt: skip

    def line(label: str, samples, wall, estimated: bool, trials: int, rollout_s, workers) -> str:
        train = f"{samples / 1e6:.2f} M | {_minutes(wall, estimated)}" if samples else "- | -"
        return f"| {label} | {train} | {trials} | {_minutes(rollout_s)} | {workers} |"

    for name, c in sorted(named.items()):
        comps = [x for x in c.get("compute", []) if x.get("train_samples") or x.get("eval")]
        for comp in comps:
            wall = comp.get("train_wall_s", comp.get("train_wall_s_estimated"))
            ev = comp.get("eval", {})
            label = run_label(name, c, comp.get("tasks", []))
            out.append(line(label, comp.get("train_samples"), wall, "train_wall_s" not in comp, comp["trials"],
                            ev.get("rollout_s"), ev.get("workers", "-")))  # fmt: skip
        if len(comps) > 1:
            total = {k: sum(x.get(k) or 0 for x in comps) for k in ("train_samples", "trials")}
            wall = sum(x.get("train_wall_s", x.get("train_wall_s_estimated")) or 0 for x in comps)
            rollout = sum(x.get("eval", {}).get("rollout_s") or 0 for x in comps)
            out.append(line(f"**{name}, all {len(comps)} runs**", total["train_samples"], wall,
                            any("train_wall_s" not in x for x in comps), total["trials"], rollout, "-"))  # fmt: skip
    return out if len(out) > 2 else []


FEATURE_KEYS = ("spread", "true_error", "shuffled_error", "predicted_error", "match")


def feature_lines(named: dict[str, dict]) -> list[str]:
    """The probe's diagnostics of every cell whose model has a dynamic clip (STAIR and its
    ablations), from its runs' `probe.json`; a cell not probed says how to probe it."""
    head = "| row | phase | " + " | ".join(k.removesuffix("_error") for k in FEATURE_KEYS) + " |"
    out = [head, "|" + "---|" * (len(FEATURE_KEYS) + 2)]
    for name, c in sorted(named.items()):
        if not any(tag in (c.get("encoder") or "") for tag in ("video:", "clip:")):
            continue
        for run in c["runs"]:
            paths = [p for p in (Path(run) / "probe.json", Path(run) / "probe_heldout.json") if p.exists()]
            if not paths:
                out.append(f"| {name} | not probed: `stair-bench probe {run} --save` |" + " |" * len(FEATURE_KEYS))
                continue
            phases = []
            for path in paths:  # training demos, then held-out ones (`probe --demos DIR --save`)
                result = json.loads(path.read_text())
                where = " (held out)" if path.name == "probe_heldout.json" else ""
                tasks = "/".join(result["tasks"]) if len(c["runs"]) > 1 else ""
                label = f"{tasks}: " if tasks else ""
                phases += [(f"{label}final{where}", result["tasks"])]
                phases += [(f"{label}{k}{where}", v["tasks"]) for k, v in result.get("snapshots", {}).items()]
            for phase, rows in phases:
                cells = []
                for k in FEATURE_KEYS:
                    vals = [r[k] for r in rows.values() if k in r]
                    v = sum(vals) / len(vals) if vals else None
                    cells.append("-" if v is None else f"{1e3 * v:.1f}" if k.endswith("_error") else f"{v:.3f}")
                out.append(f"| {name} | {phase} | " + " | ".join(cells) + " |")
    return out if len(out) > 2 else []


def recovery_rates(trials: list[dict]) -> dict[str, dict[str, dict[str, Any]]]:
    """Offset m -> cell_rates of its trials (per level, per task, overall)."""
    return {str(m): cell_rates([t for t in trials if t["m"] == m]) for m in sorted({t["m"] for t in trials})}


def recovery_section(cells: dict[str, dict], out: Path | None) -> list[str]:
    """The recovery protocol: success by offset m (capture ranges) per row, levels and overall."""
    rates = {key: recovery_rates(c["trials"]) for key, c in sorted(cells.items())}
    offsets = sorted({m for r in rates.values() for m in r}, key=float)
    lines = [
        "## Recovery: success from hand-overs perturbed by m capture ranges",
        "",
        "Each trial starts where the fluent plan hands over (object held just short of the target), the object "
        "moved by m capture ranges (and turned by up to m x half the angular tolerance); see "
        "`stair_bench/harness/recovery.py`. Success rate, 95% Wilson interval, (successes/trials).",
        "",
    ]
    cols = [*LEVELS, "overall"]
    lines += ["| row | m | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for key, by_m in rates.items():
        for m in offsets:
            if m in by_m:
                lines.append(f"| {key} | {m} | " + " | ".join(_fmt(by_m[m].get(c)) for c in cols) + " |")
    lines.append("")
    tasks = list(dict.fromkeys(t for by_m in rates.values() for r in by_m.values() for t in r if t not in cols))
    if tasks:
        lines += ["Per task:", "", "| row | task | " + " | ".join(f"m = {m}" for m in offsets) + " |",
                  "|---|---|" + "---|" * len(offsets)]  # fmt: skip
        for key, by_m in rates.items():
            for task in tasks:
                if any(task in by_m.get(m, {}) for m in offsets):
                    lines.append(f"| {key} | {task} | " + " | ".join(_fmt(by_m.get(m, {}).get(task)) for m in offsets)
                                 + " |")  # fmt: skip
        lines.append("")
    missed = {key: c["no_handover"] for key, c in sorted(cells.items()) if c.get("no_handover")}
    lines += [f"Seeds whose scripted plan failed before the hand-over (no trial, not counted above): "
              f"{', '.join(f'{k} {n}' for k, n in missed.items()) if missed else 'none'}.", ""]  # fmt: skip
    if out is not None:
        plot_recovery(rates, out / "recovery.png")
        lines += ["![Recovery curves](recovery.png)", ""]
    return lines


#: line style by data: fluent-trained rows solid, deliberate-trained ones dashed (the contrast
#: the recovery claim is about); any other data dotted
DATA_LINES = {"fluent": "-", "deliberate": "--"}


# tab10 without its grey (C7), which the scripted references wear
POLICY_COLOURS = tuple(f"C{i}" for i in (0, 1, 2, 3, 4, 5, 6, 8, 9))


def recovery_style(row: str, policies: list[str]) -> dict[str, Any]:
    """A recovery line's look ("policy/data"): one colour per policy (its place in `policies`),
    the line by data, so each policy's fluent and deliberate curves read as a pair."""
    policy, data = row.split("/", 1)
    style = {"linestyle": DATA_LINES.get(data, ":"), "marker": "o" if data == "fluent" else "s"}
    if policy.startswith("scripted"):  # the references: thin and grey, behind the policies
        return {**style, "color": "0.55", "lw": 1.0, "markersize": 3, "zorder": 1}
    ours = [p for p in policies if not p.startswith("scripted")]
    colour = POLICY_COLOURS[ours.index(policy) % len(POLICY_COLOURS)]
    return {**style, "color": colour, "lw": 1.5, "markersize": 4}


def plot_recovery(rates: dict[str, dict], out: Path) -> None:
    """Success vs m with Wilson intervals: a panel per level and overall, a line per row
    (`recovery_style`: colour by policy, line by data)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stair_bench.paths import atomic_write

    cols = [*LEVELS, "overall"]
    fig, axes = plt.subplots(1, len(cols), figsize=(3.0 * len(cols) + 2.2, 3.2), sharey=True)
    policies = sorted({k.split(":", 1)[1].split("/")[0] for k in rates} - {""})
    for ax, col in zip(axes, cols, strict=True):
        for key, by_m in rates.items():
            ms = [m for m in sorted(by_m, key=float) if by_m[m].get(col) and by_m[m][col]["n"]]
            if not ms:
                continue
            r = [by_m[m][col] for m in ms]
            y = [100 * x["rate"] for x in r]
            err = [[max(0.0, v - 100 * x["lo"]) for v, x in zip(y, r, strict=True)],
                   [max(0.0, 100 * x["hi"] - v) for v, x in zip(y, r, strict=True)]]  # fmt: skip
            row = key.split(":", 1)[1]
            ax.errorbar([float(m) for m in ms], y, yerr=err, capsize=2, label=row, **recovery_style(row, policies))
        ax.set_title(col, fontsize=9)
        ax.set_xlabel("offset m [capture ranges]")
        ax.set_ylim(-3, 103)
    axes[0].set_ylabel("success [%]")
    axes[-1].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))  # beside the panels, off the lines
    fig.tight_layout()
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)


def plot_levels(entries: list[tuple[str, dict, dict]], out: Path, title: str) -> None:
    """Grouped bars per level: simulated rate with its Wilson interval, the paper's as a mark."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from stair_bench.paths import atomic_write

    cols = [*LEVELS, "overall"]
    fig, ax = plt.subplots(figsize=(1.6 + 1.9 * len(cols), 3.8))
    width = 0.8 / max(1, len(entries))
    x = np.arange(len(cols))
    for i, ((_, sim, paper), label) in enumerate(zip(entries, bar_labels(entries), strict=True)):
        pos = x - 0.4 + width * (i + 0.5)
        vals = [100 * (sim[c]["rate"] or 0) if sim.get(c) and sim[c]["n"] else np.nan for c in cols]
        # error bars from the Wilson bounds (clamped: at 0/n the bound equals the rate up to rounding)
        lo = [
            max(0.0, v - 100 * sim[c]["lo"]) if sim.get(c) and sim[c]["n"] else 0
            for v, c in zip(vals, cols, strict=True)
        ]
        hi = [
            max(0.0, 100 * sim[c]["hi"] - v) if sim.get(c) and sim[c]["n"] else 0
            for v, c in zip(vals, cols, strict=True)
        ]
        bars = ax.bar(pos, vals, width, yerr=[lo, hi], capsize=2, label=label)
        # a 0% bar has no height: a tick at its value keeps it visible
        ax.scatter(pos, vals, marker="_", s=120, color=bars.patches[0].get_facecolor(), zorder=3)
        marks = [paper.get(c, np.nan) for c in cols]
        ax.scatter(pos, marks, marker="D", s=14, facecolor="white", edgecolor="k", zorder=3)
    ax.scatter([], [], marker="D", s=14, facecolor="white", edgecolor="k", label="paper (real robot)")
    ax.set_xticks(x, cols)
    ax.set_ylabel("success [%]")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)


def plot_alpha_success(points: list[dict[str, Any]], paper: dict[str, Any], out: Path) -> None:
    """Fig. 1-style: the alignment fraction alpha of each task's data against the success of the
    policy trained on it (one point per task and data condition), with the paper's pen-cap pair."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stair_bench.paths import atomic_write

    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    colours = {"fluent": "tab:blue", "deliberate": "tab:orange"}
    for p in points:
        ax.errorbar(
            p["alpha"],
            100 * p["rate"],
            yerr=[[max(0.0, 100 * (p["rate"] - p["lo"]))], [max(0.0, 100 * (p["hi"] - p["rate"]))]],
            fmt="o",
            color=colours.get(p["style"], "tab:gray"),
            ecolor="0.6",
            ms=4,
            capsize=2,
        )
        if p["rate"] > 0:  # the points at 0 would only pile their labels up
            ax.annotate(p["task"].replace("_", " "), (p["alpha"], 100 * p["rate"]), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")  # fmt: skip
    for style, v in paper.get("fig1_pen_cap", {}).items():
        ax.scatter(v["alignment_fraction"], v["success"], marker="*", s=120, color=colours.get(style, "k"),
                   edgecolor="k", label=f"paper, pen cap, {style}")  # fmt: skip
    for style, c in colours.items():
        ax.scatter([], [], color=c, label=f"sim, {style} data")
    ax.set_xlabel("alignment fraction alpha of the demos")
    ax.set_ylabel("success [%]")
    ax.set_xlim(0, 1)
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)


def report(
    runs_dir: str | Path,
    out: str | Path | None = None,
    figures: bool = True,
    data_dir: str | Path | None = None,
    published: tuple[str | Path, ...] = (),
    given: tuple[dict[str, dict], dict[str, dict]] | None = None,
) -> Path:
    """Write report.md (and PNG figures) for every profile found under runs_dir, and rows.json
    (every cell as counts, `harness/published.py`). Runs record the data files they trained
    on; for results that do not, `data_dir` (the `--data-dir` of training) is searched for
    `<profile>/<task>/<data>.h5`. `published` rows-files, and `given` (full, recovery) cells
    (a study ledger's), fill in cells runs_dir lacks."""

    runs_dir = Path(runs_dir)
    out = Path(out) if out else runs_dir / "report"
    if not runs_dir.is_dir():
        raise ConfigError(f"{runs_dir}: not a folder of runs; pass the --out of `stair-bench run` (e.g. runs)")
    check_report_out(out)
    from stair_bench.harness.published import load_all, merge

    given_full, given_recovery = load_all(tuple(published))
    for group, extra in zip((given_full, given_recovery), given or ({}, {}), strict=True):
        twice = sorted(set(group) & set(extra))
        if twice:
            raise ConfigError(f"{twice[0]} is both in a --with rows file and in a --with ledger; give each cell once")
        group.update(extra)
    recovery = collect(runs_dir, "results_recovery.json", required=False)
    cells = collect(runs_dir, required=not (recovery or given_full or given_recovery))
    cells, recovery = merge(cells, given_full), merge(recovery, given_recovery)
    if data_dir is not None:
        from stair_bench.demos.generate import output_path
        from stair_bench.harness.config import get_profile

        for key, cell in cells.items():
            profile, name = key.split(":", 1)
            style = name.split("/")[1]
            try:
                folder = get_profile(profile).data_name
            except UnknownNameError:  # a profile this version does not know: its own folder
                folder = profile
            trained = recorded_data(cell["runs"])
            for task in dict.fromkeys(t["task"] for t in cell["trials"]):
                path = output_path(Path(data_dir) / folder, task, style)
                if not path.exists() or any(Path(f).resolve() == path.resolve() for f in cell["data_files"]):
                    continue
                if task in trained and not same_demos(path, trained[task]):
                    print(f"report: {path} holds other demos than {name} trained on (its content digest differs); "
                          "its statistics are left out", file=sys.stderr)  # fmt: skip
                    continue
                cell["data_files"].add(str(path.resolve()))
    from stair_bench.paths import staged_folder

    with staged_folder(out) as tmp:  # a whole report or the one before: never two mixed
        write_report(cells, recovery, tmp, figures, f"under `{runs_dir}`")
    return out / "report.md"


#: what a report folder holds besides its figures (*.png): the only folder `--out` may replace
REPORT_FILES = ("report.md", "report.json", "rows.json", "study.json")


def check_report_out(out: Path, kind: str = "report", needs: tuple[str, ...] = ("report.md",)) -> None:
    """`--out` must be a new folder or an earlier report of this kind (holding `needs`), which
    is replaced whole; never a file or any other folder, whose contents a report must not delete."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; give a folder for the {kind}")
    if out.is_dir() and any(out.iterdir()):
        names = {p.name for p in out.iterdir()}
        if not set(needs) <= names or any(n not in REPORT_FILES and not n.endswith(".png") for n in names):
            raise ConfigError(
                f"--out {out} is a folder that is not a {kind}; give a new folder (or an old {kind}'s, "
                "which is replaced whole)"
            )


def write_report(
    cells: dict[str, dict],
    recovery: dict[str, dict],
    out: Path,
    figures: bool = True,
    source: str = "",
    prefix: tuple[str, ...] = (),
) -> Path:
    """report.md, report.json and rows.json in `out` for pooled cells ("profile:policy/data" ->
    trials and what the runs recorded), after the lines of `prefix` (`study report` puts its
    seed-level tables there)."""
    from stair_bench.data.stats import format_stats, plot_stats, public
    from stair_bench.env import capture_range
    from stair_bench.harness.published import rows_record
    from stair_bench.paths import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    paper = paper_results()
    by_profile: dict[str, dict[str, dict]] = defaultdict(dict)
    for key, cell in cells.items():
        profile, name = key.split(":", 1)
        by_profile[profile][name] = cell
    r, lam = resample_setting()
    lines = [
        *prefix,
        "# stair-bench replication report",
        "",
        f"From {len(cells)} evaluated (policy, data, profile) cells {source}. Simulated cells: "
        "success rate, 95% Wilson interval, (successes/trials). Paper: the real-robot figure "
        "(15 trials per task, 30 per level, 90 overall).",
        "",
    ]
    summary: dict[str, Any] = {}
    for profile, named in sorted(by_profile.items()):
        rates = {name: cell_rates(c["trials"]) for name, c in named.items()}
        summary[profile] = rates
        lines += [f"## Profile `{profile}`", ""]
        if profile.startswith("smoke"):
            lines += ["> The smoke profiles are plumbing checks (a few training steps, a trial or two per task): "
                      "their numbers say the harness runs end to end, nothing about the methods.", ""]  # fmt: skip
        for name, c in sorted(named.items()):
            if c.get("published"):
                lines.append(f"- {name}: published counts, {c['published']}")
                continue
            steps = ", ".join(str(s) for s in sorted(c["train_steps"], key=str))
            lines.append(f"- {name}: {len(c['runs'])} run(s), {steps} training steps; encoder: {c['encoder']}")
        lines.append("")
        if figures and plot_losses(named, out / f"loss_{profile}.png", f"Training loss ({profile} profile)"):
            lines += [f"![Training loss](loss_{profile}.png)", ""]
        # Table 2: methods x data by level (paper rows first, then anything else, e.g. a user's).
        t2 = [n for n in TABLE2 if n in rates] + sorted(n for n in rates if n not in TABLE2 and n not in TABLE1)
        cols = [*LEVELS, "overall"]
        if t2:
            rows = [(n, rates[n], paper["table2_by_level"].get(n, {})) for n in t2]
            lines += ["### Table 2: success by level", "", *_table(rows, cols), ""]
            if figures:
                plot_levels(rows, out / f"table2_{profile}.png", f"Table 2 ({profile} profile) vs the paper")
                lines += [f"![Table 2](table2_{profile}.png)", ""]
            tasks = [t for t in paper["table3_per_task"]["baseline/fluent"] if t != "avg"]
            per_task = {t: {n: rates[n].get(t) for n in t2} for t in tasks}
            paper3 = {t: {n: paper["table3_per_task"].get(n, {}).get(t) for n in t2} for t in tasks}
            rows3 = [(t, per_task[t], paper3[t]) for t in tasks if any(per_task[t].values())]
            lines += ["### Table 3: success per task", "", *_table(rows3, t2, first="task"), ""]
        feature = feature_lines(named)
        if feature:
            lines += [
                "### STAIR's dynamic feature (`stair-bench probe`: training demos, and held-out ones where probed)",
                "",
                "Means over tasks. spread: mean cosine between different frames' conditions (near 1: "
                "collapsed); true / shuffled / predicted: open-loop chunk error (mrad) under the frame's own "
                "clip condition, another frame's, and the query module's prediction (inference); match: "
                "cosine(predicted, true). A STAIR row is read only where shuffled is well above true (the "
                "expert uses the feature) and predicted lies nearer true than shuffled.",
                "",
                *feature,
                "",
            ]
        cost = compute_lines(named)
        if cost:
            lines += [
                "### What each row cost",
                "",
                "Training: samples drawn (steps x batch) and wall time (~: estimated from the logged rate, "
                "for runs logged before wall time was); evaluation: trials and the rollouts' seconds summed over "
                "workers (wall time is about that over the workers).",
                "",
                *cost,
                "",
            ]
        progress_lines = progress_table(named, t2 + [n for n in TABLE1 if n in rates])
        summary[f"{profile}_progress"] = {n: progress(c["trials"]) for n, c in named.items()}
        if progress_lines:
            lines += [
                "### How far trials got (partial credit)",
                "",
                "Share of trials that ever reached the task's alignment region (`in_alignment`), and in "
                "brackets each key condition (grasped, contact, ...), per task: where rows differ even when "
                "success is near zero. Overall: the alignment reach rate with its Wilson interval, and the mean "
                "share of its task's key conditions a trial met.",
                "",
                *progress_lines,
                "",
            ]
        ends = ends_table(named, t2 + [n for n in TABLE1 if n in rates])
        if ends:
            lines += [
                "### How failed trials ended",
                "",
                "Of each row's failed trials, per task: those that let go of an object they had grasped "
                "(a grasp reached and not held at the end: dropped, or released off target) and those that "
                "never entered the alignment region; and the median lateral pose error [mm] on first entering "
                "it, over every trial that did.",
                "",
                *ends,
                "",
            ]
        t1 = [n for n in TABLE1 if n in rates]
        if t1:
            rows1 = [(n, rates[n], paper["table1_pi05_by_level"].get(TABLE1[n], {})) for n in t1]
            lines += [
                "### Table 1: the data effect on an independent base policy",
                "",
                "Simulated: `bc` (CNN + MLP chunk regression); paper: pi0.5.",
                "",
                *_table(rows1, cols),
                "",
            ]
            if figures:
                plot_levels(rows1, out / f"table1_{profile}.png", f"Table 1 ({profile} profile): bc vs paper pi0.5")
                lines += [f"![Table 1](table1_{profile}.png)", ""]
        files = sorted(set().union(*(c["data_files"] for c in named.values())))
        stats = dataset_rows(files, (r, lam))
        if stats:
            lines += [
                f"### The data (paper Fig. 1 and 4): frames per phase, alpha, spread; resample r={r}, lambda={lam:g}",
                "",
                "```",
                format_stats(stats),
                "```",
                "",
            ]
            summary[f"{profile}_data"] = [public(s) for s in stats]
            if figures:
                plot_stats(stats, out / f"coverage_{profile}.png", {s["task"]: capture_range(s["task"]) for s in stats})
                lines += [f"![Fig. 4-style coverage](coverage_{profile}.png)", ""]
                alpha = {(s["task"], s["style"]): s["alpha"] for s in stats}
                points = [
                    {"task": task, "style": data, "alpha": alpha[(task, data)], **rates[f"baseline/{data}"][task]}
                    for data in ("fluent", "deliberate")
                    if f"baseline/{data}" in rates
                    for task in rates[f"baseline/{data}"]
                    if (task, data) in alpha
                ]
                if points:
                    plot_alpha_success(points, paper, out / f"alpha_success_{profile}.png")
                    lines += [f"![Fig. 1-style: alpha vs baseline success](alpha_success_{profile}.png)", ""]
    from stair_bench.harness.claims import claims, format_claims

    verdicts = claims(cells, recovery)
    lines += ["## The paper's claims, tested", "", *format_claims(verdicts), "",
              "One-sided tests at alpha 0.05 (`stair_bench/harness/claims.py`); a and b are the two rows' "
              "successes/trials (or the observed contrast of a bootstrap claim).", ""]  # fmt: skip
    summary["claims"] = verdicts
    if recovery:
        lines += recovery_section(recovery, out if figures else None)
        summary["recovery"] = {k: recovery_rates(c["trials"]) for k, c in recovery.items()}
    path = out / "report.md"
    atomic_write(path, lambda tmp: Path(tmp).write_text("\n".join(lines)))
    atomic_write(out / "report.json", lambda tmp: Path(tmp).write_text(json.dumps(summary, indent=2)))
    rows = json.dumps(rows_record(cells, recovery), indent=1)
    atomic_write(out / "rows.json", lambda tmp: Path(tmp).write_text(rows))
    return path
