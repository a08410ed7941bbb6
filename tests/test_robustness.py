"""Nothing lost, nothing hung: one writer per output, every interruption resumable, a dead
worker told in one line, other data another run, a damaged cache rebuilt (issue 15)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from stair_bench.cli import main
from stair_bench.data.reader import DemoFile
from stair_bench.data.store import parts_dir
from stair_bench.demos import generate as gen
from stair_bench.locks import LockedError, exclusive, lock_path
from stair_bench.workers import WorkerDiedError, cap_workers, results

TASK = "stack_bowls"


# --- locks --------------------------------------------------------------------------------------
def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "x.h5"
    with exclusive(out, "stair-bench generate"):
        with pytest.raises(LockedError, match=rf"x\.h5 is being written by PID {os.getpid()} on .*wait for that one"):
            with exclusive(out):
                pass
    with exclusive(out):  # released with the block
        pass


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    code = f"from stair_bench.locks import exclusive\nwith exclusive({str(out)!r}):\n    print('held', flush=True)\n"
    code += "    import time; time.sleep(60)"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(LockedError, match=f"PID {proc.pid}"):
        with exclusive(out):
            pass
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert lock_path(out).exists()  # stale, and taken over
    with exclusive(out):
        assert str(os.getpid()) in lock_path(out).read_text()


def test_generate_into_a_file_another_generate_is_writing_is_refused(tmp_path, capsys):
    path = gen.output_path(tmp_path, TASK, "fluent")
    with exclusive(path, "stair-bench generate"):
        argv = ["generate", "--task", TASK, "--style", "fluent", "--episodes", "1", "--out", str(tmp_path),
                "--no-images"]  # fmt: skip
        assert main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is being written by PID" in err[0] and "Traceback" not in err[0]
    assert not path.exists()


# --- generate: the pack-and-cleanup window, temporaries, a broken demonstrator ----------------
def test_a_kill_between_pack_and_cleanup_leaves_a_file_every_command_reads(tmp_path, monkeypatch):
    """The packed file is renamed into place, then the process dies before the parts go."""
    real = shutil.rmtree

    def die(path, *a, **k):
        raise KeyboardInterrupt  # killed here

    monkeypatch.setattr("stair_bench.data.store.shutil.rmtree", die)
    with pytest.raises(KeyboardInterrupt):
        gen.generate(TASK, "fluent", 1, out=tmp_path, images=False, progress=False)
    monkeypatch.setattr("stair_bench.data.store.shutil.rmtree", real)
    path = gen.output_path(tmp_path, TASK, "fluent")
    assert parts_dir(path).exists()
    with DemoFile(path) as f:
        assert len(f) == 1
    gen.generate(TASK, "fluent", 2, out=tmp_path, images=False, progress=False)  # the rerun completes it
    with DemoFile(path) as f:
        assert len(f) == 2
    assert not parts_dir(path).exists()


def test_temporary_files_of_a_failed_pack_are_removed_by_the_next_run(tmp_path):
    path = gen.generate(TASK, "fluent", 1, out=tmp_path, images=False, progress=False)
    junk = path.with_name(f".{path.name}.99999.tmp")
    junk.write_bytes(b"\0" * 10_000)  # what a full disk left
    gen.generate(TASK, "fluent", 1, out=tmp_path, images=False, progress=False)
    assert not junk.exists()


def test_a_demonstrator_that_fails_slot_after_slot_stops_with_the_reason(tmp_path, monkeypatch, capsys):
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        return None, gen.MAX_ATTEMPTS, [1, 2, 3, 4]

    monkeypatch.setattr(gen, "make_demo", failing)
    argv = ["generate", "--task", TASK, "--style", "fluent", "--episodes", "50", "--out", str(tmp_path), "--no-images"]
    assert main(argv) != 0
    err = [line for line in capsys.readouterr().err.splitlines() if "slots in a row" in line]
    assert len(err) == 1 and f"{gen.MAX_FAILED_SLOTS} slots in a row failed" in err[0]
    assert len(calls) == gen.MAX_FAILED_SLOTS  # not 50 slots, one after another


# --- worker processes ---------------------------------------------------------------------------
def _square_or_die(x: int) -> int:
    if x < 0:
        time.sleep(1.0)  # the finished jobs' results are read before the kill
        os.kill(os.getpid(), signal.SIGKILL)  # as an OOM kill would
    return x * x


def test_a_killed_worker_is_told_in_one_line_not_waited_for():
    got = []
    t0 = time.time()
    with pytest.raises(
        WorkerDiedError, match=r"worker PID \d+ \(exit code -9\) died \(killed, or out of memory\); kept"
    ):
        for i, r in results(_square_or_die, [1, 2, -1, 4, 5, 6], 2, "test", lambda: f"kept {len(got)}"):
            got.append((i, r))
    assert time.time() - t0 < 60  # told, not waited for (multiprocessing.Pool hung here)
    assert got[:2] == [(0, 1), (1, 4)]


def test_workers_are_capped_at_the_jobs_and_cores_with_a_note(capsys):
    assert cap_workers(64, 3, "eval") <= 3
    assert "capped" in capsys.readouterr().err
    assert cap_workers(1, 10, "eval") == 1
    assert capsys.readouterr().err == ""


# --- the render-mesh cache ----------------------------------------------------------------------
def test_an_altered_render_mesh_cache_entry_is_rebuilt(private_cache):
    from stair_bench.env import StairBenchEnv

    StairBenchEnv(TASK, obs_mode="state")  # builds the entry (or finds it)
    entries = list((private_cache / "render_meshes").glob("*.npz"))
    assert entries
    entry = entries[0]
    with np.load(entry) as z:
        arrays = {k: z[k] for k in z.files}
    size = next(k for k in arrays if k.endswith("/size"))
    arrays[size] = arrays[size] * 3  # loadable, but not what was built
    with open(entry, "wb") as f:
        np.savez_compressed(f, **arrays)
    from stair_bench import render_meshes

    with pytest.raises(ValueError, match="checksum"):
        render_meshes._load(entry)
    env = StairBenchEnv(TASK, obs_mode="state")
    with np.load(entry) as z:  # rebuilt: the original sizes back, a valid checksum
        assert np.allclose(z[size] * 3, arrays[size])
    render_meshes._load(entry)
    env.reset(seed=0)


@pytest.mark.parametrize("damage", ["truncated", "empty", "foreign_npy", "not_zip"])
def test_any_unreadable_render_mesh_entry_is_rebuilt(damage, private_cache):
    """A torn, empty or foreign entry stopped every command, state-only ones too, and stayed
    damaged: any failure to read an entry now rebuilds it."""
    from stair_bench import render_meshes
    from stair_bench.env import StairBenchEnv

    StairBenchEnv(TASK, obs_mode="state")
    (entry,) = list((private_cache / "render_meshes").glob("*.npz"))[:1]
    good = entry.read_bytes()
    if damage == "truncated":
        entry.write_bytes(good[: len(good) // 2])
    elif damage == "empty":
        entry.write_bytes(b"")
    elif damage == "foreign_npy":
        with open(entry, "wb") as f:
            np.save(f, np.arange(5))
    else:
        entry.write_bytes(b"\x00" * 4096)
    env = StairBenchEnv(TASK, obs_mode="state")
    env.reset(seed=0)
    render_meshes._load(entry)  # rebuilt, and valid again


def test_a_mujoco_gl_that_mujoco_refuses_stops_only_what_renders(tmp_path):
    """MUJOCO_GL=bogus made `import mujoco` itself fail, so every command traced. Now a
    state-only command runs and one that renders stops in one line that names the variable."""
    env = {**os.environ, "MUJOCO_GL": "bogus", "STAIR_BENCH_CACHE": str(tmp_path / "cache")}
    base = [sys.executable, "-m", "stair_bench.cli", "generate", "--task", TASK, "--style", "fluent", "--episodes", "1"]
    ok = subprocess.run([*base, "--no-images", "--out", str(tmp_path / "a")], env=env, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr[-500:]
    bad = subprocess.run([*base, "--out", str(tmp_path / "b")], env=env, capture_output=True, text=True)
    (err,) = [line for line in bad.stderr.splitlines() if "error:" in line]
    assert bad.returncode == 2 and "MUJOCO_GL='bogus'" in err and "--no-images" in err, bad.stderr[-500:]
    assert "Traceback" not in bad.stderr and not list((tmp_path / "b").rglob("*.h5"))


@pytest.mark.parametrize("broken", ["cache_dir", "atomic_write"])
def test_a_cache_that_cannot_be_written_warns_and_works_from_memory(broken, tmp_path, monkeypatch):
    """A read-only or full cache folder (simulated: tests may run as root, who writes anywhere)."""
    from stair_bench import render_meshes
    from stair_bench.robot import load_piper_spec

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path))

    monkeypatch.setattr(render_meshes, "cache_dir", (lambda: tmp_path) if broken == "atomic_write" else denied)
    monkeypatch.setattr(render_meshes, "atomic_write", denied)
    with pytest.warns(UserWarning, match="STAIR_BENCH_CACHE"):
        lean = render_meshes.lean_arm(load_piper_spec(), "agilex_piper")
    assert lean.links and lean.collision


# --- eval: a journal of finished trials ---------------------------------------------------------
@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    from stair_bench.harness.train import train

    root = tmp_path_factory.mktemp("robust")
    return train("baseline", "fluent", [TASK], "smoke", root / "runs", root / "data", "cpu", progress=False)


def test_a_killed_eval_keeps_its_trials_and_the_rerun_finishes_only_the_rest(smoke_run, monkeypatch):
    from stair_bench.harness import evaluate as ev

    real, ran = ev._trials, []

    def trial_then_die(group):
        if len(ran) == 2:
            raise KeyboardInterrupt  # killed after two trials
        ran.extend(job[3] for job in group)
        return real(group)

    monkeypatch.setattr(ev, "_trials", trial_then_die)
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(smoke_run, trials=4, device="cpu", progress=False)
    assert not (smoke_run / "results.json").exists()
    lines = (smoke_run / ev.JOURNAL).read_text().splitlines()
    assert len(lines) == 2
    with open(smoke_run / ev.JOURNAL, "a") as f:
        f.write('{"key": {"torn')  # and the kill tore a third line
    ran.clear()
    monkeypatch.setattr(ev, "_trials", lambda group: (ran.extend(j[3] for j in group), real(group))[1])
    path = ev.evaluate(smoke_run, trials=4, device="cpu", progress=False)
    assert len(ran) == 2  # only the two missing trials
    assert not (smoke_run / ev.JOURNAL).exists()  # resume-only: gone once results.json is in
    resumed = json.loads(path.read_text())["trials"]
    fresh = json.loads(ev.evaluate(smoke_run, trials=4, device="cpu", progress=False).read_text())["trials"]
    assert resumed == fresh


def test_eval_of_a_run_that_is_training_is_refused(smoke_run, capsys):
    with exclusive(smoke_run, "stair-bench train"):
        assert main(["eval", str(smoke_run), "--trials", "1", "--device", "cpu"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is being written by PID" in err[-1]


# --- a run's identity includes its data's content ----------------------------------------------
def test_other_data_with_the_same_header_is_another_run(tmp_path, smoke_run):
    import h5py

    from stair_bench.data.reader import array_checksums
    from stair_bench.harness.train import train

    data = tmp_path / "data" / "smoke" / TASK
    data.mkdir(parents=True)
    src = next((smoke_run.parent.parent / "data" / "smoke" / TASK).glob("fluent.h5"))
    shutil.copy(src, data / "fluent.h5")
    same = train("baseline", "fluent", [TASK], "smoke", smoke_run.parent, tmp_path / "data", "cpu", progress=False)
    assert same == smoke_run  # the same data in another folder: the same run
    recorded = json.loads((smoke_run / "config.json").read_text())["data_files"][0]["path"]
    assert str(tmp_path / "data") not in recorded  # which keeps its first record
    with h5py.File(data / "fluent.h5", "r+") as f:  # the same generator header, other (whole) content
        f["data/demo_0/actions"][0] += 0.01
        f["data/demo_0"].attrs["checksums"] = json.dumps(array_checksums(f["data/demo_0"]))
    other = train("baseline", "fluent", [TASK], "smoke", smoke_run.parent, tmp_path / "data", "cpu", progress=False)
    assert other != smoke_run


def test_files_are_written_with_the_users_umask(tmp_path):
    from stair_bench.paths import atomic_write

    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "a.json", lambda tmp: tmp.write_text("{}"))
        assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(old)


def test_an_error_raised_in_a_worker_reaches_the_caller_as_itself():
    from stair_bench.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="Unknown task 'nope'"):
        list(results(_unknown_task, [1, 2], 2, "test", lambda: "nothing"))


def _unknown_task(_: int) -> None:
    from stair_bench.errors import UnknownNameError

    raise UnknownNameError("task", "nope", ["stack_bowls"])


# --- a mistake is one line ---------------------------------------------------------------------
@pytest.fixture
def afile(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    return f


GEN = ["generate", "--task", TASK, "--style", "fluent", "--episodes", "1", "--no-images"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (lambda t, f: [*GEN, "--out", str(f)], "Not a directory"),  # --out is a file
        (lambda t, f: [*GEN, "--out", "/proc/stairbench-test"], "No such file or directory"),
        (lambda t, f: [*GEN, "--seed", "-1", "--out", str(t)], "--seed must be at least 0"),
        (lambda t, f: [*GEN, "--seed", "99999999999999999999", "--out", str(t)], "--seed must be below 2^32"),
        (lambda t, f: [*GEN[:-1], "--image-size", "100000", "--out", str(t)], "image size must be at most"),
        (lambda t, f: ["train", "--policy", "bc", "--profile", "smoke-state", "--device", "tpu", "--out", str(t)],
         "--device must be auto, cpu, cuda or cuda:N"),
        (lambda t, f: ["report", str(f)], "not a folder of runs"),
        (lambda t, f: ["report", str(f.parent), "--with", str(f)], "not a published-rows file"),
        (lambda t, f: ["report", str(f.parent), "--with", str(t / "rows.json")], "no such published-rows file"),
        (lambda t, f: ["bench", "--generation", "--episodes", "0"], "--episodes must be at least 1"),
    ],
)  # fmt: skip
def test_a_mistake_is_one_line_naming_it(argv, message, tmp_path, afile, capsys):
    assert main(argv(tmp_path / "out", afile)) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "out" / TASK / "fluent.h5.parts").exists()  # nothing half-begun


def test_cuda_without_cuda_is_refused_before_any_data_is_made(tmp_path, capsys, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    argv = ["train", "--policy", "bc", "--profile", "smoke-state", "--tasks", TASK, "--device", "cuda"]
    assert main([*argv, "--out", str(tmp_path)]) == 2
    assert "no CUDA" in capsys.readouterr().err and not (tmp_path / "data").exists()


def test_report_on_a_missing_or_broken_folder_writes_nothing(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nothere")]) == 2
    assert not (tmp_path / "nothere").exists()
    run = tmp_path / "runs" / "r"
    run.mkdir(parents=True)
    good = '{"task": "stack_bowls", "level": "easy", "seed": 1, "success": false, "steps": 3}'
    wrong = [  # a string counted as a success, a task that is a number, a run named by a list
        good.replace("false", '"yes"'),
        good.replace('"stack_bowls"', "5"),
        good.replace("3}", '"forty"}'),
    ]
    cases = [b'{"profile": "p", "policy": "a", "data": "b", "trials": 5}', b'{"trials": "\xff\xfe"}']
    cases += [f'{{"profile": "p", "policy": "a", "data": "b", "trials": [{good}, {w}]}}'.encode() for w in wrong]
    cases.append(f'{{"profile": 3, "policy": [1, 2], "data": "b", "trials": [{good}]}}'.encode())
    for content in cases:
        (run / "results.json").write_bytes(content)
        assert main(["report", str(tmp_path / "runs")]) == 2
        err = capsys.readouterr().err
        assert "not a stair-bench results file" in err and "Traceback" not in err
        assert not (tmp_path / "runs" / "report").exists()


def test_probe_frames_and_a_missing_vae_path_are_one_line(tmp_path, capsys):
    from stair_bench.errors import ConfigError
    from stair_bench.harness.probe import probe
    from stair_bench.policy.stair import StairConfig

    with pytest.raises(ConfigError, match="--frames must be >= 1"):
        probe(tmp_path, frames=0)
    with pytest.raises(ConfigError, match="not a folder with a diffusers VAE"):
        StairConfig(vae_path=str(tmp_path / "nonexistent"))


def test_a_vae_folder_without_weights_is_one_line(tmp_path):
    from stair_bench.errors import ConfigError
    from stair_bench.policy.stair import VideoEncoder

    (tmp_path / "config.json").write_text('{"_class_name": "AutoencoderKLWan"}')
    with pytest.raises(ConfigError, match="not a loadable diffusers AutoencoderKLWan"):
        VideoEncoder(str(tmp_path))


def test_a_file_missing_its_attributes_is_refused(tmp_path, afile):
    import h5py

    from stair_bench.data.reader import DemoFile
    from stair_bench.data.store import DatasetError
    from stair_bench.demos.generate import generate

    path = generate(TASK, "fluent", 1, seed=0, out=tmp_path, images=False, progress=False)
    with h5py.File(path, "r+") as f:
        del f.attrs["attempts"]
    with pytest.raises(DatasetError, match=r"lacks the file attributes \['attempts'\]"):
        DemoFile(path)
    with pytest.raises(DatasetError, match="lacks the file attributes"):
        generate(TASK, "fluent", 2, seed=0, out=tmp_path, images=False, progress=False)


def test_video_onto_a_folder_is_refused_before_rendering(tmp_path, capsys):
    assert main(["video", "--task", TASK, str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "is a folder" in err and "Traceback" not in err and not list(tmp_path.iterdir())


def test_a_staged_folder_is_published_whole_or_not_at_all(tmp_path):
    """Reports and exports build in a hidden sibling and take `out`'s place in one rename: a
    failure publishes nothing, and a writer that publishes while another is building is
    replaced whole, never mixed with it (two reports into one folder mixed their figures)."""
    from stair_bench.paths import staged_folder

    out = tmp_path / "report"
    with staged_folder(out) as tmp:
        (tmp / "report.md").write_text("first")
        (tmp / "loss_cpu.png").write_bytes(b"cpu")
    with pytest.raises(RuntimeError), staged_folder(out) as tmp:
        (tmp / "report.md").write_text("half")
        raise RuntimeError("killed halfway")
    assert (out / "report.md").read_text() == "first"
    with staged_folder(out) as a:
        (a / "report.md").write_text("a")
        with staged_folder(out) as b:  # another report finishes while this one is writing
            (b / "report.md").write_text("b")
            (b / "loss_state.png").write_bytes(b"state")
        assert (out / "report.md").read_text() == "b"
        (a / "loss_cpu.png").write_bytes(b"a-cpu")
    assert sorted(p.name for p in out.iterdir()) == ["loss_cpu.png", "report.md"]
    assert (out / "report.md").read_text() == "a" and (out / "loss_cpu.png").read_bytes() == b"a-cpu"
    assert [p.name for p in tmp_path.iterdir()] == ["report"]  # no partial or old folder left


def test_report_replaces_only_an_earlier_report(tmp_path, capsys):
    run = tmp_path / "runs" / "r"
    run.mkdir(parents=True)
    trial = '{"task": "stack_bowls", "level": "easy", "seed": 1, "success": false, "steps": 3}'
    (run / "results.json").write_text(f'{{"profile": "p", "policy": "a", "data": "b", "trials": [{trial}]}}')
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "todo.txt").write_text("keep")
    assert main(["report", str(tmp_path / "runs"), "--out", str(mine)]) == 2
    assert "not a report" in capsys.readouterr().err and (mine / "todo.txt").read_text() == "keep"
    for _ in range(2):  # a new folder, then that report again: replaced whole
        assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "report.md").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes", "rep", "runs"]


# --- a lock file is advice: a writer trusts nothing it did not write ------------------------------
@pytest.mark.parametrize("removed", ["lock", "parts", "one_part"])
def test_a_writer_whose_lock_or_parts_are_removed_stops_and_repair_keeps_the_intact_demos(
    removed, tmp_path, capsys, monkeypatch
):
    """Deleting a live lock file or the `.parts/` folder let a second writer in or took the
    demos from under the first, which then reported success on a damaged file and every rerun
    traced. Now the writer stops in one line before its next change, a rerun that finds parts
    missing stops too, both name `repair`, and `repair` keeps exactly the intact demos."""
    from stair_bench.data import store
    from stair_bench.data.reader import DemoFile
    from stair_bench.locks import lock_path

    out = tmp_path / "data"
    path = out / TASK / "fluent.h5"
    argv = ["generate", "--task", TASK, "--style", "fluent", "--episodes", "3", "--no-images", "--out", str(out)]
    real_append = store.DemoWriter.append

    def append_then_disturb(self, demo, attempts, failed):
        real_append(self, demo, attempts, failed)
        if self.count == 2:
            if removed == "lock":
                lock_path(path).unlink()
            elif removed == "parts":
                shutil.rmtree(store.parts_dir(path))
            else:
                (store.parts_dir(path) / "demo_0.h5").unlink()

    monkeypatch.setattr(store.DemoWriter, "append", append_then_disturb)
    assert main(argv) == 2
    err = capsys.readouterr().err
    expect = {
        "lock": "was removed or replaced while this process held it",
        "parts": "changed while this writer held it",
        "one_part": "demo_0's part fluent.h5.parts/demo_0.h5 is missing or damaged, so nothing was packed",
    }
    assert expect[removed] in err and "Traceback" not in err, err
    monkeypatch.undo()
    if removed == "lock":  # nothing was lost: the rerun goes on from the two demos
        assert main(argv) == 0
    else:
        assert main(argv) == 2  # it will not resume on demos that are gone
        assert "`stair-bench repair" in capsys.readouterr().err
        assert main(["repair", str(path)]) == 0
        printed = capsys.readouterr().out
        assert printed.count("dropped demo_") == (2 if removed == "parts" else 1)
        with DemoFile(path) as f:
            kept = 0 if removed == "parts" else 2  # one_part: the third demo was made, then the pack refused
            assert len(f) == kept
            assert int(f.attrs["attempts"]) == kept + len(json.loads(f.attrs["failed_seeds"]))  # no phantom tries
            assert len(json.loads(f.attrs["repaired"])) == (2 if removed == "parts" else 1)
        assert main(argv) == 0
    with DemoFile(path) as f:
        assert len(f) == 3 and len({f.info(i)["seed"] for i in range(3)}) == 3
        for i in range(3):
            f.demo(i)  # every array against its checksum
    assert not store.parts_dir(path).exists()
    assert main(["repair", str(path)]) == 0 and "nothing dropped" in capsys.readouterr().out


def _limited(size: int):
    """A child's file-size limit (RLIMIT_FSIZE): any write past `size` bytes fails with EFBIG,
    as a full disk fails with ENOSPC, and no test needs a small filesystem to be mounted."""
    import resource

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the error, not the signal that would kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))

    return apply


@pytest.mark.parametrize("writer", ["demo_part", "checkpoint"])
def test_a_full_disk_is_one_line_and_leaves_no_partial_output(writer, tmp_path, private_cache):
    env = {**os.environ, "STAIR_BENCH_CACHE": str(private_cache)}
    cli = [sys.executable, "-m", "stair_bench.cli"]
    data = tmp_path / "data"
    if writer == "demo_part":
        argv = [
            *cli,
            "generate",
            "--task",
            TASK,
            "--style",
            "fluent",
            "--episodes",
            "2",
            "--no-images",
            "--out",
            str(data),
        ]
    else:
        from stair_bench.harness.config import PROFILES
        from stair_bench.harness.data import ensure_data

        smoke = PROFILES["smoke-state"]
        ensure_data([TASK], "fluent", smoke, data / smoke.data_name, progress=False)  # made here, unlimited
        argv = [*cli, "train", "--policy", "bc", "--profile", "smoke-state", "--tasks", TASK,
                "--out", str(tmp_path / "runs"), "--data-dir", str(data)]  # fmt: skip
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, preexec_fn=_limited(20_000), timeout=600)
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert proc.returncode == 2 and len(errors) == 1 and "File too large" in errors[0], proc.stderr[-800:]
    assert "Traceback" not in proc.stderr and "run the same command again" in errors[0]
    left = sorted(p.name for p in tmp_path.rglob("*") if p.is_file())
    if writer == "demo_part":
        assert not list(tmp_path.rglob("*.h5")) and not list(tmp_path.rglob("*.parts")), left
    else:
        assert not list(tmp_path.rglob("checkpoint.pt")) and not [n for n in left if n.endswith(".pt")], left
    assert not [n for n in left if n.endswith(".tmp")], left


@pytest.mark.parametrize("found", ["a_users_file", "a_foreign_part"])
def test_a_parts_folder_this_writer_did_not_make_is_left_alone(found, tmp_path, capsys):
    """A `.parts/` folder with no index, holding a file no writer makes or a part that is not a
    demo, was taken over: the bad part deleted, the folder (and the user's file) removed at the
    pack. Now the writer stops in one line and touches nothing."""
    from stair_bench.data.store import parts_dir

    path = tmp_path / TASK / "fluent.h5"
    parts = parts_dir(path)
    parts.mkdir(parents=True)
    planted = parts / ("notes.txt" if found == "a_users_file" else "demo_0.h5")
    planted.write_bytes(os.urandom(2048))
    argv = ["generate", "--task", TASK, "--style", "fluent", "--episodes", "1", "--no-images", "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    message = "which no writer of fluent.h5 makes" if found == "a_users_file" else "is not an intact demo part"
    assert message in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert planted.exists() and not path.exists()


def test_extending_a_finished_file_keeps_its_demos_out_of_the_parts_folder(tmp_path, capsys, monkeypatch):
    """Appending to a finished file moved it into `.parts/`, so clearing that folder under the
    writer lost the demos that were already finished. They now wait beside the file."""
    from stair_bench.data import store
    from stair_bench.data.reader import DemoFile

    argv = ["generate", "--task", TASK, "--style", "fluent", "--no-images", "--out", str(tmp_path)]
    path = tmp_path / TASK / "fluent.h5"
    assert main([*argv, "--episodes", "2"]) == 0
    real_append = store.DemoWriter.append

    def append_then_clear(self, demo, attempts, failed):
        real_append(self, demo, attempts, failed)
        shutil.rmtree(store.parts_dir(path))  # the scratch folder, cleared under the writer

    monkeypatch.setattr(store.DemoWriter, "append", append_then_clear)
    assert main([*argv, "--episodes", "4"]) == 2
    assert "changed while this writer held it" in capsys.readouterr().err
    monkeypatch.undo()
    assert main(["repair", str(path)]) == 0 and "2 intact demos" in capsys.readouterr().out
    assert main([*argv, "--episodes", "4"]) == 0
    with DemoFile(path) as f:
        assert len(f) == 4
        for i in range(4):
            f.demo(i)
    assert sorted(p.name for p in path.parent.iterdir()) == ["fluent.h5", "fluent.h5.lock"]
