"""`stair-bench bench`: the speed figures the design budgets for, measured on this machine.

Each figure is a rate over a fixed wall-clock window (after a warm-up), so the command takes
about the same time everywhere. Ratios compare like with like: env stepping against raw
mj_step of the same scene, task-scene rendering against an empty scene at the same size.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable

import mujoco
import numpy as np

from stair_bench.robot import CAMERAS, add_stage, arm_joints, load_platform


def _rate(fn: Callable[[], object], seconds: float, warmup: int = 3) -> float:
    """Calls per second of `fn`, over at least `seconds` of wall-clock time."""
    for _ in range(warmup):
        fn()
    n, start = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n / elapsed


def empty_scene_model() -> mujoco.MjModel:
    """The bare stage (table, lights, primary camera; no robot, no objects).

    The reference for render_ratio: the renderer's fixed cost per frame in this benchmark's own
    scene, so the ratio says what the arms and the task objects cost on top of it.
    """
    spec = mujoco.MjSpec()
    add_stage(spec, load_platform())
    return spec.compile()


def run_bench(
    task: str = "lift_block", image_size: int = 128, seconds: float = 2.0, render_quality: str = "fast"
) -> dict[str, object]:
    """Measure the budgets of DESIGN.md on `task`; returns a flat JSON-able dict.

    `render_quality="full"` measures Menagerie's own meshes, for comparison.
    """
    from stair_bench.demos.ik import DualArmIK
    from stair_bench.env import StairBenchEnv
    from stair_bench.rendering import CameraRig

    results: dict[str, object] = {
        "task": task,
        "image_size": image_size,
        "render_quality": render_quality,
        "machine": platform.processor() or platform.machine(),
    }
    env = StairBenchEnv(task, obs_mode="state", image_size=image_size, render_quality=render_quality)
    env.reset(seed=0)
    model, data = env.model, env.data
    results["substeps"] = env.substeps
    results["timestep_s"] = model.opt.timestep
    results["mj_step_per_s"] = _rate(lambda: mujoco.mj_step(model, data), seconds)

    env.reset(seed=0)
    hold = env.robot.home_ctrl.astype(np.float32)
    results["env_step_per_s"] = _rate(lambda: env.step(hold), seconds)
    results["env_overhead_ratio"] = results["env_step_per_s"] * env.substeps / results["mj_step_per_s"]

    rig = CameraRig(model, image_size, image_size)

    def render_all() -> None:
        for cam in CAMERAS:
            rig.render(data, cam)

    results["render_fps_per_camera"] = _rate(render_all, seconds) * len(CAMERAS)
    rig.close()
    empty = empty_scene_model()
    empty_data = mujoco.MjData(empty)
    mujoco.mj_forward(empty, empty_data)
    empty_rig = CameraRig(empty, image_size, image_size)
    results["empty_render_fps"] = _rate(lambda: empty_rig.render(empty_data, "primary"), seconds)
    empty_rig.close()
    results["render_ratio"] = results["render_fps_per_camera"] / results["empty_render_fps"]
    results["rgb_env_step_per_s"] = _rate(_rgb_stepper(task, image_size, render_quality), seconds)

    ik = DualArmIK()
    ik.set_joints(arm_joints(env.robot.home_ctrl))
    rng = np.random.default_rng(0)
    targets = [
        {side: ik.tcp_pose(side)[0] + rng.uniform(-0.05, 0.05, 3) for side in ("left", "right")} for _ in range(16)
    ]
    rots = {side: ik.tcp_pose(side)[1] for side in ("left", "right")}
    counter = iter(range(10**9))

    def ik_step() -> None:
        goal = targets[next(counter) % len(targets)]
        for side in ("left", "right"):
            ik.set_target(side, goal[side], rots[side])
        ik.step()

    results["ik_solves_per_s"] = _rate(ik_step, seconds)
    env.close()
    return results


def _rgb_stepper(task: str, image_size: int, render_quality: str) -> Callable[[], object]:
    """env.step with all three cameras rendered: what data generation and rollouts pay."""
    from stair_bench.env import StairBenchEnv

    env = StairBenchEnv(task, obs_mode="rgb", image_size=image_size, render_quality=render_quality)
    env.reset(seed=0)
    hold = env.robot.home_ctrl.astype(np.float32)
    return lambda: env.step(hold)


def bench_generation(
    task: str = "stack_bowls", style: str = "fluent", image_size: int = 128, episodes: int = 8, workers: int = 2
) -> dict[str, object]:
    """Demo generation with images (3 cameras): frames/s against the env's own rendered step
    rate, and the speed-up of `workers` processes over one (same demos, same content)."""
    import tempfile
    import time

    from stair_bench.data.reader import DemoFile
    from stair_bench.demos.generate import generate
    from stair_bench.errors import ConfigError

    if episodes < 1 or workers < 1:
        raise ConfigError(f"--episodes and --workers must be >= 1, got {episodes} and {workers}")
    results: dict[str, object] = {"gen_task": task, "gen_style": style, "gen_episodes": episodes}
    results["rgb_env_step_per_s"] = _rate(_rgb_stepper(task, image_size, "fast"), 2.0)
    for w in sorted({1, workers}):
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            path = generate(task, style, episodes, out=out, workers=w, image_size=image_size, progress=False)
            elapsed = time.perf_counter() - start
            with DemoFile(path) as f:
                frames = sum(f.info(i)["num_samples"] for i in range(len(f)))
        results[f"gen_frames_per_s_w{w}"] = frames / elapsed
    results["gen_ratio"] = results["gen_frames_per_s_w1"] / results["rgb_env_step_per_s"]
    if workers > 1:
        results[f"gen_speedup_w{workers}"] = results[f"gen_frames_per_s_w{workers}"] / results["gen_frames_per_s_w1"]
    return results


def bench_policies(
    policies: tuple[str, ...] = ("baseline", "stair", "bc"),
    profile: str = "cpu",
    task: str = "stack_bowls",
    steps: int = 20,
    rollout_steps: int = 96,
) -> dict[str, object]:
    """Per policy at a profile's model size, untrained: training samples/s (a profile batch,
    images in memory, STAIR on cached latents as it trains), inference ms per chunk (one
    observation) and closed-loop rollout env steps/s (receding horizon, 3 cameras rendered)."""
    import dataclasses
    import tempfile
    import time

    import torch

    from stair_bench.demos.generate import generate
    from stair_bench.harness import setup
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import describe_files
    from stair_bench.harness.evaluate import EVAL_SEED_BASE, rollout
    from stair_bench.harness.run import RunSpec, task_index
    from stair_bench.policy.registry import load_preset

    prof = get_profile(profile)
    results: dict[str, object] = {"policy_profile": profile, "torch_threads": torch.get_num_threads()}
    # the limit beside the speed: this machine's dense fp32 matmul rate, at these threads
    results["matmul_gflops_per_s"] = matmul_rate()
    with tempfile.TemporaryDirectory() as out:
        path = generate(task, "fluent", 1, out=out, image_size=prof.image_size, progress=False, cameras=prof.cameras)
        for name in policies:
            files = describe_files([path], 1)
            spec = RunSpec(load_preset(name), "fluent", (task,), prof, task_index(), 0, tuple(files))
            s = setup.build(spec, [path], torch.device("cpu"), in_memory=True)
            model, batches = s.model, s.batches
            model.prepare(batches, prof.budget, fresh=False)  # caches as in training, no pre-training
            opt = torch.optim.AdamW(model.parameters(), lr=prof.lr)
            elapsed = 0.0
            for i in range(steps + 2):  # two warm-up steps
                start = time.perf_counter()
                loss = model.loss(batches.next())
                opt.zero_grad()
                loss.backward()
                opt.step()
                elapsed += (time.perf_counter() - start) if i >= 2 else 0.0
            rate = steps * prof.batch_size / elapsed
            results[f"{name}_train_samples_per_s"] = rate
            batch = batches.next()
            flops = count_flops(lambda m=model, b=batch: m.loss(b).backward()) / prof.batch_size
            _limit(results, f"{name}_train", flops, rate)
            model.eval()
            obs = batches.next()
            one = {k: obs[k][:1] for k in (model.batch_keys[0], "qpos", "task")}  # the observation alone
            model.act(one)
            chunks = _rate(lambda m=model, o=one: m.act(o), 1.0, warmup=1)
            results[f"{name}_infer_ms_per_chunk"] = 1000 / chunks
            frozen = [q for q in model.parameters() if q.requires_grad]
            for q in frozen:  # (torch's module tracker fails on no-grad calls of trainable modules)
                q.requires_grad_(False)
            _limit(results, f"{name}_infer", count_flops(lambda m=model, o=one: m.act(o)), chunks)
            for q in frozen:
                q.requires_grad_(True)
            short = dataclasses.replace(prof, max_steps=rollout_steps)
            start = time.perf_counter()
            r = rollout(model, task, spec.task_index[task], EVAL_SEED_BASE, short, torch.device("cpu"))
            results[f"{name}_rollout_steps_per_s"] = r["steps"] / (time.perf_counter() - start)
    return results


def matmul_rate(size: int = 1024, seconds: float = 1.0) -> float:
    """GFLOP/s of a dense fp32 (size x size) matmul here, at torch's current threads."""
    import torch

    a, b = torch.randn(size, size), torch.randn(size, size)
    return 2 * size**3 * _rate(lambda: a @ b, seconds) / 1e9


def count_flops(fn: Callable[[], object]) -> float:
    """FLOPs of one call of `fn` (its matmuls, convolutions and attention, as torch counts them)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def _limit(results: dict[str, object], key: str, flops: float, per_s: float) -> None:
    """FLOPs per item, the FLOP/s achieved and its share of the measured matmul rate."""
    achieved = flops * per_s / 1e9
    results[f"{key}_mflops_per_item"] = flops / 1e6
    results[f"{key}_gflops_per_s"] = achieved
    results[f"{key}_matmul_ratio"] = achieved / float(results["matmul_gflops_per_s"])


TARGETS = {"env_overhead_ratio": 0.9, "render_ratio": 0.3, "ik_solves_per_s": 1000.0, "gen_ratio": 0.7}


def format_bench(results: dict[str, object]) -> str:
    lines = []
    for key, value in results.items():
        if isinstance(value, float):
            text = f"{value:,.0f}" if abs(value) >= 100 else f"{value:.4g}"
        else:
            text = str(value)
        target = TARGETS.get(key)
        mark = "" if target is None else f"   (target >= {target:g}: {'ok' if value >= target else 'BELOW'})"
        lines.append(f"{key:24s} {text}{mark}")
    return "\n".join(lines)
