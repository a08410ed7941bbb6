"""`stair-bench train`: one multi-task policy on the six tasks' demos of one data condition.

The run directory holds `config.json`, `log.jsonl` (step, loss, samples/s) and `checkpoint.pt`
(model, optimiser, step, RNG states), written by rename every `checkpoint_every` steps, so an
interrupted run resumes where its last checkpoint was and continues the same run.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from stair_bench.data.dataset import DemoDataset
from stair_bench.demos.generate import generate, output_path
from stair_bench.errors import ConfigError
from stair_bench.harness.config import config_hash, get_profile, load_preset, model_config
from stair_bench.policy.models import BCPolicy, ChunkPolicy

DATA_CONDITIONS = ("fluent", "deliberate")


def task_names(tasks: list[str] | None = None) -> list[str]:
    from stair_bench.tasks import get_task, paper_tasks

    return [t.name for t in paper_tasks()] if not tasks else [get_task(t).name for t in tasks]


def ensure_data(tasks: list[str], style: str, profile, out: Path) -> list[Path]:
    """The demo files of a profile (generated when missing; completed when short)."""
    size, n = profile.image_size, profile.episodes
    return [
        generate(t, style, n, out=out, image_size=size, workers=default_workers(), progress=True)
        if not _complete(output_path(out, t, style), n)
        else output_path(out, t, style)
        for t in tasks
    ]


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def _complete(path: Path, episodes: int) -> bool:
    if not path.exists() or path.with_name(path.name + ".parts").exists():
        return False
    from stair_bench.data.reader import DemoFile

    with DemoFile(path) as f:
        return len(f) >= episodes


def build_policy(preset: dict, cfg) -> torch.nn.Module:
    if ":" in preset["model"]:  # a user's policy class, "package.module:Class"
        import importlib

        module, _, cls = preset["model"].partition(":")
        try:
            return getattr(importlib.import_module(module), cls)(cfg, preset)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"policy {preset['name']!r}: cannot load model {preset['model']!r} ({e})") from None
    if preset["model"] == "stair":
        from stair_bench.policy.stair import StairPolicy

        st = preset.get("stair", {})
        return StairPolicy(cfg, vae_path=st.get("vae_path") or None, lambda_dyn=float(st.get("lambda_dyn", 1.0)))
    return ChunkPolicy(cfg) if preset["model"] == "chunk" else BCPolicy(cfg)


def encoder_name(preset: dict, cfg) -> str:
    """Which encoders a run uses (recorded in every result)."""
    name = "observation: CNN + GroupNorm per camera, from scratch"
    if preset["model"] == "stair":
        path = preset.get("stair", {}).get("vae_path")
        name += "; video: " + (
            f"Wan 2.1 VAE from {path}"
            if path
            else f"small AutoencoderKLWan (base_dim {cfg.vae_base_dim}) pre-trained on the demos"
        )
        if cfg.video_size:
            name += f", clips at {cfg.video_size}x{cfg.video_size}"
    return name


def clip_offsets(preset: dict) -> tuple[int, ...]:
    return tuple(preset.get("stair", {}).get("clip_offsets", (0,))) if preset["model"] == "stair" else (0,)


def pick_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def frame_weights(resample: dict, demo: dict[str, np.ndarray]) -> np.ndarray:
    """One demo's per-frame training weights: paper Eq. 2 (lambda inside the critical window,
    1 elsewhere), or the preset's `weights = "module:function"` (a data-curation method)."""
    name = resample.get("weights")
    if not name:
        return (1.0 + (float(resample.get("lambda", 1.0)) - 1.0) * demo["key_weight"]).astype(np.float32)
    import importlib

    module, _, func = name.partition(":")
    try:
        fn = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError, ValueError) as e:
        raise ConfigError(f"resample weights {name!r}: cannot load it ({e}); write 'package.module:function'") from None
    w = np.asarray(fn(demo), dtype=np.float32)
    n = len(demo["actions"])
    if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ConfigError(
            f"resample weights {name!r} must return {n} finite, non-negative weights (one per frame, "
            f"not all 0); got shape {w.shape}"
        )
    return w


class _Batches:
    """Endless shuffled batches, with the resample weights of the preset."""

    def __init__(self, datasets: list[DemoDataset], preset: dict, batch_size: int, seed: int) -> None:
        self.clips = preset["model"] == "stair"
        self.latents: torch.Tensor | None = None  # cached VAE latents per sample (STAIR)
        self.data = torch.utils.data.ConcatDataset(datasets)
        self.task_of = np.concatenate([np.full(len(d), i) for i, d in enumerate(datasets)])
        self.batch_size = batch_size
        self.rng = np.random.default_rng(seed)
        rs = preset.get("resample", {})
        mode = rs.get("mode", "loss")
        if mode not in ("loss", "sampling"):
            raise ConfigError(f"resample mode must be 'loss' or 'sampling', got {mode!r}")
        # Per-frame weights (Eq. 2's, or a user's) either scale each sample's loss, or make
        # samples that often drawn. Samples are numbered demo by demo, as ConcatDataset does.
        self.weights: torch.Tensor | None = None
        self.p = None
        if rs.get("enabled"):
            w = np.concatenate([frame_weights(rs, d) for ds in datasets for d in ds.demos])
            if mode == "loss":
                self.weights = torch.from_numpy(w)
            else:
                self.p = w.astype(np.float64) / w.sum()

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def restore(self, state: dict) -> None:
        self.rng.bit_generator.state = state

    def next(self, task_index: list[int]) -> dict[str, torch.Tensor]:
        if self.p is None:
            idx = self.rng.integers(0, len(self.data), self.batch_size)
        else:
            idx = self.rng.choice(len(self.data), self.batch_size, p=self.p)
        items = [self.data[int(i)] for i in idx]
        clips = self.clips and self.latents is None
        keys = ("images", "qpos", "actions", "action_mask", *(("clip",) if clips else ()))
        batch = {k: torch.stack([it[k] for it in items]) for k in keys}
        if self.latents is not None:
            batch["latent"] = self.latents[torch.from_numpy(np.asarray(idx))]
        batch["task"] = torch.tensor([task_index[self.task_of[i]] for i in idx])
        if self.weights is not None:
            batch["weight"] = self.weights[torch.from_numpy(np.asarray(idx))]
        return batch


def train(
    policy: str,
    data: str,
    tasks: list[str] | None = None,
    profile: str = "smoke",
    out: str | Path = "runs",
    data_dir: str | Path = "data",
    device: str = "auto",
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """Train (or resume) a run; returns its directory."""
    from tqdm import tqdm

    if data not in DATA_CONDITIONS:
        raise ConfigError(f"--data must be one of {list(DATA_CONDITIONS)}, got {data!r}")
    preset, prof = load_preset(policy), get_profile(profile)
    names = task_names(tasks)
    all_tasks = task_names()
    files = ensure_data(names, data, prof, Path(data_dir) / prof.name)
    cfg = model_config(prof, n_tasks=len(all_tasks))
    config = {
        "policy": preset,
        "data": data,
        "tasks": names,
        "profile": prof.name,
        "model": cfg.__dict__,
        "seed": seed,
        "encoder": encoder_name(preset, cfg),
    }
    run = Path(out) / f"{preset['name']}-{data}-{prof.name}-{config_hash(config)}"
    config["data_files"] = [str(Path(f).resolve()) for f in files]  # for reports; not hashed
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config, indent=2))
    dev = pick_device(device)
    torch.manual_seed(seed)
    model = build_policy(preset, cfg).to(dev)
    radius = int(preset.get("resample", {}).get("radius", 3))
    in_memory = fits_in_memory(files, prof.image_size)
    datasets = [
        DemoDataset(f, horizon=cfg.horizon, clip_offsets=clip_offsets(preset), key_window=radius, in_memory=in_memory)
        for f in files
    ]
    batches = _Batches(datasets, preset, prof.batch_size, seed)
    chunks, qpos = training_chunks(datasets, cfg.horizon)
    model.action_norm.fit(chunks.to(dev), qpos.to(dev))
    model.qpos_norm.fit(qpos.to(dev))
    opt = torch.optim.AdamW(model.parameters(), lr=prof.lr, weight_decay=1e-4)
    step = 0
    ckpt = run / "checkpoint.pt"
    if ckpt.exists():
        state = read_checkpoint(ckpt, dev)
        restore_model(model, state, ckpt)
        opt.load_state_dict(state["optimizer"])
        batches.restore(state["batches"])
        torch.set_rng_state(state["torch_rng"])
        step = state["step"]
    elif preset["model"] == "stair" and not preset.get("stair", {}).get("vae_path"):
        vae_loss = pretrain_video_encoder(model, batches, prof.vae_steps, prof.vae_batch, prof.lr * 3, progress)
        with open(run / "log.jsonl", "a") as log:
            log.write(json.dumps({"step": 0, "vae_steps": prof.vae_steps, "vae_reconstruction_loss": vae_loss}) + "\n")
    if preset["model"] == "stair" and preset.get("stair", {}).get("cache_latents"):
        batches.latents = cache_latents(model, batches, progress)
    stage_two_at = int(preset.get("stair", {}).get("stage1_fraction", 1.0) * prof.steps)
    task_index = [all_tasks.index(n) for n in names]
    bar = tqdm(total=prof.steps, initial=step, desc=f"train {policy} on {data}", disable=not progress)
    with open(run / "log.jsonl", "a") as log:
        t0, n0 = time.perf_counter(), step
        while step < prof.steps:
            if preset["model"] == "stair" and step >= stage_two_at and model.stage == 1:
                model.start_stage_two()
            batch = {k: v.to(dev) for k, v in batches.next(task_index).items()}
            for group in opt.param_groups:
                group["lr"] = learning_rate(step, prof.steps, prof.lr)
            loss = model.loss(batch)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % 10 == 0 or step == prof.steps:
                rate = (step - n0) * prof.batch_size / max(time.perf_counter() - t0, 1e-9)
                log.write(json.dumps({"step": step, "loss": loss.item(), "samples_per_s": rate}) + "\n")
                log.flush()
            if step % prof.checkpoint_every == 0 or step == prof.steps:
                _save(ckpt, model, opt, batches, step, config)
    bar.close()
    return run


def learning_rate(step: int, total: int, peak: float) -> float:
    """Linear warm-up over the first 2% of steps, then cosine decay to 10% of the peak: a
    function of the step alone, so a resumed run follows the same schedule."""
    warmup = max(1, total // 50)
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return peak * (0.1 + 0.45 * (1 + math.cos(math.pi * progress)))


def fits_in_memory(files: list[Path], image_size: int, share: float = 0.25) -> bool:
    """Whether the decoded images of `files` take under `share` of the free memory. Training
    then decodes them once up front instead of inflating every frame at every draw, which on
    2 cores costs about a third of a training step."""
    from stair_bench.data.reader import DemoFile

    frames = 0
    for path in files:
        with DemoFile(path) as f:
            frames += sum(int(f.info(i)["num_samples"]) for i in range(len(f))) * len(f.cameras)
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not Linux: stay on disk
        return False
    return frames * image_size * image_size * 3 < share * free


def training_chunks(datasets: list[DemoDataset], horizon: int, limit: int = 50_000) -> tuple[torch.Tensor, ...]:
    """Every sample's action chunk (N, H, 14) and start qpos (N, 14), as the dataset pads them,
    for fitting the normalisers; a fixed random subset of `limit` samples on large data."""
    chunks, qpos = [], []
    for ds in datasets:
        for d in ds.demos:
            n = len(d["actions"])
            steps = np.minimum(np.arange(n)[:, None] + np.arange(horizon), n - 1)
            chunks.append(d["actions"][steps])
            qpos.append(d["obs/qpos"])
    chunks, qpos = np.concatenate(chunks), np.concatenate(qpos)
    if len(qpos) > limit:
        keep = np.sort(np.random.default_rng(0).choice(len(qpos), limit, replace=False))
        chunks, qpos = chunks[keep], qpos[keep]
    return torch.from_numpy(chunks), torch.from_numpy(qpos)


def pretrain_video_encoder(model, batches: _Batches, steps: int, batch: int, lr: float, progress: bool) -> float:
    """Reconstruction pre-training of STAIR's small video VAE on the demo clips, then frozen;
    returns the mean reconstruction loss of the last 10% of steps."""
    from tqdm import tqdm

    vae = model.video
    vae.vae.requires_grad_(True)
    vae.vae.train()
    opt = torch.optim.AdamW(vae.vae.parameters(), lr=lr)
    device = next(model.parameters()).device
    losses = []
    for _ in tqdm(range(steps), desc="pre-train video VAE", disable=not progress):
        clip = batches.next([0] * len(batches.data.datasets))["clip"][:batch, :, 0].to(device)
        loss = vae.reconstruction_loss(clip)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    vae.freeze()
    return float(np.mean(losses[-max(1, steps // 10) :])) if losses else float("nan")


def cache_latents(model, batches: _Batches, progress: bool, chunk: int = 64) -> torch.Tensor:
    """The frozen video encoder's latent of every sample's clip, once (float16): STAIR then
    trains at the baseline's speed. Memory: samples x latent size (~220 MB for the cpu profile)."""
    from tqdm import tqdm

    device = next(model.parameters()).device
    out = []
    with torch.no_grad():
        for start in tqdm(range(0, len(batches.data), chunk), desc="cache video latents", disable=not progress):
            items = [batches.data[i] for i in range(start, min(start + chunk, len(batches.data)))]
            clip = torch.stack([it["clip"] for it in items])[:, :, 0].to(device)
            out.append(model.video.encode(clip).to(torch.float16).cpu())
    return torch.cat(out).to(device)


def read_checkpoint(path: Path, dev) -> dict:
    """A checkpoint's state, or a one-line error for a damaged or foreign file."""
    try:
        state = torch.load(path, map_location=dev, weights_only=False)
    except Exception as e:  # torch raises pickle, zip and runtime errors for damaged files
        raise ConfigError(f"{path}: not a readable checkpoint ({type(e).__name__}); delete it to retrain") from None
    if not isinstance(state, dict) or not {"model", "config", "step"} <= state.keys():
        raise ConfigError(f"{path}: not a stair-bench checkpoint (no model, config and step); delete it to retrain")
    return state


def restore_model(model: torch.nn.Module, state: dict, path: Path) -> None:
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise ConfigError(
            f"{path}: its parameters do not fit this version's model ({first}); retrain it, or evaluate it "
            "with the stair-bench version that wrote it"
        ) from None


def _save(path: Path, model, opt, batches: _Batches, step: int, config: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    state = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "batches": batches.state(),
        "torch_rng": torch.get_rng_state(),
        "step": step,
        "config": config,
    }
    torch.save(state, tmp)
    os.replace(tmp, path)
