"""Policy kinds by name, and the presets that choose one (`policies/<name>.toml`).

A preset is `model = "<kind>"` (a built-in: chunk, bc, stair) or `model = "package.module:Class"`
(a user's `Policy` subclass), an optional `[resample]` table (data curation, the same for every
kind) and an optional table of the kind's own options (named by its config class's `table`,
e.g. `[stair]`). Every table is parsed into its frozen dataclass, so a misspelt key fails at
load, and the resolved preset (every default filled in) is what a run records.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Any

from stair_bench.data.resample import ResampleConfig
from stair_bench.errors import ConfigError, UnknownNameError
from stair_bench.paths import presets_dir
from stair_bench.policy.base import ModelConfig, Policy, PolicyConfig
from stair_bench.tables import parse_table, table_dict

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


def builtin_policies() -> dict[str, type[Policy]]:
    from stair_bench.policy.models import BCPolicy, ChunkPolicy
    from stair_bench.policy.stair import StairPolicy

    return {"chunk": ChunkPolicy, "bc": BCPolicy, "stair": StairPolicy}


def policy_class(model: str, where: str = "preset") -> type[Policy]:
    """The class of a built-in kind or of "package.module:Class"."""
    if ":" in model:
        module, _, name = model.partition(":")
        try:
            cls = getattr(importlib.import_module(module), name)
        except Exception as e:  # a user's module may fail in any way on import
            problem = f"{type(e).__name__}: {e}"
            raise ConfigError(
                f"{where}: cannot load model {model!r} ({problem}); write 'package.module:Class'"
            ) from None
        if not (isinstance(cls, type) and issubclass(cls, Policy)):
            raise ConfigError(f"{where}: model {model!r} is not a subclass of stair_bench.policy.base.Policy")
        config = getattr(cls, "config_class", None)
        if not (isinstance(config, type) and issubclass(config, PolicyConfig) and dataclasses.is_dataclass(config)):
            raise ConfigError(f"{where}: {model}.config_class must be a dataclass subclassing PolicyConfig")
        return cls
    kinds = builtin_policies()
    if model not in kinds:
        raise ConfigError(f"{where}: model must be one of {sorted(kinds)} or 'package.module:Class', got {model!r}")
    return kinds[model]


@dataclasses.dataclass(frozen=True)
class Preset:
    """What is trained: the policy kind, its options and the data curation."""

    name: str
    model: str
    resample: ResampleConfig
    options: PolicyConfig

    @property
    def policy_class(self) -> type[Policy]:
        return policy_class(self.model, f"preset {self.name!r}")

    def build(self, cfg: ModelConfig) -> Policy:
        return self.policy_class(cfg, self.options)

    def to_dict(self) -> dict[str, Any]:
        """The resolved preset (every default filled in), as recorded in a run's config.json."""
        out: dict[str, Any] = {"name": self.name, "model": self.model, "resample": table_dict(self.resample)}
        if dataclasses.fields(self.options):
            out[self.options.table] = table_dict(self.options)
        return out


def parse_preset(data: dict[str, Any], name: str, where: str) -> Preset:
    """A preset from its TOML (or a run's recorded dict), every table checked."""
    data = {k: v for k, v in data.items() if k != "name"}
    if "model" not in data:
        raise ConfigError(f"{where}: no `model` (a built-in kind or 'package.module:Class')")
    model = data.pop("model")
    if not isinstance(model, str):
        raise ConfigError(f"{where}: model must be a string, got {model!r}")
    cls = policy_class(model, where)
    options_table = cls.config_class.table
    valid = {"model", ResampleConfig.table, *([options_table] if dataclasses.fields(cls.config_class) else [])}
    for key in data:
        if key not in valid:
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(sorted(valid))}")
    resample = parse_table(ResampleConfig, data.get(ResampleConfig.table), where, ResampleConfig.table)
    options = parse_table(cls.config_class, data.get(options_table), where, options_table)
    return Preset(name=name, model=model, resample=resample, options=options)


def load_preset(name: str) -> Preset:
    """A preset by name (`policies/<name>.toml`) or by path to a .toml file."""
    path = Path(name) if name.endswith(".toml") else presets_dir() / f"{name}.toml"
    if not path.exists():
        names = sorted(p.stem for p in presets_dir().glob("*.toml"))
        if name.endswith(".toml"):  # a file the user means: say that it is missing
            listed = ", ".join(names)
            raise ConfigError(f"{name}: no such preset file; give a .toml path that exists, or one of {listed}")
        raise UnknownNameError("policy", name, names)
    if not path.is_file():
        raise ConfigError(f"{path}: not a regular file; give a preset .toml file")
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return parse_preset(data, path.stem, str(path))
