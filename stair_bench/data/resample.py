"""Critical-segment resampling (paper Eq. 2) and per-frame data curation: how much each
training frame counts.

`ResampleConfig` is the `[resample]` table of a policy preset; its defaults are the paper's
(radius 10 control steps, lambda 4) and live here only. A preset can name its own weighting
function instead (`weights = "package.module:function"`, a data-curation method).
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import ClassVar, Literal

import numpy as np

from stair_bench.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class ResampleConfig:
    """Eq. 2's weights w_t = lambda inside the critical window of radius `radius` frames around
    the key moments, 1 elsewhere; `mode = "loss"` weighs each sample's loss (Eq. 2 as written),
    `"sampling"` draws samples in proportion to their weight instead."""

    enabled: bool = False
    radius: int = 10
    lambda_: float = dataclasses.field(default=4.0, metadata={"key": "lambda"})
    mode: Literal["loss", "sampling"] = "loss"
    weights: str = ""  # "package.module:function": per-frame weights of a demo, instead of Eq. 2's
    table: ClassVar[str] = "resample"

    def __post_init__(self) -> None:
        if self.mode not in ("loss", "sampling"):
            raise ConfigError(f"[resample] mode must be 'loss' or 'sampling', got {self.mode!r}")
        if self.radius < 0:
            raise ConfigError(f"[resample] radius must be >= 0 frames, got {self.radius}")
        if not self.lambda_ > 0:
            raise ConfigError(f"[resample] lambda must be > 0 (a weight; 1 = no resampling), got {self.lambda_}")


def critical_window(key_moment: np.ndarray, radius: int = ResampleConfig.radius) -> np.ndarray:
    """Paper Eq. 2's window W = {t : min_k |t - k| <= r} around the key moments (bool, (T,))."""
    flags = np.asarray(key_moment).astype(bool)
    if radius <= 0 or not flags.any():
        return flags.copy()
    kernel = np.ones(2 * radius + 1)
    return np.convolve(flags.astype(float), kernel, mode="same") > 0.5


def resample_weights(key_moment: np.ndarray, radius: int, lam: float) -> np.ndarray:
    """Paper Eq. 2's per-frame weights: lambda inside the critical window, 1 elsewhere."""
    return np.where(critical_window(key_moment, radius), float(lam), 1.0)


def frame_weights(cfg: ResampleConfig, demo: dict[str, np.ndarray]) -> np.ndarray:
    """One demo's per-frame training weights: Eq. 2's (from the demo's `key_weight`, the
    critical window at the config's radius), or those of the config's `weights` function."""
    if not cfg.weights:
        return (1.0 + (cfg.lambda_ - 1.0) * demo["key_weight"]).astype(np.float32)
    module, _, func = cfg.weights.partition(":")
    try:
        fn = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError, ValueError) as e:
        raise ConfigError(
            f"resample weights {cfg.weights!r}: cannot load it ({e}); write 'package.module:function'"
        ) from None
    w = np.asarray(fn(demo), dtype=np.float32)
    n = len(demo["actions"])
    if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ConfigError(
            f"resample weights {cfg.weights!r} must return {n} finite, non-negative weights (one per frame, "
            f"not all 0); got shape {w.shape}"
        )
    return w
