"""What a number was measured on and with: the benchmark version, the code's commit, the package
builds, the CPU, the torch threads and the device.

A state-track run repeats bit for bit on one machine at a fixed thread count; another thread
count changes the reduction order of the matrix products, so the gradients differ from the
second step on and training gives another policy (docs/statistics.md). So the thread
count is part of a run's spec (one by default, on every path), and every record says which CPU
and which builds it came from: what a rerun must match.
"""

from __future__ import annotations

import contextlib
import functools
import platform
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from stair_bench.errors import ConfigError

#: What a number was measured on: the scenes, the start pose, the success tests and the
#: demonstrators. Stamped into data headers, run configs and ledger records; a record of another
#: version is read only as archived. Version 0: everything published before the study as code.
BENCHMARK_VERSION = 0

#: torch threads per training and per rollout process unless a run says otherwise
DEFAULT_THREADS = 1


def check_threads(threads: int) -> int:
    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= 1024:
        raise ConfigError(f"--threads must be a whole number from 1 to 1024, got {threads!r}")
    return threads


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """torch's intra-op threads set to `threads` inside the block, restored after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(check_threads(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


@functools.cache
def commit() -> dict[str, Any]:
    """The git commit of the code that runs (and whether its tracked files differ from it), or
    "unknown" outside a checkout (an installed wheel)."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}
    return {"commit": head, "dirty": bool(dirty)}


def versions() -> dict[str, str]:
    """The builds that decide a number: torch's (with its CUDA or CPU tag), mujoco, numpy, python."""
    import mujoco
    import numpy
    import torch

    from stair_bench import __version__

    return {
        "stair_bench": __version__,
        "torch": torch.__version__,
        "torch_cuda": str(torch.version.cuda),
        "mujoco": mujoco.__version__,
        "numpy": numpy.__version__,
        "python": platform.python_version(),
    }


def machine(device: str = "cpu") -> dict[str, Any]:
    """Where a number was measured: CPU model, cores, OS and architecture, and the GPU's name
    when the device is one."""
    import os

    out: dict[str, Any] = {"cpu": cpu_model(), "cores": os.cpu_count(), "system": platform.system(),
                           "arch": platform.machine(), "device": device}  # fmt: skip
    if device.startswith("cuda"):
        import torch

        out["gpu"] = torch.cuda.get_device_name(0)
    return out
