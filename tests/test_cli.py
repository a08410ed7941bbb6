"""The `stair-bench` command: listing, errors as one line, the scene video, the bench."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import imageio.v2 as imageio
import pytest

from stair_bench.cli import main


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stair_bench.cli", *args], capture_output=True, text=True, env=env or os.environ.copy()
    )


def test_tasks_json_lists_required_fields(capsys):
    assert main(["tasks", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    row = next(r for r in rows if r["name"] == "lift_block")
    assert row["env_id"] == "StairBench/LiftBlock-v0"
    assert row["arms"] == 1 and row["level"] == "reference" and row["instruction"]


def test_unknown_task_is_one_line_without_traceback():
    out = run_cli("video", "--task", "stack_bowl", "x.mp4")
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0
    assert "Unknown task 'stack_bowl'" in out.stderr and "Traceback" not in out.stderr


def test_missing_model_is_one_line(tmp_path):
    env = os.environ.copy()
    env["MENAGERIE_ROOT"] = str(tmp_path / "no_menagerie")
    out = run_cli("video", "--task", "lift_block", str(tmp_path / "x.mp4"), env=env)
    assert out.returncode == 2
    assert "MENAGERIE_ROOT" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "x.mp4").exists()


def test_view_without_display_says_so():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = run_cli("view", "--task", "lift_block", env=env)
    assert out.returncode == 2 and "no display" in out.stderr


def test_video_writes_a_playable_clip(tmp_path):
    path = tmp_path / "scene.mp4"
    assert (
        main(["video", "--task", "lift_block", "--seconds", "0.5", "--height", "72", "--width", "128", str(path)]) == 0
    )
    frames = list(imageio.get_reader(str(path), format="FFMPEG").iter_data())
    assert len(frames) == 15
    assert frames[0].shape[0] == 72 and frames[0].std() > 5


def test_bench_json_has_every_figure(capsys):
    assert main(["bench", "--json", "--seconds", "0.1", "--image-size", "32"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "mj_step_per_s",
        "env_step_per_s",
        "env_overhead_ratio",
        "render_fps_per_camera",
        "empty_render_fps",
        "render_ratio",
        "ik_solves_per_s",
    ):
        assert out[key] > 0, key
    assert out["env_overhead_ratio"] == pytest.approx(out["env_step_per_s"] * out["substeps"] / out["mj_step_per_s"])


def test_bench_policies_measures_training_inference_and_rollout(capsys):
    assert main(["bench", "--json", "--policies", "bc,stair", "--profile", "smoke"]) == 0
    out = json.loads(capsys.readouterr().out)
    for name in ("bc", "stair"):
        for figure in ("train_samples_per_s", "infer_ms_per_chunk", "rollout_steps_per_s"):
            assert out[f"{name}_{figure}"] > 0, (name, figure)
        # the limit beside the speed: FLOPs per item, and the FLOP/s as a share of the matmul rate
        for part in ("train", "infer"):
            flops, rate = out[f"{name}_{part}_mflops_per_item"], out[f"{name}_{part}_gflops_per_s"]
            assert flops > 0 and 0 < out[f"{name}_{part}_matmul_ratio"] < 2
            assert rate == pytest.approx(out[f"{name}_{part}_matmul_ratio"] * out["matmul_gflops_per_s"])
    assert out["stair_train_mflops_per_item"] > out["bc_train_mflops_per_item"]  # the DiT does more per sample
    assert main(["bench", "--policies", "nope", "--profile", "smoke"]) == 2


def test_bench_against_another_tree_measures_both_in_alternation(tmp_path, capsys):
    """The side-by-side speed table: each tree measured in its own process, with its own code
    (a tree that imports another copy is refused), training phases and rollout parts apart."""
    from pathlib import Path

    from stair_bench.speed import measure

    tree = Path(__file__).resolve().parent.parent
    figs = measure(tree, {"policy": "baseline", "profile": "smoke-state", "task": "stack_bowls", "threads": 1,
                          "batch": 2, "trials": 2, "train_steps": 2, "rollout_steps": 4})  # fmt: skip
    assert Path(figs.pop("code")).resolve().parent.parent == tree and figs["rollout_batch"] == 2
    parts = [figs[f"train_{p}_ms_per_step"] for p in ("data", "forward", "backward", "optimizer")]
    assert all(p > 0 for p in parts)
    assert figs["train_samples_per_s"] == pytest.approx(2 * 8 / (sum(parts) * 2 / 1000))  # 2 steps of 8 samples
    assert figs["rollout_env_steps_per_s"] > 0 and figs["rollout_env_step_ms"] > 0
    assert main(["bench", "--policies", "baseline", "--against", str(tmp_path)]) == 2
    assert "not a checkout of this project" in capsys.readouterr().err
    env = measure(tree, {"threads": 1, "env_tasks": ["lift_block", "stack_bowls"], "seconds": 0.05})
    assert set(env) == {"code", "lift_block/env_overhead_ratio", "stack_bowls/env_overhead_ratio"}
    assert all(0.2 < v < 1.5 for k, v in env.items() if k != "code")  # env steps cost at least their mj_steps
    assert main(["bench", "--against", str(tree)]) == 2
    assert "--policies P,P or --env" in capsys.readouterr().err


@pytest.mark.slow
def test_offline_without_menagerie_root_is_one_line(tmp_path):
    """No MENAGERIE_ROOT and no internet: the download fails and the message says what to do."""
    env = {k: v for k, v in os.environ.items() if k != "MENAGERIE_ROOT"}
    env["MENAGERIE_CACHE_DIR"] = str(tmp_path / "menagerie_cache")
    env["MENAGERIE_BASE_URL"] = "http://127.0.0.1:9"  # nothing listens there: fails fast, offline or not
    out = run_cli("video", "--task", "lift_block", str(tmp_path / "x.mp4"), env=env)
    assert out.returncode == 2
    assert "MENAGERIE_ROOT" in out.stderr and "Traceback" not in out.stderr


def test_video_state_writes_start_and_solved_frames(tmp_path):
    for state in ("start", "solved"):
        path = tmp_path / f"{state}.png"
        assert (
            main(["video", "--task", "stack_bowls", "--state", state, "--height", "90", "--width", "160", str(path)])
            == 0
        )
        image = imageio.imread(path)
        assert image.shape == (90, 160, 3) and image.std() > 5
    start, solved = (imageio.imread(tmp_path / f"{s}.png").astype(int) for s in ("start", "solved"))
    changed = (abs(start - solved).max(axis=2) > 30).mean()
    assert changed > 0.002  # the small bowl moved into the large one


def test_video_unknown_state_names_the_valid_ones(tmp_path):
    out = run_cli("video", "--task", "open_lock", "--state", "opened", str(tmp_path / "x.png"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "no state 'opened'" in out.stderr and "key_in_not_turned" in out.stderr
    assert not (tmp_path / "x.png").exists()


def test_gym_make_human_without_display_says_so(monkeypatch):
    """gymnasium would wrap a class lacking "human" in its pygame window; the entry point lets
    the env itself refuse in one line."""
    import gymnasium

    from stair_bench.errors import DisplayError

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(DisplayError, match="no display"):
        gymnasium.make("StairBench/StackBowls-v0", render_mode="human")
    env = gymnasium.make("StairBench/StackBowls-v0", obs_mode="state")
    assert env.unwrapped.task.name == "stack_bowls"
    env.close()
    env = gymnasium.make("StairBench/StackBowls-v0", obs_mode="state", render_mode="rgb_array_list")
    assert type(env).__name__ == "RenderCollection"  # gymnasium still wraps the list modes
    env.close()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["bench", "--seconds", "nan"], "--seconds must be a finite number"),
        (["bench", "--seconds", "0"], "--seconds must be above 0"),
        (["bench", "--cameras", "--seeds", "0"], "--seeds must be at least 1"),
        (["video", "x.mp4", "--seconds", "inf"], "--seconds must be a finite number"),
        (["video", "x.mp4", "--seed", "-1"], "--seed must be at least 0"),
        (["generate", "--style", "fluent", "--episodes", "2.5"], "--episodes must be a whole number"),
        (["generate", "--style", "fluent", "--seed", str(2**40)], "--seed must be below 2^32"),
        (["eval", "runs/x", "--trials", "-3"], "--trials must be at least 1"),
        (["stats", "x.h5", "--resample", "10,-4"], "--resample's weight must be above 0"),
        (["run", "--policy", "baseline", "--tasks", "stack_bowls", "stack_bowls"], "names 'stack_bowls' twice"),
    ],
)
def test_bad_numbers_and_lists_fail_in_one_line_before_any_work(argv, message, capsys):
    """One validator per kind of value (`stair_bench.values`), shared by every command: NaN,
    infinite, zero, negative, fractional or huge values and doubled names are refused up front."""
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own usage error
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err


def test_gym_make_validates_its_image_size_like_the_cli():
    import re

    import gymnasium as gym

    import stair_bench  # noqa: F401  (registers the envs)
    from stair_bench.errors import ConfigError

    for size, message in (("big", "a number of pixels"), ((64, 64, 3), "one side or (height, width)"),
                          (4, "at least 8x8"), (64.5, "whole number")):  # fmt: skip
        with pytest.raises(ConfigError, match=re.escape(message)):
            gym.make("StairBench/StackBowls-v0", obs_mode="state", image_size=size)


def test_a_closed_pipe_ends_a_command_quietly():
    """`stair-bench tasks --json | head`: the reader stopped reading; no traceback, rc 0."""
    proc = subprocess.run(
        f"{sys.executable} -m stair_bench.cli tasks --json | head -c 10", shell=True, capture_output=True, text=True
    )
    assert proc.stdout.startswith("[") and proc.stderr == ""


def test_a_task_without_a_scripted_plan_is_refused_up_front(tmp_path, capsys):
    """lift_block (the reference task) has no plan, so no demonstrations: generate, run and the
    library's generate refuse it in one line that lists the tasks that have one."""
    from stair_bench.demos.generate import generate
    from stair_bench.errors import ConfigError

    for argv in (["generate", "--task", "lift_block", "--style", "fluent", "--out", str(tmp_path)],
                 ["run", "--policy", "baseline", "--tasks", "lift_block", "--out", str(tmp_path)]):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "no scripted plan" in err and "stack_bowls" in err and "Traceback" not in err
    with pytest.raises(ConfigError, match="no scripted plan"):
        generate("lift_block", "fluent", 1, out=tmp_path, images=False, progress=False)
    assert not any(tmp_path.iterdir())  # nothing written


def test_cache_lists_and_clears_the_machine_caches(tmp_path, monkeypatch, capsys):
    """The command that error messages name for a damaged cache (`cache --clear`) exists."""
    monkeypatch.setenv("STAIR_BENCH_CACHE", str(tmp_path))
    (tmp_path / "render_meshes").mkdir()
    (tmp_path / "render_meshes" / "piper-x.npz").write_bytes(b"\0" * 2_000_000)
    (tmp_path / "handovers").mkdir()
    assert main(["cache"]) == 0
    out = capsys.readouterr().out
    assert "render_meshes" in out and "2.0 MB" in out and "handovers" in out
    assert (tmp_path / "render_meshes" / "piper-x.npz").exists()
    (tmp_path / "mine").mkdir()  # a folder the user keeps there: neither listed nor removed
    (tmp_path / "mine" / "keep.txt").write_text("keep")
    (tmp_path / "study_costs.json").write_text("{}")
    assert main(["cache", "--clear"]) == 0
    out = capsys.readouterr().out
    assert "cleared" in out and "mine" not in out and "study_costs.json" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"] and (tmp_path / "mine" / "keep.txt").exists()
