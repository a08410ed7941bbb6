"""Demo files: layout, interruption and resume, clear errors, the torch Dataset, stats, video."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import torch

from stair_bench.cli import main
from stair_bench.data.dataset import DemoDataset
from stair_bench.data.reader import DemoFile, check_header
from stair_bench.data.stats import file_stats
from stair_bench.data.store import SCHEMA, DatasetError, parts_dir
from stair_bench.demos.generate import generate, generator_header
from tests.helpers import header_mismatch_file

TASK = "stack_bowls"  # the quickest scripted demo (~1.5 s state-only)


@pytest.fixture(scope="module")
def state_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen")
    return generate(TASK, "fluent", 2, seed=0, out=out, images=False, progress=False)


@pytest.fixture(scope="module")
def image_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen_img")
    return generate(TASK, "deliberate", 1, seed=3, out=out, image_size=32, progress=False)


def _demo_arrays(path) -> list[dict[str, np.ndarray]]:
    with DemoFile(path) as f:
        return [f.demo(i) for i in range(len(f))]


def test_file_layout_is_robomimic_like(image_file):
    with h5py.File(image_file, "r") as f:
        assert f.attrs["schema"] == SCHEMA and f.attrs["task"] == TASK and f.attrs["style"] == "deliberate"
        assert json.loads(f.attrs["config"])["image_size"] == 32
        assert "mujoco" in json.loads(f.attrs["versions"])
        assert int(f.attrs["attempts"]) >= 1
        g = f["data/demo_0"]
        n = int(g.attrs["num_samples"])
        assert g.attrs["seed"] == 3 and bool(g.attrs["success"])
        for cam in ("primary", "left_wrist", "right_wrist"):
            ds = g[f"obs/{cam}"]
            assert ds.shape == (n, 32, 32, 3) and ds.dtype == np.uint8
            assert ds.chunks == (1, 32, 32, 3) and ds.compression == "gzip"
        assert g["obs/qpos"].shape == (n, 14) and g["actions"].shape == (n, 14)
        assert g["phase"].shape == (n,) and set(np.unique(g["phase"][()])) <= {0, 1}
        assert g["pose_error"].shape == (n, 4) and g["key_moment"].shape == (n,)
        assert g["key_conditions"].shape[0] == n and g["states"].shape[0] == n
    assert not parts_dir(image_file).exists()  # a finished run leaves one self-contained file


def test_generate_resumes_after_kill_9_with_the_same_content(tmp_path, state_file):
    """kill -9 in the middle leaves a valid file with the finished demos; the rerun completes
    it, and the result equals an uninterrupted run's (which also used another worker count)."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "stair_bench.cli", "generate", "--task", TASK, "--style", "fluent"]
    cmd += ["--episodes", "2", "--out", str(out), "--no-images"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = parts_dir(out / TASK / "fluent.h5") / "demo_0.h5"
    deadline = time.time() + 120
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    path = out / TASK / "fluent.h5"
    with DemoFile(path) as f:  # valid, with every finished demo
        assert 1 <= len(f) <= 2
        kept = f.demo(0)
    assert main(cmd[3:]) == 0
    resumed = _demo_arrays(path)
    clean = _demo_arrays(state_file)
    assert len(resumed) == len(clean) == 2
    for a, b in zip(resumed, clean, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert np.array_equal(a[key], b[key]), key
    assert np.array_equal(kept["states"], resumed[0]["states"])
    assert not parts_dir(path).exists()


def test_generate_asked_for_more_extends_a_finished_file(tmp_path, state_file):
    out = tmp_path / "grow"
    generate(TASK, "fluent", 1, out=out, images=False, progress=False)
    path = generate(TASK, "fluent", 2, out=out, images=False, progress=False)
    grown, clean = _demo_arrays(path), _demo_arrays(state_file)
    assert np.array_equal(grown[1]["actions"], clean[1]["actions"])
    with DemoFile(path) as f:
        assert len(f) == 2 and f.attrs["episodes"] == 2


def test_rerunning_a_finished_run_leaves_the_file_alone(tmp_path):
    path = generate(TASK, "fluent", 1, out=tmp_path, images=False, progress=False)
    before = (path.stat().st_mtime_ns, path.read_bytes())
    generate(TASK, "fluent", 1, out=tmp_path, images=False, progress=False)
    assert (path.stat().st_mtime_ns, path.read_bytes()) == before
    assert not parts_dir(path).exists()


def test_resuming_with_another_configuration_is_refused(tmp_path):
    out = tmp_path / "cfg"
    generate(TASK, "fluent", 1, out=out, images=False, progress=False)
    with pytest.raises(DatasetError, match="generated with config"):
        generate(TASK, "fluent", 2, seed=5, out=out, images=False, progress=False)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"not an hdf5 file at all" * 10, "not a readable HDF5 file"),
        (b"", "not a readable HDF5 file"),
    ],
)
def test_a_damaged_file_is_rejected_with_a_clear_message(tmp_path, content, message):
    path = tmp_path / "bad.h5"
    path.write_bytes(content)
    with pytest.raises(DatasetError, match=message):
        DemoFile(path)


def test_a_truncated_file_is_rejected(tmp_path, state_file):
    path = tmp_path / "cut.h5"
    path.write_bytes(state_file.read_bytes()[: state_file.stat().st_size // 2])
    with pytest.raises(DatasetError, match=r"damaged|not a readable"):
        DemoFile(path)


def _flip_byte(path, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0x10]))


def test_bit_rot_in_an_array_fails_its_checksum(tmp_path, state_file):
    """A flipped bit that leaves a finite float (here in the actions) is caught by the CRC the
    writer recorded, in one line naming the demo and the array, before training sees it."""
    path = tmp_path / "rot.h5"
    path.write_bytes(state_file.read_bytes())
    with h5py.File(path, "r") as f:
        ds = f["data/demo_1/actions"]
        offset = ds.id.get_offset() + 4 * 7 + 2  # a middle byte of one float32
        assert not ds.chunks  # contiguous: the offset is the array's own bytes
    _flip_byte(path, offset)
    with DemoFile(path) as f:
        f.demo(0)  # the other demo is whole
        with pytest.raises(DatasetError, match=r"demo_1/actions does not match its checksum"):
            f.demo(1)
    with pytest.raises(DatasetError, match="checksum"):
        DemoDataset(path, cameras=[])
    with DemoFile(path) as f:  # one array read alone (what `stats` does) is checked too
        f.array(0, "actions")
        with pytest.raises(DatasetError, match=r"demo_1/actions does not match its checksum"):
            f.array(1, "actions")


def test_bit_rot_in_an_image_chunk_is_an_error(tmp_path, image_file):
    from stair_bench.data.dataset import read_frame

    path = tmp_path / "rot_img.h5"
    path.write_bytes(image_file.read_bytes())
    with h5py.File(path, "r") as f:
        info = f["data/demo_0/obs/primary"].id.get_chunk_info(2)
    _flip_byte(path, info.byte_offset + info.size // 2)
    with h5py.File(path, "r") as f:
        ds = f["data/demo_0/obs/primary"]
        read_frame(ds, 1)  # another frame's chunk is whole
        with pytest.raises(DatasetError, match="frame 2 is damaged"):
            read_frame(ds, 2)
    with DemoFile(path) as f, pytest.raises(DatasetError, match="damaged"):
        f.demo(0)


def test_foreign_and_other_schema_files_are_rejected(tmp_path):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["data/demo_0/actions"] = np.zeros((3, 7))
    with pytest.raises(DatasetError, match="not a stair-bench demo file"):
        DemoFile(foreign)
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as f:
        f.attrs["schema"] = "stair-bench-demos/0"
        f.create_group("data")
    with pytest.raises(DatasetError, match="regenerate"):
        DemoFile(old)


def test_cli_reports_bad_files_in_one_line(tmp_path, capsys):
    path = tmp_path / "bad.h5"
    path.write_bytes(b"garbage")
    assert main(["stats", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not a readable HDF5 file" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--task", "stack_bowl", "--style", "fluent"], "Unknown task 'stack_bowl'. Did you mean 'stack_bowls'?"),
        (["--task", "stack_bowls", "--style", "fast"], "Unknown style 'fast'"),
    ],
)
def test_generate_with_unknown_names_fails_in_one_line(argv, message, capsys, tmp_path):
    assert main(["generate", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_dataset_serves_chunks_clips_and_weights(image_file):
    ds = DemoDataset(image_file, horizon=8, clip_offsets=(-6, -3, 0))
    with DemoFile(image_file) as f:
        d = f.demo(0)
    n = len(d["actions"])
    assert len(ds) == n
    s = ds[5]
    assert s["images"].shape == (3, 32, 32, 3) and s["clip"].shape == (3, 3, 32, 32, 3)
    assert np.array_equal(s["images"][0].numpy(), d["obs/primary"][5])
    assert np.array_equal(s["clip"][0, 0].numpy(), d["obs/primary"][0])  # 5 - 6 clamps to 0
    assert np.array_equal(s["actions"].numpy(), d["actions"][5:13]) and s["action_mask"].all()
    last = ds[n - 2]  # the chunk runs off the end: padded with the last action, masked
    assert last["action_mask"].tolist() == [True, True] + [False] * 6
    assert np.array_equal(last["actions"][-1].numpy(), d["actions"][-1])
    phases = np.array([int(ds[t]["phase"]) for t in range(n)])
    assert np.array_equal(phases, d["phase"])
    weights = np.array([float(ds[t]["key_weight"]) for t in range(n)])
    for t in np.flatnonzero(d["key_moment"]):
        assert weights[max(0, t - 3) : t + 4].min() == 1.0
    assert 0 < weights.mean() < 1
    mem = DemoDataset(image_file, horizon=8, clip_offsets=(-6, -3, 0), in_memory=True)
    assert all(np.array_equal(mem[7][k], ds[7][k]) for k in s)


def test_dataset_rejects_a_missing_camera(image_file):
    from stair_bench.errors import ConfigError

    with pytest.raises(ConfigError, match="no camera"):
        DemoDataset(image_file, cameras=("top",))


def test_stats_json_and_plot(state_file, image_file, tmp_path, capsys):
    plot = tmp_path / "fig4.png"
    assert main(["stats", str(state_file), str(image_file), "--json", "--plot", str(plot), "--resample", "5,3"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["style"] for r in rows] == ["fluent", "deliberate"]
    for r in rows:
        for key in ("alpha", "frames_transport", "frames_alignment", "success_rate", "attempts", "episodes"):
            assert key in r
        assert 0 < r["alpha"] < 1 and r["dx_std"] > 0 and r["dz_std"] > 0
        eff = r["resample"]["effective_alignment"]
        assert r["frames_alignment"] < eff <= 3 * r["frames_alignment"]
    # the inset as the paper's: fluent, resampling as a set of its own (its bar the effective
    # count, its transport fluent's), then deliberate
    from stair_bench.data.stats import inset_bars

    bars, label = inset_bars(rows[::-1])
    assert [b[0] for b in bars] == ["fluent", "resample", "deliberate"]
    assert bars[1] == ("resample", rows[0]["frames_transport"], rows[0]["resample"]["effective_alignment"])
    assert "lambda 3" in label and inset_bars(rows[1:])[0] == [("deliberate", *bars[2][1:])]
    direct = file_stats(state_file)
    assert direct["episodes"] == 2 and direct["success_rate"] <= 1.0
    assert plot.stat().st_size > 10_000


def test_resample_weights_follow_eq_2():
    from stair_bench.data.resample import critical_window, resample_weights

    key = np.zeros(30, np.uint8)
    key[[5, 20]] = 1
    w = resample_weights(key, 2, 4.0)
    inside = {3, 4, 5, 6, 7, 18, 19, 20, 21, 22}
    assert [t for t in range(30) if w[t] == 4.0] == sorted(inside)
    assert set(np.unique(w)) == {1.0, 4.0}
    assert critical_window(key, 0).sum() == 2 and not critical_window(np.zeros(5), 3).any()
    # the loss of Eq. 2 normalises by the summed weight
    loss = np.arange(30.0)
    eq2 = (w * loss).sum() / w.sum()
    assert eq2 == pytest.approx(np.average(loss, weights=w))


def test_stats_rejects_a_bad_resample_argument(state_file, capsys):
    assert main(["stats", str(state_file), "--resample", "0.5"]) == 2
    assert "radius in frames" in capsys.readouterr().err


def test_video_of_a_recorded_demo(image_file, tmp_path):
    out = tmp_path / "demo.mp4"
    assert main(["video", str(image_file), "--demo", "0", str(out)]) == 0
    import imageio.v2 as imageio

    frames = imageio.mimread(out, memtest=False)
    with DemoFile(image_file) as f:
        n = f.info(0)["num_samples"]
    assert len(frames) == n
    assert frames[0].shape[1] > 3 * frames[0].shape[0] * 0.9  # three views side by side
    assert main(["video", str(image_file), "--demo", "5", str(tmp_path / "x.mp4")]) == 2


def test_a_file_from_another_demonstrator_version_is_refused_with_the_reason(tmp_path):
    """Style fields can stay the same while what a demo records changes (the deliberate
    style's offsets moved to the carry): the version in the header tells such files apart."""
    header = generator_header("stack_bowls", "deliberate", images=False)
    assert header["config"]["demonstrator"] >= 2
    path = header_mismatch_file(tmp_path / "deliberate.h5", header, "demonstrator")
    with h5py.File(path, "r") as f, pytest.raises(DatasetError, match=r"older demonstrator.*DEMONSTRATOR_VERSION"):
        check_header(f, path, header)


def test_batches_without_frames_are_gathered_value_for_value_as_items_stack(state_file, image_file):
    """The state track's batches come from array indexing (`DemoDataset.gather`): the same
    values, dtypes and order as stacking the items, across datasets of other lengths."""
    from stair_bench.data.dataset import DemoDataset
    from stair_bench.data.resample import ResampleConfig
    from stair_bench.harness.data import Batches

    keys = DemoDataset.GATHERED
    sets = [DemoDataset(p, horizon=8, cameras=[], state_slots=8) for p in (state_file, image_file)]
    batches = Batches(sets, ResampleConfig(), 64, 0, keys, [0, 3])
    idx = np.random.default_rng(2).integers(0, len(batches), 64)
    fast = batches._gather(idx)
    items = [batches.dataset[int(i)] for i in idx]
    for k in keys:
        slow = torch.stack([it[k] for it in items])
        assert fast[k].dtype == slow.dtype and torch.equal(fast[k], slow), k
    drawn = Batches(sets, ResampleConfig(), 64, 0, keys, [0, 3]).next()
    assert set(drawn) >= set(keys) and drawn["task"].tolist().count(3) > 0  # both datasets drawn


def test_a_dart_file_trains_on_its_labels_or_on_what_it_executed(tmp_path):
    """One deliberate_dart file, two data conditions: `deliberate_dart` learns its labels,
    `deliberate_dart_executed` what was sent to the env; a run's record names which, and the
    two are different data (digests). A file without executed actions is refused in one line."""
    from stair_bench.errors import ConfigError
    from stair_bench.harness.data import DATA_CONDITIONS, action_key, data_style, describe_files

    assert {"deliberate_dart", "deliberate_dart_executed"} <= set(DATA_CONDITIONS)
    styles = {s: generator_header("stack_lego", s)["config"]["style"] for s in ("deliberate", "deliberate_dart")}
    assert styles["deliberate_dart"]["dart"] and "dart" not in styles["deliberate"]  # older files keep their header
    assert data_style("deliberate_dart_executed") == "deliberate_dart" and action_key("fluent") == "actions"
    offset = next(s for s in range(40) if np.random.default_rng([s, 7]).random() < 0.5)  # deliberate's offset draw
    path = generate("stack_lego", "deliberate_dart", 1, seed=offset, out=tmp_path, images=False, progress=False)
    labels = DemoDataset(path, horizon=4, cameras=[])
    executed = DemoDataset(path, horizon=4, cameras=[], action_key="executed_actions")
    with DemoFile(path) as f:
        d = f.demo(0, images=False)
    assert np.array_equal(labels.demos[0]["actions"], d["actions"])
    assert np.array_equal(executed.demos[0]["actions"], d["executed_actions"])
    assert not np.array_equal(d["actions"], d["executed_actions"])
    (a,), (b,) = describe_files([path], 1), describe_files([path], 1, "executed_actions")
    assert "actions" not in a and b["actions"] == "executed_actions" and a["digest"] != b["digest"]
    plain = generate("stack_lego", "deliberate", 1, seed=offset, out=tmp_path, images=False, progress=False)
    with pytest.raises(ConfigError, match="records no 'executed_actions'"):
        DemoDataset(plain, horizon=4, cameras=[], action_key="executed_actions")
