"""README.md and docs/: they speak of the project alone, and every command they show runs.

Each code-block line that starts with `stair-bench` is parsed by the real command-line
parser, so a renamed or removed flag fails here instead of going stale in the text. The help
of every subcommand shows its defaults, and lists tasks and policies from the registries.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from stair_bench import cli

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
#: a machine path: a slash-led path of two or more parts, not inside a URL or a relative path
ABSOLUTE = re.compile(r"(?<![\w.:/~$})\]-])/(?:[A-Za-z0-9_.-]+/)+[A-Za-z0-9_.-]*")


def code_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line inside a fenced or indented code block."""
    out, fenced = [], False
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced or line.startswith("    "):
            out.append((n, line.strip()))
    return out


def commands(text: str) -> list[tuple[int, list[str]]]:
    """The `stair-bench` commands shown in code blocks, as argv lists (comments dropped;
    a command chained after `&&` counts too)."""
    out = []
    for n, line in code_lines(text):
        for part in re.split(r"\s*&&\s*", line):
            part = part.split(" #", 1)[0].strip()
            part = re.sub(r"^(\$ |\.venv/bin/)", "", part)
            if part.startswith("stair-bench "):
                out.append((n, shlex.split(part)[1:]))
    return out


def parse(argv: list[str]) -> str | None:
    """None when the parser takes `argv`, else its one-line complaint."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            args, extra = cli.build_parser().parse_known_args(argv)
        except SystemExit as e:
            return err.getvalue().strip() or f"exit {e.code}"
    if extra and not (args.command == "video" and not any(e.startswith("-") for e in extra)):
        return f"unrecognized arguments: {' '.join(extra)}"
    return None


def test_the_pages_exist_and_the_readme_is_short():
    names = {p.relative_to(ROOT).as_posix() for p in PAGES}
    assert "README.md" in names and len(PAGES) >= 8, names
    assert len((ROOT / "README.md").read_text().splitlines()) <= 260


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_a_page_speaks_of_the_project_alone(page):
    text = page.read_text()
    for n, line in enumerate(text.splitlines(), 1):
        assert not re.search(r"\bsessions?\b", line, re.IGNORECASE), f"{page.name}:{n}: {line}"
        found = [m for m in ABSOLUTE.findall(line) if "://" not in line[: line.find(m)][-12:]]
        assert not found, f"{page.name}:{n}: a machine path {found[0]!r}: {line}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_command_shown_parses(page):
    bad = [f"{page.name}:{n}: stair-bench {' '.join(argv)}: {why}" for n, argv in commands(page.read_text())
           if (why := parse(argv))]  # fmt: skip
    assert not bad, "\n".join(bad)


def test_a_stale_flag_is_caught():
    text = "Run it:\n\n    stair-bench generate --style fluent --episode 3   # the flag is --episodes\n"
    ((n, argv),) = commands(text)
    assert n == 3 and "unrecognized arguments: --episode 3" in parse(argv)
    assert parse(["generate", "--style", "fluent", "--episodes", "3"]) is None


def leaves() -> list[tuple[str, argparse.ArgumentParser]]:
    out = []

    def walk(prefix: str, parser: argparse.ArgumentParser) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        out.append((prefix, parser))
        for sub in subs:
            for name, child in sub.choices.items():
                walk(f"{prefix} {name}".strip(), child)

    walk("", cli.build_parser())
    return out


def test_every_help_shows_its_defaults_and_the_registries():
    from stair_bench.paths import presets_dir
    from stair_bench.tasks import TASKS

    for name, parser in leaves():
        text = parser.format_help()
        for action in parser._actions:
            shown = action.default not in (None, False, argparse.SUPPRESS) and action.option_strings
            if shown and action.help != argparse.SUPPRESS:
                assert "default" in (action.help or "") or f"(default: {action.default})" in " ".join(text.split()), (
                    name,
                    action.option_strings,
                )
    top = " ".join(cli.build_parser().format_help().split())
    assert all(t in top for t in TASKS) and all(p.stem in top for p in presets_dir().glob("*.toml"))
