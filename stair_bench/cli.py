"""The `stair-bench` command. Errors from the library become one line and exit status 2."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from stair_bench.errors import StairBenchError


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
        }
        for t in TASKS.values()
    ]


def cmd_tasks(args: argparse.Namespace) -> None:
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
    from stair_bench.video import scene_clip, state_frame, write_image, write_video

    if args.state is not None:
        path = write_image(args.out, state_frame(args.task, args.seed, args.state, size=(args.height, args.width)))
        print(f"wrote {path} (primary camera, {args.task} seed {args.seed}, state {args.state!r})")
        return
    frames = scene_clip(args.task, args.seed, seconds=args.seconds, size=(args.height, args.width))
    path = write_video(args.out, frames)
    print(f"wrote {path} ({len(frames)} frames)")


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

    results = run_bench(task=args.task, image_size=args.image_size, seconds=args.seconds, render_quality=args.quality)
    print(json.dumps(results, indent=2) if args.json else format_bench(results))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stair-bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("tasks", help="list the registered tasks")
    p.add_argument("--json", action="store_true", help="print a JSON list of objects")
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser("video", help="record a short clip of a task scene")
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--width", type=int, default=640)
    p.add_argument(
        "--state",
        help="write one primary-camera frame (.png) of the start state ('start'), the solved state "
        "('solved') or a near miss instead of a clip",
    )
    p.add_argument("out", help="output .mp4 (or .gif); .png with --state")
    p.set_defaults(func=cmd_video)

    p = sub.add_parser("view", help="open a task scene in MuJoCo's interactive viewer")
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("bench", help="measure stepping, rendering and IK speed on this machine")
    p.add_argument("--task", default="lift_block")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--seconds", type=float, default=2.0, help="measuring time per figure")
    p.add_argument("--quality", choices=("fast", "full"), default="fast", help="render meshes to measure")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except StairBenchError as e:
        print(f"stair-bench: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stair-bench: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
