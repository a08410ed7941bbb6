"""Does a trained policy use what it is conditioned on? Offline checks on demo frames.

Closed-loop success says whether a row works; it does not say why a row fails. For every run
this measures the open-loop chunk error (mean |a - a*| in radians over the valid steps of the
chunk) beside the error of holding the current joint positions, on all frames and on those of
the alignment and the transport phase. For a STAIR run it also measures, per task:

- what the policy's own `diagnose` hook reports (STAIR's: whether its expert uses its
  condition); keys ending in `_error` are chunk errors like the others.

Frames are drawn without replacement with a fixed seed, so two probes of a run agree. With
held-out demos (new scenes, `generate --seed 500`) the same numbers measure generalisation.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stair_bench.errors import ConfigError
from stair_bench.harness.data import content_digest, data_style
from stair_bench.harness.run import RunSpec


def _files(spec: RunSpec, data_dir: str | Path | None, demos: str | Path | None) -> dict[str, Path]:
    """The run's training files, or with `demos` (a `generate --out` folder) its held-out ones."""
    from stair_bench.data.reader import DemoFile, check_header, recorded_header
    from stair_bench.demos.generate import generator_header, output_path
    from stair_bench.robot import CAMERAS

    recorded = {f["task"]: Path(f["path"]) for f in spec.data_files}
    obs = spec.observation
    cams = "" if tuple(obs["cameras"]) == CAMERAS else f" --cameras {','.join(obs['cameras'])}"
    out = {}
    for task in spec.tasks:
        if demos is not None:
            path = output_path(demos, task, data_style(spec.data))
            hint = (
                f"write them with `stair-bench generate --task {task} --style {data_style(spec.data)} --seed 500 "
                f"--image-size {obs['image_size']}{cams} --out {demos}`"
            )
        else:
            path = recorded.get(task)
            if (path is None or not path.exists()) and data_dir is not None:
                path = output_path(Path(data_dir) / spec.profile.data_name, task, data_style(spec.data))
            hint = "pass --data-dir (the `train --data-dir`)"
        if path is None or not path.exists():
            raise ConfigError(f"no {spec.data} demos of {task} at {path or '(not recorded)'}: {hint}")
        with DemoFile(path) as f:  # what the run needs of them (any seed: held-out demos differ there)
            seed = int(recorded_header(f.file, ("config",))["config"]["seed"])
            want = generator_header(task, data_style(spec.data), seed, True, obs["image_size"], tuple(obs["cameras"]))
            check_header(f.file, path, want, f"regenerate them: {hint}")
            record = next((r for r in spec.data_files if r["task"] == task), None)
            if demos is None and record is not None and "digest" in record:  # the very demos it trained on
                got = content_digest(f.groups[: record["episodes"]], record.get("actions", "actions"))
                if got != record["digest"]:
                    raise ConfigError(
                        f"{path}: not the demos this run trained on (their content digest is {got}, the run "
                        f"recorded {record['digest']}); pass the --data-dir it was trained with"
                    )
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
    save: bool = False,
) -> dict[str, Any]:
    """Per task: chunk errors (and the policy's own diagnostics) on `frames` frames of the
    run's training demos, or of held-out demos in `demos` (the gap between the two is how much
    the policy memorised its scenes). The snapshots a recipe kept at its phase ends (STAIR's
    `stage1.pt`) get their diagnostics too, under "snapshots". With `save` the result goes to
    the run's `probe.json` (`probe_heldout.json` with `demos`), where `report` reads it."""
    from stair_bench.harness.checkpoint import checkpoint_file, load_run
    from stair_bench.paths import atomic_write

    if frames < 1:
        raise ConfigError(f"--frames must be >= 1, got {frames}")
    model, spec, step, dev = load_run(run, "cpu")
    files = _files(spec, data_dir, demos)
    out: dict[str, Any] = {
        "run": str(run),
        "policy": spec.preset.name,
        "step": step,
        "frames_from": "held-out demos" if demos is not None else "training demos",
        "legend": model.diagnostics_legend,
        "tasks": _rows(model, spec, files, frames, seed, dev),
        "snapshots": {},
    }
    folder = checkpoint_file(run).parent
    for snap in sorted(folder.glob("*.pt")):
        if snap.name != "checkpoint.pt":
            snap_model, _, snap_step, _ = load_run(snap, "cpu")
            rows = _rows(snap_model, spec, files, frames, seed, dev, diagnostics_only=True)
            out["snapshots"][snap.stem] = {"step": snap_step, "tasks": rows}
    if save and getattr(model, "video", None) is not None:
        out["reconstructions"] = str(save_reconstructions(model, spec, files, folder / "vae_reconstructions.png"))
    if save:
        name = "probe_heldout.json" if demos is not None else "probe.json"
        text = json.dumps(out, indent=2)
        atomic_write(folder / name, lambda tmp: Path(tmp).write_text(text))
    return out


def save_reconstructions(model, spec: RunSpec, files: dict[str, Path], path: Path) -> Path:
    """A figure of the frozen video encoder at work: per task, one alignment-phase clip (top)
    above its reconstruction (bottom), frame by frame; to see whether the gripper and the held
    object survive the encoder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stair_bench.harness import setup
    from stair_bench.paths import atomic_write

    rows = []
    for task, file in files.items():
        ds = setup.dataset(spec, model, file, episodes=1)
        phase = ds.demos[0]["phase"]
        t = int(np.flatnonzero(phase == 1)[0]) if (phase == 1).any() else len(phase) // 2
        video, rec = model.video.reconstruct(ds[t]["clip"][None, :, 0])
        rows.append((task, video[0], rec[0]))  # (3, T, H, W)
    frames = rows[0][1].shape[1]
    fig, axes = plt.subplots(2 * len(rows), frames, figsize=(1.3 * frames, 2.6 * len(rows)), squeeze=False)
    for i, (task, video, rec) in enumerate(rows):
        for k in range(frames):
            for j, v in enumerate((video, rec)):
                ax = axes[2 * i + j, k]
                ax.imshow(((v[:, k].permute(1, 2, 0).numpy() + 1) / 2).clip(0, 1))
                ax.set_xticks([])
                ax.set_yticks([])
            axes[2 * i, k].set_title(f"+{model.clip_offsets[k]}" if k < len(model.clip_offsets) else "", fontsize=7)
        axes[2 * i, 0].set_ylabel(f"{task}\nclip", fontsize=7)
        axes[2 * i + 1, 0].set_ylabel("VAE", fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    plt.close(fig)
    return path


def _rows(
    model, spec: RunSpec, files: dict[str, Path], frames: int, seed: int, dev, diagnostics_only: bool = False
) -> dict[str, dict[str, Any]]:
    from stair_bench.harness import setup
    from stair_bench.tasks import get_task

    rng = np.random.default_rng(seed)  # the same frames for every model probed

    def noise() -> torch.Generator:  # the same flow noise for every chunk compared
        return torch.Generator().manual_seed(seed)

    keys = dict.fromkeys(("qpos", "actions", "action_mask", *model.batch_keys))
    out = {}
    for task, path in files.items():
        ds = setup.dataset(spec, model, path, episodes=None)
        phase = np.concatenate([d["phase"] for d in ds.demos])  # samples are numbered demo by demo
        idx = _frames(phase, min(frames, len(ds)), rng)
        items = [ds[int(i)] for i in idx]
        aligned = torch.from_numpy(phase[idx] == 1).to(dev)
        b = {k: torch.stack([it[k] for it in items]).to(dev) for k in keys}
        b["task"] = torch.full((len(idx),), spec.task_index[task], device=dev)
        b["instruction"] = [get_task(task).instruction] * len(idx)  # as inference batches carry it
        target, mask = b["actions"], b["action_mask"].float()
        row: dict[str, Any] = {"frames": len(idx), "alignment_frames": int(aligned.sum())}
        if not diagnostics_only:
            chunk = model.act(b, noise())
            hold = b["qpos"][:, None].expand_as(target)
            row |= {
                "hold": _error(hold, target, mask),
                "hold_alignment": _error(hold, target, mask, aligned),
                "policy": _error(chunk, target, mask),
                "policy_alignment": _error(chunk, target, mask, aligned),
                "policy_transport": _error(chunk, target, mask, ~aligned),
            }
        row |= model.diagnose(b, lambda c, target=target, mask=mask: _error(c, target, mask), noise)
        out[task] = row
    return out


def format_probe(result: dict[str, Any]) -> str:
    """A fixed-width table: one line per task, errors in milliradians; a policy's diagnostics
    (`Policy.diagnose`) as extra columns, with its legend below."""
    rows = result["tasks"]
    standard = {
        "frames",
        "alignment_frames",
        "hold",
        "hold_alignment",
        "policy",
        "policy_alignment",
        "policy_transport",
    }
    extra = list(dict.fromkeys(k for r in rows.values() for k in r if k not in standard))
    names = {k: k.removesuffix("_error") for k in extra}
    head = f"{'task':16s} {'frames':>6s} {'hold':>7s} {'policy':>7s} {'align (hold)':>13s} {'transp':>7s}"
    head += "".join(f" {names[k]:>8s}" for k in extra)
    lines = [
        f"{result['policy']} at step {result['step']}: open-loop chunk error (mrad) on {result['frames_from']}",
        head,
    ]
    for task, r in rows.items():
        line = f"{task:16s} {r['frames']:6d} {1e3 * r['hold']:7.1f} {1e3 * r['policy']:7.1f}"
        align = f"{1e3 * r['policy_alignment']:.1f} ({1e3 * r['hold_alignment']:.1f})"
        line += f" {align:>13s} {1e3 * r['policy_transport']:7.1f}"
        for k in extra:
            v = r.get(k, float("nan"))
            line += f" {1e3 * v:8.1f}" if k.endswith("_error") else f" {v:8.3f}"
        lines.append(line)
    lines.append(
        "hold: holding the current joint positions; policy: the policy's chunk (as at inference), on all "
        "frames and on those of the alignment (beside holding still there) / transport phase (half the "
        "frames are drawn from each)"
    )
    for name, snap in result.get("snapshots", {}).items():
        keys = [k for k in extra if any(k in r for r in snap["tasks"].values())]
        if not keys:
            continue
        lines += ["", f"snapshot {name} (step {snap['step']}): " + " ".join(f"{names[k]:>8s}" for k in keys)]
        for task, r in snap["tasks"].items():
            vals = [f"{1e3 * r[k]:8.1f}" if k.endswith("_error") else f"{r[k]:8.3f}" for k in keys]
            lines.append(f"  {task:16s} " + " ".join(vals))
    if extra and result.get("legend"):
        lines.append(result["legend"])
    return "\n".join(lines)
