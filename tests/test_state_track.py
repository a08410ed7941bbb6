"""The state track: the privileged state observation, its storage, and runs that train on it."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from stair_bench.cli import main
from stair_bench.env import STATE_SLOT, StairBenchEnv
from stair_bench.tasks import paper_tasks

TASKS = [t.name for t in paper_tasks()]


@pytest.mark.parametrize("task", [*TASKS, "lift_block"])
def test_the_state_is_a_fixed_layout_of_the_scene(task):
    env = StairBenchEnv(task, obs_mode="state")
    layout = env.state_layout
    assert layout[:2] == ("left_tcp", "right_tcp") and "target" in layout
    sizes = set()
    for seed in (11, 12):
        obs, info = env.reset(seed=seed)
        assert env.observation_space.contains(obs)
        state = obs["state"].reshape(-1, STATE_SLOT)
        sizes.add(state.shape)
        slot = dict(zip(layout, state, strict=True))
        np.testing.assert_allclose(slot["right_tcp"][:3], info["tcp_pos"][1], atol=1e-6)
        for name in env.task.objects:  # each object's position and the first two rotation columns
            pose = info["object_poses"][name]
            np.testing.assert_allclose(slot[name][:3], pose[:3], atol=1e-6)
            rot = env.data.xmat[env.task.body_id[name]].reshape(3, 3)
            np.testing.assert_allclose(slot[name][3:], np.concatenate([rot[:, 0], rot[:, 1]]), atol=1e-6)
        target = env.task.target_pose(env.data)
        np.testing.assert_allclose(slot["target"][:3], target[:3, 3], atol=1e-6)
        for pose in state[[i for i, n in enumerate(layout) if n != "scalars"]]:  # unit, orthogonal columns
            a, b = pose[3:6], pose[6:]
            assert np.linalg.norm(a) == pytest.approx(1, abs=1e-5) and abs(a @ b) < 1e-5
        if env.task.scalar_names:
            n = len(env.task.scalar_names)
            np.testing.assert_allclose(slot["scalars"][:n], env.task.state_scalars(env.data), atol=1e-6)
            assert not slot["scalars"][n:].any()
    assert len(sizes) == 1  # the same size on every seed
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_the_state_is_built_exactly_as_the_slot_by_slot_definition(task):
    """The env gathers the state in a few array copies and asks the task for its goal alone
    (`target_pose`), for speed: the vector is bit-identical to composing `pose_slot` slot by
    slot with the goal of the whole `insertion`, mid-motion too."""
    from stair_bench.geometry import pose_slot

    env = StairBenchEnv(task, obs_mode="state")
    env.reset(seed=21)
    rng = np.random.default_rng(2)
    for _ in range(15):
        obs, *_ = env.step((env.robot.home_ctrl + rng.normal(0, 0.1, 14)).astype(np.float32))
    d = env.data
    slots = [pose_slot(d.site_xmat[s].reshape(3, 3), d.site_xpos[s]) for s in env._tcp_sites]
    slots += [pose_slot(d.xmat[b].reshape(3, 3), d.xpos[b]) for b in env.task.body_id.values()]
    goal = env.task.insertion(d).goal
    assert np.array_equal(env.task.target_pose(d), goal)
    slots.append(pose_slot(goal[:3, :3], goal[:3, 3]))
    if env.task.scalar_names:
        slots.append(np.pad(np.array(env.task.state_scalars(d)), (0, STATE_SLOT - len(env.task.scalar_names))))
    assert np.array_equal(obs["state"], np.concatenate(slots).astype(np.float32))
    env.close()


def test_the_lock_state_follows_its_mechanism():
    env = StairBenchEnv("open_lock", obs_mode="state")
    env.reset(seed=3)
    env.task.construct(env.data, "solved")
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    scalars = env.privileged_state().reshape(-1, STATE_SLOT)[-1]
    assert env.state_layout[-1] == "scalars" and env.task.scalar_names == ("pin_depth", "cylinder_turn", "shackle_rise")
    assert scalars[2] > 0.0  # the solved lock's shackle is up
    env.close()


def test_state_mode_passes_the_gymnasium_checker():
    env = gym.make("StairBench/OpenLock-v0", obs_mode="state")
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_demo_files_record_the_state_and_the_dataset_pads_it(tmp_path):
    from stair_bench.data.dataset import DemoDataset
    from stair_bench.data.reader import DemoFile
    from stair_bench.demos.generate import generate

    path = generate("stack_bowls", "fluent", 1, out=tmp_path, images=False, progress=False)
    with DemoFile(path) as f:
        stored = f.demo(0)["obs/state"]
    assert stored.shape[1] == STATE_SLOT * 5  # 2 TCPs, 2 bowls, target
    ds = DemoDataset(path, horizon=4, cameras=[], state_slots=8)
    item = ds[7]
    assert item["state"].shape == (72,) and "images" not in item and "clip" not in item
    np.testing.assert_array_equal(item["state"][:45].numpy(), stored[7])
    assert not item["state"][45:].any()
    # the state clip (STAIR's ablation): state and joints at t + offsets, clamped to the demo
    ds = DemoDataset(path, horizon=4, clip_offsets=(0, 3, 10_000), cameras=[], state_slots=8)
    with DemoFile(path) as f:
        qpos = f.demo(0)["obs/qpos"]
    clip = ds[7]["state_clip"].numpy()
    assert clip.shape == (3, 72 + 14)
    np.testing.assert_array_equal(clip[1, :45], stored[10])
    np.testing.assert_array_equal(clip[1, 72:], qpos[10])
    np.testing.assert_array_equal(clip[2, 72:], qpos[-1])


@pytest.mark.parametrize("policy", ["baseline", "stair", "stair_state"])
def test_a_state_track_run_trains_and_evaluates(policy, tmp_path_factory, capsys):
    out = tmp_path_factory.mktemp("runs")
    data = tmp_path_factory.getbasetemp() / "state-data"
    argv = ["run", "--policy", policy, "--profile", "smoke-state", "--tasks", "stack_bowls", "open_lock"]
    assert main([*argv, "--out", str(out), "--data-dir", str(data), "--device", "cpu"]) == 0
    (results,) = out.glob("*/results.json")
    res = json.loads(results.read_text())
    assert res["profile"] == "smoke-state" and len(res["trials"]) == 2
    cost = res["compute"]  # what the row cost: 20 steps of 8, two rollouts
    assert cost["train_samples"] == 160 and cost["train_wall_s"] > 0 and cost["eval"]["rollout_s"] > 0
    assert res["encoder"].startswith("observation: privileged state")
    config = json.loads((results.parent / "config.json").read_text())
    assert config["observation"] == {"mode": "state", "image_size": 32, "cameras": ["primary"]}
    assert config["model"]["observation"] == "state"
    if policy == "stair":  # the dynamic feature still comes from video: the primary camera's clip
        assert "video: small AutoencoderKLWan" in res["encoder"]
    if policy == "stair_state":
        assert "clip: privileged state" in res["encoder"]
    probed = json.loads((results.parent / "probe.json").read_text())  # `run` probes what it evaluates
    assert set(probed["tasks"]) == {"stack_bowls", "open_lock"}
    if policy.startswith("stair"):  # Stage I's end kept, and its diagnostics probed beside the final model's
        assert (results.parent / "stage1.pt").exists()
        snap = probed["snapshots"]["stage1"]
        assert snap["step"] == 10 and {"spread", "true_error", "shuffled_error"} <= set(snap["tasks"]["open_lock"])
        assert {"spread", "predicted_error", "match"} <= set(probed["tasks"]["stack_bowls"])
        assert ("vae_psnr" in probed["tasks"]["stack_bowls"]) == (policy == "stair")
        assert (results.parent / "vae_reconstructions.png").exists() == (policy == "stair")
        from stair_bench.harness.report import report

        text = report(out, figures=False).read_text()
        assert f"| {policy}/fluent | stage1 |" in text and f"| {policy}/fluent | final |" in text
        assert "### What each row cost" in text and f"| {policy}/fluent | 0.00 M |" in text
    else:
        assert probed["snapshots"] == {}
    from stair_bench.data.reader import DemoFile

    with DemoFile(data / "smoke-state" / "stack_bowls" / "fluent.h5") as f:
        assert f.cameras == ["primary"] and f.demo(0)["obs/primary"].shape[1:] == (32, 32, 3)
    assert "overall" in capsys.readouterr().out


def test_state_track_evaluation_does_not_depend_on_workers(tmp_path):
    from stair_bench.harness.evaluate import evaluate
    from stair_bench.harness.train import train

    run = train("bc", "fluent", ["stack_bowls"], "smoke-state", tmp_path, tmp_path / "data", "cpu", progress=False)
    one = json.loads(evaluate(run, trials=2, device="cpu", progress=False).read_text())["trials"]
    two = json.loads(evaluate(run, trials=2, device="cpu", progress=False, workers=2).read_text())["trials"]
    assert one == two
    model = torch.load(run / "checkpoint.pt", weights_only=False)["model"]
    assert model["encoder.std"].shape == (72,)  # the state normaliser, fitted and saved


def test_a_per_task_profile_trains_one_run_per_task_and_the_report_pools_them(tmp_path_factory, monkeypatch):
    """The state profile's row: one policy per task, each its own run (own tasks, own hash),
    one cell in the report; the data folder is shared with the mixture profile's."""
    import dataclasses

    from stair_bench.harness import config
    from stair_bench.harness.report import report

    base = config.PROFILES["smoke-state"]
    prof = dataclasses.replace(base, name="smoke-pt", per_task=True, data_folder="smoke-state")
    monkeypatch.setitem(config.PROFILES, "smoke-pt", prof)
    out = tmp_path_factory.mktemp("runs-pt")
    data = tmp_path_factory.getbasetemp() / "state-data"  # shared with the mixture test above
    argv = ["run", "--policy", "bc", "--profile", "smoke-pt", "--tasks", "stack_bowls", "open_lock"]
    assert main([*argv, "--out", str(out), "--data-dir", str(data), "--device", "cpu"]) == 0
    runs = sorted(out.glob("*/results.json"))
    assert len(runs) == 2
    tasks = [json.loads((r.parent / "config.json").read_text())["tasks"] for r in runs]
    assert sorted(tasks) == [["open_lock"], ["stack_bowls"]]
    assert (data / "smoke-state" / "open_lock" / "fluent.h5").exists() and not (data / "smoke-pt").exists()
    summary = json.loads((report(out, figures=False).parent / "report.json").read_text())
    assert summary["smoke-pt"]["bc/fluent"]["overall"]["n"] == 2
