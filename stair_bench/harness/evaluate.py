"""`stair-bench eval`: closed-loop rollouts of a checkpoint, tables like the paper's 2 and 3.

Evaluation seeds are `EVAL_SEED_BASE + trial`, far above every seed a generator can draw
(slot + retry * 10^6 < 10^8), so no evaluation scene was ever a training scene. A trial
succeeds if the task reports success at any step before the horizon.

Execution (`execution`):
* "receding" (default): the first half of each predicted chunk is executed, then the policy
  replans from the new observation (one inference per H/2 steps).
* "ensemble": ACT-style temporal ensembling: a chunk is predicted at every step and the action
  executed is the weighted mean of every chunk's prediction for that step, the oldest weighted
  most (w_i = exp(-m i), i = 0 for the oldest); smoother, H/2 times more inference.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from stair_bench.errors import ConfigError
from stair_bench.harness.checkpoint import load_run
from stair_bench.harness.recovery import OFFSETS, recovery_rollouts, recovery_seeds, recovery_table
from stair_bench.harness.rollout import (
    ENSEMBLE_DECAY,
    EXECUTIONS,
    TemporalEnsemble,
    observation_batch,
    rollout,
    rollouts,
    table,
)

__all__ = ["ENSEMBLE_DECAY", "EVAL_SEED_BASE", "TemporalEnsemble", "evaluate", "observation_batch", "rollout", "table"]
from stair_bench.locks import exclusive
from stair_bench.paths import atomic_write
from stair_bench.provenance import DEFAULT_THREADS, check_threads, commit, machine, torch_threads, versions
from stair_bench.workers import cap_workers, results

EVAL_SEED_BASE = 1_000_000_000


def eval_seeds(trials: int) -> list[int]:
    return [EVAL_SEED_BASE + k for k in range(trials)]


_LOADED: dict = {}


def _trials(group: list[tuple]) -> list[dict]:
    """A group of one task's rollouts, stepped side by side (in this process or a worker: the
    checkpoint is loaded once per process)."""
    from stair_bench.video import write_video

    checkpoint, device, task, _, video, execution, m = group[0]
    t0 = time.perf_counter()
    if checkpoint not in _LOADED:
        _LOADED[checkpoint] = load_run(checkpoint, device)
    model, spec, _, dev = _LOADED[checkpoint]
    index = spec.task_index[task]
    if m is None:
        out = rollouts(model, task, index, [j[3] for j in group], spec.profile, dev, video, execution)
    else:
        out = recovery_rollouts(model, task, index, [(j[3], j[6]) for j in group], spec.profile, dev, video,
                                execution)  # fmt: skip
    wall = (time.perf_counter() - t0) / len(group)
    for r, job in zip(out, group, strict=True):
        frames = r.pop("_frames")
        if video and frames:
            run = Path(checkpoint) if Path(checkpoint).is_dir() else Path(checkpoint).parent
            seed, jm = job[3], job[6]
            write_video(run / "videos" / (f"{task}-{seed}.mp4" if jm is None else f"{task}-{seed}-m{jm}.mp4"), frames)
        r["_wall_s"] = wall  # the rollout's seconds (kept out of the trial: runs compare trials)
    return out


def groups_of(jobs: list[tuple], batch: int) -> list[list[tuple]]:
    """Consecutive jobs of one task in groups of up to `batch` (one worker steps a group's envs
    side by side)."""
    out: list[list[tuple]] = []
    for job in jobs:
        if out and len(out[-1]) < batch and out[-1][0][2] == job[2] and (out[-1][0][6] is None) == (job[6] is None):
            out[-1].append(job)
        else:
            out.append([job])
    return out


def evaluate(
    checkpoint: str | Path,
    trials: int | None = None,
    device: str = "auto",
    video: bool = False,
    progress: bool = True,
    workers: int = 1,
    execution: str = "receding",
    protocol: str = "full",
    offsets: tuple[float, ...] = OFFSETS,
    threads: int = DEFAULT_THREADS,
    batch: int = 1,
) -> Path:
    """Roll out a checkpoint on every task it was trained on; writes results.json beside it
    (the recovery protocol: results_recovery.json, `trials` per task and offset).
    `workers` processes share the trials (the results do not depend on how many). Each
    finished trial goes to the run's trials journal at once, so a killed eval keeps its trials
    and the same command continues; results.json is replaced only when every trial is in.
    `threads`: torch threads per rollout, here or in each worker (the policy's sampling reduces
    in their order, so they are part of what a trial is). `batch`: envs a process steps side by
    side with one policy call for all of them (a trial is the same up to float rounding)."""
    check_threads(threads)
    model, spec, step, dev = load_run(checkpoint, device)
    if isinstance(batch, bool) or not isinstance(batch, int) or not 1 <= batch <= 256:
        raise ConfigError(f"--batch must be a whole number from 1 to 256, got {batch!r}")
    if batch > 1 and not getattr(model, "batched_rollouts", True):
        raise ConfigError(f"{checkpoint}: its policy keeps one episode's state ({type(model).__name__}); use --batch 1")
    check_rig(spec, checkpoint)
    trials = spec.profile.trials if trials is None else trials
    if trials < 1 or workers < 1:  # checked before anything is written: results.json stays as it was
        raise ConfigError(f"--trials and --workers must be >= 1, got {trials} and {workers}")
    run = Path(checkpoint) if Path(checkpoint).is_dir() else Path(checkpoint).parent
    if execution not in EXECUTIONS:
        raise ConfigError(f"--execution must be one of {list(EXECUTIONS)}, got {execution!r}")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"--protocol must be one of {list(PROTOCOLS)}, got {protocol!r}")
    if protocol == "recovery" and (not offsets or min(offsets) < 0):
        raise ConfigError(f"--offsets must be capture-range multiples >= 0, got {list(offsets)}")
    ck = str(checkpoint)
    offsets = tuple(int(m) if float(m).is_integer() else float(m) for m in offsets)  # 1 and 1.0: one column
    if protocol == "full":
        jobs = [(ck, device, t, s, video, execution, None) for t in spec.tasks for s in eval_seeds(trials)]
    else:  # a seed's offsets side by side: a worker computes its hand-over once
        jobs = [(ck, device, t, s, video, execution, m) for t in spec.tasks for s in recovery_seeds(trials)
                for m in offsets]  # fmt: skip
    key = {"config_hash": spec.hash, "step": step, "execution": execution, "protocol": protocol, "video": video,
           "threads": threads, **({"batch": batch} if batch > 1 else {})}  # fmt: skip
    with exclusive(run, "stair-bench eval"), torch_threads(threads):
        results, seconds = _run_trials(jobs, run / JOURNAL, key, workers, progress, threads, batch)
        compute = {"rollout_s": seconds, "workers": workers, "threads": threads, "batch": batch, **machine(dev.type)}
        path = _write_results(run, spec, step, execution, results, protocol, compute)
        (run / JOURNAL).unlink(missing_ok=True)  # resume-only: a later eval rolls out again
    return path


JOURNAL = "trials.jsonl"  # each finished trial as it lands: a killed eval resumes from it (removed when done)
PROTOCOLS = ("full", "recovery")


def check_rig(spec, where) -> None:
    """An image-track run is evaluated only under the camera rig its training images came from
    (a state-track run's policy sees no image, so any rig will do)."""
    from stair_bench.robot import camera_rig_id

    if spec.profile.obs_mode != "rgb" or not spec.data_files:
        return
    now = camera_rig_id(tuple(spec.profile.cameras))
    recorded = sorted({str((f.get("config") or {}).get("camera_rig")) for f in spec.data_files})
    if now not in recorded:
        raise ConfigError(
            f"{where}: trained on images of camera rig {', '.join(recorded)} and the cameras are now rig {now} "
            "(assets/platform.toml or the room changed since): evaluate it with the stair-bench it was trained "
            "with, or retrain it"
        )


def _trial_id(task: str, seed: int, m) -> tuple:
    return (task, seed, m)


def _read_journal(journal: Path, key: dict, seconds: dict | None = None) -> dict[tuple[str, int], dict]:
    """The finished trials a journal holds for this checkpoint and execution, by (task, seed);
    a torn last line (a kill mid-write) is ignored. Their rollout seconds go into `seconds`."""
    done = {}
    if journal.exists():
        for line in journal.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if row.get("key") == key:
                t = row["trial"]
                done[_trial_id(t["task"], t["seed"], t.get("m"))] = t
                if seconds is not None:
                    seconds[_trial_id(t["task"], t["seed"], t.get("m"))] = row.get("wall_s", 0.0)
    return done


def _run_trials(
    jobs: list[tuple],
    journal: Path,
    key: dict,
    workers: int,
    progress: bool,
    threads: int = DEFAULT_THREADS,
    batch: int = 1,
) -> tuple[list[dict], float]:
    """Every job's trial, in job order: taken from the journal where it already ran, else
    rolled out and appended to the journal (flushed) as it finishes; and the rollouts' total
    seconds (summed over workers, across resumes)."""
    from tqdm import tqdm

    seconds: dict = {}
    done = _read_journal(journal, key, seconds)
    todo = [j for j in jobs if _trial_id(j[2], j[3], j[6]) not in done]
    if journal.exists() and journal.stat().st_size and not journal.read_bytes().endswith(b"\n"):
        with open(journal, "a") as log:  # end a torn line, so the next trial starts its own
            log.write("\n")
    with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="eval", disable=not progress) as bar, \
            open(journal, "a") as log:  # fmt: skip
        groups = groups_of(todo, batch)
        n = cap_workers(workers, len(groups), "eval") if workers > 1 and groups else 1
        stream = results(_trials, groups, n, "eval", lambda: f"{len(done)} finished trials are kept in {journal}",
                         ordered=False, initializer=torch.set_num_threads, initargs=(threads,))  # fmt: skip
        for _, group in stream:
            for r in group:
                wall = r.pop("_wall_s", 0.0)
                done[_trial_id(r["task"], r["seed"], r.get("m"))] = r
                seconds[_trial_id(r["task"], r["seed"], r.get("m"))] = wall
                log.write(json.dumps({"key": key, "trial": r, "wall_s": wall}) + "\n")
                log.flush()
                bar.update(1)
    ids = [_trial_id(j[2], j[3], j[6]) for j in jobs]
    return [done[i] for i in ids], float(sum(seconds.get(i, 0.0) for i in ids))


def _write_results(
    run: Path, spec, step: int, execution: str, results: list[dict], protocol: str = "full", compute: dict | None = None
) -> Path:
    profile = spec.profile

    out = {
        "policy": spec.preset.name,
        "data": spec.data,
        "profile": profile.name,
        "config_hash": spec.hash,
        "train_steps": step,
        "execution": execution,
        "encoder": spec.encoder,
        "data_files": [f["path"] for f in spec.data_files],
        "versions": versions(),
        **commit(),
        "protocol": protocol,
        "compute": {**train_compute(run, profile.batch_size), "eval": compute or {}},  # what the row cost, for planning
        "trials": results,
        "table": table(results) if protocol == "full" else recovery_table(results),
    }
    path = run / ("results.json" if protocol == "full" else "results_recovery.json")
    from stair_bench.harness.seal import sealed  # the reader checks it

    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(sealed(out), indent=2)))
    return path


def train_compute(run: Path, batch_size: int) -> dict:
    """Training's cost from the run's log: samples drawn and wall seconds (logged `wall_s`
    across resumes; for logs without it, samples / the last logged rate, marked estimated)."""
    log = run / "log.jsonl"
    rows = []
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if "samples_per_s" in row:
                rows.append(row)
    if not rows:
        return {}
    last = rows[-1]
    out = {"train_steps": last["step"], "train_samples": last["step"] * batch_size}
    if "wall_s" in last:
        out["train_wall_s"] = last["wall_s"]
    elif last["samples_per_s"] > 0:
        out["train_wall_s_estimated"] = last["step"] * batch_size / last["samples_per_s"]
    return out


def format_recovery(res: dict) -> str:
    t = res["table"]
    head = "".join(f"  m={m:<5}" for m in t["offsets"])
    lines = [
        f"{res['policy']} on {res['data']} ({res['profile']} profile): recovery, success by offset",
        f"  {'':16s}{head}",
    ]
    for name, row in [*t["per_task"].items(), *t["per_level"].items(), ("overall", t["overall"])]:
        lines.append(f"  {name:16s}" + "".join(f"  {row[str(m)]['success']:6.1%}" for m in t["offsets"]))
    return "\n".join(lines)


def format_table(res: dict) -> str:
    if res.get("protocol") == "recovery":
        return format_recovery(res)
    t = res["table"]
    lines = [f"{res['policy']} on {res['data']} ({res['profile']} profile, {res['train_steps']} steps)"]
    for name, row in t["per_task"].items():
        reached = ", ".join(f"{k} {v:.0%}" for k, v in row.get("reached", {}).items())
        line = f"  {name:16s} {row['success']:6.1%}  ({row['trials']} trials)"
        lines.append(line + (f"  reached: {reached}" if reached else ""))
    for level, row in t["per_level"].items():
        if row["trials"]:
            lines.append(f"  {level:16s} {row['success']:6.1%}")
    lines.append(f"  {'overall':16s} {t['overall']['success']:6.1%}")
    return "\n".join(lines)
