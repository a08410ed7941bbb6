"""Checkpoints: the model, optimiser, sampler and RNG states and the run's config in one file,
written by rename (`paths.atomic_write`), read back with one-line errors for damaged, foreign
and other-version files."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stair_bench.errors import ConfigError
from stair_bench.harness.run import RunSpec
from stair_bench.paths import atomic_write
from stair_bench.policy.base import Policy


def pick_device(device: str) -> torch.device:
    """`auto`, `cpu`, `cuda` or `cuda:N`; a one-line error for anything else or for CUDA without it."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device != "cpu" and not (device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())):
        raise ConfigError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: this torch build has no CUDA device to use; pass --device cpu (or auto)")
    return torch.device(device)


def state_digest(obj: Any) -> str:
    """SHA-256 of everything a checkpoint holds (tensors by their bytes, containers in key
    order, the rest by repr): a bit flipped anywhere in its numbers changes it."""
    h = hashlib.sha256()

    def walk(x: Any) -> None:
        if isinstance(x, torch.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(x, np.ndarray):
            h.update(f"A{x.dtype}{x.shape}".encode() + np.ascontiguousarray(x).tobytes())
        elif isinstance(x, dict):
            h.update(b"{")
            for k in sorted(x, key=repr):
                h.update(repr(k).encode())
                walk(x[k])
            h.update(b"}")
        elif isinstance(x, (list, tuple)):
            h.update(b"[")
            for v in x:
                walk(v)
            h.update(b"]")
        elif isinstance(x, (set, frozenset)):  # no order of its own (string hashes vary by process)
            walk(sorted(x, key=repr))
        else:
            h.update(repr(x).encode())

    walk(obj)
    return h.hexdigest()


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """`state` with its digest (`state_digest`), written by rename: a reader checks the one
    against the other, as demo files carry checksums of their arrays."""
    sealed = {**state, DIGEST_KEY: state_digest(state)}
    buffer = io.BytesIO()  # serialised in memory, written by a plain write: a full disk is then an
    torch.save(sealed, buffer)  # OSError(ENOSPC) that names itself, not torch's zip writer's RuntimeError
    atomic_write(path, lambda tmp: tmp.write_bytes(buffer.getbuffer()))


DIGEST_KEY = "sha256"


def read_checkpoint(path: Path, dev) -> dict:
    """A checkpoint's state, or a one-line error for a damaged or foreign file. Its digest is
    checked where it has one (checkpoints written before digests were added have none)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises pickle, zip and runtime errors for damaged files
        raise ConfigError(f"{path}: not a readable checkpoint ({type(e).__name__}); delete it to retrain") from None
    if not isinstance(state, dict) or not {"model", "config", "step"} <= state.keys():
        raise ConfigError(f"{path}: not a stair-bench checkpoint (no model, config and step); delete it to retrain")
    digest = state.pop(DIGEST_KEY, None)
    if digest is not None and digest != state_digest(state):
        raise ConfigError(f"{path}: damaged (its contents do not match their checksum); delete it to retrain")
    if str(dev) != "cpu":
        state = _to(state, torch.device(dev))
    return state


def _to(x: Any, dev: torch.device) -> Any:
    if isinstance(x, torch.Tensor):
        return x.to(dev)
    if isinstance(x, dict):
        return {k: _to(v, dev) for k, v in x.items()}
    if isinstance(x, list):
        return [_to(v, dev) for v in x]
    return x


def restore_model(model: torch.nn.Module, state: dict, path: Path) -> None:
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise ConfigError(
            f"{path}: its parameters do not fit this version's model ({first}); retrain it, or evaluate it "
            "with the stair-bench version that wrote it"
        ) from None


def checkpoint_file(path: str | Path) -> Path:
    path = Path(path)
    ckpt = path / "checkpoint.pt" if path.is_dir() else path
    if not ckpt.exists():
        raise ConfigError(f"{ckpt}: no checkpoint; train one with `stair-bench train`")
    return ckpt


def load_run(path: str | Path, device: str = "auto") -> tuple[Policy, RunSpec, int, torch.device]:
    """A trained run's policy (eval mode), its recorded spec, its step and the device."""
    ckpt = checkpoint_file(path)
    dev = pick_device(device)
    state = read_checkpoint(ckpt, dev)
    spec = RunSpec.from_json(state["config"], str(ckpt))
    model = spec.preset.build(spec.model_config).to(dev)
    restore_model(model, state, ckpt)
    model.eval()
    return model, spec, state["step"], dev
