"""Profiles (how big a study is) and policy presets (`policies/<name>.toml`: what is trained).

A run is (policy preset, data condition, profile). The profile fixes the data (demos per task,
image size), the model width, the training budget and the evaluation; the preset fixes the
model kind and the loss. Changing one never changes the other.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from stair_bench.errors import ConfigError, UnknownNameError
from stair_bench.policy.models import ModelConfig

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


@dataclasses.dataclass(frozen=True)
class Profile:
    name: str
    episodes: int  # demos per task and style
    image_size: int
    steps: int  # training steps
    batch_size: int
    lr: float
    trials: int  # evaluation rollouts per task
    max_steps: int | None  # cap on the evaluation horizon (None: the task's own)
    model: dict = dataclasses.field(default_factory=dict)  # ModelConfig overrides
    checkpoint_every: int = 500
    vae_steps: int = 500  # pre-training of the small video VAE (STAIR without Wan weights)
    vae_batch: int = 16


PROFILES: dict[str, Profile] = {
    # Seconds to a few minutes on 2 cores: plumbing only (CI and tests).
    "smoke": Profile(
        "smoke", episodes=1, image_size=32, steps=20, batch_size=8, lr=3e-4, trials=1, max_steps=40,
        model={"dim": 32, "cnn_width": 8, "queries": 4, "query_layers": 1, "expert_layers": 1, "horizon": 8,
               "flow_steps": 4},
        checkpoint_every=10, vae_steps=3,
    ),
    # The most informative study a 2-core machine finishes in about an hour per row.
    "cpu": Profile(
        "cpu", episodes=10, image_size=64, steps=6000, batch_size=32, lr=3e-4, trials=5, max_steps=None,
        model={"dim": 128, "cnn_width": 32, "expert_layers": 4, "horizon": 16, "vae_base_dim": 8, "video_size": 32},
        vae_steps=300, vae_batch=16,
    ),
    # The paper's protocol: 100 demos per task, 15 trials per task; for a GPU.
    "paper": Profile(
        "paper", episodes=100, image_size=128, steps=30000, batch_size=64, lr=1e-4, trials=15, max_steps=None,
        model={"dim": 256, "cnn_width": 64, "expert_layers": 6, "horizon": 16},
        checkpoint_every=2000, vae_steps=5000, vae_batch=32,
    ),
}  # fmt: skip


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise UnknownNameError("profile", name, PROFILES)
    return PROFILES[name]


def presets_dir() -> Path:
    """`policies/` at the top of the repository (an installed package looks there first)."""
    return Path(__file__).resolve().parents[2] / "policies"


BUILTIN_MODELS = ("chunk", "bc", "stair")


def load_preset(name: str) -> dict:
    """A preset by name (`policies/<name>.toml`) or by path to a .toml file. Its `model` is a
    built-in kind or "package.module:Class", a class taking (ModelConfig, preset) that offers
    `loss(batch)` and `act(batch)`: a new policy needs no change to the harness."""
    path = Path(name) if name.endswith(".toml") else presets_dir() / f"{name}.toml"
    if not path.exists():
        names = sorted(p.stem for p in presets_dir().glob("*.toml"))
        raise UnknownNameError("policy", name, names)
    with open(path, "rb") as f:
        preset = tomllib.load(f)
    model = preset.get("model")
    if model not in BUILTIN_MODELS and not (isinstance(model, str) and ":" in model):
        raise ConfigError(f"{path}: model must be one of {list(BUILTIN_MODELS)} or 'module:Class', got {model!r}")
    preset["name"] = path.stem
    return preset


def model_config(profile: Profile, n_tasks: int) -> ModelConfig:
    return ModelConfig(n_tasks=n_tasks, **profile.model)


def config_hash(config: dict) -> str:
    """A short, stable hash of a run's configuration (for results and checkpoints). Where the
    data files lie (`data_files`) is not part of it: the same run on another disk is the same."""
    same = {k: v for k, v in config.items() if k != "data_files"}
    return hashlib.sha256(json.dumps(same, sort_keys=True).encode()).hexdigest()[:12]
