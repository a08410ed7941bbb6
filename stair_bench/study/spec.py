"""A study file (`studies/*.toml`) as typed configs, and the cells it plans.

A study is rows (a policy preset on a data condition, optionally trained for other steps),
one profile, the tasks, the training seeds and the protocols with their trials. Its unit of
work is a *cell*: one row, one task group (one task with a per-task profile, all of them with a
mixture) and one training seed, which trains one policy and evaluates every protocol the row
asks for. Cells share nothing but the demo files, so any executor can run them in any order.

Every key and type is checked as the presets' are (`tables.parse_table`): an unknown key or a
value of the wrong type fails in one line naming the file, the table and what is valid.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError, StairBenchError
from stair_bench.provenance import BENCHMARK_VERSION, DEFAULT_THREADS
from stair_bench.tables import parse_table

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PROTOCOL_NAMES = ("full", "recovery")


def _check_seeds(seeds: tuple[int, ...]) -> None:
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds are given twice: {list(seeds)}")
    bad = [x for x in seeds if not 0 <= x < 2**32]
    if bad:
        raise ConfigError(f"seeds must be in [0, 2^32), got {bad}")


def _check_tasks(tasks: tuple[str, ...]) -> None:
    if len(set(tasks)) != len(tasks):
        raise ConfigError(f"tasks are given twice: {list(tasks)}")


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How a cell's policy is evaluated: `trials` per task (and per offset for recovery)."""

    trials: int
    offsets: tuple[float, ...] = ()  # recovery only: offsets in capture ranges

    def __post_init__(self) -> None:
        if not 1 <= self.trials <= 100_000:
            raise ConfigError(f"trials must be from 1 to 100000, got {self.trials}")
        if any(not 0 <= m <= 100 for m in self.offsets):  # (NaN fails both comparisons)
            raise ConfigError(f"offsets must be from 0 to 100 capture ranges, got {list(self.offsets)}")
        if len(set(self.offsets)) != len(self.offsets):
            raise ConfigError(f"offsets are given twice: {list(self.offsets)}")

    def to_dict(self) -> dict[str, Any]:
        return {"trials": self.trials, **({"offsets": [_num(m) for m in self.offsets]} if self.offsets else {})}


def _num(m: float) -> float | int:
    return int(m) if float(m).is_integer() else float(m)


@dataclasses.dataclass(frozen=True)
class Row:
    """One row of a study table: a preset (a name in policies/ or a path) on a data condition."""

    policy: str
    data: str
    steps: int = 0  # training steps; 0: the profile's
    protocols: tuple[str, ...] = ()  # which of the study's protocols; empty: all of them
    tasks: tuple[str, ...] = ()  # empty: the study's
    seeds: tuple[int, ...] = ()  # empty: the study's

    def __post_init__(self) -> None:
        if not 0 <= self.steps <= 10_000_000:
            raise ConfigError(f"steps must be from 0 (the profile's) to 10000000, got {self.steps}")
        _check_seeds(self.seeds)
        _check_tasks(self.tasks)

    @property
    def name(self) -> str:
        return f"{Path(self.policy).stem}/{self.data}" + (f"@{self.steps}" if self.steps else "")


@dataclasses.dataclass(frozen=True)
class Settings:
    """The study's top-level keys."""

    name: str
    profile: str
    seeds: tuple[int, ...]
    tasks: tuple[str, ...] = ()  # empty: the six paper tasks
    threads: int = DEFAULT_THREADS  # torch threads per cell, for training and rollouts
    batch: int = 1  # envs a cell steps side by side with one policy call (eval --batch); part of its trials
    device: str = ""  # cpu, cuda or auto; empty: the profile's (`config.default_device`)
    description: str = ""

    def __post_init__(self) -> None:
        _check_seeds(self.seeds)
        _check_tasks(self.tasks)
        if not 1 <= self.threads <= 1024:
            raise ConfigError(f"threads must be from 1 to 1024, got {self.threads}")
        if not 1 <= self.batch <= 256:
            raise ConfigError(f"batch must be from 1 to 256, got {self.batch}")


@dataclasses.dataclass(frozen=True)
class Cell:
    """One trained policy and its evaluations: what an executor runs and a ledger records."""

    study: str
    row: str
    policy: str
    data: str
    profile: str  # the profile as `get_profile` names it (with -steps<N> for a row's steps)
    tasks: tuple[str, ...]
    seed: int
    protocols: tuple[tuple[str, Protocol], ...]
    threads: int
    device: str
    batch: int = 1

    @property
    def id(self) -> str:
        """A readable name, unique within a ledger: row, profile, task group and seed."""
        return f"{self.profile}:{self.row}:{'+'.join(self.tasks)}:seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "study": self.study, "row": self.row, "policy": self.policy, "data": self.data,
                "profile": self.profile, "tasks": list(self.tasks), "seed": self.seed,
                "protocols": {n: p.to_dict() for n, p in self.protocols}, "threads": self.threads,
                **({"batch": self.batch} if self.batch > 1 else {}),
                "device": self.device, "benchmark_version": BENCHMARK_VERSION}  # fmt: skip

    @property
    def spec_hash(self) -> str:
        """What decides the cell's outcomes (its spec, not the study's name): a ledger record
        stands for a cell only if it was run to the same spec."""
        d = {k: v for k, v in self.to_dict().items() if k != "study"}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


@dataclasses.dataclass(frozen=True)
class Study:
    settings: Settings
    protocols: dict[str, Protocol]
    rows: tuple[Row, ...]
    path: str

    @property
    def name(self) -> str:
        return self.settings.name

    def cells(self) -> list[Cell]:
        """Every cell, row by row, then seed by seed, then task group: the order a local
        executor starts them in (the first seed of every row first, so a partial study already
        has one policy per cell)."""
        from stair_bench.harness.config import default_device, get_profile
        from stair_bench.harness.train import task_names

        out: list[Cell] = []
        s = self.settings
        device = s.device or default_device(s.profile)
        seeds_first = sorted({seed for r in self.rows for seed in (r.seeds or s.seeds)})
        per_row = []
        for row in self.rows:
            profile = f"{s.profile}-steps{row.steps}" if row.steps else s.profile
            prof = get_profile(profile)
            tasks = task_names(list(row.tasks or s.tasks) or None)
            groups = [(t,) for t in tasks] if prof.per_task else [tuple(tasks)]
            names = row.protocols or tuple(self.protocols)
            protocols = tuple((n, self.protocols[n]) for n in names)
            per_row.append((row, profile, groups, protocols))
        for seed in seeds_first:
            for row, profile, groups, protocols in per_row:
                if seed not in (row.seeds or s.seeds):
                    continue
                for g in groups:
                    out.append(Cell(self.name, row.name, row.policy, row.data, profile, g, seed, protocols,
                                    s.threads, device, s.batch))  # fmt: skip
        return out


def load_study(path: str | Path) -> Study:
    """A study file, every key checked; the rows' presets, data conditions, tasks and profile
    must exist (a typo fails here, before any cell runs)."""
    path = Path(path)
    where = str(path)
    if path.exists() and not path.is_dir() and not path.is_file():
        raise ConfigError(f"{path}: not a regular file (a pipe or a device); give a study file")
    try:
        doc = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file (the shipped ones are in studies/)") from None
    except IsADirectoryError:
        raise ConfigError(f"{path} is a folder; give a study file (studies/*.toml)") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    top = {k: v for k, v in doc.items() if k not in ("protocols", "rows")}
    settings = parse_table(Settings, top, where, "study")
    if not settings.seeds:
        raise ConfigError(f"{where}: seeds is empty; give the training seeds, e.g. seeds = [0, 1, 2]")
    raw_protocols = doc.get("protocols", {})
    if not isinstance(raw_protocols, dict) or not raw_protocols:
        raise ConfigError(f"{where}: give at least one protocol, e.g. [protocols.full] with trials = 50")
    protocols = {}
    for name, table in raw_protocols.items():
        if name not in PROTOCOL_NAMES:
            raise ConfigError(f"{where}: unknown protocol [protocols.{name}]; valid: {', '.join(PROTOCOL_NAMES)}")
        protocols[name] = parse_table(Protocol, table, where, f"protocols.{name}")
        if (name == "recovery") != bool(protocols[name].offsets):
            need = "needs offsets, e.g. [0, 1, 2, 3]" if name == "recovery" else "takes no offsets"
            raise ConfigError(f"{where}: [protocols.{name}] {need}")
    raw_rows = doc.get("rows", [])
    if not isinstance(raw_rows, list) or not raw_rows:
        raise ConfigError(f"{where}: give at least one [[rows]] table with policy and data")
    rows = tuple(parse_table(Row, r, where, f"rows {i}") for i, r in enumerate(raw_rows))
    study = Study(settings, protocols, rows, where)
    _check(study, where)
    return study


def _check(study: Study, where: str) -> None:
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import DATA_CONDITIONS
    from stair_bench.policy.registry import load_preset

    s = study.settings
    try:
        get_profile(s.profile)
        for i, row in enumerate(study.rows):
            load_preset(row.policy)
            if row.data not in DATA_CONDITIONS:
                raise ConfigError(f"rows {i}: data must be one of {list(DATA_CONDITIONS)}, got {row.data!r}")
            unknown = [p for p in row.protocols if p not in study.protocols]
            if unknown:
                raise ConfigError(f"rows {i}: protocols {unknown} are not among the study's {list(study.protocols)}")
        if s.device not in ("", "cpu", "cuda", "auto"):
            raise ConfigError(f"device must be cpu, cuda or auto, got {s.device!r}")
        cells = study.cells()
    except StairBenchError as e:
        raise ConfigError(f"{where}: {e}") from None
    ids = [c.id for c in cells]
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise ConfigError(f"{where}: cell {twice[0]} is planned twice (two rows with the same policy, data and steps)")
