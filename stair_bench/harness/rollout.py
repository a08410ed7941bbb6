"""One trial's control loop, shared by the full and the recovery protocol: the env a run's
trials use, the policy driving it (receding-horizon chunks or ACT-style temporal ensembling),
and the partial credit a trial records.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from stair_bench.env import StairBenchEnv
from stair_bench.errors import ConfigError
from stair_bench.harness.config import Profile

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


def make_env(task: str, profile: Profile, video: bool = False, slot: int = 0) -> StairBenchEnv:
    """The env a run's trials use (its track's observations, images and cameras), built once
    per process and reset by every trial: `reset(seed)` restores everything a trial reads.
    `slot`: which of the envs a batch of trials steps side by side."""
    track = profile.observation
    key = (task, track["mode"], track["image_size"], tuple(track["cameras"]), video, slot)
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
    return rollouts(model, task, task_index, [seed], profile, dev, video, execution)[0]


def rollouts(
    model,
    task: str,
    task_index: int,
    seeds: list[int],
    profile: Profile,
    dev,
    video: bool = False,
    execution: str = "receding",
) -> list[dict]:
    """Full-protocol trials of one task at `seeds`, stepped side by side (`drive_many`)."""
    envs = [make_env(task, profile, video, slot=i) for i in range(len(seeds))]
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds, strict=True)]
    env = envs[0]
    horizon = (
        env.task.max_episode_steps if profile.max_steps is None else min(profile.max_steps, env.task.max_episode_steps)
    )
    out = drive_many(model, envs, obs, task_index, seeds, horizon, profile, dev, video, execution)
    return [{"task": task, "level": env.task.level, "seed": seed, **r} for seed, r in zip(seeds, out, strict=True)]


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
    physics error: success, steps, the key conditions ever reached and those still true at the
    end (in a failed trial a grasp reached and lost is a drop, or a release off target), and
    the pose error when the alignment region was first entered (None if never) and at the end."""
    return drive_many(model, [env], [obs], task_index, [seed], horizon, profile, dev, video, execution)[0]


class _Trial:
    """One env's trial inside `drive_many`: its queue or ensemble, noise and partial credit."""

    def __init__(self, env: StairBenchEnv, obs: dict, seed: int, dev) -> None:
        self.env, self.obs = env, obs
        self.ensemble, self.queue, self.frames = TemporalEnsemble(), [], []
        self.success, self.terminated, self.steps = False, False, 0
        # How far a trial got, for partial credit: each key condition ever true, alignment reached.
        self.reached = dict.fromkeys([*env.task.key_conditions(env.data), "alignment"], False)
        self.generator = torch.Generator(device=dev).manual_seed(seed)  # the trial's own noise
        self.entry_error, self.now = None, {}

    def running(self, horizon: int) -> bool:
        return self.steps < horizon and not self.success and not self.terminated

    def result(self) -> dict:
        env = self.env
        return {
            "success": self.success,
            "steps": self.steps,
            "reached": self.reached,
            "final_conditions": {k: bool(v) for k, v in self.now.items()},
            "entry_pose_error": self.entry_error,
            "final_pose_error": [float(x) for x in env.task.pose_error(env.data)],
            **({"physics_error": env.physics_error} if env.physics_error else {}),
            "_frames": self.frames,
        }


def drive_many(
    model,
    envs: list[StairBenchEnv],
    obs: list[dict[str, np.ndarray]],
    task_index: int,
    seeds: list[int],
    horizon: int,
    profile: Profile,
    dev,
    video: bool = False,
    execution: str = "receding",
) -> list[dict]:
    """`drive` for K envs of one task in lockstep: one batched policy call per control step for
    the envs that need a new chunk. Each trial keeps its own noise generator (its flow noise is
    drawn from it alone), so a trial is the one `drive` runs up to float rounding: a batched
    matrix product may round otherwise than a product of one row."""
    track = profile.observation
    if execution not in EXECUTIONS:
        raise ConfigError(f"execution must be one of {list(EXECUTIONS)}, got {execution!r}")
    replan = model.steps_per_chunk if execution == "receding" else 1
    model.reset()
    trials = [_Trial(e, o, s, dev) for e, o, s in zip(envs, obs, seeds, strict=True)]
    step = 0
    while any(t.running(horizon) for t in trials):
        live = [t for t in trials if t.running(horizon)]
        if step % replan == 0:  # every live trial replans at the same steps: they started together
            batch = collate([observation_batch(t.obs, track, task_index, dev, t.env.task.instruction) for t in live])
            gens = [t.generator for t in live]
            chunks = model.act(batch, generator=gens if len(gens) > 1 else gens[0]).cpu().numpy()
            for t, chunk in zip(live, chunks, strict=True):
                if execution == "ensemble":
                    t.ensemble.add(step, chunk)
                else:
                    t.queue = list(chunk[:replan])
        for t in live:
            env = t.env
            action = t.ensemble.action(step) if execution == "ensemble" else t.queue.pop(0)
            t.obs, _, t.terminated, _, info = env.step(action.astype(np.float32))
            t.steps += 1
            if video:
                t.frames.append(env.render())
            t.success = bool(info["is_success"])
            t.now = {**env.task.key_conditions(env.data), "alignment": env.task.in_alignment(env.data)}
            t.reached = {k: t.reached[k] or bool(v) for k, v in t.now.items()}
            if t.entry_error is None and t.now["alignment"]:
                t.entry_error = [float(x) for x in env.task.pose_error(env.data)]
        step += 1
    return [t.result() for t in trials]


def collate(batches: list[dict[str, Any]]) -> dict[str, Any]:
    """Inference batches of one (`observation_batch`) as one batch: tensors concatenated, the
    instruction lists joined, the camera order kept."""
    if len(batches) == 1:
        return batches[0]
    out: dict[str, Any] = {}
    for key, value in batches[0].items():
        if isinstance(value, torch.Tensor):
            out[key] = torch.cat([b[key] for b in batches])
        elif key == "instruction":
            out[key] = [x for b in batches for x in b[key]]
        else:
            out[key] = value
    return out


def observation_batch(
    obs: dict[str, np.ndarray], track: dict, task_index: int, dev, instruction: str | None = None
) -> dict[str, Any]:
    """A policy's inference batch (of one) from an env observation of the run's track: qpos,
    gripper_width, the task index and, for policies that read text, the `instruction` (a list
    of one string); `state`, or `images` with their `cameras`, by the track."""
    batch: dict[str, Any] = {
        "qpos": torch.from_numpy(obs["qpos"])[None].to(dev),
        "gripper_width": torch.from_numpy(obs["gripper_width"])[None].to(dev),
        "task": torch.tensor([task_index], device=dev),
    }
    if instruction is not None:
        batch["instruction"] = [instruction]
    if track["mode"] == "state":
        batch["state"] = torch.from_numpy(obs["state"])[None].to(dev)
    else:
        batch["images"] = torch.from_numpy(np.stack([obs[f"{c}_image"] for c in track["cameras"]]))[None].to(dev)
        batch["cameras"] = list(track["cameras"])  # the images' order
    return batch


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
