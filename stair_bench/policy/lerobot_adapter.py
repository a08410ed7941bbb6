"""A policy trained elsewhere with LeRobot, evaluated by this benchmark's harness.

The preset names the policy class and its saved folder:

    model = "stair_bench.policy.lerobot_adapter:LeRobotAdapter"
    [lerobot]
    policy = "lerobot.policies.act.modeling_act:ACTPolicy"    # any class with from_pretrained
    path = "outputs/train/act_stair/checkpoints/last/pretrained_model"

and `stair-bench run --policy that.toml --profile state` records it as a run (no training:
`trainable = False`) and evaluates it. Each control step the adapter turns this benchmark's
observation into the names `stair-bench export --format lerobot` gives the features
(`observation.state`: 14 joint positions + 2 gripper widths; `observation.environment_state`:
the privileged state padded to 8 slots; `observation.images.<cam>`: (B, 3, H, W) floats in
[0, 1]; `task`: the instruction) and calls LeRobot's `select_action`, which keeps the policy's
own action queue; `reset` clears it at each episode's start.

The loaded policy is held outside this module's parameters, so the run's checkpoint stays
small and the weights are read from `path` whenever the run is rebuilt.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, ClassVar

import torch

from stair_bench.errors import ConfigError
from stair_bench.policy.base import ModelConfig, Policy, PolicyConfig

STATE_SLOTS = 8


@dataclasses.dataclass(frozen=True)
class LeRobotConfig(PolicyConfig):
    """The `[lerobot]` table of a preset."""

    policy: str = ""  # "package.module:Class" with from_pretrained(path), reset() and select_action(obs)
    path: str = ""  # the saved policy's folder (or what from_pretrained takes)
    table: ClassVar[str] = "lerobot"


def _load(spec: str, path: str) -> Any:
    if ":" not in spec:
        raise ConfigError(f"[lerobot] policy must be 'package.module:Class', got {spec!r}")
    module, name = spec.split(":", 1)
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ConfigError(
            f"[lerobot] policy {spec!r} cannot be imported ({e}); install the package that has it"
        ) from None
    try:
        return cls.from_pretrained(path)
    except (OSError, ValueError) as e:
        raise ConfigError(f"[lerobot] {spec} could not load {path!r}: {e}") from None


class LeRobotAdapter(Policy):
    config_class = LeRobotConfig
    options: LeRobotConfig
    trainable: ClassVar[bool] = False
    batch_keys: tuple[str, ...] = ("images", "qpos", "gripper_width", "actions", "action_mask")

    def __init__(self, cfg: ModelConfig, options: LeRobotConfig | None = None) -> None:
        super().__init__(cfg, options)
        if not self.options.policy:
            raise ConfigError("[lerobot] policy is empty: name the LeRobot policy class ('package.module:Class')")
        self.__dict__["outside"] = _load(self.options.policy, self.options.path)  # not a submodule: not saved

    def describe(self) -> str:
        return f"LeRobot policy {self.options.policy} from {self.options.path}"

    @property
    def steps_per_chunk(self) -> int:
        return 1  # select_action returns one action a call and keeps its own queue

    def reset(self) -> None:
        self.outside.reset()

    def observation(self, batch: dict[str, Any]) -> dict[str, Any]:
        """This benchmark's inference batch as LeRobot feature names (see the module docstring)."""
        obs: dict[str, Any] = {"observation.state": torch.cat([batch["qpos"], batch["gripper_width"]], -1).float()}
        if "state" in batch:
            s = batch["state"].float()
            obs["observation.environment_state"] = torch.nn.functional.pad(s, (0, 9 * STATE_SLOTS - s.shape[-1]))
        if "images" in batch:  # (B, cams, H, W, 3) uint8, in the order of batch["cameras"]
            images = batch["images"].permute(0, 1, 4, 2, 3).float() / 255.0
            for i, cam in enumerate(batch["cameras"]):
                obs[f"observation.images.{cam}"] = images[:, i]
        if "instruction" in batch:
            obs["task"] = list(batch["instruction"])
        return obs

    batched_rollouts = False  # LeRobot's select_action keeps one batch's action queue: one env at a time

    @torch.no_grad()
    def act(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        action = self.outside.select_action(self.observation(batch))
        action = torch.as_tensor(action, dtype=torch.float32).reshape(-1, self.cfg.action_dim)
        return action[:, None]  # (B, 1, 14): one step

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        raise ConfigError("a LeRobot policy is trained with LeRobot; stair-bench only evaluates it")
