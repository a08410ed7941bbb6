"""Every option of every subcommand, given hostile values (property-based, with hypothesis).

A value the CLI refuses must cost the user one line, with no traceback; a value it accepts
must reach the command's work. The library calls that do the work (generate, train,
evaluate, report, ...) are replaced by a stand-in that stops there, so an example takes
milliseconds and writes nothing of size; what the command wrote before that point must
hold no half-written file. The values: NaN, infinities, negatives, zero, huge numbers,
empty and blank strings, duplicated lists, bytes that are not UTF-8 (as the OS passes
them: surrogate escapes), other scripts, option look-alikes and paths.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
from pathlib import Path
from unittest import mock

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stair_bench import cli


class Reached(Exception):
    """The command's values passed every check before its work began."""


#: (module, name) of the calls where a command's work begins
WORK = [
    ("stair_bench.demos.generate", "generate"),
    ("stair_bench.harness.train", "train_row"),
    ("stair_bench.harness.evaluate", "evaluate"),
    ("stair_bench.harness.report", "report"),
    ("stair_bench.harness.probe", "probe"),
    ("stair_bench.data.lerobot", "export_lerobot"),
    ("stair_bench.data.stats", "file_stats"),
    ("stair_bench.data.store", "repair"),
    ("stair_bench.bench", "run_bench"),
    ("stair_bench.bench", "bench_generation"),
    ("stair_bench.bench", "bench_policies"),
    ("stair_bench.speed", "side_by_side"),
    ("stair_bench.footprint", "footprint"),
    ("stair_bench.video", "scene_clip"),
    ("stair_bench.video", "demo_frames"),
    ("stair_bench.video", "state_frame"),
    ("stair_bench.study.runner", "plan"),
    ("stair_bench.study.runner", "run_study"),
    ("stair_bench.study.ledger", "merge"),
    ("stair_bench.study.report", "study_report"),
    ("stair_bench.env", "StairBenchEnv"),
]

NASTY = [
    "nan", "NaN", "inf", "-inf", "1e400", "-1", "0", "-0", "0.0", "1e-320", "99999999999999999999",
    "2147483648", "1.5", "0x10", "", " ", "\t", "a,a", "1,1", "0,0", ",", "stack_bowls,stack_bowls",
    "stack_bowls", "lift_block", "fluent", "deliberate", "bc", "state", "smoke-state", "\udcff\udcfe",
    "caf\u00e9", "\u4efb\u52a1", "\U0001f916", "-", "--", "--x", "/", ".", "..", "/dev/null", "nope.h5",
    "empty.h5", "x" * 300, "10,-4", "-4,10", "1,nan", "primary,primary", "a b",
]  # fmt: skip
VALUES = st.one_of(st.sampled_from(NASTY), st.integers(-(10**12), 10**12).map(str), st.text(max_size=6))
#: valid values for the options a subcommand requires, so that the drawn ones are what is tested
REQUIRED = {"--style": "fluent", "--policy": "bc", "--out": "out"}


def commands() -> list[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """(argv prefix, parser) of every leaf subcommand, nested ones (`study run`) included."""
    out = []

    def walk(prefix: tuple[str, ...], parser: argparse.ArgumentParser) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out.append((prefix, parser))
            return
        for name, sub in subs[0].choices.items():
            walk((*prefix, name), sub)

    walk((), cli.build_parser())
    return out


COMMANDS = commands()


@st.composite
def argvs(draw) -> list[str]:
    prefix, parser = draw(st.sampled_from(COMMANDS))
    argv = list(prefix)
    options = [a for a in parser._actions if a.option_strings and not isinstance(a, argparse._HelpAction)]
    for action in parser._actions:  # positionals: a file, or a drawn value; required options: a plain value
        if not action.option_strings:
            argv.append(draw(st.one_of(st.just("empty.h5"), VALUES)))
        elif action.required:
            argv += [action.option_strings[0], REQUIRED.get(action.option_strings[0], "x")]
    drawn = draw(st.lists(st.sampled_from(options), max_size=3, unique_by=id)) if options else []
    for action in drawn:
        flag = action.option_strings[-1]
        if action.nargs == 0:
            argv.append(flag)
            continue
        many = action.nargs in ("+", "*")
        argv += [flag, *draw(st.lists(VALUES, min_size=1, max_size=3 if many else 1))]
    return argv


def test_every_command_lists_its_options():
    names = {" ".join(p) for p, _ in COMMANDS}
    assert {"generate", "train", "eval", "run", "report", "bench", "study run", "study report", "repair"} <= names


@settings(max_examples=250, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(argv=argvs())
def test_a_hostile_value_is_one_line_or_reaches_the_work(argv, tmp_path_factory):
    root = tmp_path_factory.getbasetemp() / "fuzz"
    root.mkdir(exist_ok=True)
    (root / "empty.h5").touch()
    err, out = io.StringIO(), io.StringIO()
    before = set(root.rglob("*"))

    def stop(*args, **kwargs):
        raise Reached

    with contextlib.ExitStack() as stack:
        for module, name in WORK:
            stack.enter_context(mock.patch(f"{module}.{name}", stop))
        stack.enter_context(mock.patch.dict(os.environ, {"STAIR_BENCH_CACHE": str(root / "cache")}))
        stack.enter_context(contextlib.chdir(root))
        stack.enter_context(contextlib.redirect_stderr(err))
        stack.enter_context(contextlib.redirect_stdout(out))
        try:
            rc = cli.main(argv)
        except Reached:
            rc = None
        except SystemExit as e:  # argparse's own refusals
            rc = e.code
    text = err.getvalue()
    assert "Traceback" not in text, (argv, text)
    if rc not in (None, 0):
        errors = [line for line in text.splitlines() if "error:" in line]
        lines = [line for line in text.splitlines() if line.strip()]
        assert rc == 2 and len(errors) == 1 and lines[-1] == errors[0], (argv, text)
    new = set(root.rglob("*")) - before
    half = [p for p in new if p.name.endswith((".tmp", ".part")) or ".partial-" in p.name]
    assert not half, (argv, sorted(map(str, half)))
    for p in new:  # leave the next example the same folder
        if p.is_file() and p.name != "empty.h5":
            p.unlink()
    for p in sorted((p for p in new if p.is_dir()), key=lambda p: -len(p.parts)):
        with contextlib.suppress(OSError):
            Path(p).rmdir()
