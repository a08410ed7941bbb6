"""`stair-bench stats`: what a demo file holds, in the paper's terms (Sec. 3.1, Fig. 4).

alpha is the alignment fraction of a trajectory (frames whose state passes the task's
alignment test over all frames), averaged over the file's demos. The spread of the
alignment-phase states is measured on the target-relative pose error: the std of dx and dz
over every alignment frame, and the area those (dx, dz) points cover on a 1 mm grid.
With critical-segment resampling (paper Eq. 2: frames within r frames of a key moment weigh
lambda, the others 1) the effective alignment count is the summed weight of the alignment
frames per trajectory, as in the paper's Fig. 4 inset.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from stair_bench.data.reader import DemoFile
from stair_bench.data.resample import resample_weights

GRID_M = 0.001  # cell size of the coverage area


def coverage_mm2(points: np.ndarray, cell: float = GRID_M) -> float:
    """Area [mm^2] of the grid cells the (dx, dz) points fall in."""
    if len(points) == 0:
        return 0.0
    cells = np.unique(np.floor(points / cell).astype(np.int64), axis=0)
    return float(len(cells) * (cell * 1000) ** 2)


def file_stats(path: str | os.PathLike, resample: tuple[int, float] | None = None) -> dict[str, Any]:
    """The figures of one demo file (see the module docstring); `resample` = (r frames, lambda)."""
    with DemoFile(path) as f:
        phases = [f.array(i, "phase").astype(bool) for i in range(len(f))]
        keys = [f.array(i, "key_moment") for i in range(len(f))]
        errors = [f.array(i, "pose_error") for i in range(len(f))]
        attrs = f.attrs
        task, style = f.task, f.style
    lengths = np.array([len(p) for p in phases])
    align = np.array([int(p.sum()) for p in phases])
    points = (
        np.concatenate([e[p][:, [0, 2]] for e, p in zip(errors, phases, strict=True)]) if phases else np.zeros((0, 2))
    )
    episodes = len(phases)
    attempts = int(attrs["attempts"])
    out: dict[str, Any] = {
        "file": str(path),
        "task": task,
        "style": style,
        "episodes": episodes,
        "attempts": attempts,
        "failed_seeds": len(json.loads(attrs["failed_seeds"])),
        "success_rate": episodes / attempts if attempts else 0.0,
        "frames_total": float(lengths.mean()) if episodes else 0.0,
        "frames_transport": float((lengths - align).mean()) if episodes else 0.0,
        "frames_alignment": float(align.mean()) if episodes else 0.0,
        "alpha": float((align / np.maximum(lengths, 1)).mean()) if episodes else 0.0,
        "dx_std": float(points[:, 0].std()) if len(points) else 0.0,
        "dz_std": float(points[:, 1].std()) if len(points) else 0.0,
        "coverage_mm2": coverage_mm2(points),
    }
    if resample is not None:
        r, lam = resample
        weighted = [resample_weights(k, r, lam)[p].sum() for k, p in zip(keys, phases, strict=True)]
        out["resample"] = {"r": r, "lambda": lam, "effective_alignment": float(np.mean(weighted)) if weighted else 0.0}
    out["_points"] = points
    return out


def public(stats: dict[str, Any]) -> dict[str, Any]:
    """The JSON-able part (without the scatter points)."""
    return {k: v for k, v in stats.items() if not k.startswith("_")}


def format_stats(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'task':15s} {'style':10s} {'demos':>5s} {'tries':>5s} {'succ':>5s} {'trans':>6s} {'align':>6s} "
        f"{'alpha':>5s} {'dx_std':>7s} {'dz_std':>7s} {'area':>7s}"
    )
    lines = [head, "  (frames per trajectory; pose spreads in mm; area of alignment (dx, dz) points in mm^2)"]
    for r in rows:
        lines.append(
            f"{r['task']:15s} {r['style']:10s} {r['episodes']:5d} {r['attempts']:5d} {r['success_rate']:5.2f} "
            f"{r['frames_transport']:6.1f} {r['frames_alignment']:6.1f} {r['alpha']:5.2f} "
            f"{r['dx_std'] * 1000:7.2f} {r['dz_std'] * 1000:7.2f} {r['coverage_mm2']:7.0f}"
        )
        if "resample" in r:
            rs = r["resample"]
            lines.append(
                f"{'':27s} resample r={rs['r']:g} lambda={rs['lambda']:g}: "
                f"effective alignment {rs['effective_alignment']:.1f} frames/trajectory"
            )
    return "\n".join(lines)


def inset_bars(rows: list[dict[str, Any]]) -> tuple[list[tuple[str, float, float]], str]:
    """The paper's Fig. 4 inset: (set, transport, alignment frames per trajectory) for each set,
    fluent first, and resampling as a set of its own (fluent's states, so no scatter of its own)
    whose alignment bar is the effective count; and the alignment bar's legend label."""
    bars, label = [], "alignment"
    for r in sorted(rows, key=lambda r: r["style"] != "fluent"):
        bars.append((r["style"], r["frames_transport"], r["frames_alignment"]))
        if r["style"] == "fluent" and "resample" in r:
            rs = r["resample"]
            bars.append(("resample", r["frames_transport"], rs["effective_alignment"]))
            label = f"alignment (resample: effective, r {rs['r']}, lambda {rs['lambda']:g})"
    return bars, label


def plot_stats(rows: list[dict[str, Any]], out: str | os.PathLike, capture: dict[str, float]) -> None:
    """Fig. 4-style: per task, the (dx, dz) alignment states of each style over the band of
    lateral offsets that still go in (`capture`: each task's capture range [m], from
    `env.capture_range`), with inset bars of frames per phase (`inset_bars`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stair_bench.paths import atomic_write

    tasks = sorted({r["task"] for r in rows})
    cols = min(3, len(tasks))
    nrows = (len(tasks) + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(4.6 * cols, 4.2 * nrows), squeeze=False)
    for ax in axes.flat[len(tasks) :]:
        ax.set_visible(False)
    colours = {"fluent": "tab:blue", "deliberate": "tab:orange"}
    order = {"deliberate": 0, "fluent": 1}  # fluent on top: it is the narrower cloud
    for ax, task in zip(axes.flat, tasks, strict=False):
        mine = sorted((r for r in rows if r["task"] == task), key=lambda r: order.get(r["style"], 2))
        ax.axvspan(-capture[task] * 1000, capture[task] * 1000, color="tab:green", alpha=0.12, label="capture range")
        for r in mine:
            p = r["_points"] * 1000
            ax.scatter(
                p[:, 0],
                p[:, 1],
                s=3,
                alpha=0.35,
                color=colours.get(r["style"], "tab:gray"),
                label=f"{r['style']} (alpha {r['alpha']:.2f})",
            )
        ax.axvline(0, color="k", lw=0.5)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(task)
        ax.set_xlabel("dx to target [mm]")
        ax.set_ylabel("dz to target [mm]")
        ax.legend(loc="upper right", fontsize=7, markerscale=3)
        inset = ax.inset_axes([0.06, 0.62, 0.3, 0.3])
        bars, effective = inset_bars(mine)
        names = [b[0] for b in bars]
        x = np.arange(len(bars))
        inset.bar(x - 0.2, [b[1] for b in bars], 0.4, label="transport", color="0.6")
        inset.bar(x + 0.2, [b[2] for b in bars], 0.4, label=effective, color="tab:red")
        inset.set_xticks(x, names, fontsize=6)
        inset.tick_params(labelsize=6)
        inset.set_title("frames / trajectory", fontsize=6, pad=2)
        inset_handles = inset.get_legend_handles_labels()
    # one legend for every inset, below the panels (inside a 30% inset it was cut off)
    fig.legend(*inset_handles, loc="lower center", ncol=3, fontsize=8, title="insets", title_fontsize=8)
    fig.tight_layout(rect=(0, 0.07 / nrows, 1, 1))
    atomic_write(Path(out), lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
