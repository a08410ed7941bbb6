"""What the cameras show of each task, in pixels at policy resolution (`stair-bench bench --cameras`).

From MuJoCo's segmentation rendering (each pixel: the geom it shows, or nothing), per task and
seed, at two states:

- reset: for every camera, the share of pixels that show the table or a task object (not the
  robot, the floor or the walls: what a policy has to look at), and each task object's pixel
  count;
- alignment: the scripted fluent plan's hand-over (`demos/handover.py`: the held object on the
  approach axis just short of the target), where the acting arm's wrist camera should show
  both the held object and the part it is fitted to (`Task.target_body`).

A pixel counts for an object if its geom belongs to the object's body or a body below it (the
lock's cylinder and shackle count for the lock).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from stair_bench.robot import CAMERAS


def _object_pixels(env, seg: np.ndarray) -> dict[str, int]:
    """Pixel count per task object in a segmentation image (H, W, 2)."""
    m = env.model
    ids, types = seg[..., 0], seg[..., 1]
    geom = (types == mujoco.mjtObj.mjOBJ_GEOM) & (ids >= 0)
    root = np.full(ids.shape, -1)
    root[geom] = m.body_rootid[m.geom_bodyid[ids[geom]]]
    return {name: int((root == bid).sum()) for name, bid in env.task.body_id.items()}


def _view(env, camera: str) -> dict[str, Any]:
    seg = env.render_camera(camera, segmentation=True)
    pixels = _object_pixels(env, seg)
    table = env.model.geom("table").id
    on_table = int(((seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (seg[..., 0] == table)).sum())
    return {"filled": (on_table + sum(pixels.values())) / seg[..., 0].size, "pixels": pixels}


def footprint(task: str, seeds: Sequence[int], image_size: int = 64) -> list[dict[str, Any]]:
    """One row per seed: the views at reset and at the hand-over (see the module docstring)."""
    from stair_bench.demos.handover import NoHandoverError, restore, run_to_handover
    from stair_bench.env import StairBenchEnv

    env = StairBenchEnv(task, obs_mode="rgb", image_size=image_size, cameras=CAMERAS)
    planner = StairBenchEnv(task, obs_mode="state")
    rows = []
    try:
        for seed in seeds:
            env.reset(seed=seed)
            row: dict[str, Any] = {"seed": seed, "reset": {c: _view(env, c) for c in CAMERAS}}
            try:
                h = run_to_handover(planner, seed)
            except NoHandoverError:
                rows.append(row)
                continue
            restore(env, h.state)
            side = h.insertion.grip.side
            wrist = _view(env, f"{side}_wrist")
            row["alignment"] = {
                "side": side,
                "held": wrist["pixels"].get(h.insertion.grip.body, 0),
                "target": wrist["pixels"].get(env.task.target_body, 0),
                "primary": _view(env, "primary")["pixels"],
            }
            rows.append(row)
    finally:
        env.close()
        planner.close()
    return rows


def summarize(task: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Minimum (and median) over seeds of what the targets are stated in."""
    out: dict[str, Any] = {"task": task, "seeds": len(rows)}
    for cam in ("left_wrist", "right_wrist"):
        out[f"reset_{cam}_filled_min"] = min(r["reset"][cam]["filled"] for r in rows)
    objects = rows[0]["reset"]["primary"]["pixels"]
    out["reset_primary_px_min"] = {o: min(r["reset"]["primary"]["pixels"][o] for r in rows) for o in objects}
    aligned = [r["alignment"] for r in rows if "alignment" in r]
    for part in ("held", "target"):
        vals = [a[part] for a in aligned]
        out[f"alignment_{part}_px_min"] = min(vals) if vals else None
        out[f"alignment_{part}_px_median"] = float(np.median(vals)) if vals else None
    return out


def format_footprints(summaries: list[dict[str, Any]], image_size: int) -> str:
    lines = [
        f"camera footprints at {image_size}x{image_size} (minimum over seeds; alignment: the acting arm's wrist view)",
        f"{'task':16s} {'seeds':>5s} {'wrist table+obj L/R':>19s} {'held px min/med':>16s} {'target px min/med':>18s}"
        "  primary px at reset (min)",
    ]
    for s in summaries:
        filled = f"{s['reset_left_wrist_filled_min']:.0%}/{s['reset_right_wrist_filled_min']:.0%}"
        held = f"{s['alignment_held_px_min']}/{s['alignment_held_px_median']:.0f}"
        target = f"{s['alignment_target_px_min']}/{s['alignment_target_px_median']:.0f}"
        primary = ", ".join(f"{o} {v}" for o, v in s["reset_primary_px_min"].items())
        lines.append(f"{s['task']:16s} {s['seeds']:5d} {filled:>19s} {held:>16s} {target:>18s}  {primary}")
    return "\n".join(lines)
