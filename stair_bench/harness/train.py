"""`stair-bench train`: one multi-task policy on the six tasks' demos of one data condition (or,
with a `per_task` profile, one policy per task: `train_row`).

The run directory holds `config.json` (the resolved run, `harness/run.py`), `log.jsonl` (step,
loss, samples/s) and `checkpoint.pt` (model, optimiser, sampler and RNG states, step, config),
written by rename every `checkpoint_every` steps, so an interrupted run resumes where its last
checkpoint was and continues the same run. What a policy does beyond the loop (pre-training,
caches, stages) is its own hooks' (`policy/base.py`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import torch

from stair_bench.errors import ConfigError
from stair_bench.harness import setup
from stair_bench.harness.checkpoint import pick_device, read_checkpoint, restore_model, save_checkpoint
from stair_bench.harness.config import get_profile
from stair_bench.harness.data import DATA_CONDITIONS, action_key, describe_files, ensure_data
from stair_bench.harness.run import RunSpec, task_index, write_config
from stair_bench.locks import exclusive
from stair_bench.paths import atomic_write
from stair_bench.policy.registry import load_preset
from stair_bench.provenance import DEFAULT_THREADS, check_threads, torch_threads


def task_names(tasks: list[str] | None = None) -> list[str]:
    from stair_bench.tasks import paper_tasks
    from stair_bench.tasks.registry import planned_task
    from stair_bench.values import unique

    if not tasks:
        return [t.name for t in paper_tasks()]
    return unique([planned_task(t).name for t in tasks], "--tasks")  # demos exist only where a plan does


def train_row(
    policy: str, data: str, tasks: list[str] | None = None, profile: str = "smoke", *args: Any, **kwargs: Any
) -> list[Path]:
    """A row of the study: one run on the tasks' mixture, or, with a `per_task` profile, one
    run per task (the report pools a row's runs by policy, data and profile). The arguments
    after `profile` are `train`'s (out, data_dir, device, seed, progress)."""
    names = task_names(tasks)
    groups = [[t] for t in names] if get_profile(profile).per_task else [names]
    return [train(policy, data, group, profile, *args, **kwargs) for group in groups]


def trim_log(path: Path, upto: int | None) -> None:
    """Drop what an earlier attempt logged past the checkpoint this one starts from (`upto`;
    None: it starts fresh, so every row is gone with its work), and any torn line: the log of a
    finished run is then the log of one training."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if upto is not None and isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= upto:
            keep.append(line + "\n")
    atomic_write(path, lambda tmp: tmp.write_text("".join(keep)))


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
    threads: int = DEFAULT_THREADS,
) -> Path:
    """Train (or resume) a run; returns its directory. `threads`: torch threads, part of the
    run's identity (another count reduces in another order: another policy)."""

    if data not in DATA_CONDITIONS:
        raise ConfigError(f"--data must be one of {list(DATA_CONDITIONS)}, got {data!r}")
    preset, prof = load_preset(policy), get_profile(profile)
    names = task_names(tasks)
    dev = pick_device(device)  # before any data is generated
    if not 0 <= seed < 2**32:
        raise ConfigError(f"--seed must be in [0, 2^32), got {seed}")
    files = ensure_data(names, data, prof, Path(data_dir) / prof.data_name, progress)
    described = tuple(describe_files(files, prof.episodes, action_key(data)))
    spec = RunSpec(preset, data, tuple(names), prof, task_index(), seed, described, threads=check_threads(threads))
    with torch_threads(threads):
        s = setup.build(spec, files, dev)
        model, batches = s.model, s.batches
        spec = dataclasses.replace(spec, encoder=model.describe())
        run = Path(out) / spec.folder
        run.mkdir(parents=True, exist_ok=True)
        with exclusive(run, "stair-bench train"):
            _loop(run, spec, model, batches, dev, f"train {policy} on {data}", progress)
    return run


def _loop(run: Path, spec: RunSpec, model, batches, dev, desc: str, progress: bool) -> None:
    """Train (or resume) the run in `run` to its profile's step count (the caller holds its lock)."""
    from tqdm import tqdm

    prof, seed = spec.profile, spec.seed
    if not (run / "config.json").exists():  # a run keeps its first record (the same data elsewhere: the same run)
        write_config(run, spec)
    config = spec.to_json()
    # (a policy trained elsewhere may hold no parameters: a placeholder keeps the checkpoint's shape)
    params = list(model.parameters()) or [torch.nn.Parameter(torch.zeros(()))]
    opt = torch.optim.AdamW(params, lr=prof.lr, weight_decay=1e-4)
    # the policy's training randomness, checkpointed: resume is bit-exact on any device
    model.noise = torch.Generator(device=dev).manual_seed(seed)
    step, wall0 = 0, 0.0  # wall0: training seconds before this process (resumes add up)
    ckpt = run / "checkpoint.pt"
    fresh = not ckpt.exists()
    if not fresh:
        state = read_checkpoint(ckpt, dev)
        missing = [k for k in ("optimizer", "batches", "torch_rng", "noise", "noise_device") if k not in state]
        if missing:
            raise ConfigError(f"{ckpt}: a checkpoint without {missing} cannot be resumed; delete it to retrain")
        if state["noise_device"] != dev.type:  # generator states differ in kind between devices
            raise ConfigError(
                f"{ckpt}: trained on {state['noise_device']}, resumed on {dev.type}: resume with "
                f"--device {state['noise_device']} (its noise generator lives there)"
            )
        restore_model(model, state, ckpt)
        opt.load_state_dict(state["optimizer"])
        batches.restore(state["batches"])
        torch.set_rng_state(state["torch_rng"].cpu())
        model.noise.set_state(state["noise"].cpu())  # RNG states are CPU tensors on any device
        step = state["step"]
        wall0 = float(state.get("wall_s", 0.0))
    trim_log(run / "log.jsonl", step if not fresh else None)
    logged = model.prepare(batches, prof.budget, fresh)
    if logged:
        with open(run / "log.jsonl", "a") as log:
            log.write(json.dumps({"step": step, **logged}) + "\n")
    total = prof.steps if model.trainable else 0  # a policy trained elsewhere: recorded, not trained
    if total == 0 and not ckpt.exists():
        _save(ckpt, model, opt, batches, step, config, 0.0)
    bar = tqdm(total=total, initial=step, desc=desc, disable=not progress)
    try:
        with open(run / "log.jsonl", "a") as log:
            t0, n0 = time.perf_counter(), step
            while step < total:
                phase = model.training_phase
                model.on_step(step, prof.steps)
                snapshot = run / f"{phase}.pt"
                if phase and model.training_phase != phase and not snapshot.exists():
                    # (a resume past the switch finds it written: it precedes every later checkpoint)
                    save_checkpoint(snapshot, {"model": model.state_dict(), "step": step, "config": config})
                batch = {k: v.to(dev) for k, v in batches.next().items()}
                loss = train_step(
                    model, opt, batch, learning_rate(step, prof.steps, prof.lr), f"{run} at step {step + 1}"
                )
                step += 1
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}")
                if step % 10 == 0 or step == total:
                    rate = (step - n0) * prof.batch_size / max(time.perf_counter() - t0, 1e-9)
                    wall = wall0 + time.perf_counter() - t0
                    log.write(json.dumps({"step": step, "loss": loss, "samples_per_s": rate, "wall_s": wall}) + "\n")
                    log.flush()
                if step % prof.checkpoint_every == 0 or step == total:
                    _save(ckpt, model, opt, batches, step, config, wall0 + time.perf_counter() - t0)
    finally:
        bar.close()


def train_step(model, opt, batch: dict[str, torch.Tensor], lr: float, where: str) -> float:
    """One optimiser step (gradients clipped at norm 1); returns the loss. A non-finite loss
    stops training before the step, so the last checkpoint keeps the last good state."""
    for group in opt.param_groups:
        group["lr"] = lr
    loss = model.loss(batch)
    if not torch.isfinite(loss):
        raise ConfigError(
            f"{where}: the training loss became {loss.item()}; the last checkpoint is kept: check the data "
            "and the preset (a curation method's weights, the learning rate)"
        )
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return loss.item()


def _save(path: Path, model, opt, batches, step: int, config: dict, wall_s: float) -> None:
    save_checkpoint(
        path,
        {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "batches": batches.state(),
            "torch_rng": torch.get_rng_state(),
            "noise": model.noise.get_state(),
            "noise_device": model.noise.device.type,
            "step": step,
            "config": config,
            "wall_s": wall_s,  # training seconds so far, over every resume
        },
    )


def learning_rate(step: int, total: int, peak: float) -> float:
    """Linear warm-up over the first 2% of steps, then cosine decay to 10% of the peak: a
    function of the step alone, so a resumed run follows the same schedule."""
    warmup = max(1, total // 50)
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return peak * (0.1 + 0.45 * (1 + math.cos(math.pi * progress)))
