"""`stair-bench export --format lerobot`: a LeRobotDataset v3 folder that the format's checker
accepts and that reads back to the demo files' numbers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stair_bench.cli import main
from stair_bench.data.reader import DemoFile
from stair_bench.errors import ConfigError

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> list[Path]:
    from stair_bench.demos.generate import generate

    out = tmp_path_factory.mktemp("demos")
    return [
        generate(t, "fluent", 1, out=out, image_size=32, cameras=("primary", "right_wrist"), progress=False)
        for t in ("stack_bowls", "insert_pen_cap")
    ]


@pytest.fixture(scope="module")
def exported(demos, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot")
    assert main(["export", *map(str, demos), "--format", "lerobot", "--out", str(out), "--quiet"]) == 0
    return out / "fluent"


def test_the_format_checker_finds_no_errors(exported):
    doctor = Path(sys.executable).with_name("lerobot-doctor")
    if not doctor.exists():
        pytest.skip("lerobot-doctor is not installed (the dev extra installs it)")
    result = subprocess.run([str(doctor), str(exported), "--json"], capture_output=True, text=True, timeout=300)
    report = json.loads(result.stdout)
    assert report["format_version"] == "v3" and report["total_episodes"] == 2
    failed = [(c["name"], m["message"]) for c in report["checks"] for m in c["messages"] if m["severity"] == "FAIL"]
    assert not failed, failed


def test_it_reads_back_to_the_demo_files(exported, demos):
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 and info["total_tasks"] == 2
    assert set(info["features"]) >= {"observation.state", "action", "observation.images.primary", "phase", "demo.seed"}
    data = pq.read_table(next((exported / "data").rglob("*.parquet")))
    episodes = pq.read_table(next((exported / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    tasks = pq.read_table(exported / "meta" / "tasks.parquet").to_pylist()
    assert [t["task"] for t in tasks] == ["put the small bowl into the large bowl", "put the cap on the pen"]
    assert data.num_rows == info["total_frames"] == sum(e["length"] for e in episodes)
    for ep, path in zip(episodes, demos, strict=True):
        with DemoFile(path) as f:
            demo, seed = f.demo(0), f.info(0)["seed"]
        rows = slice(ep["dataset_from_index"], ep["dataset_to_index"])
        column = {k: np.asarray(data.column(k).to_pylist()[rows]) for k in data.column_names}
        np.testing.assert_array_equal(column["action"], demo["actions"].astype(np.float32))
        np.testing.assert_array_equal(column["observation.state"][:, :14], demo["obs/qpos"].astype(np.float32))
        np.testing.assert_array_equal(column["phase"], demo["phase"])
        np.testing.assert_array_equal(column["frame_index"], np.arange(ep["length"]))
        assert (column["demo.seed"] == seed).all() and ep["stair_bench/seed"] == seed
        assert (column["task_index"] == ep["episode_index"]).all()  # one task per file here
        for cam in ("primary", "right_wrist"):
            key = f"observation.images.{cam}"
            path_v = exported / info["video_path"].format(
                video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"], file_index=ep[f"videos/{key}/file_index"]
            )
            with av.open(str(path_v)) as c:
                frames = np.stack([fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)])
            start = round(ep[f"videos/{key}/from_timestamp"] * 30)
            got = frames[start : start + ep["length"]].astype(int)
            # lossless H.264 in YUV 4:4:4: only the colour conversion's rounding is left
            assert got.shape == demo[f"obs/{cam}"].shape
            assert np.abs(got - demo[f"obs/{cam}"]).max() <= 3
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    assert np.allclose(stats["action"]["mean"], np.asarray(data.column("action").to_pylist()).mean(0), atol=1e-5)


def test_an_interrupted_export_leaves_nothing_that_looks_complete(demos, tmp_path, monkeypatch):
    import stair_bench.data.lerobot as lr

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(lr, "_write_meta", boom)
    with pytest.raises(KeyboardInterrupt):
        lr.export_lerobot(demos[:1], tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its partial folder
    (tmp_path / ".fluent.partial-999999999").mkdir()  # what a kill -9 leaves (a dead process's)
    monkeypatch.undo()
    (done,) = lr.export_lerobot(demos[:1], tmp_path, progress=False)  # the rerun starts clean
    assert (done / "meta" / "info.json").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["fluent"]
    with pytest.raises(ConfigError, match="already holds a dataset"):
        lr.export_lerobot(demos[:1], tmp_path, progress=False)


def test_bad_input_fails_in_one_line(demos, tmp_path, capsys):
    assert main(["export", str(tmp_path / "nope.h5"), "--out", str(tmp_path)]) != 0
    assert main(["export", str(tmp_path), "--out", str(tmp_path / "x")]) != 0  # a folder without demo files
    assert main(["export", str(demos[0]), "--out", str(tmp_path / "y"), "--fps", "10"]) != 0
    err = capsys.readouterr().err
    assert "no such file or folder" in err and "no demo files" in err and "recorded at 30 Hz" in err
    assert "Traceback" not in err
    shutil.rmtree(tmp_path / "y", ignore_errors=True)


def test_a_lerobot_policy_is_evaluated_through_the_adapter(tmp_path):
    """The other way round: a policy trained elsewhere (LeRobot's calling convention) runs
    through `stair-bench run` with no training step, one `select_action` per control step."""
    from tests.fixtures.lerobot_standin import HoldStill

    (tmp_path / "pretrained").mkdir()
    (tmp_path / "pretrained" / "config.json").write_text(json.dumps({"n_action_steps": 4}))
    preset = tmp_path / "lerobot_hold.toml"
    preset.write_text(
        'model = "stair_bench.policy.lerobot_adapter:LeRobotAdapter"\n[lerobot]\n'
        f'policy = "tests.fixtures.lerobot_standin:HoldStill"\npath = "{tmp_path / "pretrained"}"\n'
    )
    argv = ["run", "--policy", str(preset), "--profile", "smoke-state", "--tasks", "stack_bowls"]
    assert main([*argv, "--out", str(tmp_path / "runs"), "--data-dir", str(tmp_path / "data"), "--device", "cpu"]) == 0
    (results,) = (tmp_path / "runs").glob("*/results.json")
    res = json.loads(results.read_text())
    assert res["train_steps"] == 0 and "LeRobot policy tests.fixtures.lerobot_standin:HoldStill" in res["encoder"]
    (trial,) = res["trials"]
    assert trial["steps"] == 40 and not trial["success"]  # held still for the whole horizon
    assert HoldStill.calls >= 40 and HoldStill.resets >= 1
    assert {"observation.state", "observation.environment_state", "task"} <= HoldStill.seen


def test_a_demo_file_given_twice_is_refused_and_a_finished_dataset_is_never_replaced(demos, tmp_path, capsys):
    """`export F F` exported every demo twice; two exports into one folder replaced each
    other's datasets. The second is refused, and the first export's dataset is kept."""
    import stair_bench.data.lerobot as lr

    for argv in ([demos[0], demos[0]], [demos[0].parent, demos[0]]):
        assert main(["export", *map(str, argv), "--out", str(tmp_path / "x"), "--quiet"]) == 2
        assert "is given twice" in capsys.readouterr().err
    copy, link = tmp_path / "copy.h5", tmp_path / "link.h5"
    shutil.copy(demos[0], copy)
    os.link(demos[0], link)
    for other in (copy, link):  # the same demos under another name: found by what they are
        assert main(["export", str(demos[0]), str(other), "--out", str(tmp_path / "x"), "--quiet"]) == 2
        assert "is the same demonstration as" in capsys.readouterr().err
    copy.unlink()
    link.unlink()
    assert not (tmp_path / "x").exists()
    (first,) = lr.export_lerobot(demos[:1], tmp_path, progress=False)
    info = (first / "meta" / "info.json").read_bytes()
    with pytest.raises(ConfigError, match="another export finished a dataset there"):  # one that began before it
        lr._export_style(pa, pq, av, "fluent", demos[1:], first, 30, False)
    assert (first / "meta" / "info.json").read_bytes() == info
    assert [p.name for p in tmp_path.iterdir()] == ["fluent"]
