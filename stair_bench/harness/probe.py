"""Does a trained policy use what it is conditioned on? Offline checks on demo frames.

Closed-loop success says whether a row works; it does not say why a row fails. For every run
this measures the open-loop chunk error (mean |a - a*| in radians over the valid steps of the
chunk) beside the error of holding the current joint positions, on all frames and on those of
the alignment and the transport phase. For a STAIR run it also measures, per task:

- `match`: the cosine between Stage II's predicted condition and the video condition;
- `spread`: the mean cosine between the video conditions of different frames (near 1: the
  condition has collapsed to one vector and carries little about the motion);
- the chunk error with the predicted, the true, and a shuffled true condition (true conditions
  of other frames). Shuffled as good as true means the expert ignores the condition, and STAIR
  is then the baseline without its query tokens.

Frames are drawn without replacement with a fixed seed, so two probes of a run agree. With
held-out demos (new scenes, `generate --seed 500`) the same numbers measure generalisation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from stair_bench.errors import ConfigError


def _files(config: dict, data_dir: str | Path | None, demos: str | Path | None) -> dict[str, Path]:
    """The run's training files, or with `demos` (a `generate --out` folder) its held-out ones."""
    from stair_bench.demos.generate import output_path

    recorded = {Path(f).parent.name: Path(f) for f in config.get("data_files", [])}
    out = {}
    for task in config["tasks"]:
        if demos is not None:
            path = output_path(demos, task, config["data"])
            hint = f"write them with `stair-bench generate --style {config['data']} --seed 500 --out {demos}`"
        else:
            path = recorded.get(task)
            if (path is None or not path.exists()) and data_dir is not None:
                path = output_path(Path(data_dir) / config["profile"], task, config["data"])
            hint = "pass --data-dir (the `train --data-dir`)"
        if path is None or not path.exists():
            raise ConfigError(f"no {config['data']} demos of {task} at {path or '(not recorded)'}: {hint}")
        out[task] = path
    return out


def _error(chunk: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, rows: torch.Tensor | None = None) -> float:
    """Mean |chunk - target| over the valid chunk steps, of all frames or of those in `rows`."""
    per_step = (chunk - target).abs().mean(-1) * mask  # (B, H)
    if rows is not None:
        per_step, mask = per_step[rows], mask[rows]
    return float(per_step.sum() / mask.sum()) if mask.sum() > 0 else float("nan")


def _frames(phase: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n frames without replacement, half from the alignment phase where it has them: the
    phase the paper is about is a small share of fluent demos and would hardly be drawn."""
    align, other = np.flatnonzero(phase == 1), np.flatnonzero(phase != 1)
    k = min(n // 2, len(align))
    picked = [rng.choice(align, k, replace=False), rng.choice(other, min(n - k, len(other)), replace=False)]
    return np.concatenate(picked)


@torch.no_grad()
def probe(
    run: str | Path,
    frames: int = 48,
    data_dir: str | Path | None = None,
    demos: str | Path | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Per task: chunk errors (and, for STAIR, the condition checks) on `frames` frames of the
    run's training demos, or of held-out demos in `demos` (the gap between the two is how much
    the policy memorised its scenes)."""
    from stair_bench.data.dataset import DemoDataset
    from stair_bench.harness.evaluate import load_checkpoint
    from stair_bench.harness.train import clip_offsets, task_names

    model, config, step, dev = load_checkpoint(run, "cpu")
    stair = config["policy"]["model"] == "stair"
    all_tasks = task_names()
    rng = np.random.default_rng(seed)

    def noise() -> torch.Generator:  # the same flow noise for every chunk compared
        return torch.Generator().manual_seed(seed)

    out: dict[str, Any] = {
        "run": str(run),
        "policy": config["policy"]["name"],
        "step": step,
        "frames_from": "held-out demos" if demos is not None else "training demos",
        "tasks": {},
    }
    for task, path in _files(config, data_dir, demos).items():
        ds = DemoDataset(path, horizon=model.cfg.horizon, clip_offsets=clip_offsets(config["policy"]))
        phase = np.concatenate([d["phase"] for d in ds.demos])  # samples are numbered demo by demo
        idx = _frames(phase, min(frames, len(ds)), rng)
        items = [ds[int(i)] for i in idx]
        aligned = torch.from_numpy(phase[idx] == 1).to(dev)
        keys = ("images", "qpos", "actions", "action_mask", *(("clip",) if stair else ()))
        b = {k: torch.stack([it[k] for it in items]).to(dev) for k in keys}
        b["task"] = torch.full((len(idx),), all_tasks.index(task), device=dev)
        target, mask = b["actions"], b["action_mask"].float()
        chunk = model.act(b, noise())
        hold = b["qpos"][:, None].expand_as(target)
        row = {
            "frames": len(idx),
            "alignment_frames": int(aligned.sum()),
            "hold": _error(hold, target, mask),
            "hold_alignment": _error(hold, target, mask, aligned),
            "policy": _error(chunk, target, mask),
            "policy_alignment": _error(chunk, target, mask, aligned),
            "policy_transport": _error(chunk, target, mask, ~aligned),
        }
        if stair:
            tokens = model.encoder(b["images"], model.qpos_norm(b["qpos"]), b["task"])
            predicted, true = model.query(tokens), model.dynamic_condition(b)
            flat = F.normalize(true.flatten(1), dim=-1)
            others = ~torch.eye(len(idx), dtype=torch.bool, device=dev)
            shuffled = true[torch.roll(torch.arange(len(idx)), 1)]  # every frame gets another's
            row |= {
                "match": float(F.cosine_similarity(predicted, true, dim=-1).mean()),
                "spread": float((flat @ flat.T)[others].mean()) if len(idx) > 1 else 1.0,
                "with_true": _error(model.act_on(tokens, true, b["qpos"], noise()), target, mask),
                "with_shuffled": _error(model.act_on(tokens, shuffled, b["qpos"], noise()), target, mask),
            }
        out["tasks"][task] = row
    return out


def format_probe(result: dict[str, Any]) -> str:
    """A fixed-width table: one line per task, errors in milliradians."""
    rows = result["tasks"]
    stair = any("match" in r for r in rows.values())
    head = f"{'task':16s} {'frames':>6s} {'hold':>7s} {'policy':>7s} {'align (hold)':>13s} {'transp':>7s}"
    if stair:
        head += f" {'true':>7s} {'shuffled':>8s} {'match':>6s} {'spread':>6s}"
    lines = [
        f"{result['policy']} at step {result['step']}: open-loop chunk error (mrad) on {result['frames_from']}",
        head,
    ]
    for task, r in rows.items():
        line = f"{task:16s} {r['frames']:6d} {1e3 * r['hold']:7.1f} {1e3 * r['policy']:7.1f}"
        align = f"{1e3 * r['policy_alignment']:.1f} ({1e3 * r['hold_alignment']:.1f})"
        line += f" {align:>13s} {1e3 * r['policy_transport']:7.1f}"
        if stair:
            line += f" {1e3 * r['with_true']:7.1f} {1e3 * r['with_shuffled']:8.1f} {r['match']:6.3f} {r['spread']:6.3f}"
        lines.append(line)
    lines.append(
        "hold: holding the current joint positions; policy: the policy's chunk (STAIR: with its predicted "
        "condition, as at inference), on all frames and on those of the alignment (beside holding still "
        "there) / transport phase (half the frames are drawn from each)"
    )
    if stair:
        lines.append(
            "true / shuffled: STAIR's chunk with the video condition of this / another frame; "
            "match: cosine(predicted, true); spread: mean cosine between frames' conditions"
        )
    return "\n".join(lines)
