"""What every policy is to the harness: a model class with its options, and a few hooks.

A policy kind is a frozen options dataclass (a preset's table of that kind, `PolicyConfig`)
plus a `Policy` subclass built from (ModelConfig, options), LeRobot's pattern. The harness
trains, checkpoints, evaluates and probes any `Policy` through this interface alone: a kind
with a training recipe of its own (pre-training, caches, stages, diagnostics) implements the
hooks, whose defaults do nothing, and no harness code names a kind.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import torch
from torch import nn

if TYPE_CHECKING:
    from collections.abc import Sequence


@dataclasses.dataclass
class ModelConfig:
    """Network sizes, set by the profile (the same for every policy kind at a profile)."""

    n_cameras: int = 3
    n_tasks: int = 8
    action_dim: int = 14
    horizon: int = 16
    dim: int = 128
    cnn_width: int = 32
    grid: int = 4
    queries: int = 8
    query_layers: int = 2
    expert_layers: int = 4
    heads: int = 4
    flow_steps: int = 10
    relative_actions: bool = True  # learn chunks as offsets from the current qpos (ActionCodec)
    vae_base_dim: int = 16  # STAIR's small video VAE (without Wan 2.1 weights)
    video_size: int = 0  # STAIR clips resized to this before the VAE (0: the images' size)
    observation: str = "rgb"  # the track: "rgb" (camera images) or "state" (the privileged state)
    state_slots: int = 8  # state track: slots of 9 numbers a state is padded to (the largest task has 7)
    augment: bool = True  # image track: random shift + colour jitter of training images (policy/augment.py)


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """A policy kind's options: the preset's table named `table`. Kinds with options subclass
    it; every default lives in the subclass's fields."""

    table: ClassVar[str] = "options"


@dataclasses.dataclass(frozen=True)
class Budget:
    """What a profile allows a policy's `prepare` (its pre-training before the main loop)."""

    steps: int  # training steps of the main loop
    batch_size: int
    lr: float
    pretrain_steps: int
    pretrain_batch: int


class TrainingData(Protocol):
    """The harness's batch sampler, as `prepare` sees it."""

    dataset: Sequence[dict[str, torch.Tensor]]  # every training sample, numbered as batches index them

    def next(self) -> dict[str, torch.Tensor]:
        """A batch of the profile's size, with the policy's `batch_keys`."""
        ...

    def attach(self, key: str, values: torch.Tensor, replaces: str | None = None) -> None:
        """Add one value per sample (e.g. a cached encoding) to every later batch as `key`,
        in place of the item key `replaces`."""
        ...


class Policy(nn.Module):
    """Base of every policy. Subclasses implement `loss` and `act`, and may override the hooks.

    `noise` is the generator the harness gives a policy for its training randomness (flow
    matching's noise and times): seeded from the run's seed and checkpointed, so an
    interrupted run resumes bit for bit on any device. None: torch's global generator.
    """

    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig
    #: Keys of the dataset items a training batch needs.
    batch_keys: tuple[str, ...] = ("images", "qpos", "actions", "action_mask")
    #: Frames of the video clip each item carries, in control steps from the current one.
    clip_offsets: tuple[int, ...] = (0,)
    #: False for a policy trained elsewhere (an adapter around outside weights): `train` then
    #: records the run and its checkpoint without a training step, so `eval` can run it.
    trainable: ClassVar[bool] = True

    def __init__(self, cfg: ModelConfig, options: PolicyConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.options = self.config_class() if options is None else options
        self.noise: torch.Generator | None = None
        # the observation a batch carries depends on the track
        if cfg.observation == "state":
            self.batch_keys = tuple("state" if k == "images" else k for k in type(self).batch_keys)

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The training loss of a batch (a scalar)."""
        raise NotImplementedError

    def augmented(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The batch with its observation images augmented (random shift, colour jitter) when
        training with `cfg.augment`; unchanged otherwise (evaluation, probes, the state track).
        Built-in policies call it at the top of `loss`."""
        if not (self.training and self.cfg.augment and "images" in batch):
            return batch
        from stair_bench.policy.augment import augment_images

        return {**batch, "images": augment_images(batch["images"], self.noise)}

    def act(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Action chunks (B, H, 14) in the env's units from observations alone."""
        raise NotImplementedError

    # --- hooks, no-ops by default --------------------------------------------------------------
    def fit_statistics(self, stats: dict[str, torch.Tensor]) -> None:
        """Fit data statistics before training on the training data's action chunks
        (`chunks`, (N, H, 14)), start qpos (`qpos`, (N, 14)) and, on the state track, states
        (`state`, (N, S)): by default the `action_norm`, `qpos_norm` and the encoder's `fit`
        where the policy has them."""
        if isinstance(getattr(self, "action_norm", None), nn.Module):
            self.action_norm.fit(stats["chunks"], stats["qpos"])
        if isinstance(getattr(self, "qpos_norm", None), nn.Module):
            self.qpos_norm.fit(stats["qpos"])
        encoder = getattr(self, "encoder", None)
        if "state" in stats and hasattr(encoder, "fit"):
            encoder.fit(stats["state"])

    def describe(self) -> str:
        """Which encoders the policy uses (recorded with every result)."""
        return type(self).__name__

    def prepare(self, data: TrainingData, budget: Budget, fresh: bool) -> dict[str, Any]:
        """Once before the training loop, after the normalisers are fitted: pre-training (only
        when `fresh`, i.e. not resuming from a checkpoint), caches (every time). Returns what
        to log."""
        return {}

    def on_step(self, step: int, total: int) -> None:
        """Before each training step (stage switches); also after a resume, at its step."""

    def reset(self) -> None:
        """At the start of every evaluation episode (a policy with its own action queue or
        history clears it here)."""

    @property
    def steps_per_chunk(self) -> int:
        """How many actions of each chunk evaluation executes before it asks again (receding
        execution): half the chunk by default; 1 for a policy that keeps its own queue."""
        return max(1, self.cfg.horizon // 2)

    @property
    def training_phase(self) -> str:
        """The recipe's current phase (STAIR: stage1, stage2); when it changes, training keeps a
        snapshot of the model as it ended the phase (`<phase>.pt` in the run), for `probe`."""
        return ""

    def diagnose(
        self,
        batch: dict[str, torch.Tensor],
        error: Callable[[torch.Tensor], float],
        noise: Callable[[], torch.Generator],
    ) -> dict[str, float]:
        """Kind-specific offline checks for `stair-bench probe` on a batch of demo frames:
        `error(chunk)` scores a chunk against the demos' actions, `noise()` is a fresh
        generator with the probe's seed. Keys ending in `_error` are chunk errors [rad]."""
        return {}

    #: One line per diagnostic that `probe` prints under its table.
    diagnostics_legend: ClassVar[str] = ""
