"""The dual-arm platform: assembly, lean render meshes, and the missing-model error."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from stair_bench import robot
from stair_bench.errors import ModelNotFoundError
from stair_bench.render_meshes import COLLISION_GROUP, VISUAL_GROUP


@pytest.fixture(scope="module")
def models() -> dict[str, mujoco.MjModel]:
    return {q: robot.build_platform_spec(q).compile() for q in ("fast", "full")}


def test_two_arms_with_menagerie_actuators(models):
    model = models["fast"]
    arm = robot.DualArm(model)
    assert model.nu == 14
    names = [model.actuator(int(i)).name for i in arm.actuator_ids]
    assert names[:7] == [f"left/joint{i}" for i in range(1, 7)] + ["left/gripper"]
    assert names[7:] == [f"right/joint{i}" for i in range(1, 7)] + ["right/gripper"]
    # Menagerie's gains, scaled by platform.toml's [arm_servo] (kv by the root), and ranges.
    scale = robot.load_platform().arm_kp_scale
    assert model.actuator_gainprm[arm.actuator_ids[0], 0] == pytest.approx(80.0 * scale)
    assert model.actuator_biasprm[arm.actuator_ids[4], 2] == pytest.approx(-1.5 * np.sqrt(scale))
    assert model.actuator_ctrlrange[arm.actuator_ids[6]].tolist() == pytest.approx([0.0, 0.035])
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    for cam in robot.CAMERAS:
        assert model.camera(cam).id >= 0


def test_tcp_sits_between_the_fingertips(models):
    model = models["fast"]
    data = mujoco.MjData(model)
    arm = robot.DualArm(model)
    data.qpos[arm.qpos_adr] = arm.home_ctrl
    for side in robot.ARM_SIDES:  # open 40 mm: joint8 mirrors joint7
        data.qpos[model.joint(f"{side}/joint7").qposadr[0]] = 0.02
        data.qpos[model.joint(f"{side}/joint8").qposadr[0]] = -0.02
    mujoco.mj_forward(model, data)
    for side in robot.ARM_SIDES:
        tcp, rot = arm.tcp_pose(data, side)
        # The distal pad of each finger (the outer collision box) lies 20 mm either side of
        # the TCP along the closing axis (TCP y), level with it along the gripper axis (TCP z).
        for body in arm.finger_bodies[side]:
            pads = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_type[g] == 6]
            distal = max(pads, key=lambda g: rot[:, 2] @ (data.geom_xpos[g] - tcp))
            rel = rot.T @ (data.geom_xpos[distal] - tcp)
            assert abs(rel[1]) == pytest.approx(0.02 + 0.0025, abs=1e-3)  # pad centre is 2.5 mm behind its face
            assert abs(rel[2]) < 1e-3 and abs(rel[0]) < 1e-3
    assert arm.gripper_width(data) == pytest.approx([0.04, 0.04])


def test_lean_arm_is_one_draw_per_link_with_the_same_collision(models):
    fast, full = models["fast"], models["full"]
    visual = [g for g in range(fast.ngeom) if fast.geom_group[g] == VISUAL_GROUP]
    assert len(visual) == 18  # base + 6 links + 2 fingers, per arm
    assert sum(fast.mesh_facenum) < 12000 < sum(full.mesh_facenum)
    # Collision geometry is the same capsule set Menagerie fits to its meshes.
    for m in (fast, full):
        assert m.nbody == fast.nbody
    col_fast = [g for g in range(fast.ngeom) if fast.geom_group[g] == COLLISION_GROUP]
    col_full = [g for g in range(full.ngeom) if full.geom_group[g] == COLLISION_GROUP]
    assert len(col_fast) == len(col_full) > 0
    for a, b in zip(col_fast, col_full, strict=True):
        assert fast.geom_type[a] == full.geom_type[b]
        np.testing.assert_allclose(fast.geom_size[a], full.geom_size[b], atol=1e-9)
        np.testing.assert_allclose(fast.geom_pos[a], full.geom_pos[b], atol=1e-9)
    np.testing.assert_allclose(fast.body_mass, full.body_mass)


def test_render_meshes_are_cached(private_cache):
    robot.build_platform_spec("fast")
    cached = list((private_cache / "render_meshes").glob("piper-*.npz"))
    assert len(cached) == 1


def test_missing_model_names_menagerie_root(monkeypatch, tmp_path):
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path / "nowhere"))
    with pytest.raises(ModelNotFoundError, match="MENAGERIE_ROOT"):
        robot.load_piper_spec()


def test_look_at_rejects_parallel_up():
    with pytest.raises(robot.ConfigError, match="parallel"):
        robot.look_at_xyaxes(np.zeros(3), np.array([0, 0, -1.0]), np.array([0, 0, 1.0]))


def test_camera_footprints_count_each_objects_pixels_from_segmentation():
    """`bench --cameras`: the held bowl and the large bowl are in the acting wrist view at the
    hand-over, counts are per object and never exceed the image."""
    from stair_bench.footprint import footprint, summarize

    (row,) = footprint("stack_bowls", [0], image_size=32)
    for cam, view in row["reset"].items():
        assert 0.0 < view["filled"] <= 1.0, cam
        assert sum(view["pixels"].values()) <= 32 * 32
    assert row["reset"]["primary"]["pixels"]["large_bowl"] > 0
    assert row["alignment"]["side"] == "right" and row["alignment"]["held"] > 0 and row["alignment"]["target"] > 0
    s = summarize("stack_bowls", [row])
    assert s["alignment_held_px_min"] == row["alignment"]["held"] and s["seeds"] == 1
