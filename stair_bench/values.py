"""One validator per kind of value a user gives, shared by the command line and `gym.make`.

Each takes the raw value (a command-line string, or what a Python caller passed), returns it
converted, and raises ConfigError naming the value, what is valid and what was given: a NaN
number of seconds, a negative seed, a list of tasks that names one twice or an image size of
"big" fail in one line, never as a hang or a traceback from deep inside. `arg` wraps one as an
argparse `type` whose refusal the command prints as its one-line error.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from stair_bench.errors import ConfigError, StairBenchError

MAX_SEED = 2**32  # numpy's and torch's seeds


def _number(value: Any, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ConfigError(f"{what} must be a finite number, got {value!r}")
    return x


def positive(value: Any, what: str = "value") -> float:
    """A finite number above zero (a duration, a weight)."""
    x = _number(value, what)
    if x <= 0:
        raise ConfigError(f"{what} must be above 0, got {value!r}")
    return x


def count(value: Any, what: str = "count", minimum: int = 1, maximum: int | None = None) -> int:
    """A whole number of things, at least `minimum` (and at most `maximum`, where there is one)."""
    if isinstance(value, bool):
        raise ConfigError(f"{what} must be a whole number, got {value!r}")
    try:
        n = int(str(value).strip()) if isinstance(value, str) else int(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{what} must be a whole number, got {value!r}") from None
    if not isinstance(value, str) and n != value:  # 2.5 is not a count
        raise ConfigError(f"{what} must be a whole number, got {value!r}")
    if n < minimum:
        raise ConfigError(f"{what} must be at least {minimum}, got {value!r}")
    if maximum is not None and n > maximum:
        raise ConfigError(f"{what} must be at most {maximum:,}, got {value!r}")
    return n


def seed(value: Any, what: str = "seed") -> int:
    """A random seed: a whole number in [0, 2^32)."""
    n = count(value, what, minimum=0)
    if n >= MAX_SEED:
        raise ConfigError(f"{what} must be below 2^32, got {value!r}")
    return n


def image_size(value: Any, low: int = 8, high_w: int = 1280, high_h: int = 720) -> tuple[int, int]:
    """An image size: one side (a square) or (height, width), whole pixels within the
    offscreen framebuffer."""
    if isinstance(value, (str, bytes)) and not str(value).strip().isdigit():
        raise ConfigError(f"image size must be a number of pixels or (height, width), got {value!r}")
    if isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
        if len(value) != 2:
            raise ConfigError(f"image size must be one side or (height, width), got {value!r}")
        h, w = (count(v, "image size") for v in value)
    else:
        h = w = count(value, "image size")
    if h < low or w < low:
        raise ConfigError(f"image size must be at least {low}x{low} pixels, got {h}x{w}")
    if w > high_w or h > high_h:
        raise ConfigError(f"image size must be at most {high_h}x{high_w} pixels (height x width), got {h}x{w}")
    return h, w


def unique(values: Sequence[str], what: str) -> list[str]:
    """A list that names nothing twice (a task given twice would double its trials)."""
    seen: list[str] = []
    for v in values:
        if v in seen:
            raise ConfigError(f"{what} names {v!r} twice; give each once")
        seen.append(v)
    return seen


class BadValue(StairBenchError):
    """A command-line value a validator refused. Not a ValueError, so that argparse lets it
    through rather than printing its usage: the command reports it as its one-line error."""


def arg(check: Callable[..., Any], what: str, **kwargs: Any) -> Callable[[str], Any]:
    """`check` as an argparse `type`: what it refuses reaches the command as one line."""

    def parse(text: str) -> Any:
        try:
            return check(text, what, **kwargs)
        except ConfigError as e:
            raise BadValue(str(e)) from None

    parse.__name__ = what
    return parse


def one_line(text: str) -> str:
    """`text` with every character a terminal would not print as itself (a newline, a carriage
    return, an escape, a byte that was not UTF-8) written as its escape: an error message that
    quotes a user's value stays one line, and shows the value as it really is."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
