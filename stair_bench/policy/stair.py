"""STAIR (paper Sec. 3.4): a dynamic feature from video as the interface to the action expert.

* Video encoder: the Wan VAE design (diffusers' `AutoencoderKLWan`). Wan 2.1 weights are
  loaded from a local path when given; otherwise a small AutoencoderKLWan is pre-trained on
  the benchmark's own demo clips (reconstruction) and then frozen. Which one was used is
  recorded with every result (`describe`).
* Projector: a 3D convolution over the VAE latent of the clip at offsets Delta (the frames
  across the chunk), then a Q-Former -> K tokens; an MLP turns them into the dynamic condition.
  With `motion` (a deviation, on by default) the projector sees the clip's first latent frame
  and each later frame's change from it: a static scene then adds nothing to the later
  frames, and what changes is the gripper and the held object. With `standardize` (a
  deviation, on by default) the latents are first standardised per element over the
  training clips, so that what every clip shares does not set the condition's direction.
* `clip_source = "state"` (an ablation): the clip's frames are the privileged state and
  joints at the same offsets, standardised (a fixed encoder) and read by an MLP; it tells a
  failure of the video encoder from one of the method.
* Stage I: the action expert is conditioned on (observation tokens, dynamic condition); the
  flow-matching loss trains projector, MLP, action expert and observation encoder (the video
  encoder stays frozen).
* Stage II: video encoder, projector and MLP are frozen; the query module learns to predict
  the condition from the observation tokens (1 - cosine similarity, weight lambda_dyn) while
  the action expert keeps training on the frozen, video-derived condition.
* Inference: the current observation only; the query module's predicted condition.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stair_bench.errors import ConfigError
from stair_bench.geometry import POSE_SLOT
from stair_bench.policy.action_expert import ActionExpert, FlowMatching
from stair_bench.policy.base import Budget, ModelConfig, Policy, PolicyConfig, TrainingData
from stair_bench.policy.encoder import STATE_STD_FLOOR, make_encoder, pad_state
from stair_bench.policy.models import QPOS_STD_FLOOR, ActionCodec, Normalizer, observation_encoder, weighted_mean
from stair_bench.policy.query import QFormer


@dataclasses.dataclass(frozen=True)
class StairConfig(PolicyConfig):
    """The `[stair]` table of a preset."""

    # control steps of the clip from the chunk's start: its frames across the 16-step chunk (WoG's)
    clip_offsets: tuple[int, ...] = (0, 3, 7, 11, 15)
    stage1_fraction: float = 0.5  # share of the training steps in Stage I, then Stage II
    lambda_dyn: float = 1.0  # weight of Stage II's 1 - cosine term
    vae_path: str = ""  # a local Wan 2.1 VAE (diffusers format); empty: pre-train a small one on the demos
    cache_latents: bool = True  # encode every training clip once with the frozen VAE (float16, in memory)
    vae_lr_scale: float = 3.0  # the small VAE's pre-training learning rate, in units of the profile's
    clip_source: str = "video"  # "video" (the paper) or "state": the clip as privileged state (ablation)
    standardize: bool = True  # clip latents standardised per element over the training clips
    motion: bool = True  # the projector sees the first frame and each later frame's change from it
    table: ClassVar[str] = "stair"

    def __post_init__(self) -> None:

        if not 0.0 <= self.stage1_fraction <= 1.0:
            raise ConfigError(f"[stair] stage1_fraction must be in [0, 1], got {self.stage1_fraction}")
        if not self.clip_offsets:
            raise ConfigError("[stair] clip_offsets must name at least one frame")
        if self.clip_source not in ("video", "state"):
            raise ConfigError(f"[stair] clip_source must be 'video' or 'state', got {self.clip_source!r}")
        if self.vae_path and not (Path(self.vae_path) / "config.json").is_file():
            raise ConfigError(
                f"[stair] vae_path {self.vae_path!r} is not a folder with a diffusers VAE (no config.json there): "
                "give a local Wan 2.1 VAE folder (diffusers format), or leave it empty to pre-train a small one"
            )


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

            try:
                self.vae = AutoencoderKLWan.from_pretrained(path)
            except (OSError, ValueError) as e:  # no weights, a foreign config
                first = f"{type(e).__name__}: " + (str(e).strip().splitlines() or [""])[0]
                raise ConfigError(
                    f"vae_path {path}: not a loadable diffusers AutoencoderKLWan ({first}); point it at a Wan 2.1 VAE "
                    "folder (config.json + weights) or leave it empty to pre-train the small VAE"
                ) from None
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

    def reconstruction_loss(self, clip: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Pre-training on demo clips: reconstruction + a small KL term."""
        video = self.to_video(clip)
        dist = self.vae.encode(video).latent_dist
        rec = self.vae.decode(dist.sample(generator)).sample
        return F.mse_loss(rec, video) + 1e-6 * dist.kl().mean()

    @torch.no_grad()
    def reconstruct(self, clip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The clip as the VAE sees it and its reconstruction from the latent mean, both
        (B, 3, T, H, W) in [-1, 1]."""
        video = self.to_video(clip)
        return video, self.vae.decode(self.vae.encode(video).latent_dist.mean).sample.clamp(-1, 1)

    def freeze(self) -> None:
        self.vae.requires_grad_(False)
        self.vae.eval()


def motion_frames(x: torch.Tensor, dim: int) -> torch.Tensor:
    """The first frame along `dim` and each later frame's change from it."""
    first = x.narrow(dim, 0, 1)
    return torch.cat([first, x.narrow(dim, 1, x.shape[dim] - 1) - first], dim=dim)


class LatentStandardizer(nn.Module):
    """Per-element standardisation of clip latents (z, T', h, w) with statistics of the training
    clips (`fit`): what every clip shares (the static scene, the VAE's own biases) becomes zero
    and the projector sees how this clip differs from the others. Before `fit` it passes
    latents through; its statistics are buffers, sized by `fit` or by the checkpoint."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(0))
        self.register_buffer("std", torch.ones(0))

    def fit(self, latents: torch.Tensor) -> None:
        x = latents.float()
        self.mean = x.mean(0)
        std = x.std(0)
        # an element (nearly) constant over the data is not blown up: a tenth of the typical spread
        self.std = std.clamp(min=0.1 * float(std.mean()) + 1e-6)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        for key in ("mean", "std"):
            if prefix + key in state_dict:
                setattr(self, key, torch.empty_like(state_dict[prefix + key]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return latent if self.mean.numel() == 0 else (latent - self.mean) / self.std


def reconstruction_psnr(video: torch.Tensor, reconstruction: torch.Tensor) -> float:
    """PSNR [dB] of a reconstruction of videos in [-1, 1] (peak-to-peak 2)."""
    mse = float((video - reconstruction).pow(2).mean())
    return 10 * float(np.log10(4.0 / max(mse, 1e-12)))


class Projector(nn.Module):
    """VAE latent -> K tokens: 3D conv, flatten to tokens, Q-Former."""

    def __init__(self, z_dim: int, dim: int, n_queries: int, layers: int, heads: int, motion: bool = True) -> None:
        super().__init__()
        self.motion = motion
        # stride 2 in space: a quarter of the tokens for the Q-Former (it was 60% of a STAIR step on a CPU)
        self.conv = nn.Sequential(
            nn.Conv3d(z_dim, dim, 3, stride=(1, 2, 2), padding=1), nn.GroupNorm(8, dim), nn.SiLU()
        )
        self.qformer = QFormer(dim, n_queries, layers, heads)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        if self.motion:
            latent = motion_frames(latent, 2)  # (B, z, T', h, w)
        tokens = self.conv(latent).flatten(2).transpose(1, 2)  # (B, T'*h*w, dim)
        return self.qformer(tokens)


class StateClipProjector(nn.Module):
    """The clip as privileged state, (B, frames, state + joints) -> K tokens: standardised with
    the training data's statistics (a fixed encoder; `fit`), the first frame and the later
    frames' changes from it with `motion`, an MLP to K tokens."""

    def __init__(self, frames: int, width: int, dim: int, n_queries: int, motion: bool = True) -> None:
        super().__init__()
        self.motion, self.n_queries, self.dim = motion, n_queries, dim
        self.norm = Normalizer(width, STATE_STD_FLOOR)
        self.net = nn.Sequential(
            nn.Linear(frames * width, 4 * dim), nn.SiLU(), nn.Linear(4 * dim, n_queries * dim)
        )  # fmt: skip

    def forward(self, clip: torch.Tensor) -> torch.Tensor:
        x = self.norm(clip.float())
        if self.motion:
            x = motion_frames(x, 1)
        return self.net(x.flatten(1)).view(-1, self.n_queries, self.dim)


class StairPolicy(Policy):
    """STAIR, with its training recipe: `prepare` pre-trains the small video VAE (when no Wan
    weights are given) and caches the clips' latents, `on_step` switches to Stage II."""

    config_class = StairConfig
    options: StairConfig

    def __init__(self, cfg: ModelConfig, options: StairConfig | None = None) -> None:
        super().__init__(cfg, options)
        opts = self.options
        self.clip_offsets = tuple(opts.clip_offsets)
        self.encoder = make_encoder(cfg)
        self.query = QFormer(cfg.dim, cfg.queries, cfg.query_layers, cfg.heads)
        self.video: VideoEncoder | None = None
        if opts.clip_source == "state":
            self.batch_keys = (*self.batch_keys, "state_clip")
            width = POSE_SLOT * cfg.state_slots + cfg.action_dim
            self.projector = StateClipProjector(len(self.clip_offsets), width, cfg.dim, cfg.queries, opts.motion)
        else:  # on either track the clip is video
            self.batch_keys = (*self.batch_keys, "clip")
            self.video = VideoEncoder(opts.vae_path or None, base_dim=cfg.vae_base_dim, size=cfg.video_size)
            self.latent_norm = LatentStandardizer()
            self.projector = Projector(
                self.video.z_dim, cfg.dim, cfg.queries, cfg.query_layers, cfg.heads, opts.motion
            )  # fmt: skip
            self.video.freeze()
        self.condition_mlp = nn.Sequential(nn.Linear(cfg.dim, cfg.dim), nn.SiLU(), nn.Linear(cfg.dim, cfg.dim))
        self.expert = ActionExpert(cfg.action_dim, cfg.horizon, cfg.dim, cfg.expert_layers, cfg.heads)
        self.flow = FlowMatching(steps=cfg.flow_steps)
        self.qpos_norm = Normalizer(cfg.action_dim, QPOS_STD_FLOOR)
        self.action_norm = ActionCodec(cfg.action_dim, cfg.relative_actions)
        self.lambda_dyn = opts.lambda_dyn
        self.stage = 1

    def describe(self) -> str:
        clip = f"video: {self.video.name}" if self.video is not None else "clip: privileged state (ablation)"
        motion = ", as motion (first frame + changes)" if self.options.motion else ""
        return f"{observation_encoder(self.cfg)}; {clip}{motion}, offsets {list(self.clip_offsets)}"

    @property
    def training_phase(self) -> str:
        return f"stage{self.stage}"

    def fit_statistics(self, stats: dict[str, torch.Tensor]) -> None:
        super().fit_statistics(stats)
        if isinstance(self.projector, StateClipProjector):
            state = pad_state(stats["state"], self.cfg.state_slots)
            self.projector.norm.fit(torch.cat([state, stats["qpos"].float()], -1))

    # --- the training recipe ------------------------------------------------------------------
    def prepare(self, data: TrainingData, budget: Budget, fresh: bool) -> dict[str, Any]:
        """Pre-train the small video VAE on demo clips and freeze it (a fresh run without Wan
        weights); then, with `cache_latents`, encode every training clip once."""
        log: dict[str, Any] = {}
        if self.video is None:  # the state clip: nothing to pre-train or cache
            return log
        if fresh and not self.options.vae_path:
            loss = self.pretrain_video(
                data, budget.pretrain_steps, budget.pretrain_batch, budget.lr * self.options.vae_lr_scale
            )
            log = {"vae_steps": budget.pretrain_steps, "vae_reconstruction_loss": loss}
        if self.options.cache_latents:
            latents = self.cache_latents(data)
            data.attach("latent", latents, replaces="clip")
        else:  # statistics from a few batches' clips
            with torch.no_grad():
                latents = torch.cat([self.video.encode(data.next()["clip"][:, :, 0]) for _ in range(8)])
        if self.options.standardize:
            self.latent_norm.fit(latents)
        return log

    def on_step(self, step: int, total: int) -> None:
        if self.stage == 1 and step >= int(self.options.stage1_fraction * total):
            self.start_stage_two()

    def pretrain_video(self, data: TrainingData, steps: int, batch: int, lr: float) -> float:
        """Reconstruction pre-training of the small video VAE on the demo clips, then frozen;
        returns the mean reconstruction loss of the last 10% of steps."""
        from tqdm import tqdm

        vae = self.video
        assert vae is not None
        vae.vae.requires_grad_(True)
        vae.vae.train()
        opt = torch.optim.AdamW(vae.vae.parameters(), lr=lr)
        device = next(self.parameters()).device
        losses = []
        for _ in tqdm(range(steps), desc="pre-train video VAE", disable=None):
            clip = data.next()["clip"][:batch, :, 0].to(device)
            loss = vae.reconstruction_loss(clip, self.noise)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        vae.freeze()
        return float(np.mean(losses[-max(1, steps // 10) :])) if losses else float("nan")

    @torch.no_grad()
    def cache_latents(self, data: TrainingData, chunk: int = 64) -> torch.Tensor:
        """The frozen video encoder's latent of every sample's clip, once (float16): STAIR then
        trains at the baseline's speed. Memory: samples x latent size (~220 MB for the cpu profile)."""
        from tqdm import tqdm

        device = next(self.parameters()).device
        n = len(data.dataset)
        out = []
        for start in tqdm(range(0, n, chunk), desc="cache video latents", disable=None):
            items = [data.dataset[i] for i in range(start, min(start + chunk, n))]
            clip = torch.stack([it["clip"] for it in items])[:, :, 0].to(device)
            out.append(self.video.encode(clip).to(torch.float16).cpu())  # type: ignore[union-attr]
        return torch.cat(out).to(device)

    def frozen_pathway(self) -> list[nn.Module]:
        """What Stage II freezes: video encoder, projector, condition MLP."""
        return [m for m in (self.video, self.projector, self.condition_mlp) if m is not None]

    def start_stage_two(self) -> None:
        self.stage = 2
        for module in self.frozen_pathway():
            module.requires_grad_(False)

    def dynamic_condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """From the batch's cached VAE latents ("latent"), or by encoding the primary
        camera's clip ("clip": (B, offsets, cams, H, W, 3)) with the frozen video encoder; or
        from the privileged state's clip ("state_clip") in the ablation."""
        if self.video is None:
            return self.condition_mlp(self.projector(batch["state_clip"]))
        if "latent" in batch:
            latent = batch["latent"].float()
        else:
            with torch.no_grad():
                latent = self.video.encode(batch["clip"][:, :, 0])
        return self.condition_mlp(self.projector(self.latent_norm(latent)))

    @staticmethod
    def expert_condition(cond: torch.Tensor) -> torch.Tensor:
        """What the action expert sees of a condition: each token's direction (at the norm of
        sqrt(dim)). Stage II matches directions only (1 - cosine), so a predicted condition
        may be right in direction and off in scale (measured: cosine 0.999, norm 2.2x the
        target's); scale-free, the expert sees what the query module learned to match."""
        return F.normalize(cond, dim=-1) * cond.shape[-1] ** 0.5

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = self.augmented(batch)  # the observation's images; the clip stays as recorded
        tokens = self.encoder(batch, self.qpos_norm(batch["qpos"]))
        actions = self.action_norm.encode(batch["actions"], batch["qpos"])
        mask = batch.get("action_mask")
        if self.stage == 1:
            cond = self.expert_condition(self.dynamic_condition(batch))
            per_sample = self.flow.loss(self.expert, actions, torch.cat([tokens, cond], 1), mask, self.noise)
            return weighted_mean(per_sample, batch.get("weight"))
        with torch.no_grad():
            target = self.dynamic_condition(batch)
        predicted = self.query(tokens)
        dyn = (1 - F.cosine_similarity(predicted, target, dim=-1)).mean()
        context = torch.cat([tokens, self.expert_condition(target)], 1)
        per_sample = self.flow.loss(self.expert, actions, context, mask, self.noise)
        return weighted_mean(per_sample, batch.get("weight")) + self.lambda_dyn * dyn

    @torch.no_grad()
    def act(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        tokens = self.encoder(batch, self.qpos_norm(batch["qpos"]))
        return self.act_on(tokens, self.query(tokens), batch["qpos"], generator)

    diagnostics_legend: ClassVar[str] = (
        "true / shuffled / predicted: STAIR's chunk with the clip's condition of this frame / of another "
        "frame / predicted by the query module (as at inference); match: cosine(predicted, true); "
        "spread: mean cosine between frames' conditions (near 1: collapsed); vae_psnr: the frozen video "
        "encoder's reconstruction of the clips [dB]"
    )

    @torch.no_grad()
    def diagnose(
        self,
        batch: dict[str, torch.Tensor],
        error: Callable[[torch.Tensor], float],
        noise: Callable[[], torch.Generator],
    ) -> dict[str, float]:
        """Does the expert use its condition? `match`: cosine between Stage II's predicted
        condition and the video one; `spread`: mean cosine between the video conditions of
        different frames (near 1: collapsed); the chunk error under the true condition and under
        a shuffled one (other frames'): shuffled as good as true means the condition is ignored."""
        tokens = self.encoder(batch, self.qpos_norm(batch["qpos"]))
        predicted, true = self.query(tokens), self.dynamic_condition(batch)
        n = len(true)
        flat = F.normalize(true.flatten(1), dim=-1)
        others = ~torch.eye(n, dtype=torch.bool, device=true.device)
        shuffled = true[torch.roll(torch.arange(n), 1)]  # every frame gets another's
        out = {
            "match": float(F.cosine_similarity(predicted, true, dim=-1).mean()),
            "spread": float((flat @ flat.T)[others].mean()) if n > 1 else 1.0,
            "true_error": error(self.act_on(tokens, true, batch["qpos"], noise())),
            "shuffled_error": error(self.act_on(tokens, shuffled, batch["qpos"], noise())),
            "predicted_error": error(self.act_on(tokens, predicted, batch["qpos"], noise())),
        }
        if self.video is not None and "clip" in batch:
            out["vae_psnr"] = reconstruction_psnr(*self.video.reconstruct(batch["clip"][:, :, 0]))
        return out

    @torch.no_grad()
    def act_on(
        self, tokens: torch.Tensor, condition: torch.Tensor, qpos: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        """The chunk for observation tokens under a given condition: at inference the predicted
        one; `probe` also passes the video condition and other frames' to see if it matters."""
        context = torch.cat([tokens, self.expert_condition(condition)], 1)
        return self.action_norm.decode(self.flow.sample(self.expert, context, generator), qpos)
