"""A run's identity: everything that decides what it trains and how it is evaluated, resolved
and recorded in its `config.json` (and its checkpoint), so that `eval`, `probe` and `report`
read the run and never today's tables.

The config holds the resolved preset (every option, defaults filled in), the profile's
contents, the observation track, the task -> instruction-index map, the model sizes, the seed
and the data files with their generator settings. Its hash, which names the run folder, covers
all of that except where the data files lie: the same data on another disk is the same run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError
from stair_bench.harness.config import Profile, profile_from_dict
from stair_bench.policy.base import ModelConfig
from stair_bench.policy.registry import Preset, parse_preset
from stair_bench.provenance import DEFAULT_THREADS
from stair_bench.tables import parse_table

#: Bumped when what a config means changes (the fields, or how a model reads them).
CONFIG_FORMAT = 2


def task_index() -> dict[str, int]:
    """Today's paper tasks -> instruction-embedding index (a run records its own)."""
    from stair_bench.tasks import paper_tasks

    return {t.name: i for i, t in enumerate(paper_tasks())}


@dataclasses.dataclass(frozen=True)
class RunSpec:
    preset: Preset
    data: str  # "fluent" or "deliberate"
    tasks: tuple[str, ...]  # the tasks trained (and evaluated) on
    profile: Profile
    task_index: dict[str, int]  # every task the model has an instruction for -> its index
    seed: int
    data_files: tuple[dict[str, Any], ...] = ()  # see harness.data.describe_files
    encoder: str = ""  # the policy's `describe()`
    model: ModelConfig | None = None  # as recorded; None: from the profile (a new run)
    recorded_hash: str = ""  # the hash the run was written with (a read run keeps it)
    # torch threads it trains with: another count is another policy (provenance.py); 0: not recorded
    threads: int = DEFAULT_THREADS

    @property
    def model_config(self) -> ModelConfig:
        if self.model is not None:
            return self.model
        return ModelConfig(n_tasks=len(self.task_index), observation=self.profile.obs_mode, **self.profile.model)

    @property
    def observation(self) -> dict[str, Any]:
        return self.profile.observation

    def to_json(self) -> dict[str, Any]:
        return {
            "format": CONFIG_FORMAT,
            "policy": self.preset.to_dict(),
            "data": self.data,
            "tasks": list(self.tasks),
            "profile": dataclasses.asdict(self.profile),
            "observation": self.observation,
            "task_index": dict(self.task_index),
            "model": dataclasses.asdict(self.model_config),
            "seed": self.seed,
            "threads": self.threads,
            "encoder": self.encoder,
            "data_files": [dict(f) for f in self.data_files],
        }

    @property
    def hash(self) -> str:
        return self.recorded_hash or config_hash(self.to_json())

    @property
    def folder(self) -> str:
        return f"{self.preset.name}-{self.data}-{self.profile.name}-{self.hash}"

    @classmethod
    def from_json(cls, config: dict[str, Any], where: str) -> RunSpec:
        """The spec a run recorded; a config of an older stair-bench fails in one line."""
        if not isinstance(config, dict) or config.get("format") != CONFIG_FORMAT:
            raise ConfigError(
                f"{where}: written by another stair-bench version (config format "
                f"{config.get('format', 1) if isinstance(config, dict) else '?'}, this one reads {CONFIG_FORMAT}); "
                "retrain the run, or evaluate it with the version that wrote it"
            )
        try:
            policy = config["policy"]
            return cls(
                preset=parse_preset(policy, policy["name"], where),
                data=config["data"],
                tasks=tuple(config["tasks"]),
                profile=profile_from_dict(config["profile"], where),
                task_index=dict(config["task_index"]),
                seed=int(config["seed"]),
                threads=int(config.get("threads", 0)),
                data_files=tuple(config.get("data_files", ())),
                encoder=config.get("encoder", ""),
                # the model as it was built, not as today's defaults would build it
                model=parse_table(ModelConfig, config["model"], where, "model"),
                recorded_hash=config_hash(config),
            )
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(
                f"{where}: an incomplete or damaged run config ({type(e).__name__}: {e}); retrain"
            ) from None


def config_hash(config: dict[str, Any]) -> str:
    """A short, stable hash of a run's configuration; data files count by what they hold
    (task, style, generator settings, demos used), not by where they lie."""
    same = {k: v for k, v in config.items()}
    same["data_files"] = [{k: v for k, v in f.items() if k != "path"} for f in config.get("data_files", [])]
    return hashlib.sha256(json.dumps(same, sort_keys=True).encode()).hexdigest()[:12]


def write_config(run: Path, spec: RunSpec) -> None:
    from stair_bench.paths import atomic_write

    text = json.dumps(spec.to_json(), indent=2)
    atomic_write(run / "config.json", lambda tmp: tmp.write_text(text))
