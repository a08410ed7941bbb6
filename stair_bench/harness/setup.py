"""What train, bench and probe build from a run's spec: the policy, its datasets and batches."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import torch

from stair_bench.data.dataset import DemoDataset
from stair_bench.harness.data import Batches, fits_in_memory, training_chunks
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
    datasets = [
        DemoDataset(
            f,
            horizon=cfg.horizon,
            clip_offsets=model.clip_offsets,
            key_window=spec.preset.resample.radius,
            in_memory=in_memory,
            episodes=spec.profile.episodes,
        )
        for f in files
    ]
    index = [spec.task_index[t] for t in spec.tasks]
    batches = Batches(datasets, spec.preset.resample, spec.profile.batch_size, spec.seed, model.batch_keys, index)
    if fit:
        chunks, qpos = training_chunks(datasets, cfg.horizon)
        model.fit_statistics(chunks.to(device), qpos.to(device))
    return Setup(model, datasets, batches)
