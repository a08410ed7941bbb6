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
import platform
from pathlib import Path

import numpy as np
import torch

from stair_bench.env import StairBenchEnv
from stair_bench.errors import ConfigError
from stair_bench.harness.checkpoint import load_run
from stair_bench.harness.config import Profile
from stair_bench.harness.recovery import OFFSETS, recovery_rollout, recovery_seeds
from stair_bench.locks import exclusive
from stair_bench.paths import atomic_write
from stair_bench.workers import cap_workers, results

EVAL_SEED_BASE = 1_000_000_000


def eval_seeds(trials: int) -> list[int]:
    return [EVAL_SEED_BASE + k for k in range(trials)]


EXECUTIONS = ("receding", "ensemble")
ENSEMBLE_DECAY = 0.1  # m in w_i = exp(-m i)


class TemporalEnsemble:
    """The running weighted mean of every predicted chunk's action for the current step."""

    def __init__(self, decay: float = ENSEMBLE_DECAY) -> None:
        self.decay = decay
        self.chunks: list[tuple[int, np.ndarray]] = []  # (step predicted at, chunk (H, D))

    def add(self, step: int, chunk: np.ndarray) -> None:
        self.chunks = [(s, c) for s, c in self.chunks if step - s < len(c)] + [(step, chunk)]

    def action(self, step: int) -> np.ndarray:
        preds = np.stack([c[step - s] for s, c in self.chunks])  # oldest first
        w = np.exp(-self.decay * np.arange(len(preds)))
        return (w[:, None] * preds).sum(0) / w.sum()


_ENVS: dict[tuple, StairBenchEnv] = {}  # per process: building one costs ~0.5 s, a reset ~10 ms


def make_env(task: str, profile: Profile, video: bool = False) -> StairBenchEnv:
    """The env a run's trials use (its track's observations, images and cameras), built once
    per process and reset by every trial: `reset(seed)` restores everything a trial reads."""
    track = profile.observation
    key = (task, track["mode"], track["image_size"], tuple(track["cameras"]), video)
    if key not in _ENVS:
        _ENVS[key] = StairBenchEnv(
            task,
            obs_mode=track["mode"],
            image_size=track["image_size"],
            cameras=tuple(track["cameras"]),
            render_mode="rgb_array" if video else None,
        )
    return _ENVS[key]


def rollout(
    model,
    task: str,
    task_index: int,
    seed: int,
    profile: Profile,
    dev,
    video: bool = False,
    execution: str = "receding",
) -> dict:
    env = make_env(task, profile, video)
    obs, _ = env.reset(seed=seed)
    horizon = (
        env.task.max_episode_steps if profile.max_steps is None else min(profile.max_steps, env.task.max_episode_steps)
    )
    out = drive(model, env, obs, task_index, seed, horizon, profile, dev, video, execution)
    return {"task": task, "level": env.task.level, "seed": seed, **out}


def drive(
    model,
    env: StairBenchEnv,
    obs: dict[str, np.ndarray],
    task_index: int,
    seed: int,
    horizon: int,
    profile: Profile,
    dev,
    video: bool = False,
    execution: str = "receding",
) -> dict:
    """The policy in control of `env` from `obs` for up to `horizon` steps, until success or a
    physics error: success, steps, the key conditions ever reached, the final pose error."""
    track = profile.observation
    if execution not in EXECUTIONS:
        raise ConfigError(f"execution must be one of {list(EXECUTIONS)}, got {execution!r}")
    replan = max(1, model.cfg.horizon // 2) if execution == "receding" else 1
    ensemble = TemporalEnsemble()
    success, steps, frames, queue = False, 0, [], []
    # How far a trial got, for partial credit: each key condition ever true, alignment reached.
    reached = dict.fromkeys([*env.task.key_conditions(env.data), "alignment"], False)
    generator = torch.Generator(device=dev).manual_seed(seed)
    terminated = False
    while steps < horizon and not success and not terminated:
        if steps % replan == 0:
            batch = observation_batch(obs, track, task_index, dev)
            chunk = model.act(batch, generator=generator)[0].cpu().numpy()
            if execution == "ensemble":
                ensemble.add(steps, chunk)
            else:
                queue = list(chunk[:replan])
        action = ensemble.action(steps) if execution == "ensemble" else queue.pop(0)
        obs, _, terminated, _, info = env.step(action.astype(np.float32))
        steps += 1
        if video:
            frames.append(env.render())
        success = bool(info["is_success"])
        now = {**env.task.key_conditions(env.data), "alignment": env.task.in_alignment(env.data)}
        reached = {k: reached[k] or bool(v) for k, v in now.items()}
    return {
        "success": success,
        "steps": steps,
        "reached": reached,
        "final_pose_error": [float(x) for x in env.task.pose_error(env.data)],
        **({"physics_error": env.physics_error} if env.physics_error else {}),
        "_frames": frames,
    }


def observation_batch(obs: dict[str, np.ndarray], track: dict, task_index: int, dev) -> dict[str, torch.Tensor]:
    """A policy's inference batch (of one) from an env observation of the run's track."""
    batch = {"qpos": torch.from_numpy(obs["qpos"])[None].to(dev), "task": torch.tensor([task_index], device=dev)}
    if track["mode"] == "state":
        batch["state"] = torch.from_numpy(obs["state"])[None].to(dev)
    else:
        batch["images"] = torch.from_numpy(np.stack([obs[f"{c}_image"] for c in track["cameras"]]))[None].to(dev)
    return batch


_LOADED: dict = {}


def _trial(job: tuple) -> dict:
    """One rollout (in this process or a worker: the checkpoint is loaded once per process)."""
    from stair_bench.video import write_video

    checkpoint, device, task, seed, video, execution, m = job
    if checkpoint not in _LOADED:
        _LOADED[checkpoint] = load_run(checkpoint, device)
    model, spec, _, dev = _LOADED[checkpoint]
    if m is None:
        r = rollout(model, task, spec.task_index[task], seed, spec.profile, dev, video, execution)
    else:
        r = recovery_rollout(model, task, spec.task_index[task], seed, m, spec.profile, dev, video, execution)
    frames = r.pop("_frames")
    if video and frames:
        run = Path(checkpoint) if Path(checkpoint).is_dir() else Path(checkpoint).parent
        write_video(run / "videos" / (f"{task}-{seed}.mp4" if m is None else f"{task}-{seed}-m{m}.mp4"), frames)
    return r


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
) -> Path:
    """Roll out a checkpoint on every task it was trained on; writes results.json beside it
    (the recovery protocol: results_recovery.json, `trials` per task and offset).
    `workers` processes share the trials (the results do not depend on how many). Each
    finished trial goes to the run's trials journal at once, so a killed eval keeps its trials
    and the same command continues; results.json is replaced only when every trial is in."""
    _, spec, step, _ = load_run(checkpoint, device)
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
    key = {"config_hash": spec.hash, "step": step, "execution": execution, "protocol": protocol, "video": video}
    with exclusive(run, "stair-bench eval"):
        results = _run_trials(jobs, run / JOURNAL, key, workers, progress)
        path = _write_results(run, spec, step, execution, results, protocol)
        (run / JOURNAL).unlink(missing_ok=True)  # resume-only: a later eval rolls out again
    return path


JOURNAL = "trials.jsonl"  # each finished trial as it lands: a killed eval resumes from it (removed when done)
PROTOCOLS = ("full", "recovery")


def _trial_id(task: str, seed: int, m) -> tuple:
    return (task, seed, m)


def _read_journal(journal: Path, key: dict) -> dict[tuple[str, int], dict]:
    """The finished trials a journal holds for this checkpoint and execution, by (task, seed);
    a torn last line (a kill mid-write) is ignored."""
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
    return done


def _run_trials(jobs: list[tuple], journal: Path, key: dict, workers: int, progress: bool) -> list[dict]:
    """Every job's trial, in job order: taken from the journal where it already ran, else
    rolled out and appended to the journal (flushed) as it finishes."""
    from tqdm import tqdm

    done = _read_journal(journal, key)
    todo = [j for j in jobs if _trial_id(j[2], j[3], j[6]) not in done]
    if journal.exists() and journal.stat().st_size and not journal.read_bytes().endswith(b"\n"):
        with open(journal, "a") as log:  # end a torn line, so the next trial starts its own
            log.write("\n")
    with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="eval", disable=not progress) as bar, \
            open(journal, "a") as log:  # fmt: skip
        n = cap_workers(workers, len(todo), "eval") if workers > 1 and todo else 1
        stream = results(_trial, todo, n, "eval", lambda: f"{len(done)} finished trials are kept in {journal}",
                         ordered=False, initializer=torch.set_num_threads, initargs=(1,))  # fmt: skip
        for _, r in stream:
            done[_trial_id(r["task"], r["seed"], r.get("m"))] = r
            log.write(json.dumps({"key": key, "trial": r}) + "\n")
            log.flush()
            bar.update(1)
    return [done[_trial_id(j[2], j[3], j[6])] for j in jobs]


def _write_results(run: Path, spec, step: int, execution: str, results: list[dict], protocol: str = "full") -> Path:
    import mujoco

    from stair_bench import __version__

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
        "versions": {
            "stair_bench": __version__,
            "torch": torch.__version__,
            "mujoco": mujoco.__version__,
            "python": platform.python_version(),
        },
        "protocol": protocol,
        "trials": results,
        "table": table(results) if protocol == "full" else recovery_table(results),
    }
    path = run / ("results.json" if protocol == "full" else "results_recovery.json")
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(out, indent=2)))
    return path


def table(results: list[dict]) -> dict:
    """Success rates per task, per level and overall (paper Tables 2 and 3)."""

    def rate(rows):
        out = {"success": float(np.mean([r["success"] for r in rows])) if rows else None, "trials": len(rows)}
        if rows and all("reached" in r for r in rows):  # share of trials that reached each condition
            names = dict.fromkeys(k for r in rows for k in r["reached"])
            out["reached"] = {k: float(np.mean([r["reached"].get(k, False) for r in rows])) for k in names}
        return out

    return {
        "per_task": {
            t: rate([r for r in results if r["task"] == t]) for t in dict.fromkeys(r["task"] for r in results)
        },
        "per_level": {lv: rate([r for r in results if r["level"] == lv]) for lv in ("easy", "middle", "hard")},
        "overall": rate(results),
    }


def recovery_table(results: list[dict]) -> dict:
    """Success per offset m: per task, per level and overall (the recovery curves)."""
    offsets = sorted({r["m"] for r in results})
    out: dict = {"offsets": offsets, "per_task": {}, "per_level": {}, "overall": {}}
    for m in offsets:
        rows = [r for r in results if r["m"] == m]
        t = table(rows)
        for name, row in t["per_task"].items():
            out["per_task"].setdefault(name, {})[str(m)] = row
        for level, row in t["per_level"].items():
            if row["trials"]:
                out["per_level"].setdefault(level, {})[str(m)] = row
        out["overall"][str(m)] = t["overall"]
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
