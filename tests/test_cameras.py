"""The camera rig (assets/platform.toml): what the policy cameras show at policy resolution,
the room that keeps the views from being black, and the rig's record in demo files.

The footprint targets (`stair-bench bench --cameras` measures them over 20 seeds): at 64x64,
at the scripted plan's hand-over, the held object and the part it is fitted to each cover >= 40
px of the acting arm's wrist view; at reset every task object covers >= 6 px of the primary
view. Two hand-over parts fall short by geometry, and a strict xfail keeps that on record:
the coin is pinched by its faces, so a camera above the fingers sees it edge-on (~25 px), and
the pen is held coaxially by the other gripper, behind the cap. Small objects (the 25 mm coin,
the cap, the key and their stands) cover 2-5 px of a 64 px primary view that frames all six
tasks' workspace; at the paper profile's 128 px each covers >= 6 px. At reset half of each
wrist view should show the table or the objects; at Menagerie's home pose the objects lie under
the wrist and the views show 7% (a retracted start pose would give 93%: docs/cameras.md).
Each shortfall is a strict xfail, so the day it is met the marker has to go.
"""

from __future__ import annotations

import h5py
import mujoco
import numpy as np
import pytest

from stair_bench import robot
from stair_bench.data.reader import check_header
from stair_bench.data.schema import DatasetError
from stair_bench.demos.generate import generator_header
from stair_bench.footprint import footprint
from stair_bench.tasks.registry import paper_tasks
from tests.helpers import header_mismatch_file

PAPER_TASKS = [t.name for t in paper_tasks()]
SHORT = {("coin_into_safe", "held"), ("insert_pen_cap", "target")}  # see the module docstring


@pytest.fixture(scope="module")
def rows() -> dict[str, dict]:
    return {task: footprint(task, [3], image_size=64)[0] for task in PAPER_TASKS}


@pytest.mark.parametrize("part", ["held", "target"])
@pytest.mark.parametrize("task", PAPER_TASKS)
def test_acting_wrist_sees_the_held_object_and_its_target_at_the_hand_over(rows, task, part, request):
    if (task, part) in SHORT:
        request.applymarker(pytest.mark.xfail(strict=True, reason="occluded by geometry (module docstring)"))
    row = rows[task]
    assert "alignment" in row, f"{task}: no hand-over"
    assert row["alignment"][part] >= 40, (task, part, row["alignment"])


def test_primary_view_shows_every_task_object_at_reset(rows):
    for task, row in rows.items():
        pixels = row["reset"]["primary"]["pixels"]
        assert min(pixels.values()) >= 1, (task, pixels)  # every object in the frame at 64 px


SMALL_AT_64 = {"insert_pen_cap", "coin_into_safe", "open_lock"}  # the cap, the coin, the key


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_every_task_object_covers_six_pixels_of_the_primary_view_at_64(rows, task, request):
    if task in SMALL_AT_64:
        request.applymarker(pytest.mark.xfail(strict=True, reason="one frame for six tasks (module docstring)"))
    pixels = rows[task]["reset"]["primary"]["pixels"]
    assert min(pixels.values()) >= 6, pixels


@pytest.mark.xfail(strict=True, reason="Menagerie's home pose: the objects lie under the wrist (docs/cameras.md)")
@pytest.mark.parametrize("task", ["stack_bowls", "open_lock"])
def test_half_of_each_wrist_view_shows_the_table_or_objects_at_reset(rows, task):
    filled = [rows[task]["reset"][f"{side}_wrist"]["filled"] for side in ("left", "right")]
    assert min(filled) >= 0.5, filled


@pytest.mark.parametrize("task", ["coin_into_safe", "open_lock"])
def test_small_objects_reach_six_pixels_at_the_paper_resolution(task):
    (row,) = footprint(task, [3], image_size=128)
    pixels = row["reset"]["primary"]["pixels"]
    assert min(pixels.values()) >= 6, pixels


def test_no_camera_looks_into_the_void_and_the_walls_are_visual_only():
    """The floor and walls fill what lies beyond the table (no background pixel in any view at
    reset). The walls take part in no contact; the floor does, for what falls off the table
    (tests/test_physics_errors.py), and touches nothing at reset."""
    from stair_bench.env import StairBenchEnv

    env = StairBenchEnv("stack_bowls", obs_mode="rgb", image_size=32)
    env.reset(seed=0)
    for cam in robot.CAMERAS:
        seg = env.render_camera(cam, segmentation=True)
        assert (seg[..., 0] >= 0).all(), f"{cam}: {(seg[..., 0] < 0).mean():.0%} background"
    for name in ("back_wall", "far_wall"):
        g = env.model.geom(name)
        assert g.contype == 0 and g.conaffinity == 0, name
    floor = env.model.geom("floor").id
    contacts = env.data.contact[: env.data.ncon]
    assert not np.isin(floor, np.concatenate([contacts.geom1, contacts.geom2])), "the floor touches something at reset"
    env.close()


def test_camera_rig_id_follows_the_rig(monkeypatch):
    base = robot.camera_rig_id(robot.CAMERAS)
    assert robot.camera_rig_id(robot.CAMERAS) == base
    assert robot.camera_rig_id(("primary",)) != base
    platform = robot.load_platform()
    moved = [
        c if c.name != "primary" else robot.CameraSpec(c.name, c.parent, (0.9, *c.pos[1:]), c.lookat, c.up, c.fovy_deg)
        for c in platform.cameras
    ]
    monkeypatch.setattr(robot, "load_platform", lambda: robot.dataclasses.replace(platform, cameras=tuple(moved)))
    assert robot.camera_rig_id(robot.CAMERAS) != base
    with pytest.raises(robot.ConfigError, match="unknown cameras"):
        robot.camera_rig_id(("top",))


def test_a_file_from_another_camera_rig_is_refused_with_the_reason(tmp_path):
    header = generator_header("stack_bowls", "fluent", image_size=32)
    path = header_mismatch_file(tmp_path / "fluent.h5", header, "camera_rig")
    with h5py.File(path, "r") as f, pytest.raises(DatasetError, match=r"another camera rig.*platform\.toml"):
        check_header(f, path, header)
    assert generator_header("stack_bowls", "fluent", images=False)["config"].get("camera_rig") is None


def test_segmentation_ids_are_geoms_of_this_model():
    """The footprint counts rest on MuJoCo's segmentation: (id, type) per pixel."""
    from stair_bench.env import StairBenchEnv

    env = StairBenchEnv("stack_lego", obs_mode="rgb", image_size=32)
    env.reset(seed=0)
    seg = env.render_camera("primary", segmentation=True)
    geoms = seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM
    assert geoms.any() and (seg[..., 0][geoms] < env.model.ngeom).all()
    assert np.isin(env.model.geom("table").id, seg[..., 0][geoms])
    env.close()


def test_an_image_run_is_evaluated_only_under_its_own_camera_rig():
    from types import SimpleNamespace

    from stair_bench.errors import ConfigError
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.evaluate import check_rig

    cpu, state = get_profile("cpu"), get_profile("state")
    ours = {"config": {"camera_rig": robot.camera_rig_id(tuple(cpu.cameras))}}
    check_rig(SimpleNamespace(profile=cpu, data_files=[ours]), "run")
    old = {"config": {"image_size": 64}}  # a file from before the record
    with pytest.raises(ConfigError, match=r"camera rig None .* retrain"):
        check_rig(SimpleNamespace(profile=cpu, data_files=[old]), "run")
    check_rig(SimpleNamespace(profile=state, data_files=[old]), "run")  # its policy sees no image


def test_the_rig_id_does_not_depend_on_how_a_number_is_written(monkeypatch):
    platform = robot.load_platform()
    base = robot.camera_rig_id(robot.CAMERAS)
    as_int = tuple(robot.dataclasses.replace(c, fovy_deg=int(c.fovy_deg)) if c.fovy_deg == int(c.fovy_deg) else c
                   for c in platform.cameras)  # fmt: skip
    monkeypatch.setattr(robot, "load_platform", lambda: robot.dataclasses.replace(platform, cameras=as_int))
    assert robot.camera_rig_id(robot.CAMERAS) == base
    shifted = robot.dataclasses.replace(platform, table_center_x=platform.table_center_x + 0.1)
    monkeypatch.setattr(robot, "load_platform", lambda: shifted)
    assert robot.camera_rig_id(robot.CAMERAS) != base
