"""Offscreen camera rendering, set up for a CPU renderer (EGL + Mesa llvmpipe).

One `mujoco.Renderer` per image size is created once and reused for every camera of that
size: one GL context, meshes uploaded once, no context switches between cameras. Policy
cameras render without shadows (a shadow map pass costs more than the scene here).
"""

from __future__ import annotations

import warnings

import mujoco
import numpy as np

from stair_bench.errors import StairBenchError, UnknownNameError


class CameraRig:
    """Renders named cameras of one model into uint8 RGB arrays."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, shadows: bool = False) -> None:
        self.model = model
        self.height, self.width = height, width
        if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
            raise StairBenchError(
                f"image size {height}x{width} exceeds the offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        from stair_bench import gl_backend

        if gl_backend.BAD is not None:
            raise StairBenchError(
                f"MUJOCO_GL={gl_backend.BAD!r} is not a GL backend MuJoCo knows; set MUJOCO_GL=egl "
                "(or osmesa, glfw), or run without images (--no-images, obs_mode='state')"
            )
        with warnings.catch_warnings(record=True) as said:  # GLFW warns, then fails: one line, not both
            warnings.simplefilter("always")
            try:
                self.renderer = mujoco.Renderer(model, height, width)
            except Exception as e:  # GL context creation fails in many backend-specific ways
                why = "; ".join(dict.fromkeys(str(w.message) for w in said)) or str(e)
                raise StairBenchError(
                    f"could not create an offscreen renderer ({e}; {why}). On a machine without a display set "
                    "MUJOCO_GL=egl (or osmesa) before mujoco is imported, or use obs_mode='state'."
                ) from None
        for w in said:  # warnings of a renderer that did start are the caller's to see
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        self.camera_ids = {model.camera(i).name: i for i in range(model.ncam)}

    def render(self, data: mujoco.MjData, camera: str, segmentation: bool = False) -> np.ndarray:
        """One camera's image: (H, W, 3) uint8, or (H, W, 2) int32 (object id, type) if segmented."""
        if camera not in self.camera_ids:
            raise UnknownNameError("camera", camera, self.camera_ids)
        if segmentation:
            self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(data, self.camera_ids[camera])
            return self.renderer.render()
        finally:
            if segmentation:
                self.renderer.disable_segmentation_rendering()

    def close(self) -> None:
        self.renderer.close()
