"""The recovery protocol: perturbed hand-overs where the scripted plan stops (issue 19)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stair_bench.env import StairBenchEnv
from stair_bench.harness import handover_cache, recovery
from tests.task_helpers import PAPER_TASKS

SEED = recovery.RECOVERY_SEED_BASE + 1


@pytest.fixture(scope="module")
def envs():
    return {t: StairBenchEnv(t, obs_mode="state") for t in PAPER_TASKS}


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_the_handover_is_in_the_alignment_region_and_offsets_land_where_asked(task, envs):
    env = envs[task]
    nominal = recovery.start(env, SEED, 0)
    assert env.task.in_alignment(env.data), task
    assert nominal["measured_offset_m"] < 0.1 * recovery.start(env, SEED, 1)["offset_m"] + 1e-3
    # two capture ranges (30 mm) put the small bowl on the large one's rim: it records 24 mm
    for m in (1,) if task == "stack_bowls" else (1, 2):
        r = recovery.start(env, SEED, m)
        assert env.task.in_alignment(env.data), (task, m)
        assert r["offset_m"] > 0
        assert abs(r["measured_offset_m"] - r["offset_m"]) <= 0.1 * r["offset_m"], (task, m, r["measured_offset_m"])
        assert abs(r["measured_rotation_rad"] - abs(r["rotation_rad"])) <= 0.1 * abs(r["rotation_rad"]) + 0.02


@pytest.fixture
def cold(tmp_path, monkeypatch):
    """No hand-over computed yet: an empty disk cache and none kept in the process."""
    monkeypatch.setenv("STAIR_BENCH_CACHE", str(tmp_path / "cache"))
    recovery._HANDOVERS.clear()
    return tmp_path / "cache"


def test_a_trial_is_a_function_of_seed_and_offset(envs, cold):
    env = envs["stack_lego"]
    a = recovery.start(env, SEED, 2)  # computes the hand-over
    qa = env.data.qpos.copy()
    b = recovery.start(env, SEED, 2)  # restores it
    assert a == b and np.array_equal(qa, env.data.qpos)
    c = recovery.start(env, SEED + 1, 2)
    assert c["direction"] != a["direction"]
    assert recovery.start(env, SEED, 1)["direction"] == a["direction"]  # one direction per seed, every m


def test_a_start_is_computed_once_per_machine_and_a_damaged_entry_again(envs, cold, monkeypatch):
    """The perturbed hand-over is cached on disk: another process (here: the process's own
    memo cleared) restores it without running the plan, to the same state and record."""
    env = envs["insert_flowers"]
    fresh = recovery.start(env, SEED, 1)
    state = env.data.qpos.copy(), env.data.qvel.copy(), env.data.ctrl.copy()
    recovery._HANDOVERS.clear()
    planned = []
    real = recovery.run_to_handover
    monkeypatch.setattr(recovery, "run_to_handover", lambda *a, **k: planned.append(a) or real(*a, **k))
    env.reset(seed=SEED + 5)
    assert recovery.start(env, SEED, 1) == fresh and not planned
    assert all(np.array_equal(x, y) for x, y in zip(state, (env.data.qpos, env.data.qvel, env.data.ctrl), strict=True))
    entry = handover_cache.entry_path("insert_flowers", SEED, 1)
    entry.write_bytes(entry.read_bytes()[:40])  # torn
    assert recovery.start(env, SEED, 1) == fresh and len(planned) == 1
    assert np.array_equal(state[0], env.data.qpos)
    assert handover_cache.load("insert_flowers", SEED, 1) is not None  # rewritten


def test_a_seed_the_plan_fails_is_cached_as_failed(envs, cold, monkeypatch):
    def fail(env, seed, style="fluent"):
        raise recovery.NoHandoverError(f"{env.task.name} seed {seed}: the episode ended before the hand-over")

    monkeypatch.setattr(recovery, "run_to_handover", fail)
    with pytest.raises(recovery.NoHandoverError, match="before the hand-over"):
        recovery.start(envs["stack_bowls"], SEED, 0)
    monkeypatch.undo()
    monkeypatch.setenv("STAIR_BENCH_CACHE", str(cold))
    with pytest.raises(recovery.NoHandoverError, match="before the hand-over"):  # from the cache
        recovery.start(envs["stack_bowls"], SEED, 0)


def test_an_image_track_handover_is_planned_without_rendering(envs, cold, monkeypatch):
    """The plan to the hand-over runs on a state-only env; the image env only restores it (and
    renders the trial's own frames)."""
    image_env = StairBenchEnv("stack_lego", obs_mode="rgb", image_size=32, cameras=("primary",))
    renders = []
    monkeypatch.setattr(image_env, "render_camera", lambda *a, **k: renders.append(a) or np.zeros((32, 32, 3)))
    on_image = recovery.start(image_env, SEED, 2)
    q_image = image_env.data.qpos.copy()
    assert len(renders) <= 2  # not one per plan step (the plan runs ~200 of them)
    recovery._HANDOVERS.clear()
    monkeypatch.setenv("STAIR_BENCH_CACHE", str(cold.parent / "other"))
    on_state = recovery.start(envs["stack_lego"], SEED, 2)
    assert on_image == on_state and np.allclose(q_image, envs["stack_lego"].data.qpos, atol=1e-9)
    image_env.close()


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_the_scripted_fluent_demonstrator_finishes_from_the_nominal_handover(task):
    r = recovery.scripted_trial(task, "fluent", SEED, 0)
    assert r["success"], (task, r["steps"], r["reached"])
    assert r["steps"] <= recovery.recovery_horizon(task)


def test_recovery_eval_writes_its_own_results_and_does_not_depend_on_workers(tmp_path):
    from stair_bench.harness.evaluate import evaluate
    from stair_bench.harness.train import train

    run = train("baseline", "fluent", ["stack_bowls"], "smoke-state", tmp_path / "runs", tmp_path / "data", "cpu",
                progress=False)  # fmt: skip
    one = json.loads(evaluate(run, trials=1, device="cpu", progress=False, protocol="recovery",
                              offsets=(0, 2)).read_text())  # fmt: skip
    assert not (run / "results.json").exists() and not (run / "trials.jsonl").exists()
    two = json.loads(evaluate(run, trials=1, device="cpu", progress=False, workers=2, protocol="recovery",
                              offsets=(0, 2)).read_text())  # fmt: skip
    assert one["trials"] == two["trials"]
    assert [t["m"] for t in one["trials"]] == [0, 2] and one["protocol"] == "recovery"
    assert {"direction", "rotation_rad", "measured_offset_m", "final_pose_error"} <= set(one["trials"][0])
    assert set(one["table"]["overall"]) == {"0", "2"}
    assert min(t["seed"] for t in one["trials"]) >= recovery.RECOVERY_SEED_BASE


def test_report_draws_the_recovery_curves_beside_the_tables(tmp_path):
    from stair_bench.harness.recovery import evaluate_scripted
    from stair_bench.harness.report import report

    evaluate_scripted("fluent", ["stack_bowls"], 1, (0, 1), tmp_path / "runs", progress=False)
    path = report(tmp_path / "runs")
    text = path.read_text()
    assert "## Recovery" in text and "| scripted:scripted-fluent/fluent | 1 |" in text
    done = json.loads((tmp_path / "runs" / "scripted-fluent" / "results_recovery.json").read_text())["trials"]
    k = [sum(t["success"] for t in done if t["m"] == m) for m in (0, 1)]
    line = next(x for x in text.splitlines() if x.startswith("| scripted:scripted-fluent/fluent | stack_bowls |"))
    assert [c.split("(")[-1].rstrip(") ") for c in line.split("|")[3:5]] == [f"{k[0]}/1", f"{k[1]}/1"]  # per task
    assert (path.parent / "recovery.png").stat().st_size > 10_000
