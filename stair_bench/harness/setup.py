"""What train, bench and probe build from a run's spec: the policy, its datasets and batches."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import torch

from stair_bench.data.dataset import DemoDataset
from stair_bench.harness.data import Batches, action_key, fits_in_memory, training_chunks
from stair_bench.harness.run import RunSpec
from stair_bench.policy.base import Policy


@dataclasses.dataclass
class Setup:
    model: Policy
    datasets: list[DemoDataset]
    batches: Batches


def build(
    spec: RunSpec, files: Sequence[Path], device: torch.device, in_memory: bool | None = None, fit: bool = True
) -> Setup:
    """The policy (initialised from the run's seed, normalisers fitted on the data with `fit`),
    one dataset per task file (the profile's number of demos) and the batch sampler."""
    torch.manual_seed(spec.seed)
    cfg = spec.model_config
    model = spec.preset.build(cfg).to(device)
    if in_memory is None:
        in_memory = fits_in_memory(files, spec.profile.image_size)
    datasets = [dataset(spec, model, f, in_memory) for f in files]
    index = [spec.task_index[t] for t in spec.tasks]
    batches = Batches(datasets, spec.preset.resample, spec.profile.batch_size, spec.seed, model.batch_keys, index)
    if fit:
        model.fit_statistics({k: v.to(device) for k, v in training_chunks(datasets, cfg.horizon).items()})
    return Setup(model, datasets, batches)


def cameras_needed(spec: RunSpec, model: Policy) -> list[str]:
    """The cameras a policy's batches read: every one for image observations, the first (the
    primary camera) for a video clip alone, none on the state track without video."""
    cams = list(spec.observation["cameras"])
    if "images" in model.batch_keys:
        return cams
    return cams[:1] if "clip" in model.batch_keys else []


def _needs_state(spec: RunSpec, model: Policy) -> bool:
    """The state track, or a policy that reads the privileged state's clip (STAIR's ablation)."""
    return spec.observation["mode"] == "state" or "state_clip" in model.batch_keys


def dataset(
    spec: RunSpec, model: Policy, path: Path, in_memory: bool = False, episodes: int | None = -1
) -> DemoDataset:
    """One demo file as the policy trains on it (`episodes=-1`: the profile's number of demos)."""
    return DemoDataset(
        path,
        horizon=model.cfg.horizon,
        clip_offsets=model.clip_offsets,
        cameras=cameras_needed(spec, model),
        key_window=spec.preset.resample.radius,
        in_memory=in_memory,
        episodes=spec.profile.episodes if episodes == -1 else episodes,
        state_slots=model.cfg.state_slots if _needs_state(spec, model) else None,
        action_key=action_key(spec.data),
    )
