"""The `stair-bench` command. Errors from the library become one line and exit status 2."""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from stair_bench import values
from stair_bench.demos.styles import STYLES
from stair_bench.errors import ConfigError, StairBenchError
from stair_bench.provenance import DEFAULT_THREADS
from stair_bench.values import arg

#: the most evaluation trials per task one command takes (seeds 10^9 + k; 50 is the norm)
MAX_TRIALS = 100_000
#: what stair-bench keeps in its cache folder (`paths.cache_dir`): all that `cache --clear` removes
CACHES = ("render_meshes", "handovers", "study_costs.json")
#: errno values that mean the disk (or the user's quota, or the file-size limit) is full
FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def _task_rows() -> list[dict[str, object]]:
    from stair_bench.tasks import TASKS

    return [
        {
            "name": t.name,
            "env_id": t.env_id(),
            "level": t.level,
            "arms": len(t.arms),
            "arm_sides": list(t.arms),
            "instruction": t.instruction,
            "max_episode_steps": t.max_episode_steps,
            "timestep_s": t.timestep(),
            "tolerances": dict(t.tolerances),
            "states": ["start", *t.constructed_states],  # what `video --state` draws
        }
        for t in TASKS.values()
    ]


def cmd_tasks(args: argparse.Namespace) -> None:
    if args.figure:
        from stair_bench.video import tasks_figure

        if Path(args.figure).suffix.lower() not in (".png", ".jpg", ".pdf", ".svg"):
            raise ConfigError(f"--figure {args.figure}: give a .png, .jpg, .pdf or .svg file to write")
        print(f"wrote {tasks_figure(args.figure)}")
        return
    rows = _task_rows()
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'name':16s} {'env id':28s} {'level':10s} {'arms':4s}  instruction / tolerances")
    for r in rows:
        tol = ", ".join(f"{k}={v:g}" for k, v in r["tolerances"].items())
        print(f"{r['name']:16s} {r['env_id']:28s} {r['level']:10s} {r['arms']:<4d}  {r['instruction']}")
        if tol:
            print(f"{'':62s}  {tol}")


def cmd_video(args: argparse.Namespace) -> None:
    from stair_bench.video import demo_frames, scene_clip, state_frame, write_image, write_video

    if not 1 <= len(args.paths) <= 2:
        raise ConfigError("video takes [FILE] OUT: a demo file and an output .mp4, or just OUT with --task")
    args.file, args.out = (None, *args.paths) if len(args.paths) == 1 else args.paths
    if Path(args.out).is_dir():  # checked before anything is rendered
        raise ConfigError(f"{args.out} is a folder; give the file to write, e.g. {Path(args.out) / 'clip.mp4'}")
    if args.file is not None:
        if args.task is not None or args.state is not None:
            raise ConfigError("give either a demo FILE (with --demo) or --task, not both")
        frames = demo_frames(args.file, args.demo)
        path = write_video(args.out, frames)
        print(f"wrote {path} ({len(frames)} frames of demo {args.demo}; top strip: grey transport, orange alignment)")
        return
    if args.task is None:
        raise ConfigError("say what to film: a demo file (`video FILE --demo i OUT.mp4`) or `--task T`")
    if args.state is not None:
        path = write_image(args.out, state_frame(args.task, args.seed, args.state, size=(args.height, args.width)))
        print(f"wrote {path} (primary camera, {args.task} seed {args.seed}, state {args.state!r})")
        return
    frames = scene_clip(args.task, args.seed, seconds=args.seconds, size=(args.height, args.width))
    path = write_video(args.out, frames)
    print(f"wrote {path} ({len(frames)} frames)")


def _tasks_arg(name: str) -> list[str]:
    from stair_bench.tasks import paper_tasks
    from stair_bench.tasks.registry import planned_task

    return [t.name for t in paper_tasks()] if name == "all" else [planned_task(name).name]


def cmd_generate(args: argparse.Namespace) -> None:
    from stair_bench.demos.generate import generate
    from stair_bench.demos.styles import get_style
    from stair_bench.robot import load_piper_spec

    get_style(args.style)
    tasks = _tasks_arg(args.task)
    load_piper_spec()  # a missing robot model fails here, before any folder or progress bar
    for task in tasks:
        path = generate(
            task,
            args.style,
            args.episodes,
            seed=args.seed,
            out=args.out,
            workers=args.workers,
            image_size=args.image_size,
            images=not args.no_images,
            **(
                {"cameras": tuple(values.unique([c.strip() for c in args.cameras.split(",")], "--cameras"))}
                if args.cameras
                else {}
            ),
        )
        print(f"wrote {path}")


def cmd_export(args: argparse.Namespace) -> None:
    from stair_bench.data.lerobot import export_lerobot

    files: list[Path] = []
    for item in map(Path, args.inputs):
        if item.is_dir():
            found = sorted(f for f in item.rglob("*.h5") if ".parts" not in f.parts and not f.name.startswith("."))
            if not found:
                raise ConfigError(f"{item}: no demo files (*.h5) below it; write some with `stair-bench generate`")
            files += found
        elif item.exists():
            files.append(item)
        else:
            raise ConfigError(f"{item}: no such file or folder")
    seen: dict[Path, Path] = {}
    for path in files:  # the same demo file twice would export every demo in it twice
        first = seen.setdefault(path.resolve(), path)
        if first is not path:
            raise ConfigError(f"{path} is given twice (also as {first}); give each demo file or folder once")
    import zlib

    from stair_bench.data.reader import DemoFile

    where: dict[tuple, str] = {}
    for path in files:  # every input opens and passes its checksums before the output folder exists
        with DemoFile(path) as f:
            for i in range(len(f)):
                actions = f.demo(i, images=False)["actions"]
                # a demo is the same demo wherever it is: a copy, a hard link, an overlapping rerun
                key = (f.task, f.style, f.info(i)["seed"], zlib.crc32(actions.tobytes()))
                first = where.setdefault(key, f"{path} demo {i}")
                if first != f"{path} demo {i}":
                    raise ConfigError(
                        f"{path} demo {i} is the same demonstration as {first} ({f.task}, {f.style}, seed "
                        f"{key[2]}); give each demo once (a copy or a link of a file exports it twice)"
                    )
    for path in export_lerobot(files, args.out, args.fps, progress=not args.quiet):
        print(f"wrote {path}")


def cmd_repair(args: argparse.Namespace) -> None:
    from stair_bench.data.reader import open_demo_file
    from stair_bench.data.store import repair
    from stair_bench.locks import exclusive

    open_demo_file(args.file).close()  # a file that is there and is a demo file, before any lock is made
    with exclusive(args.file, "stair-bench repair"):
        kept, dropped = repair(args.file)
    for line in dropped:
        print(f"dropped {line}")
    print(f"{args.file}: {kept} intact demos, one self-contained file" + ("" if dropped else "; nothing dropped"))


def cmd_cache(args: argparse.Namespace) -> None:
    import shutil

    from stair_bench.paths import cache_dir

    root = cache_dir()
    for name in CACHES:  # only what stair-bench writes: the folder may hold other things
        entry = root / name
        if not entry.exists():
            continue
        files = [f for f in entry.rglob("*") if f.is_file()] if entry.is_dir() else [entry]
        print(f"{name:18s} {sum(f.stat().st_size for f in files) / 1e6:8.1f} MB")
        if args.clear and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)
        elif args.clear:
            entry.unlink(missing_ok=True)
    print(f"{'cleared' if args.clear else 'cache'}: {root} (rebuilt on next use; STAIR_BENCH_CACHE moves it)")


def cmd_stats(args: argparse.Namespace) -> None:
    from stair_bench.data.stats import file_stats, format_stats, plot_stats, public

    resample = None
    if args.resample is not None:
        parts = args.resample.split(",")
        if len(parts) != 2:
            raise ConfigError(
                f"--resample takes 'r,lambda': a radius in frames and a weight (e.g. 10,4), got {args.resample!r}"
            )
        resample = (
            values.count(parts[0], "--resample's radius", minimum=0),
            values.positive(parts[1], "--resample's weight"),
        )
    rows = [file_stats(path, resample) for path in args.files]
    if args.plot:
        from stair_bench.env import capture_range

        plot_stats(rows, args.plot, {r["task"]: capture_range(r["task"]) for r in rows})
    if args.json:
        print(json.dumps([public(r) for r in rows], indent=2))
    else:
        print(format_stats(rows))
    if args.plot:
        print(f"wrote {args.plot}", file=sys.stderr if args.json else sys.stdout)


def cmd_train(args: argparse.Namespace) -> None:
    from stair_bench.harness.train import train_row

    out, data_dir = _folders(args)
    for run in train_row(args.policy, args.data, args.tasks, args.profile, out, data_dir, args.device, args.seed,
                         threads=args.threads):  # fmt: skip
        print(f"trained {run}")


def cmd_eval(args: argparse.Namespace) -> None:
    from stair_bench.harness.evaluate import evaluate, format_table

    try:
        offsets = tuple(float(x) if "." in x else int(x) for x in args.offsets.split(","))
    except ValueError:
        raise ConfigError(f"--offsets must be comma-separated numbers, got {args.offsets!r}") from None
    if args.checkpoint.startswith("scripted-"):
        from stair_bench.harness.recovery import evaluate_scripted
        from stair_bench.harness.train import task_names

        style = args.checkpoint.removeprefix("scripted-")
        if style not in STYLES or args.protocol != "recovery":
            raise ConfigError(
                f"scripted reference rows are scripted-<style> ({', '.join(STYLES)}), with --protocol recovery"
            )
        trials = 20 if args.trials is None else args.trials
        path = evaluate_scripted(style, task_names(args.tasks), trials, offsets, args.out, args.workers)
    else:
        if args.tasks:
            raise ConfigError("--tasks is for the scripted-<style> rows; a trained run is evaluated on the tasks "
                              "it was trained on (its config.json)")  # fmt: skip
        path = evaluate(args.checkpoint, args.trials, args.device, args.video, workers=args.workers,
                        execution=args.execution, protocol=args.protocol, offsets=offsets,
                        threads=args.threads, batch=args.batch)  # fmt: skip
    print(format_table(json.loads(path.read_text())))
    print(f"wrote {path}")


def cmd_run(args: argparse.Namespace) -> None:
    from stair_bench.harness.data import default_workers
    from stair_bench.harness.evaluate import evaluate, format_table
    from stair_bench.harness.probe import format_probe, probe
    from stair_bench.harness.train import train_row

    out, data_dir = _folders(args)
    runs = train_row(args.policy, args.data, args.tasks, args.profile, out, data_dir, args.device, args.seed,
                     threads=args.threads)  # fmt: skip
    for run in runs:  # one per task with a per-task profile
        # one rollout per core (each with --threads torch threads); the trials do not depend on how many
        path = evaluate(run, None, args.device, workers=1 if args.profile.startswith("smoke") else default_workers(),
                        threads=args.threads)  # fmt: skip
        print(format_table(json.loads(path.read_text())))
        print(f"wrote {path}")
        # what the row's model does with its inputs (STAIR: its condition), beside its success (report)
        print(format_probe(probe(run, save=True)))
        print(f"wrote {run / 'probe.json'}")


def cmd_report(args: argparse.Namespace) -> None:
    from stair_bench.harness.report import report

    given = list(args.with_rows or ())
    ledgers = [p for p in given if p.endswith(".jsonl")]
    cells = None
    if ledgers:  # a study ledger's rows beside the runs' (archived ones under v0-<profile>, apart)
        from stair_bench.study.report import load, pooled_cells

        cells = pooled_cells(load(ledgers))
    rows = tuple(p for p in given if not p.endswith(".jsonl"))
    path = report(args.runs, args.out, data_dir=args.data_dir, published=rows, given=cells)
    if args.claims:
        from stair_bench.harness.claims import format_claims

        print("\n".join(format_claims(json.loads((path.parent / "report.json").read_text())["claims"])))
    print(f"wrote {path}")


def cmd_probe(args: argparse.Namespace) -> None:
    from stair_bench.harness.probe import format_probe, probe

    result = probe(args.run, args.frames, args.data_dir, args.demos, save=args.save)
    print(json.dumps(result, indent=2) if args.json else format_probe(result))


def _train_args(p: argparse.ArgumentParser) -> None:
    from stair_bench.paths import presets_dir

    presets = ", ".join(sorted(f.stem for f in presets_dir().glob("*.toml")))
    p.add_argument("--policy", required=True, help=f"a preset in policies/ ({presets}) or a .toml path")
    p.add_argument("--data", default="fluent", help=f"the demonstrations' style: {', '.join(STYLES)}")
    p.add_argument("--tasks", nargs="+", help=f"some of {_paper_names()} (default: all six)")
    p.add_argument("--profile", default="smoke", help="smoke, smoke-state, cpu, state or paper")
    p.add_argument("--out", help="runs folder (default: runs)")
    p.add_argument("--data-dir", help="demo files go to DATA_DIR/<profile>/ (default: data, or OUT/data with --out)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument(
        "--seed", type=arg(values.seed, "--seed"), default=0, help="the run's seed (weights, sampling, noise)"
    )
    p.add_argument("--threads", type=arg(values.count, "--threads"), default=DEFAULT_THREADS,
                   help="torch threads for training and for each rollout (part of the run: another count "
                   "trains another policy)")  # fmt: skip


def _folders(args: argparse.Namespace) -> tuple[str, str]:
    """(runs folder, data folder): demos go beside the runs when --out names another place."""
    out = args.out or "runs"
    return out, args.data_dir or ("data" if out == "runs" else str(Path(out) / "data"))


def cmd_view(args: argparse.Namespace) -> None:
    from stair_bench.env import StairBenchEnv, has_display
    from stair_bench.errors import DisplayError

    if not has_display():
        raise DisplayError(
            "no display found (DISPLAY is unset): `stair-bench view` needs a desktop session; "
            "use `stair-bench video --task T OUT.mp4` to record a clip instead."
        )
    import mujoco.viewer

    env = StairBenchEnv(args.task, obs_mode="state")
    env.reset(seed=args.seed)
    mujoco.viewer.launch(env.model, env.data)


def cmd_bench(args: argparse.Namespace) -> None:
    from stair_bench.bench import format_bench, run_bench

    if args.cameras:
        from stair_bench.footprint import footprint, format_footprints, summarize
        from stair_bench.tasks import get_task, paper_tasks

        tasks = [t.name for t in paper_tasks()] if args.task == "lift_block" else [get_task(args.task).name]
        summaries = [summarize(t, footprint(t, range(args.seeds), args.image_size)) for t in tasks]
        print(json.dumps(summaries, indent=2) if args.json else format_footprints(summaries, args.image_size))
        return
    if args.generation:
        from stair_bench.bench import bench_generation

        task = "stack_bowls" if args.task == "lift_block" else args.task
        results = bench_generation(task=task, image_size=args.image_size, episodes=args.episodes, workers=args.workers)
    elif args.against:
        from stair_bench.speed import format_side_by_side, side_by_side
        from stair_bench.tasks import paper_tasks

        if not (args.policies or args.env):
            raise ConfigError("--against measures --policies P,P or --env (or both): give one")
        task = "coin_into_safe" if args.task == "lift_block" else args.task
        policies = tuple(args.policies.split(",")) if args.policies else ()
        env_tasks = (*(t.name for t in paper_tasks()), "lift_block") if args.env else ()
        results = side_by_side(
            args.against, policies, args.profile, task, args.repeats, batch=args.batch, env_tasks=env_tasks
        )
        print(json.dumps(results, indent=2) if args.json else format_side_by_side(results))
        return
    elif args.policies:
        from stair_bench.bench import bench_policies

        task = "stack_bowls" if args.task == "lift_block" else args.task
        results = bench_policies(tuple(args.policies.split(",")), args.profile, task)
    else:
        results = run_bench(
            task=args.task, image_size=args.image_size, seconds=args.seconds, render_quality=args.quality
        )
    print(json.dumps(results, indent=2) if args.json else format_bench(results))


def cmd_study(args: argparse.Namespace) -> None:
    from stair_bench.study.spec import load_study

    if args.study_command == "run":
        from stair_bench.study import ledger
        from stair_bench.study.runner import format_plan, plan, run_study

        study = load_study(args.file)
        out = Path(args.out)
        path = Path(args.ledger) if args.ledger else out / "ledger.jsonl"
        if args.dry_run:
            from stair_bench.study.costs import estimate
            from stair_bench.study.executors import EXECUTORS

            if args.executor not in EXECUTORS or not 1 <= args.workers <= 4096:
                raise ConfigError(f"--executor must be one of {list(EXECUTORS)} and --workers from 1 to 4096")

            todo, have = plan(study, path, args.only)
            records = ledger.read(path) if path.exists() else []
            costs, source = estimate(todo, records)
            print(format_plan(study, todo, have, costs, source))
            return
        res = run_study(study, out, args.executor, args.workers, args.address, args.only, path,
                        progress=not args.quiet)  # fmt: skip
        print(f"study {study.name}: {res['run']} cells run, {res['skipped']} already in {res['ledger']}")
        if res["failed"]:
            raise ConfigError(f"{len(res['failed'])} cells failed (the others are in the ledger): {res['failed'][0]}")
    elif args.study_command == "merge":
        from stair_bench.study.ledger import merge

        n, dropped = merge(args.ledgers, args.out)
        print(f"wrote {args.out} ({n} records; {dropped} duplicates dropped)")
    elif args.study_command == "report":
        from stair_bench.study.report import check_publish, publish, study_report

        if args.publish:
            check_publish(args.ledgers)  # before anything is written
        path, _ = study_report(args.ledgers, args.out)
        print(f"wrote {path}")
        if args.publish:
            print(f"published {publish(args.ledgers)} and the README's results")


class _Help(argparse.HelpFormatter):
    """Help that shows an option's default where it has one and its text does not say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = action.default is not None and action.default is not False and action.default != argparse.SUPPRESS
        if shown and "default" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


def _paper_names() -> str:
    """The paper tasks, from the registry (what `generate`, `train` and `run` take)."""
    from stair_bench.tasks import paper_tasks

    return ", ".join(t.name for t in paper_tasks())


def _all_names() -> str:
    from stair_bench.tasks import TASKS

    return ", ".join(TASKS)


class _Parser(argparse.ArgumentParser):
    """A usage mistake is one line, as every other error is, and says where the usage is
    (argparse would print the whole usage block first). No abbreviated flags: `--episode`
    for `--episodes` would keep working after a rename, so scripts and docs would go stale."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {values.one_line(message)} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    from stair_bench.paths import presets_dir

    presets = ", ".join(sorted(f.stem for f in presets_dir().glob("*.toml")))
    epilog = (f"paper tasks: {_paper_names()} (all tasks: {_all_names()}). policies (presets in policies/): "
              f"{presets}. demonstration styles: {', '.join(STYLES)}. `stair-bench COMMAND --help`: "
              "each command's options and defaults.")  # fmt: skip
    parser = _Parser(prog="stair-bench", description=__doc__, epilog=epilog)
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser = sub.add_parser
    sub.add_parser = lambda *a, **k: add_parser(*a, formatter_class=_Help, **k)  # type: ignore[method-assign]

    p = sub.add_parser("tasks", help="list the registered tasks")
    p.add_argument("--json", action="store_true", help="print a JSON list of objects")
    p.add_argument("--figure", metavar="OUT.png", help="draw the six paper tasks at their start and solved instead")
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser("generate", help="write scripted demonstrations to DIR/<task>/<style>.h5")
    p.add_argument("--task", default="all", help=f"one of {_paper_names()}, or 'all' (the six)")
    p.add_argument("--style", required=True, help=", ".join(STYLES))
    p.add_argument("--episodes", type=arg(values.count, "--episodes"), default=10, help="successful demos per task")
    p.add_argument("--seed", type=arg(values.seed, "--seed"), default=0, help="demo i first tries env seed SEED + i")
    p.add_argument("--out", default="data", help="output folder DIR")
    p.add_argument(
        "--workers", type=arg(values.count, "--workers"), default=1, help="processes (the result does not depend on it)"
    )
    p.add_argument(
        "--image-size",
        type=arg(values.count, "--image-size", minimum=16),
        default=128,
        help="rendered image side in pixels",
    )
    p.add_argument("--no-images", action="store_true", help="record states only (fast)")
    p.add_argument("--cameras", help="comma-separated cameras to record (default: all; e.g. primary)")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("train", help="train one multi-task policy on a data condition")
    _train_args(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="closed-loop rollouts of a trained run; writes results.json")
    p.add_argument(
        "checkpoint",
        help="a run folder (or its checkpoint.pt), or scripted-fluent / scripted-deliberate: "
        "the demonstrator as a recovery reference row",
    )
    p.add_argument(
        "--trials",
        type=arg(values.count, "--trials", maximum=MAX_TRIALS),
        help="per task (default: the profile's)",
    )
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--video", action="store_true", help="also write an mp4 per trial")
    p.add_argument("--workers", type=arg(values.count, "--workers"), default=1, help="processes sharing the trials")
    p.add_argument("--threads", type=arg(values.count, "--threads"), default=DEFAULT_THREADS,
                   help="torch threads per rollout process (the trials depend on it)")  # fmt: skip
    p.add_argument("--batch", type=arg(values.count, "--batch"), default=1,
                   help="envs each process steps side by side, one policy call for all (a trial is the same up "
                   "to float rounding)")  # fmt: skip
    p.add_argument(
        "--execution",
        default="receding",
        help="receding (execute half of each chunk, replan) or ensemble (ACT-style temporal ensembling)",
    )
    p.add_argument("--protocol", default="full", help="full (whole episodes) or recovery (perturbed hand-overs)")
    p.add_argument("--offsets", default="0,1,2,3", help="recovery: offsets in capture ranges")
    p.add_argument("--tasks", nargs="+", help=f"with scripted-*: some of {_paper_names()} (default: all six)")
    p.add_argument("--out", default="runs", help="with scripted-*: where its reference row goes")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("run", help="generate the data if missing, train, evaluate, print the table")
    _train_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="the paper's tables and figures from every results.json under RUNS")
    p.add_argument("runs", metavar="RUNS", help="a folder of evaluated runs")
    p.add_argument("--out", help="where report.md and the figures go (default RUNS/report)")
    p.add_argument("--data-dir", help="where runs without recorded data files trained (`train --data-dir`)")
    p.add_argument("--claims", action="store_true", help="also print the table of the paper's claims and verdicts")
    p.add_argument("--with", dest="with_rows", action="append", metavar="FILE",
                   help="published rows (a report's rows.json, or a study ledger such as "
                   "assets/results/ledgers/v0-archive.jsonl) for the cells RUNS lacks; repeatable")  # fmt: skip
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("probe", help="open-loop checks of a trained run: chunk error; STAIR's use of its condition")
    p.add_argument("run", metavar="RUN", help="a trained run folder")
    p.add_argument(
        "--frames",
        type=arg(values.count, "--frames"),
        default=48,
        help="frames per task, half from the alignment phase",
    )
    p.add_argument("--data-dir", help="where the run's demos are, if not where it recorded them")
    p.add_argument("--demos", metavar="DIR", help="held-out demos instead (DIR/<task>/<data>.h5, from `generate`)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--save", action="store_true", help="also write RUN/probe.json (read by `report`)")
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser("export", help="demo files as LeRobotDataset v3 folders, one per style")
    p.add_argument("inputs", nargs="+", metavar="FILE_OR_DIR", help="demo files, or folders searched for *.h5")
    p.add_argument("--format", choices=["lerobot"], default="lerobot", help="the dataset format")
    p.add_argument("--out", required=True, help="the datasets go to OUT/<style>/")
    p.add_argument("--fps", type=int, help="must be the recording rate (30 Hz); the default")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("repair", help="rewrite a damaged demo file as one file of its intact demos")
    p.add_argument("file", metavar="FILE", help="a demo file (DIR/<task>/<style>.h5) an interrupted writer left")
    p.set_defaults(func=cmd_repair)

    p = sub.add_parser("cache", help="list this machine's caches (render meshes, hand-over states)")
    p.add_argument("--clear", action="store_true", help="remove them; each is rebuilt when next needed")
    p.set_defaults(func=cmd_cache)

    p = sub.add_parser("stats", help="episodes, success, phase frames, alpha and spread of demo files")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--plot", metavar="OUT.png", help="Fig. 4-style figure of the alignment states")
    p.add_argument(
        "--resample",
        metavar="r,lambda",
        help="also the effective alignment count after paper Eq. 2's up-weighting (radius in frames, weight)",
    )
    p.set_defaults(func=cmd_stats)

    p = sub.add_parser("video", help="a recorded demo (FILE --demo i) or a short clip of a task scene")
    p.add_argument("paths", nargs="*", metavar="[FILE] OUT", help="a demo file written by `generate`, and the output")
    p.add_argument("--demo", type=arg(values.count, "--demo", minimum=0), default=0, help="which demo of FILE")
    p.add_argument("--task", help=f"instead of FILE, a scene of one of {_all_names()}")
    p.add_argument("--seed", type=arg(values.seed, "--seed"), default=0, help="with --task: the scene's seed")
    p.add_argument("--seconds", type=arg(values.positive, "--seconds"), default=3.0, help="with --task: clip length")
    p.add_argument("--height", type=arg(values.count, "--height", minimum=8), default=360, help="frame height [px]")
    p.add_argument("--width", type=arg(values.count, "--width", minimum=8), default=640, help="frame width [px]")
    p.add_argument(
        "--state",
        help="write one primary-camera frame (.png) of the start state ('start'), the solved state "
        "('solved') or a near miss instead of a clip (each task's: `stair-bench tasks --json`, 'states')",
    )
    p.set_defaults(func=cmd_video)

    p = sub.add_parser("view", help="open a task scene in MuJoCo's interactive viewer")
    p.add_argument("--task", required=True, help=f"one of {_all_names()}")
    p.add_argument("--seed", type=arg(values.seed, "--seed"), default=0, help="the scene's seed")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("study", help="run a study file's cells into a ledger, merge ledgers, report from them")
    study = p.add_subparsers(dest="study_command", required=True)
    add_study = study.add_parser
    study.add_parser = lambda *a, **k: add_study(*a, formatter_class=_Help, **k)  # type: ignore[method-assign]
    q = study.add_parser("run", help="train and evaluate every cell (row x task group x training seed) not in the "
                         "ledger")  # fmt: skip
    q.add_argument("file", metavar="FILE", help="a study file (studies/paper.toml, ablations.toml, smoke.toml)")
    q.add_argument("--out", required=True, help="runs, demos and the ledger go here")
    q.add_argument("--ledger", help="the ledger to resume and append to (default: OUT/ledger.jsonl)")
    q.add_argument("--executor", default="local", help="local (processes here) or ray (pip install -e '.[ray]')")
    q.add_argument("--address", help="with --executor ray: the cluster (ray.init(address=...)); default: a local one")
    q.add_argument(
        "--workers",
        type=arg(values.count, "--workers"),
        default=1,
        help="cells at once (each runs the study's threads)",
    )
    q.add_argument("--only", metavar="PATTERN", help="only cells whose id matches this glob or contains it")
    q.add_argument("--dry-run", action="store_true", help="print the cells and their estimated cost; run nothing")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q = study.add_parser("merge", help="join ledgers from several machines; two different records of a cell "
                         "are refused")  # fmt: skip
    q.add_argument("ledgers", nargs="+", metavar="LEDGER")
    q.add_argument("--out", required=True, help="the merged ledger to write")
    q = study.add_parser("report", help="tables, figures and claims from ledgers alone")
    q.add_argument("ledgers", nargs="+", metavar="LEDGER")
    q.add_argument("--out", required=True, help="where report.md, study.json and the figures go")
    q.add_argument("--publish", action="store_true",
                   help="also rewrite assets/results/ (ledgers, report, figures) and the README's results")  # fmt: skip
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("bench", help="measure stepping, rendering and IK speed on this machine")
    p.add_argument("--task", default="lift_block", help=f"one of {_all_names()}")
    p.add_argument(
        "--image-size", type=arg(values.count, "--image-size", minimum=8), default=128, help="rendered image side [px]"
    )
    p.add_argument("--seconds", type=arg(values.positive, "--seconds"), default=2.0, help="measuring time per figure")
    p.add_argument("--quality", choices=("fast", "full"), default="fast", help="render meshes to measure")
    p.add_argument("--generation", action="store_true", help="measure demo generation (a paper task) instead")
    p.add_argument(
        "--workers",
        type=arg(values.count, "--workers"),
        default=2,
        help="with --generation: processes to compare with one",
    )
    p.add_argument(
        "--episodes", type=arg(values.count, "--episodes"), default=8, help="with --generation: demos per measurement"
    )
    p.add_argument(
        "--policies",
        metavar="P,P",
        help="measure training samples/s, inference ms per chunk and rollout steps/s of these presets instead",
    )
    p.add_argument("--profile", default="cpu", help="with --policies: the model size and batch to measure")
    p.add_argument(
        "--cameras",
        action="store_true",
        help="the cameras' pixel footprints of every paper task (or --task) at reset and at the hand-over, "
        "at --image-size (give 64 for the cpu profile's), over --seeds",
    )
    p.add_argument("--seeds", type=arg(values.count, "--seeds"), default=20, help="with --cameras: seeds per task")
    p.add_argument(
        "--against",
        metavar="TREE",
        help="with --policies and/or --env: also measure another checkout of this project (e.g. a `git "
        "worktree` of an older commit), alternating, and print both with their ratio",
    )
    p.add_argument(
        "--repeats",
        type=arg(values.count, "--repeats"),
        default=3,
        help="with --against: measurements per side (the median)",
    )
    p.add_argument(
        "--batch",
        type=arg(values.count, "--batch"),
        default=8,
        help="with --against: envs this tree's rollouts step together",
    )
    p.add_argument(
        "--env",
        action="store_true",
        help="with --against: also env.step's overhead ratio (against raw mj_step) on every task, side by side",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_bench)
    _show_defaults(parser)
    return parser


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Give every option with a default a help text, however short, so that `_Help` prints
    its default (argparse prints nothing at all for an option without help)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _show_defaults(child)
        elif action.help is None and action.option_strings:
            action.help = action.dest.replace("_", " ")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)  # a value a validator refuses raises here (`values.arg`)
        # `video FILE --demo i OUT.mp4`: argparse stops taking positionals at the first option.
        if args.command == "video" and extra and not any(e.startswith("-") for e in extra):
            args.paths += extra
        elif extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.func(args)
    except StairBenchError as e:
        print(f"stair-bench: error: {values.one_line(str(e))}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `stair-bench tasks --json | head`: the reader has what it wanted
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush is silent too
        return 0
    except OSError as e:
        if e.errno in FULL:  # what was finished is kept (every writer writes by rename)
            where = f" writing {values.one_line(str(e.filename))}" if e.filename else ""
            print(f"stair-bench: error: {os.strerror(e.errno)}{where}; free some space (or give another --out, "
                  "or STAIR_BENCH_CACHE), then run the same command again: finished work is kept",
                  file=sys.stderr)  # fmt: skip
            return 2
        if e.filename is None:  # not about a path the user gave: a real fault, keep its traceback
            raise
        what = e.strerror or type(e).__name__
        where = values.one_line(str(e.filename))
        print(f"stair-bench: error: {where}: {what}; check the path you gave (--out, a file or folder "
              "argument): it must be a folder or file this user can create and write", file=sys.stderr)  # fmt: skip
        return 2
    except KeyboardInterrupt:
        print("stair-bench: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
