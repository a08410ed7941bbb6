"""STAIR (paper Sec. 3.4): a dynamic feature from video as the interface to the action expert.

* Video encoder: the Wan VAE design (diffusers' `AutoencoderKLWan`). Wan 2.1 weights are
  loaded from a local path when given; otherwise a small AutoencoderKLWan is pre-trained on
  the benchmark's own demo clips (reconstruction) and then frozen. Which one was used is
  recorded with every result (`encoder_name`).
* Projector: a 3D convolution over the VAE latent of the clip at offsets Delta around the
  chunk, then a Q-Former -> K tokens; an MLP turns them into the dynamic condition.
* Stage I: the action expert is conditioned on (observation tokens, dynamic condition); the
  flow-matching loss trains projector, MLP, action expert and observation encoder (the video
  encoder stays frozen).
* Stage II: video encoder, projector and MLP are frozen; the query module learns to predict
  the condition from the observation tokens (1 - cosine similarity, weight lambda_dyn) while
  the action expert keeps training on the frozen, video-derived condition.
* Inference: the current observation only; the query module's predicted condition.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stair_bench.policy.action_expert import ActionExpert, FlowMatching
from stair_bench.policy.encoder import ObservationEncoder
from stair_bench.policy.models import ActionCodec, ModelConfig, Normalizer, weighted_mean
from stair_bench.policy.query import QFormer


def small_wan_vae(z_dim: int = 8, base_dim: int = 16):
    """A small AutoencoderKLWan (~0.6 M parameters): spatial /4, causal temporal /2."""
    from diffusers import AutoencoderKLWan

    return AutoencoderKLWan(
        base_dim=base_dim, z_dim=z_dim, dim_mult=[1, 2, 2], num_res_blocks=1, temperal_downsample=[False, True]
    )


class VideoEncoder(nn.Module):
    """Clip (B, T, H, W, 3) uint8 -> VAE latent mean (B, z, T', h, w); frozen after pre-training.

    `size` > 0 resizes the clip's frames to size x size first (area averaging): on a CPU the
    small VAE at 64 px encodes ~17 clips/s per core and pre-trains at ~2, at 32 px with
    base_dim 8 ~180 and ~16, which is what makes the cpu profile's STAIR row finish."""

    def __init__(self, path: str | None = None, z_dim: int = 8, base_dim: int = 16, size: int = 0) -> None:
        super().__init__()
        self.size = size
        if path:
            from diffusers import AutoencoderKLWan

            self.vae = AutoencoderKLWan.from_pretrained(path)
            self.name = f"wan2.1-vae ({path})"
        else:
            self.vae = small_wan_vae(z_dim, base_dim)
            self.name = f"small AutoencoderKLWan (base_dim {base_dim}) pre-trained on the demos"
        self.z_dim = self.vae.config.z_dim
        if size:
            self.name += f", clips at {size}x{size}"

    def to_video(self, clip: torch.Tensor) -> torch.Tensor:
        video = clip.permute(0, 4, 1, 2, 3).float() / 127.5 - 1.0  # (B, 3, T, H, W) in [-1, 1]
        if self.size and video.shape[-1] != self.size:
            b, c, t, h, w = video.shape
            frames = video.transpose(1, 2).reshape(b * t, c, h, w)
            frames = F.interpolate(frames, size=(self.size, self.size), mode="area")
            video = frames.reshape(b, t, c, self.size, self.size).transpose(1, 2)
        return video

    def encode(self, clip: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(self.to_video(clip)).latent_dist.mean

    def reconstruction_loss(self, clip: torch.Tensor) -> torch.Tensor:
        """Pre-training on demo clips: reconstruction + a small KL term."""
        video = self.to_video(clip)
        dist = self.vae.encode(video).latent_dist
        rec = self.vae.decode(dist.sample()).sample
        return F.mse_loss(rec, video) + 1e-6 * dist.kl().mean()

    def freeze(self) -> None:
        self.vae.requires_grad_(False)
        self.vae.eval()


class Projector(nn.Module):
    """VAE latent -> K tokens: 3D conv, flatten to tokens, Q-Former."""

    def __init__(self, z_dim: int, dim: int, n_queries: int, layers: int, heads: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(nn.Conv3d(z_dim, dim, 3, padding=1), nn.GroupNorm(8, dim), nn.SiLU())
        self.qformer = QFormer(dim, n_queries, layers, heads)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        tokens = self.conv(latent).flatten(2).transpose(1, 2)  # (B, T'*h*w, dim)
        return self.qformer(tokens)


class StairPolicy(nn.Module):
    def __init__(self, cfg: ModelConfig, vae_path: str | None = None, lambda_dyn: float = 1.0) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = ObservationEncoder(cfg.n_cameras, cfg.n_tasks, cfg.action_dim, cfg.dim, cfg.cnn_width, cfg.grid)
        self.query = QFormer(cfg.dim, cfg.queries, cfg.query_layers, cfg.heads)
        self.video = VideoEncoder(vae_path, base_dim=cfg.vae_base_dim, size=cfg.video_size)
        self.projector = Projector(self.video.z_dim, cfg.dim, cfg.queries, cfg.query_layers, cfg.heads)
        self.condition_mlp = nn.Sequential(nn.Linear(cfg.dim, cfg.dim), nn.SiLU(), nn.Linear(cfg.dim, cfg.dim))
        self.expert = ActionExpert(cfg.action_dim, cfg.horizon, cfg.dim, cfg.expert_layers, cfg.heads)
        self.flow = FlowMatching(steps=cfg.flow_steps)
        self.qpos_norm = Normalizer(cfg.action_dim)
        self.action_norm = ActionCodec(cfg.action_dim, cfg.relative_actions)
        self.lambda_dyn = lambda_dyn
        self.stage = 1
        self.video.freeze()

    @property
    def encoder_name(self) -> str:
        return self.video.name

    def frozen_pathway(self) -> list[nn.Module]:
        """What Stage II freezes: video encoder, projector, condition MLP."""
        return [self.video, self.projector, self.condition_mlp]

    def start_stage_two(self) -> None:
        self.stage = 2
        for module in self.frozen_pathway():
            module.requires_grad_(False)

    def dynamic_condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """From the batch's cached VAE latents ("latent"), or by encoding the primary
        camera's clip ("clip": (B, offsets, cams, H, W, 3)) with the frozen video encoder."""
        if "latent" in batch:
            latent = batch["latent"].float()
        else:
            with torch.no_grad():
                latent = self.video.encode(batch["clip"][:, :, 0])
        return self.condition_mlp(self.projector(latent))

    @staticmethod
    def expert_condition(cond: torch.Tensor) -> torch.Tensor:
        """What the action expert sees of a condition: each token's direction (at the norm of
        sqrt(dim)). Stage II matches directions only (1 - cosine), so a predicted condition
        may be right in direction and off in scale (measured: cosine 0.999, norm 2.2x the
        target's); scale-free, the expert sees what the query module learned to match."""
        return F.normalize(cond, dim=-1) * cond.shape[-1] ** 0.5

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens = self.encoder(batch["images"], self.qpos_norm(batch["qpos"]), batch["task"])
        actions = self.action_norm.encode(batch["actions"], batch["qpos"])
        mask = batch.get("action_mask")
        if self.stage == 1:
            cond = self.expert_condition(self.dynamic_condition(batch))
            per_sample = self.flow.loss(self.expert, actions, torch.cat([tokens, cond], 1), mask)
            return weighted_mean(per_sample, batch.get("weight"))
        with torch.no_grad():
            target = self.dynamic_condition(batch)
        predicted = self.query(tokens)
        dyn = (1 - F.cosine_similarity(predicted, target, dim=-1)).mean()
        context = torch.cat([tokens, self.expert_condition(target)], 1)
        per_sample = self.flow.loss(self.expert, actions, context, mask)
        return weighted_mean(per_sample, batch.get("weight")) + self.lambda_dyn * dyn

    @torch.no_grad()
    def act(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        tokens = self.encoder(batch["images"], self.qpos_norm(batch["qpos"]), batch["task"])
        return self.act_on(tokens, self.query(tokens), batch["qpos"], generator)

    @torch.no_grad()
    def act_on(
        self, tokens: torch.Tensor, condition: torch.Tensor, qpos: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        """The chunk for observation tokens under a given condition: at inference the predicted
        one; `probe` also passes the video condition and other frames' to see if it matters."""
        context = torch.cat([tokens, self.expert_condition(condition)], 1)
        return self.action_norm.decode(self.flow.sample(self.expert, context, generator), qpos)
