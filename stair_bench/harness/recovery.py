"""`stair-bench eval --protocol recovery`: success from perturbed hand-over states (issue 19).

Full episodes mix alignment with everything else (transport, grasping, drift over hundreds of
steps). A recovery trial isolates it: the task's scripted fluent plan carries the object to
the hand-over (`demos/handover.py`), the object is moved physically by m capture ranges (and
turned by up to m x half the angular tolerance), and the policy takes over for
`recovery_horizon(task)` steps: twice the mean alignment length of the task's deliberate demos
(measured with `stair-bench stats` on 30 seeds per task with the style before
DEMONSTRATOR_VERSION 2, and kept fixed so that rows compare). Once was not enough for that
style: redoing its approach from the hand-over it took up to 1.54x as long, and a shorter
horizon would cut off the careful behaviour the protocol is there to reward. The current
deliberate style finishes within 0.8-1.2x (docs/harness.md, the recovery protocol).

Seeds are `RECOVERY_SEED_BASE + k`, disjoint from the generators' (< 10^8) and from the full
protocol's (10^9 + k). Trial (seed, m) is a function of both alone: the hand-over of a seed
is the same for every m and every row, and the direction of its offset is the same for every
m, so a row's curve over m is paired across offsets and across rows.
"""

from __future__ import annotations

import itertools

import mujoco
import numpy as np

from stair_bench.demos.handover import (
    STATE_SPEC,
    Handover,
    NoHandoverError,
    perturb,
    perturbation,
    restore,
    run_to_handover,
)
from stair_bench.env import StairBenchEnv
from stair_bench.harness import handover_cache
from stair_bench.harness.rollout import drive_many, make_env, table

RECOVERY_SEED_BASE = 1_500_000_000
OFFSETS = (0, 1, 2, 3)
#: mean alignment frames per trajectory of 30 deliberate demos per task (2026-12-16, the style
#: before 1aece1c): a fixed figure, so that recovery rows measured before and after compare
DELIBERATE_ALIGNMENT_FRAMES = {
    "stack_bowls": 264,
    "stack_lego": 218,
    "insert_flowers": 236,
    "insert_pen_cap": 356,
    "coin_into_safe": 203,
    "open_lock": 283,
}


def _no_handover(task: str, level: str, seed: int, m: float, error: Exception) -> dict:
    """The record of a trial whose seed the demonstrator failed before the hand-over."""
    return {"task": task, "level": level, "seed": seed, "m": m, "protocol": "recovery", "handover_failed": str(error),
            "success": False, "steps": 0, "reached": {}}  # fmt: skip


def recovery_seeds(trials: int) -> list[int]:
    return [RECOVERY_SEED_BASE + k for k in range(trials)]


def recovery_horizon(task: str) -> int:
    return 2 * DELIBERATE_ALIGNMENT_FRAMES.get(task, 250)


_HANDOVERS: dict[tuple[str, int], tuple[np.ndarray, object]] = {}  # per process: (task, seed) -> state
_PLANNERS: dict[str, StairBenchEnv] = {}  # per process: a state-only env per task, for the hand-overs


def _planner(env: StairBenchEnv) -> StairBenchEnv:
    """Where a hand-over is computed: `env` itself on the state track; on the image track a
    state-only env of the same task (the plan renders nothing there; the physics state is the
    same size and is restored into `env`)."""
    if env.obs_mode == "state":
        return env
    name = env.task.name
    if name not in _PLANNERS:
        _PLANNERS[name] = StairBenchEnv(name, obs_mode="state")
    planner = _PLANNERS[name]
    sizes = {mujoco.mj_stateSize(e.model, STATE_SPEC) for e in (env, planner)}
    return planner if len(sizes) == 1 else env


def start(env: StairBenchEnv, seed: int, m: float) -> dict:
    """Put `env` at trial (seed, m)'s perturbed hand-over; returns what the trial records of it.
    The start is computed once per machine (`handover_cache`) and restored after: it depends
    on the task, the seed and m alone, so every row of a study shares it."""
    name = env.task.name
    cached = handover_cache.load(name, seed, m)
    if cached is None:
        cached = _compute_start(env, seed, m)
        handover_cache.save(name, seed, m, *cached)
    state, record = cached
    if state is None:
        raise NoHandoverError(record["handover_failed"])
    env.reset(seed=seed)  # the episode's bookkeeping; the state is then the perturbed hand-over's
    restore(env, state)
    env.physics_error = record.get("perturb_physics_error")  # an unstable perturbation fails the trial at once
    return record


def _compute_start(env: StairBenchEnv, seed: int, m: float) -> tuple[np.ndarray | None, dict]:
    """(the perturbed hand-over's state, its record), or (None, why) where the plan failed
    before its hand-over. The nominal hand-over of a seed is kept per process for its other m."""
    key = (env.task.name, seed)
    planner = _planner(env)
    if key not in _HANDOVERS:
        try:
            h = run_to_handover(planner, seed)
        except NoHandoverError as e:
            return None, {"handover_failed": str(e)}
        _HANDOVERS[key] = (h.state, h.insertion)
    state, ins = _HANDOVERS[key]
    planner.reset(seed=seed)
    restore(planner, state)
    spec = perturbation(ins, m, seed)
    record = {**spec, **perturb(planner, ins, spec)}
    record["handover_pose_error"] = [float(x) for x in planner.task.pose_error(planner.data)]
    if planner.physics_error:
        record["perturb_physics_error"] = planner.physics_error
    moved = np.empty(mujoco.mj_stateSize(planner.model, STATE_SPEC))
    mujoco.mj_getState(planner.model, planner.data, moved, STATE_SPEC)
    return moved, record


def scripted_trial(task: str, style: str, seed: int, m: float) -> dict:
    """A reference row: the scripted demonstrator in `style` finishing from the perturbed
    hand-over (its plan goes on from where it stopped, closed-loop on the object's pose)."""
    from stair_bench.demos.demonstrator import execute

    env = StairBenchEnv(task, obs_mode="state")
    try:
        h: Handover = run_to_handover(env, seed, style)
    except NoHandoverError as e:
        env.close()
        return _no_handover(task, env.task.level, seed, m, e)
    # The plan's own servo moves the object and goes on: a fresh one (as a policy trial's, after
    # the restored hand-over) loses the integral correction the plan built up, and the 0.5 mm
    # keyhole then misses at m = 0. The nominal state is the same; the realised offset of both
    # kinds of row is recorded (measured_offset_m).
    spec = perturbation(h.insertion, m, seed)
    servo = h.servo
    record = {**spec, **perturb(env, h.insertion, spec, servo)}
    horizon = recovery_horizon(task)
    steps, success = 0, False
    reached = dict.fromkeys([*env.task.key_conditions(env.data), "alignment"], False)

    class _Done(Exception):
        pass

    def count(action, result) -> None:
        nonlocal steps, success, reached
        steps += 1
        success = bool(result[4]["is_success"])
        now = {**env.task.key_conditions(env.data), "alignment": env.task.in_alignment(env.data)}
        reached = {k: reached[k] or bool(v) for k, v in now.items()}
        if result[2] or steps >= horizon:
            raise _Done

    servo.on_step = count
    try:
        for seg in itertools.chain([h.first], h.plan):  # lazily: each segment reads the scene as it is
            for styled in h.episode.apply(seg):
                execute(servo, styled)
        while True:  # the plan ran out: hold until the horizon
            servo.hold(1)
    except _Done:
        pass
    out = {"task": task, "level": env.task.level, "seed": seed, "success": success, "steps": steps,
           "reached": reached, "final_pose_error": [float(x) for x in env.task.pose_error(env.data)],
           "protocol": "recovery", **record}  # fmt: skip
    env.close()
    return out


def recovery_rollout(model, task: str, task_index: int, seed: int, m: float, profile, dev, video: bool = False,
                     execution: str = "receding") -> dict:  # fmt: skip
    """One policy trial of the recovery protocol (evaluate's worker calls it)."""
    return recovery_rollouts(model, task, task_index, [(seed, m)], profile, dev, video, execution)[0]


def recovery_rollouts(model, task: str, task_index: int, trials: list[tuple[int, float]], profile, dev,
                      video: bool = False, execution: str = "receding") -> list[dict]:  # fmt: skip
    """Recovery trials (seed, m) of one task, stepped side by side (`drive_many`); a seed whose
    hand-over the demonstrator never reached is recorded without a trial."""
    out: list[dict | None] = [None] * len(trials)
    envs, obs, seeds, records, where = [], [], [], [], []
    for i, (seed, m) in enumerate(trials):
        env = make_env(task, profile, video, slot=i)
        try:
            record = start(env, seed, m)
        except NoHandoverError as e:  # the demonstrator failed this seed before the hand-over: no trial
            out[i] = {**_no_handover(task, env.task.level, seed, m, e), "_frames": []}
            continue
        envs.append(env)
        obs.append(env.observation())
        seeds.append(seed)
        records.append(record)
        where.append(i)
    horizon = recovery_horizon(task) if profile.max_steps is None else min(profile.max_steps, recovery_horizon(task))
    if envs:
        driven = drive_many(model, envs, obs, task_index, seeds, horizon, profile, dev, video, execution)
        for i, env, seed, record, r in zip(where, envs, seeds, records, driven, strict=True):
            out[i] = {"task": task, "level": env.task.level, "seed": seed, **r, "protocol": "recovery", **record}
    return out  # type: ignore[return-value]


def policy_trials(results: list[dict]) -> tuple[list[dict], int]:
    """The trials a policy acted in, and how many seeds gave it none: where the scripted plan
    failed before the hand-over (the same seed for every row) there is no policy failure to count."""
    trials = [r for r in results if "handover_failed" not in r]
    return trials, len(results) - len(trials)


def recovery_table(results: list[dict]) -> dict:
    """Success per offset m: per task, per level and overall (the recovery curves); seeds
    without a hand-over counted apart (`policy_trials`)."""
    results, missed = policy_trials(results)
    offsets = sorted({r["m"] for r in results})
    out: dict = {"offsets": offsets, "per_task": {}, "per_level": {}, "overall": {}, "no_handover": missed}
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


def _scripted_job(job: tuple) -> dict:
    return scripted_trial(*job)


def evaluate_scripted(style: str, tasks, trials: int, offsets=OFFSETS, out=".", workers: int = 1,
                      progress: bool = True):  # fmt: skip
    """The reference row of the scripted demonstrator in `style`: OUT/scripted-<style>/results_recovery.json."""
    import json
    from pathlib import Path

    from tqdm import tqdm

    from stair_bench.errors import ConfigError
    from stair_bench.locks import exclusive
    from stair_bench.paths import atomic_write
    from stair_bench.workers import cap_workers, results

    if trials < 1 or workers < 1 or not offsets or min(offsets) < 0:
        raise ConfigError(f"--trials and --workers must be >= 1 and --offsets >= 0, got {trials}, {workers}, {offsets}")
    run = Path(out) / f"scripted-{style}"
    run.mkdir(parents=True, exist_ok=True)
    jobs = [(t, style, s, m) for t in tasks for s in recovery_seeds(trials) for m in offsets]
    rows: list = [None] * len(jobs)
    with exclusive(run, "stair-bench eval --scripted"), tqdm(total=len(jobs), desc=f"scripted {style}",
                                                             disable=not progress) as bar:  # fmt: skip
        n = cap_workers(workers, len(jobs), "eval") if workers > 1 else 1
        for i, r in results(_scripted_job, jobs, n, "eval", lambda: "no trials are kept (rerun)", ordered=False):
            rows[i] = r
            bar.update(1)
        res = {"policy": f"scripted-{style}", "data": style, "profile": "scripted", "protocol": "recovery",
               "trials": rows, "table": recovery_table(rows)}  # fmt: skip
        path = run / "results_recovery.json"
        from stair_bench.harness.seal import sealed  # the reader checks it

        atomic_write(path, lambda tmp: tmp.write_text(json.dumps(sealed(res), indent=2)))
    return path
