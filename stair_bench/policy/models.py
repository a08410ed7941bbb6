"""Policies built from the shared parts, so that rows of the paper's Table 2 differ by one factor.

* `ChunkPolicy` (baseline, resample): observation encoder -> tokens; query module -> K
  conditioning tokens learned through the action loss only; DiT action expert by flow
  matching on action chunks. `resample` is the same model trained with paper Eq. 2's weights.
* `BCPolicy` (bc): an independent, simpler policy for the paper's Part A claim: its own CNN,
  an MLP on the flattened tokens that regresses the whole chunk.

Batches are DemoDataset items collated: images (B, cams, H, W, 3) uint8, qpos (B, 14),
actions (B, H, 14), action_mask (B, H), task (B,) task index, optional weight (B,).
"""

from __future__ import annotations

import torch
from torch import nn

from stair_bench.policy.action_expert import ActionExpert, FlowMatching
from stair_bench.policy.base import ModelConfig, Policy, PolicyConfig
from stair_bench.policy.encoder import make_encoder
from stair_bench.policy.query import QFormer

__all__ = ["ActionCodec", "BCPolicy", "ChunkPolicy", "ModelConfig", "Normalizer", "weighted_mean"]


class Normalizer(nn.Module):
    """Per-dimension standardisation of qpos and actions, fitted on the training data and
    saved with the model (buffers)."""

    def __init__(self, dim: int = 14, floor: float = 1e-3) -> None:
        super().__init__()
        self.floor = floor  # the smallest std: a number constant in the data is not blown up
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: torch.Tensor) -> Normalizer:
        flat = x.reshape(-1, x.shape[-1]).float()
        self.mean.copy_(flat.mean(0))
        self.std.copy_(flat.std(0).clamp(min=self.floor))
        return self

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


class ActionCodec(nn.Module):
    """Action chunks <-> the normalised targets a policy learns.

    With `relative`, a chunk is learned as its offsets from the current joint positions,
    a_{t+k} - q_t. Absolute targets vary over the whole workspace (std 0.2-0.8 rad per joint
    here) while the next half second's offsets are a few centimetres, so the same network fits
    them far better on little data; the absolute chunk is recovered exactly by adding q_t back.
    """

    def __init__(self, dim: int = 14, relative: bool = True) -> None:
        super().__init__()
        self.relative = relative
        self.norm = Normalizer(dim)

    def _offsets(self, chunks: torch.Tensor, qpos: torch.Tensor) -> torch.Tensor:
        return chunks - qpos[:, None] if self.relative else chunks

    def fit(self, chunks: torch.Tensor, qpos: torch.Tensor) -> ActionCodec:
        """chunks (N, H, D) in env units and the qpos (N, D) they start from."""
        self.norm.fit(self._offsets(chunks, qpos))
        return self

    def encode(self, chunks: torch.Tensor, qpos: torch.Tensor) -> torch.Tensor:
        return self.norm(self._offsets(chunks, qpos))

    def decode(self, x: torch.Tensor, qpos: torch.Tensor) -> torch.Tensor:
        out = self.norm.inverse(x)
        return out + qpos[:, None] if self.relative else out


def weighted_mean(per_sample: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Paper Eq. 2: sum_t w_t l_t / sum_t w_t (plain mean without weights)."""
    if weight is None:
        return per_sample.mean()
    w = weight.float()
    return (w * per_sample).sum() / w.sum().clamp(min=1e-8)


def observation_encoder(cfg: ModelConfig) -> str:
    """What `describe` says of the observation encoder of a config's track."""
    if cfg.observation == "state":
        return "observation: privileged state, a token per slot and a scene token (MLPs, std floor 1 cm)"
    return "observation: CNN + GroupNorm per camera, from scratch"


QPOS_STD_FLOOR = 1e-2  # rad: an idle arm's joints (constant in a task's demos) drift a little in closed loop


class ChunkPolicy(Policy):
    def __init__(self, cfg: ModelConfig, options: PolicyConfig | None = None) -> None:
        super().__init__(cfg, options)
        self.encoder = make_encoder(cfg)
        self.query = QFormer(cfg.dim, cfg.queries, cfg.query_layers, cfg.heads)
        self.expert = ActionExpert(cfg.action_dim, cfg.horizon, cfg.dim, cfg.expert_layers, cfg.heads)
        self.flow = FlowMatching(steps=cfg.flow_steps)
        self.qpos_norm = Normalizer(cfg.action_dim, QPOS_STD_FLOOR)
        self.action_norm = ActionCodec(cfg.action_dim, cfg.relative_actions)

    def describe(self) -> str:
        return observation_encoder(self.cfg)

    def context(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens = self.encoder(batch, self.qpos_norm(batch["qpos"]))
        return torch.cat([tokens, self.query(tokens)], dim=1)

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = self.augmented(batch)
        actions = self.action_norm.encode(batch["actions"], batch["qpos"])
        per_sample = self.flow.loss(self.expert, actions, self.context(batch), batch.get("action_mask"), self.noise)
        return weighted_mean(per_sample, batch.get("weight"))

    @torch.no_grad()
    def act(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """An action chunk (B, H, 14) in the env's units."""
        return self.action_norm.decode(self.flow.sample(self.expert, self.context(batch), generator), batch["qpos"])


class BCPolicy(Policy):
    def __init__(self, cfg: ModelConfig, options: PolicyConfig | None = None) -> None:
        super().__init__(cfg, options)
        self.encoder = make_encoder(cfg)
        hidden = 4 * cfg.dim
        self.head = nn.Sequential(
            nn.Linear(self.encoder.n_tokens * cfg.dim, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, cfg.horizon * cfg.action_dim),
        )  # fmt: skip
        self.qpos_norm = Normalizer(cfg.action_dim, QPOS_STD_FLOOR)
        self.action_norm = ActionCodec(cfg.action_dim, cfg.relative_actions)

    def describe(self) -> str:
        return observation_encoder(self.cfg)

    def _predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens = self.encoder(batch, self.qpos_norm(batch["qpos"]))
        return self.head(tokens.flatten(1)).view(-1, self.cfg.horizon, self.cfg.action_dim)

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = self.augmented(batch)
        err = (self._predict(batch) - self.action_norm.encode(batch["actions"], batch["qpos"])).pow(2).mean(dim=-1)
        mask = batch.get("action_mask")
        per_sample = err.mean(-1) if mask is None else (err * mask).sum(-1) / mask.float().sum(-1).clamp(min=1)
        return weighted_mean(per_sample, batch.get("weight"))

    @torch.no_grad()
    def act(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        return self.action_norm.decode(self._predict(batch), batch["qpos"])
