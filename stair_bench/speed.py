"""Side-by-side speed of two checkouts of this project on one machine, in one run.

A speed claim ("2x faster than commit X") is only worth the conditions it was measured
under, and on a shared VM those drift by tens of percent within minutes. So both code trees
are measured here in alternation, each figure in a fresh process with the same threads, and
the median of the repeats is reported: the drift then hits both sides alike.

Each measurement runs `MEASURE` (below) with the tree on PYTHONPATH. It uses only the
library's long-standing entry points (`setup.build`, `rollout`, with `rollouts` where the
tree has it), so an older commit checked out in a worktree can be measured by the same code.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from stair_bench.errors import ConfigError

# Run in a child: argv = json settings; prints one JSON line of figures.
MEASURE = r"""
import json, sys, tempfile, time
import torch
cfg = json.loads(sys.argv[1])
torch.set_num_threads(cfg["threads"])
if cfg.get("env_tasks"):  # env.step against raw mj_step of the same scene, as `bench` measures it
    import statistics
    import mujoco
    import numpy as np
    import stair_bench
    from stair_bench.env import StairBenchEnv
    def rate(fn, seconds):
        for _ in range(3):
            fn()
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            fn()
            n += 1
        return n / (time.perf_counter() - start)
    out = {}
    for name in cfg["env_tasks"]:
        env = StairBenchEnv(name, obs_mode="state")
        hold = env.robot.home_ctrl.astype(np.float32)
        ratios = []
        for _ in range(3):  # interleaved: the two rates see the same machine
            env.reset(seed=0)
            raw = rate(lambda: mujoco.mj_step(env.model, env.data), cfg["seconds"])
            env.reset(seed=0)
            ratios.append(rate(lambda: env.step(hold), cfg["seconds"]) * env.substeps / raw)
        out[f"{name}/env_overhead_ratio"] = statistics.median(ratios)
        env.close()
    out["code"] = stair_bench.__file__
    print(json.dumps(out))
    sys.exit(0)
from stair_bench.demos.generate import generate
from stair_bench.harness import setup
from stair_bench.harness.config import get_profile
from stair_bench.harness.data import describe_files
from stair_bench.harness.run import RunSpec, task_index
from stair_bench.policy.registry import load_preset
import stair_bench.harness.rollout as rollout_mod
import dataclasses
import stair_bench

prof = get_profile(cfg["profile"])
out, task = {}, cfg["task"]
with tempfile.TemporaryDirectory() as tmp:
    path = generate(task, "fluent", 1, out=tmp, image_size=prof.image_size, progress=False, cameras=prof.cameras)
    files = tuple(describe_files([path], 1))
    spec = RunSpec(load_preset(cfg["policy"]), "fluent", (task,), prof, task_index(), 0, files)
    s = setup.build(spec, [path], torch.device("cpu"), in_memory=True)
    model, batches = s.model, s.batches
    model.prepare(batches, prof.budget, fresh=False)
    opt = torch.optim.AdamW(model.parameters(), lr=prof.lr)
    phases = dict.fromkeys(("data", "forward", "backward", "optimizer"), 0.0)
    for i in range(cfg["train_steps"] + 2):  # two warm-up steps
        t0 = time.perf_counter()
        batch = batches.next()
        t1 = time.perf_counter()
        loss = model.loss(batch)
        t2 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        t4 = time.perf_counter()
        if i >= 2:
            for key, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                phases[key] += dt
    elapsed = sum(phases.values())
    out["train_samples_per_s"] = cfg["train_steps"] * prof.batch_size / elapsed
    for key, dt in phases.items():
        out[f"train_{key}_ms_per_step"] = 1000 * dt / cfg["train_steps"]
    model.eval()
    timers = {"env_step": 0.0, "policy": 0.0}
    env_step, act = rollout_mod.StairBenchEnv.step, model.act
    def timed(key, fn):
        def call(*a, **kw):
            start = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                timers[key] += time.perf_counter() - start
        return call
    rollout_mod.StairBenchEnv.step = timed("env_step", env_step)
    model.act = timed("policy", act)
    short = dataclasses.replace(prof, max_steps=cfg["rollout_steps"])
    seeds = [10_000 + i for i in range(cfg["trials"])]
    k = cfg["batch"] if hasattr(rollout_mod, "rollouts") else 1
    cpu, index = torch.device("cpu"), spec.task_index[task]
    for i in range(k):  # the envs are built once per process: not part of a trial's time
        rollout_mod.make_env(task, short, slot=i) if k > 1 else rollout_mod.make_env(task, short)
    start = time.perf_counter()
    steps = 0
    for i in range(0, len(seeds), k):
        if k > 1:
            results = rollout_mod.rollouts(model, task, index, seeds[i : i + k], short, cpu)
        else:
            results = [rollout_mod.rollout(model, task, index, seeds[i], short, cpu)]
        steps += sum(r["steps"] for r in results)
    wall = time.perf_counter() - start
    out["rollout_env_steps_per_s"] = steps / wall
    out["rollout_env_step_ms"] = 1000 * timers["env_step"] / steps
    out["rollout_policy_ms_per_step"] = 1000 * timers["policy"] / steps
    out["rollout_harness_ms_per_step"] = 1000 * (wall - timers["env_step"] - timers["policy"]) / steps
    out["rollout_batch"] = k
out["code"] = stair_bench.__file__
print(json.dumps(out))
"""


def measure(tree: Path, settings: dict) -> dict[str, float]:
    """One measurement of `settings` with the code of `tree` (a checkout's root)."""
    environ = {**os.environ, "PYTHONPATH": str(tree)}
    threads = str(settings["threads"])
    environ.update({"OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "OPENBLAS_NUM_THREADS": threads})
    proc = subprocess.run(
        [sys.executable, "-c", MEASURE, json.dumps(settings)], env=environ, cwd=tree, capture_output=True, text=True
    )  # run from the tree: `python -c` puts the working folder first on sys.path
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise ConfigError(f"measuring {tree} failed: {tail}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def side_by_side(
    reference: str | Path,
    policies: tuple[str, ...] = ("baseline", "stair"),
    profile: str = "state",
    task: str = "coin_into_safe",
    repeats: int = 3,
    threads: int = 1,
    batch: int = 8,
    trials: int = 8,
    train_steps: int = 10,
    rollout_steps: int = 120,
    env_tasks: tuple[str, ...] = (),
    env_seconds: float = 0.5,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """Median figures of this tree and of `reference` (another checkout's root), measured
    in alternation, `repeats` times each: {"<policy>/<figure>": {"reference", "this", "ratio"}}.
    The reference's rollouts run one env at a time where it has no batched rollouts. With
    `env_tasks`, also each task's env.step overhead ratio ("<task>/env_overhead_ratio":
    env steps/s x substeps over raw mj_steps/s, the median of three interleaved pairs)."""
    ref = Path(reference).resolve()
    if not (ref / "stair_bench" / "__init__.py").is_file():
        raise ConfigError(f"{reference}: not a checkout of this project (no stair_bench/ package there)")
    this = Path(__file__).resolve().parent.parent
    figures: dict[str, dict[str, list[float]]] = {}
    jobs = [(policy, {"policy": policy, "profile": profile, "task": task, "threads": threads, "batch": batch,
                      "trials": trials, "train_steps": train_steps, "rollout_steps": rollout_steps})
            for policy in policies]  # fmt: skip
    if env_tasks:
        jobs.append(("", {"threads": threads, "env_tasks": list(env_tasks), "seconds": env_seconds}))
    for policy, settings in jobs:
        for r in range(repeats):
            for side, tree in (("reference", ref), ("this", this)):
                if progress:
                    print(f"  {policy or 'env.step'}: {side} {r + 1}/{repeats}", file=sys.stderr, flush=True)
                figs = measure(tree, settings)
                if Path(figs.pop("code")).resolve().parent.parent != tree:
                    raise ConfigError(f"measuring {tree} imported stair_bench from elsewhere; is it installed there?")
                for key, value in figs.items():
                    name = f"{policy}/{key}" if policy else key
                    figures.setdefault(name, {}).setdefault(side, []).append(float(value))
    out: dict[str, dict[str, float]] = {}
    for key, sides in figures.items():
        med = {side: statistics.median(v) for side, v in sides.items()}
        out[key] = {**med, "ratio": med["this"] / med["reference"] if med["reference"] else float("nan")}
    return out


def format_side_by_side(results: dict[str, dict[str, float]]) -> str:
    lines = [f"{'figure':42s} {'reference':>10s} {'this':>10s} {'ratio':>7s}"]
    for key, v in results.items():
        if key.endswith("/rollout_batch"):  # not a speed: how many envs each side stepped together
            lines.append(f"{key:42s} {v['reference']:10.0f} {v['this']:10.0f}")
            continue
        digits = 3 if key.endswith("_ratio") else 1
        lines.append(f"{key:42s} {v['reference']:10.{digits}f} {v['this']:10.{digits}f} {v['ratio']:6.2f}x")
    return "\n".join(lines)
