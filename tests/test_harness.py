"""The train / evaluate harness on the smoke profile: resume, seeds, results.json."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from stair_bench.cli import main
from stair_bench.data.resample import ResampleConfig
from stair_bench.demos.generate import MAX_ATTEMPTS, SEED_STRIDE, episode_seed
from stair_bench.harness import train as train_mod
from stair_bench.harness.checkpoint import save_checkpoint
from stair_bench.harness.config import PROFILES
from stair_bench.harness.data import Batches
from stair_bench.harness.evaluate import eval_seeds

TASKS = ["stack_bowls"]


def _batches(datasets, resample, batch_size, seed):
    keys = ("images", "qpos", "actions", "action_mask")
    return Batches(datasets, resample, batch_size, seed, keys, [0] * len(datasets))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


def _params(run) -> dict[str, torch.Tensor]:
    return torch.load(run / "checkpoint.pt", weights_only=False)["model"]


def test_interrupted_training_resumes_the_same_run(tmp_path, data_dir, monkeypatch):
    whole = train_mod.train("resample", "fluent", TASKS, "smoke", tmp_path / "a", data_dir, "cpu", progress=False)
    real_save = train_mod._save

    def save_then_stop(path, model, opt, batches, step, config, *rest):
        real_save(path, model, opt, batches, step, config, *rest)
        if step == 10:
            raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "_save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train("resample", "fluent", TASKS, "smoke", tmp_path / "b", data_dir, "cpu", progress=False)
    monkeypatch.setattr(train_mod, "_save", real_save)
    resumed = train_mod.train("resample", "fluent", TASKS, "smoke", tmp_path / "b", data_dir, "cpu", progress=False)
    assert torch.load(resumed / "checkpoint.pt", weights_only=False)["step"] == PROFILES["smoke"].steps
    a, b = _params(whole), _params(resumed)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(line)["step"] for line in (resumed / "log.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps[-1] == PROFILES["smoke"].steps
    whole_steps = [json.loads(line)["step"] for line in (whole / "log.jsonl").read_text().splitlines()]
    assert steps == whole_steps  # the interrupted attempt's rows past its checkpoint are not kept twice
    # an attempt that died before its first checkpoint (a full disk): its rows go with its work
    (resumed / "checkpoint.pt").unlink()
    (resumed / "log.jsonl").write_text('{"step": 10, "loss": 9.0}\n{"step": 20, "lo')
    again = train_mod.train("resample", "fluent", TASKS, "smoke", tmp_path / "b", data_dir, "cpu", progress=False)
    assert [json.loads(line)["step"] for line in (again / "log.jsonl").read_text().splitlines()] == whole_steps


def test_a_steps_profile_trains_longer_on_the_same_demos_as_a_run_of_its_own(tmp_path, data_dir):
    from stair_bench.harness.config import get_profile

    base = train_mod.train("baseline", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    longer = train_mod.train("baseline", "fluent", TASKS, "smoke-steps30", tmp_path, data_dir, "cpu", progress=False)
    assert longer != base and "smoke-steps30" in longer.name
    assert torch.load(longer / "checkpoint.pt", weights_only=False)["step"] == 30
    config = json.loads((longer / "config.json").read_text())
    assert config["profile"]["name"] == "smoke-steps30" and config["profile"]["steps"] == 30
    assert json.loads((base / "config.json").read_text())["data_files"] == config["data_files"]  # the same demos
    same = dataclasses.replace(get_profile("smoke-steps30"), name="smoke", steps=20, data_folder="")
    assert same == PROFILES["smoke"]  # nothing else changed
    with pytest.raises(LookupError, match="profile"):
        get_profile("smoke-steps0")


def test_evaluation_seeds_are_disjoint_from_every_training_seed():
    most = max(p.episodes for p in PROFILES.values())
    train_seeds = {episode_seed(s, i, k) for s in range(10) for i in range(most) for k in range(MAX_ATTEMPTS)}
    assert max(train_seeds) < MAX_ATTEMPTS * SEED_STRIDE + most + 10
    assert not train_seeds & set(eval_seeds(max(p.trials for p in PROFILES.values())))


@pytest.mark.parametrize("policy", ["baseline", "stair"])
def test_run_end_to_end_writes_results(policy, tmp_path, data_dir, capsys):
    argv = ["run", "--policy", policy, "--profile", "smoke", "--tasks", *TASKS]
    assert main([*argv, "--out", str(tmp_path / "runs"), "--data-dir", str(data_dir), "--device", "cpu"]) == 0
    (results,) = (tmp_path / "runs").glob("*/results.json")
    res = json.loads(results.read_text())
    assert res["policy"] == policy and res["data"] == "fluent" and res["profile"] == "smoke"
    assert res["encoder"] and res["config_hash"] and "torch" in res["versions"]
    assert len(res["trials"]) == PROFILES["smoke"].trials * len(TASKS)
    for trial in res["trials"]:
        assert trial["task"] in TASKS and trial["level"] == "easy" and trial["seed"] >= 10**9
        assert 0 < trial["steps"] <= PROFILES["smoke"].max_steps
        assert {"grasped", "placed", "alignment"} <= trial["reached"].keys()  # stack_bowls' conditions
    assert res["table"]["overall"]["trials"] == len(res["trials"])
    reached = res["table"]["per_task"]["stack_bowls"]["reached"]
    assert reached["alignment"] == np.mean([t["reached"]["alignment"] for t in res["trials"]])
    assert [p.split("/")[-2:] for p in res["data_files"]] == [[t, "fluent.h5"] for t in TASKS]
    assert results.parent.name.endswith(res["config_hash"])
    assert "overall" in capsys.readouterr().out
    if policy == "stair":
        assert "AutoencoderKLWan" in res["encoder"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--policy", "stairz"], "Unknown policy 'stairz'"),
        (["--policy", "baseline", "--profile", "huge"], "Unknown profile 'huge'"),
        (["--policy", "baseline", "--data", "slow"], "--data must be one of"),
    ],
)
def test_bad_run_arguments_fail_in_one_line(argv, message, tmp_path, capsys):
    assert main(["train", *argv, "--out", str(tmp_path), "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err


def test_resample_by_sampling_draws_critical_frames_lambda_times_as_often(data_dir):
    from stair_bench.data.dataset import DemoDataset
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import ensure_data

    (path,) = ensure_data(TASKS, "fluent", get_profile("smoke"), data_dir / "smoke")
    ds = DemoDataset(path, horizon=8, clip_offsets=(0,), key_window=10)
    sampling = ResampleConfig(enabled=True, lambda_=4.0, mode="sampling")
    batches = _batches([ds], sampling, batch_size=4000, seed=0)
    window = np.concatenate([d["key_weight"] for d in ds.demos]).astype(bool)
    idx = batches.rng.choice(len(ds), 200_000, p=batches.p)
    per_frame_inside = np.isin(idx, np.flatnonzero(window)).mean() / window.sum()
    per_frame_outside = np.isin(idx, np.flatnonzero(~window)).mean() / (~window).sum()
    assert per_frame_inside / per_frame_outside == pytest.approx(4.0, rel=0.1)
    assert "weight" not in batches.next()  # sampling replaces the loss weights
    # in loss mode each sample carries Eq. 2's weight of its frame
    from stair_bench.data.resample import resample_weights

    eq2 = np.concatenate([resample_weights(d["key_moment"], 10, 4.0) for d in ds.demos])
    loss = _batches([ds], dataclasses.replace(sampling, mode="loss"), 512, seed=1)
    state = loss.state()
    weights = loss.next()["weight"]
    loss.restore(state)
    assert np.array_equal(weights.numpy(), eq2[loss.rng.integers(0, len(ds), 512)])


def test_eval_with_workers_gives_the_same_trials(tmp_path, data_dir):
    from stair_bench.harness.evaluate import evaluate

    run = train_mod.train("bc", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    one = json.loads(evaluate(run, trials=2, device="cpu", progress=False).read_text())["trials"]
    two = json.loads(evaluate(run, trials=2, device="cpu", progress=False, workers=2).read_text())["trials"]
    assert one == two and len(one) == 2


def test_a_new_policy_is_a_preset_file_and_a_module(tmp_path, data_dir):
    preset = tmp_path / "mean.toml"
    preset.write_text('model = "tests.fixtures.mean_policy:MeanPolicy"\n')
    assert main(["run", "--policy", str(preset), "--profile", "smoke", "--tasks", *TASKS, "--device", "cpu",
                 "--out", str(tmp_path / "runs"), "--data-dir", str(data_dir)]) == 0  # fmt: skip
    (results,) = (tmp_path / "runs").glob("mean-*/results.json")
    assert json.loads(results.read_text())["policy"] == "mean"
    # ... and the report shows it as a row of its own, beside the paper's rows
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")]) == 0
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "| mean/fluent | 0% [0, 79] (0/1)" in text or "| mean/fluent | 100% [21, 100] (1/1)" in text
    assert (tmp_path / "rep" / "table2_smoke.png").stat().st_size > 1000
    assert (tmp_path / "rep" / "coverage_smoke.png").exists()
    assert (tmp_path / "rep" / "loss_smoke.png").stat().st_size > 1000  # the run's training loss
    assert "![Training loss](loss_smoke.png)" in text
    bad = tmp_path / "bad.toml"
    bad.write_text('model = "tests.fixtures.mean_policy:Nope"\n')
    assert main(["train", "--policy", str(bad), "--profile", "smoke", "--tasks", *TASKS,
                 "--out", str(tmp_path / "r2"), "--data-dir", str(data_dir)]) == 2  # fmt: skip


def test_eval_with_temporal_ensembling_records_its_execution(tmp_path, data_dir):
    from stair_bench.harness.evaluate import evaluate

    run = train_mod.train("bc", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    res = json.loads(evaluate(run, trials=1, device="cpu", progress=False, execution="ensemble").read_text())
    assert res["execution"] == "ensemble" and res["trials"][0]["steps"] > 0
    assert main(["eval", str(run), "--execution", "chunky", "--device", "cpu"]) == 2


def test_training_images_are_decoded_into_memory_only_when_they_fit(data_dir):
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import ensure_data, fits_in_memory

    files = ensure_data(TASKS, "fluent", get_profile("smoke"), data_dir / "smoke")
    assert fits_in_memory(files, 32)
    assert not fits_in_memory(files, 32, share=1e-12)


def test_wilson_interval_matches_known_values():
    from stair_bench.harness.report import wilson

    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson(0, 15) == pytest.approx((0.0, 0.2039), abs=1e-4)
    assert wilson(15, 15) == pytest.approx((0.7961, 1.0), abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)


def test_level_plot_takes_cells_at_zero_and_all_successes(tmp_path):
    from stair_bench.harness.report import cell_rates, plot_levels

    trials = [{"task": "stack_bowls", "level": "easy", "success": False}] * 10
    trials += [{"task": "coin_into_safe", "level": "hard", "success": True}] * 7
    rates = cell_rates(trials)
    assert rates["easy"]["k"] == 0 and rates["hard"]["rate"] == 1.0 and rates["middle"]["n"] == 0
    plot_levels([("baseline/fluent", rates, {"easy": 90.0})], tmp_path / "t.png", "t")
    assert (tmp_path / "t.png").stat().st_size > 1000
    from stair_bench.harness.report import paper_results, plot_alpha_success, rate, wilson

    assert wilson(0, 5)[0] == 0.0 and wilson(5, 5)[1] == 1.0  # exact at the ends
    zero = {"task": "stack_lego", "style": "fluent", "alpha": 0.1, **rate(trials[:5])}
    plot_alpha_success([zero], paper_results(), tmp_path / "a.png")
    assert (tmp_path / "a.png").stat().st_size > 1000


def test_a_row_on_fewer_tasks_says_so_in_the_level_figure():
    from stair_bench.harness.report import bar_labels, cell_rates

    def trials(tasks):
        return [{"task": t, "level": "middle", "success": i % 2 == 0} for t in tasks for i in range(4)]

    full = cell_rates(trials(["stack_bowls", "insert_flowers", "insert_pen_cap", "open_lock"]))
    part = cell_rates(trials(["insert_flowers", "insert_pen_cap"]))
    labels = bar_labels([("baseline/fluent", full, {}), ("baseline/deliberate_no_pause", part, {})])
    assert labels == ["baseline/fluent (sim)", "baseline/deliberate_no_pause (sim, 2 of 4 tasks)"]
    assert bar_labels([("a", part, {}), ("b", part, {})]) == ["a (sim)", "b (sim)"]


def test_partial_credit_pools_alignment_and_key_conditions_over_tasks():
    from stair_bench.harness.report import progress, progress_table

    trials = [
        {"task": "stack_bowls", "reached": {"grasped": True, "placed": False, "alignment": True}},
        {"task": "open_lock", "reached": {"key_grasped": True, "lock_held": True, "open": True, "alignment": False}},
        {"task": "open_lock", "success": False},  # recorded by an older version: left out
    ]
    p = progress(trials)
    assert (p["alignment"]["k"], p["alignment"]["n"]) == (1, 2)
    assert p["conditions"] == pytest.approx((0.5 + 1.0) / 2)
    lines = progress_table({"x/fluent": {"trials": trials}}, ["x/fluent"])
    assert lines[-1] == "| **overall** | 1/2 [9, 91]; conditions met 75% |"
    assert "| open_lock | 0/1 (key_grasped 1, lock_held 1, open 1) |" in lines


def test_the_ends_of_failed_trials_count_drops_and_misses_per_task():
    from stair_bench.harness.report import ends_table

    def trial(success, grasped_end, entry):
        return {"task": "insert_pen_cap", "success": success, "entry_pose_error": entry,
                "reached": {"pen_grasped": True, "cap_grasped": True, "alignment": entry is not None},
                "final_conditions": {"pen_grasped": True, "cap_grasped": grasped_end}}  # fmt: skip

    trials = [
        trial(False, False, [0.003, 0.004, 0.01, 0.0]),  # let the cap go after entering, 5 mm off
        trial(False, True, None),  # still holding, never entered
        trial(True, False, [0.001, 0.0, 0.01, 0.0]),  # released on success: not a failure
        {"task": "insert_pen_cap", "success": False, "reached": {}},  # an older record: left out
    ]
    lines = ends_table({"x/fluent": {"trials": trials}}, ["x/fluent"])
    assert lines[-1] == "| insert_pen_cap | 2 failed: let go 1, never entered 1; entry 3.0 mm |"


def test_report_on_nothing_or_a_broken_results_file_fails_in_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "no results.json" in capsys.readouterr().err
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "results.json").write_text("{not json")
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not a stair-bench results file" in err


def test_a_curation_method_is_a_weights_function_in_a_preset(data_dir):
    from stair_bench.data.dataset import DemoDataset
    from stair_bench.errors import ConfigError
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import ensure_data

    (path,) = ensure_data(TASKS, "fluent", get_profile("smoke"), data_dir / "smoke")
    ds = DemoDataset(path, horizon=8, clip_offsets=(0,))
    phase = np.concatenate([d["phase"] for d in ds.demos])
    rs = ResampleConfig(enabled=True, weights="tests.fixtures.curation:alignment_only")
    sampling = _batches([ds], dataclasses.replace(rs, mode="sampling"), 256, seed=0)
    drawn = sampling.rng.choice(len(ds), 1000, p=sampling.p)
    assert (phase[drawn] == 1).all()  # only alignment frames are drawn
    loss = _batches([ds], rs, 64, seed=0)
    state = loss.state()
    batch = loss.next()
    loss.restore(state)
    idx = loss.rng.integers(0, len(ds), 64)
    assert torch.equal(batch["weight"], torch.from_numpy((phase[idx] == 1).astype(np.float32)))
    bad = ResampleConfig(enabled=True, weights="tests.fixtures.curation:wrong_length")
    with pytest.raises(ConfigError, match=r"must return \d+ finite, non-negative weights"):
        _batches([ds], bad, 8, seed=0)
    with pytest.raises(ConfigError, match="cannot load it"):
        _batches([ds], ResampleConfig(enabled=True, weights="nope:f"), 8, seed=0)


def test_damaged_or_foreign_checkpoints_fail_in_one_line(tmp_path, capsys):
    (tmp_path / "checkpoint.pt").write_bytes(b"\x00garbage" * 10)
    assert main(["eval", str(tmp_path), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not a readable checkpoint" in err
    torch.save({"weights": 1}, tmp_path / "checkpoint.pt")
    assert main(["eval", str(tmp_path), "--device", "cpu"]) == 2
    assert "not a stair-bench checkpoint" in capsys.readouterr().err


def test_a_checkpoint_of_another_model_version_fails_in_one_line(tmp_path, data_dir, capsys):
    run = train_mod.train("bc", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    state["model"]["action_norm.mean"] = state["model"].pop("action_norm.norm.mean")  # an older layout
    state.pop("sha256")  # as written before checkpoints carried a digest
    torch.save(state, run / "checkpoint.pt")
    capsys.readouterr()
    assert main(["eval", str(run), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "do not fit this version's model" in err


def test_a_bit_flipped_in_a_checkpoints_weights_fails_its_checksum(tmp_path, data_dir, capsys):
    """A checkpoint carries the digest of everything in it, as demo files do of their arrays:
    one flipped bit in one weight (a file torch still reads) is refused, not evaluated."""
    run = train_mod.train("bc", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    assert main(["eval", str(run), "--device", "cpu", "--trials", "1"]) == 0
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    weight = next(v for v in state["model"].values() if v.dtype == torch.float32 and v.numel() > 10)
    weight.view(-1)[3:4].view(torch.int32).bitwise_xor_(1 << 20)
    torch.save(state, run / "checkpoint.pt")
    capsys.readouterr()
    assert main(["eval", str(run), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "do not match their checksum" in err


def test_report_finds_the_data_of_runs_that_did_not_record_it(tmp_path, data_dir, capsys):
    from stair_bench.harness.config import get_profile
    from stair_bench.harness.data import ensure_data
    from stair_bench.harness.report import report

    ensure_data(TASKS, "fluent", get_profile("smoke"), data_dir / "smoke")
    trial = {"task": "stack_bowls", "level": "easy", "seed": 10**9, "success": True, "steps": 9}
    res = {"policy": "baseline", "data": "fluent", "profile": "smoke", "trials": [trial], "train_steps": 20}
    (tmp_path / "runs" / "old").mkdir(parents=True)
    (tmp_path / "runs" / "old" / "results.json").write_text(json.dumps(res))
    text = report(tmp_path / "runs", tmp_path / "rep", figures=False, data_dir=data_dir).read_text()
    assert "| baseline/fluent | 100% [21, 100] (1/1) | 90.0%" in text
    assert "stack_bowls     fluent" in text  # its data, found under data_dir/smoke
    # a run that recorded what it trained on: data_dir's file is used only if it is those demos
    record = {"task": "stack_bowls", "episodes": 1, "digest": "0" * 16, "path": "gone.h5"}
    (tmp_path / "runs" / "old" / "config.json").write_text(json.dumps({"data_files": [record]}))
    text = report(tmp_path / "runs", tmp_path / "rep", figures=False, data_dir=data_dir).read_text()
    assert "stack_bowls     fluent" not in text and "holds other demos than" in capsys.readouterr().err


def test_probe_measures_chunk_error_and_whether_stair_uses_its_condition(tmp_path, data_dir, capsys):
    from stair_bench.errors import ConfigError
    from stair_bench.harness.probe import probe

    run = train_mod.train("stair", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    res = probe(run, frames=4)
    row = res["tasks"]["stack_bowls"]
    assert row["frames"] == 4 and row["alignment_frames"] == 2  # half from the alignment phase
    assert -1 <= row["match"] <= 1 and -1 <= row["spread"] <= 1
    errors = ("hold", "hold_alignment", "policy", "policy_alignment", "policy_transport", "true_error")
    errors += ("shuffled_error",)
    assert all(np.isfinite(row[k]) and row[k] > 0 for k in errors)
    # all frames' error is the frame-weighted mean of the two phases' (equal step counts unless a chunk runs off)
    assert min(row["policy_alignment"], row["policy_transport"]) <= row["policy"]
    assert row["policy"] <= max(row["policy_alignment"], row["policy_transport"])
    assert probe(run, frames=4) == res  # the same frames and noise every time
    # the training files given as "held-out" demos: the same frames, the same numbers
    same = probe(run, frames=4, demos=data_dir / "smoke")
    assert same["tasks"] == res["tasks"] and same["frames_from"] == "held-out demos"
    with pytest.raises(ConfigError, match=r"no fluent demos of stack_bowls at .*: write them with `stair-bench gen"):
        probe(run, frames=4, demos=tmp_path / "none")
    bc = train_mod.train("bc", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    assert "match" not in probe(bc, frames=2)["tasks"]["stack_bowls"]
    capsys.readouterr()
    assert main(["probe", str(run), "--frames", "3"]) == 0
    out = capsys.readouterr().out
    assert "shuffled" in out and "stack_bowls" in out


def test_a_data_file_made_at_another_image_size_is_never_trained_on(tmp_path, data_dir, monkeypatch, capsys):
    from stair_bench.harness.data import ensure_data

    smoke = PROFILES["smoke"]
    ensure_data(TASKS, "fluent", smoke, data_dir / "smoke")  # made at 32 px
    capsys.readouterr()
    monkeypatch.setitem(PROFILES, "smoke", dataclasses.replace(smoke, image_size=48))
    argv = ["train", "--policy", "bc", "--tasks", *TASKS, "--out", str(tmp_path), "--data-dir", str(data_dir)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "fluent.h5 was generated with config.image_size = 32 (wanted: 48); delete it to regenerate it" in err
    assert not list(tmp_path.glob("*/checkpoint.pt"))


def test_eval_and_probe_read_the_run_not_todays_tables(tmp_path, data_dir, monkeypatch):
    from stair_bench.harness import run as run_mod
    from stair_bench.harness.evaluate import evaluate
    from stair_bench.harness.probe import probe

    run = train_mod.train("baseline", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    config = json.loads((run / "config.json").read_text())
    assert config["profile"] == json.loads(json.dumps(dataclasses.asdict(PROFILES["smoke"])))
    assert config["task_index"]["stack_bowls"] == 0 and len(config["task_index"]) == 6
    assert config["policy"]["resample"] == {
        "enabled": False,
        "radius": 10,
        "lambda": 4.0,
        "mode": "loss",
        "weights": "",
    }
    (f,) = config["data_files"]
    assert (f["task"], f["style"], f["episodes"], f["config"]["image_size"]) == ("stack_bowls", "fluent", 1, 32)
    before = json.loads(evaluate(run, trials=1, device="cpu", progress=False).read_text())
    probed = probe(run, frames=4)
    # today's tables change under the run: another image size and horizon, another task order,
    # another default of the model's sampler
    monkeypatch.setitem(PROFILES, "smoke", dataclasses.replace(PROFILES["smoke"], image_size=16, max_steps=3))
    monkeypatch.setattr(run_mod, "task_index", lambda: {"stack_bowls": 5})
    from stair_bench.policy.base import ModelConfig

    defaults = list(ModelConfig.__init__.__defaults__)
    defaults[[f.name for f in dataclasses.fields(ModelConfig)].index("flow_steps")] = 2
    monkeypatch.setattr(ModelConfig.__init__, "__defaults__", tuple(defaults))
    assert ModelConfig().flow_steps == 2
    after = json.loads(evaluate(run, trials=1, device="cpu", progress=False).read_text())
    assert after["trials"] == before["trials"] and after["config_hash"] == before["config_hash"]
    assert probe(run, frames=4) == probed


def test_training_noise_comes_from_the_runs_generator_and_is_checkpointed(tmp_path, data_dir):
    from stair_bench.policy.base import ModelConfig
    from stair_bench.policy.registry import load_preset

    cfg = ModelConfig(n_tasks=6, **PROFILES["smoke"].model)
    torch.manual_seed(0)
    policy = load_preset("baseline").build(cfg)
    b = 3
    batch = {
        "images": torch.randint(0, 255, (b, 3, 32, 32, 3), dtype=torch.uint8),
        "qpos": torch.randn(b, 14),
        "actions": torch.randn(b, cfg.horizon, 14),
        "action_mask": torch.ones(b, cfg.horizon, dtype=torch.bool),
        "task": torch.zeros(b, dtype=torch.long),
    }
    losses = []
    for junk in (1, 2):
        torch.manual_seed(junk)  # the global generator in another state each time
        policy.noise = torch.Generator().manual_seed(5)
        losses.append(policy.loss(batch).item())
    assert losses[0] == losses[1]
    policy.noise = torch.Generator().manual_seed(6)
    assert policy.loss(batch).item() != losses[0]  # ...and it is what the noise comes from
    run = train_mod.train("baseline", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert isinstance(state["noise"], torch.Tensor) and state["noise"].dtype == torch.uint8


def test_eval_with_no_trials_fails_before_touching_results(tmp_path, data_dir, capsys):
    run = train_mod.train("bc", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    (run / "results.json").write_text('{"kept": true}')
    for n in ("0", "-3"):
        assert main(["eval", str(run), "--trials", n, "--device", "cpu"]) == 2
        assert "--trials must be at least 1" in capsys.readouterr().err
    assert json.loads((run / "results.json").read_text()) == {"kept": True}


def test_non_finite_demo_data_or_loss_stops_training_in_one_line(tmp_path, data_dir, capsys, monkeypatch):
    import shutil

    import h5py

    from stair_bench.data.reader import array_checksums
    from stair_bench.harness.data import ensure_data

    (good,) = ensure_data(TASKS, "fluent", PROFILES["smoke"], data_dir / "smoke")
    capsys.readouterr()
    bad_dir = tmp_path / "bad"
    (bad_dir / "smoke" / "stack_bowls").mkdir(parents=True)
    shutil.copy(good, bad_dir / "smoke" / "stack_bowls" / "fluent.h5")
    with h5py.File(bad_dir / "smoke" / "stack_bowls" / "fluent.h5", "a") as f:  # NaN as written (checksum agrees)
        f["data/demo_0/actions"][5, 3] = np.nan
        f["data/demo_0"].attrs["checksums"] = json.dumps(array_checksums(f["data/demo_0"]))
    argv = ["train", "--policy", "bc", "--tasks", *TASKS, "--out", str(tmp_path / "runs"), "--device", "cpu"]
    assert main([*argv, "--data-dir", str(bad_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "demo_0 has non-finite or impossible values" in err and "['actions']" in err
    with h5py.File(bad_dir / "smoke" / "stack_bowls" / "fluent.h5", "a") as f:  # finite, but no joint goes there
        f["data/demo_0/actions"][5, 3] = 1e30
        f["data/demo_0"].attrs["checksums"] = json.dumps(array_checksums(f["data/demo_0"]))
    assert main([*argv, "--data-dir", str(bad_dir)]) == 2
    assert "impossible values (beyond 10.0 rad) in ['actions']" in capsys.readouterr().err
    from stair_bench.policy.models import BCPolicy

    monkeypatch.setattr(BCPolicy, "loss", lambda self, batch: self.head[0].weight.sum() * float("nan"))
    assert main([*argv, "--data-dir", str(data_dir)]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]  # after the closed progress bar
    assert last.startswith("stair-bench: error: ") and "at step 1: the training loss became nan" in last


def test_a_checkpoint_resumed_on_another_device_or_incomplete_fails_in_one_line(tmp_path, data_dir, capsys):
    run = train_mod.train("baseline", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    argv = ["train", "--policy", "baseline", "--tasks", *TASKS, "--out", str(tmp_path), "--device", "cpu"]
    argv += ["--data-dir", str(data_dir)]
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    for change, message in [({"noise_device": "cuda"}, "trained on cuda, resumed on cpu: resume with --device cuda"),
                            ({"noise": None}, "a checkpoint without ['noise'] cannot be resumed")]:  # fmt: skip
        broken = {k: v for k, v in {**state, **change}.items() if v is not None and k != "sha256"}
        broken["step"] = 10  # not finished: train resumes it
        save_checkpoint(run / "checkpoint.pt", broken)  # sealed anew: what is tested is its contents
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert message in err, err


def test_a_training_on_several_image_track_tasks_fits_its_statistics(data_dir):
    """Newer files record states of each task's own width; the image track must not stack them."""
    from stair_bench.data.dataset import DemoDataset
    from stair_bench.harness.data import ensure_data, training_chunks

    files = ensure_data(["stack_bowls", "open_lock"], "fluent", PROFILES["smoke"], data_dir / "smoke")
    stats = training_chunks([DemoDataset(f, horizon=8, cameras=[]) for f in files], 8)
    assert "state" not in stats and stats["chunks"].shape[1:] == (8, 14)
    padded = training_chunks([DemoDataset(f, horizon=8, cameras=[], state_slots=8) for f in files], 8)
    assert padded["state"].shape[1] == 72


def test_a_user_policy_keeps_its_own_batch_keys_on_either_track():
    from stair_bench.policy.base import ModelConfig, Policy

    class Clips(Policy):
        batch_keys = (*Policy.batch_keys, "clip")

    assert Clips(ModelConfig()).batch_keys == ("images", "qpos", "actions", "action_mask", "clip")
    assert Clips(ModelConfig(observation="state")).batch_keys == ("state", "qpos", "actions", "action_mask", "clip")


class _Replay:
    """A stand-in policy that plays back a recorded demo's actions, one chunk of 8 at a time."""

    steps_per_chunk = 8

    def __init__(self, actions: np.ndarray) -> None:
        self.actions, self.t = actions, 0

    def reset(self) -> None:
        self.t = 0

    def act(self, batch, generator=None) -> torch.Tensor:
        idx = np.minimum(np.arange(self.t, self.t + self.steps_per_chunk), len(self.actions) - 1)
        self.t += self.steps_per_chunk
        return torch.from_numpy(self.actions[idx])[None]


@pytest.mark.parametrize("drop_at", [None, 150])
def test_a_trial_records_where_it_entered_the_alignment_and_what_it_still_holds(drop_at):
    """A fluent demo played back as the policy succeeds, entering the alignment region once
    with the bowl near the target, and ends placed and let go; the same demo with the grippers
    opened mid-transport loses the grasp it had reached (a drop) and never enters."""
    from stair_bench.demos.demonstrator import record
    from stair_bench.demos.styles import get_style
    from stair_bench.harness.rollout import drive, make_env

    d = record("stack_bowls", get_style("fluent"), 0, images=False)
    actions = d.frames["actions"].copy()
    if drop_at is not None:
        actions[drop_at:, 6::7] = 0.035  # both grippers open
    profile = PROFILES["smoke-state"]
    env = make_env("stack_bowls", profile)
    obs, _ = env.reset(seed=d.seed)
    r = drive(_Replay(actions), env, obs, 0, d.seed, len(actions) + 30, profile, "cpu")
    assert r["final_conditions"].keys() == r["reached"].keys()
    if drop_at is None:
        assert r["success"] and r["final_conditions"]["placed"] and not r["final_conditions"]["grasped"]  # released
        assert r["entry_pose_error"] is not None and np.hypot(*r["entry_pose_error"][:2]) < 0.01
    else:
        assert not r["success"] and r["reached"]["grasped"] and not r["final_conditions"]["grasped"]
        assert r["entry_pose_error"] is None and not r["reached"]["alignment"]


def test_recovery_lines_pair_each_policy_by_colour_and_tell_data_by_line():
    from stair_bench.harness.report import recovery_style

    pols = ["baseline", "bc", "stair"]
    fl, de = recovery_style("stair/fluent", pols), recovery_style("stair/deliberate", pols)
    assert fl["color"] == de["color"] != recovery_style("baseline/fluent", pols)["color"]
    assert (fl["linestyle"], de["linestyle"]) == ("-", "--")
    assert recovery_style("baseline/deliberate_random", pols)["linestyle"] == ":"
    assert recovery_style("scripted-fluent/fluent", pols)["color"] == "0.55"  # references in grey
    # with the references among the names, as the report passes them: seven policies, seven colours
    many = sorted(
        [
            "baseline",
            "bc",
            "bc_resample",
            "resample",
            "resample_matched",
            "scripted-deliberate",
            "scripted-fluent",
            "stair",
            "stair_state",
        ]
    )
    colours = [recovery_style(f"{p}/fluent", many)["color"] for p in many if not p.startswith("scripted")]
    assert len(set(colours)) == len(colours) and "C7" not in colours  # all distinct, none grey


def test_batched_rollouts_draw_each_trials_own_noise_and_differ_only_by_rounding(tmp_path):
    """K envs stepped side by side with one policy call: each trial's flow noise comes from its
    own generator, so a batched chunk is the single one up to float rounding (the trials that
    then differ, differ by the amplification of that rounding in contact-rich physics)."""
    import torch

    from stair_bench.errors import ConfigError
    from stair_bench.harness.checkpoint import load_run
    from stair_bench.harness.evaluate import evaluate
    from stair_bench.harness.rollout import collate, make_env, observation_batch
    from stair_bench.harness.train import train

    run = train("baseline", "fluent", ["stack_bowls"], "smoke-state", tmp_path / "runs", tmp_path / "data", "cpu",
                progress=False)  # fmt: skip
    model, spec, _, dev = load_run(run, "cpu")
    env = make_env("stack_bowls", spec.profile)
    obs, _ = env.reset(seed=7)
    one = observation_batch(obs, spec.profile.observation, spec.task_index["stack_bowls"], dev, env.task.instruction)
    single = model.act(one, generator=torch.Generator().manual_seed(3))
    batched = model.act(collate([one] * 4), generator=[torch.Generator().manual_seed(3) for _ in range(4)])
    assert batched.shape[0] == 4 and (batched - single).abs().max() < 1e-4
    other = model.act(one, generator=torch.Generator().manual_seed(4))
    assert (other - single).abs().max() > 1e-3  # the noise matters: the test above could fail
    res = json.loads(evaluate(run, 3, "cpu", progress=False, batch=3, protocol="recovery", offsets=(0, 1)).read_text())
    assert sorted((t["seed"], t["m"]) for t in res["trials"]) == sorted(
        (s, m) for s in range(1_500_000_000, 1_500_000_003) for m in (0, 1))  # fmt: skip
    assert res["compute"]["eval"]["batch"] == 3 and all(t["steps"] > 0 for t in res["trials"])
    with pytest.raises(ConfigError, match="--batch must be"):
        evaluate(run, 1, "cpu", progress=False, batch=0)


def test_probe_refuses_demos_other_than_those_the_run_trained_on(tmp_path, data_dir, capsys):
    """`probe --data-dir OTHER` read whatever demos were there: now their content digest must be
    the one the run recorded, or the probe stops in one line."""
    from stair_bench.demos.generate import generate
    from stair_bench.harness.checkpoint import load_run

    run = train_mod.train("bc", "fluent", TASKS, "smoke", tmp_path, data_dir, "cpu", progress=False)
    smoke = PROFILES["smoke"]
    _, spec, _, _ = load_run(run, "cpu")
    obs = spec.observation
    other = tmp_path / "other"
    generate(TASKS[0], "fluent", smoke.episodes, seed=77, out=other / smoke.data_name, image_size=obs["image_size"],
             progress=False, cameras=tuple(obs["cameras"]))  # fmt: skip
    recorded = spec.data_files[0]["path"]
    aside = tmp_path / "aside.h5"
    shutil.move(recorded, aside)  # the run's own file gone: --data-dir is where the probe looks
    capsys.readouterr()
    try:
        assert main(["probe", str(run), "--frames", "2", "--data-dir", str(other)]) == 2
        err = capsys.readouterr().err
        assert "not the demos this run trained on" in err and err.count("\n") == 1
    finally:
        shutil.move(aside, recorded)
    assert main(["probe", str(run), "--frames", "2"]) == 0
