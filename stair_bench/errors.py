"""One root exception for the package, so callers (and the CLI) can catch everything we raise.

Every message names the bad value and says how to fix it; the CLI prints the message on one
line and exits non-zero instead of showing a traceback.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class StairBenchError(Exception):
    """Root of every error stair-bench raises on purpose."""


class ModelNotFoundError(StairBenchError):
    """The PiPER model is neither under MENAGERIE_ROOT nor downloadable."""


class UnknownNameError(StairBenchError, LookupError):
    """A task, camera, policy or style name that does not exist."""

    def __init__(self, kind: str, name: str, valid: Iterable[str]) -> None:
        valid = sorted(valid)
        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        plural = kind[:-1] + "ies" if kind.endswith("y") else kind + "s"
        super().__init__(f"Unknown {kind} {name!r}.{hint} Valid {plural}: {', '.join(valid)}.")
        self.kind = kind
        self.name = name
        self.valid = valid

    def __reduce__(self):  # rebuilt from its arguments when a worker process sends it back
        return (self.__class__, (self.kind, self.name, self.valid))


class ShapeError(StairBenchError, ValueError):
    """An array (action, observation, batch) with the wrong shape."""


class ConfigError(StairBenchError, ValueError):
    """An invalid combination of settings."""


class DisplayError(StairBenchError):
    """An interactive viewer was asked for where there is no display."""
