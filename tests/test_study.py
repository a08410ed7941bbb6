"""The study as code: study files, the runner on both executors, the ledger, and reproducibility."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from stair_bench.cli import main
from stair_bench.errors import ConfigError
from stair_bench.study import ledger
from stair_bench.study.runner import plan, run_study
from stair_bench.study.spec import load_study

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "studies" / "smoke.toml"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


MINIMAL = """
name = "t"
profile = "smoke-state"
tasks = ["stack_bowls"]
seeds = [0]
[protocols.full]
trials = 1
[[rows]]
policy = "baseline"
data = "fluent"
"""


def test_the_shipped_studies_plan_their_cells():
    paper = load_study(REPO / "studies" / "paper.toml")
    cells = paper.cells()
    # eleven rows x six tasks (one policy per task on the state track) x three training seeds
    assert len(cells) == 11 * 6 * 3 and len({c.id for c in cells}) == len(cells)
    assert {c.data for c in cells} >= {"deliberate_dart", "deliberate_human"}
    assert len(load_study(REPO / "studies" / "styles.toml").cells()) == 4 * 2 * 3
    assert {c.seed for c in cells} == {0, 1, 2} and all(c.threads == 1 and c.batch == 8 for c in cells)
    assert cells[0].seed == 0 and cells[-1].seed == 2  # every row's first seed comes first
    recovery = {c.row for c in cells if dict(c.protocols).get("recovery")}
    assert recovery == {"baseline/fluent", "baseline/deliberate", "stair/fluent", "stair/deliberate",
                        "bc/fluent", "bc/deliberate"}  # fmt: skip
    ablations = load_study(REPO / "studies" / "ablations.toml").cells()
    assert any(c.profile == "state-steps5000" for c in ablations)
    assert {c.tasks for c in ablations if c.data == "deliberate_no_pause"} == {
        ("insert_flowers",), ("insert_pen_cap",), ("coin_into_safe",)}  # fmt: skip
    assert len(load_study(SMOKE).cells()) == 4


def test_a_mixture_profile_makes_one_cell_per_seed(tmp_path):
    study = load_study(_write(tmp_path, MINIMAL.replace('"smoke-state"', '"smoke"').replace(
        'tasks = ["stack_bowls"]', 'tasks = ["stack_bowls", "stack_lego"]')))  # fmt: skip
    (cell,) = study.cells()
    assert cell.tasks == ("stack_bowls", "stack_lego")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("trials = 1", "trials = 1\ntrails = 3"), "unknown key 'trails' in [protocols.full]"),
        (("seeds = [0]", "seeds = 0"), "seeds must be a list of int"),
        (("seeds = [0]", "seeds = [0, 0]"), "seeds are given twice"),
        (("seeds = [0]", "seeds = [-1]"), "seeds must be in [0, 2^32)"),
        (("[protocols.full]", "[protocols.fll]"), "unknown protocol [protocols.fll]"),
        (('data = "fluent"', 'data = "fluentt"'), "data must be one of"),
        (('policy = "baseline"', 'policy = "baselin"'), "baselin"),
        (('profile = "smoke-state"', 'profile = "smok"'), "Unknown profile 'smok'"),
        (('tasks = ["stack_bowls"]', 'tasks = ["stack_bowl"]'), "Unknown task 'stack_bowl'"),
        (("[protocols.full]", "[protocols.recovery]"), "needs offsets"),
        (("name =", "namee = 1\nname ="), "unknown key 'namee' in [study]"),
    ],
)
def test_a_bad_study_file_fails_in_one_line_naming_it(tmp_path, change, message):
    path = _write(tmp_path, MINIMAL.replace(*change, 1))
    with pytest.raises(ConfigError) as e:
        load_study(path)
    assert message in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)


def test_a_study_file_that_is_not_utf8_or_not_toml_fails_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"name = '\xff'\n")
    assert main(["study", "run", str(bad), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    assert "not UTF-8" in capsys.readouterr().err
    bad.write_text("name = [")
    assert main(["study", "run", str(bad), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    assert "not valid TOML" in capsys.readouterr().err


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """The smoke study on the local executor, two cells at a time."""
    out = tmp_path_factory.mktemp("smoke_local")
    res = run_study(load_study(SMOKE), out, "local", workers=2, progress=False)
    assert res["failed"] == [] and res["run"] == 4
    return out, ledger.index(ledger.read(out / "ledger.jsonl"))


def _outcomes(records: dict) -> dict:
    return {k: (r["outcomes"], r["weights_digest"], r["config_hash"]) for k, r in records.items()}


def test_the_ledger_records_what_a_rerun_must_match(smoke_run):
    _, records = smoke_run
    r = records["smoke-state:baseline/fluent:stack_bowls:seed0"]
    assert r["threads"] == {"train": 1, "eval": 1} and r["machine"]["cpu"] and r["versions"]["torch"]
    assert r["benchmark_version"] == 0 and (len(r["commit"]) == 40 or r["commit"] == "unknown")
    full, rec = r["outcomes"]["full"]["stack_bowls"], r["outcomes"]["recovery"]["stack_bowls"]
    assert full["seed"] == [1_000_000_000, 1_000_000_001] and len(full["success"]) == 2 and "reached" in full
    assert sorted(rec["m"]) == [0, 1] and len(rec["direction"]) == 2 and len(rec["direction"][0]) == 3
    assert "recovery" not in records["smoke-state:bc/fluent:stack_bowls:seed0"]["outcomes"]  # its row asks full only
    assert r["wall_s"]["full"] > 0 and r["wall_s"]["recovery"] > 0


def test_the_same_study_twice_on_one_machine_gives_the_same_trials_and_weights(smoke_run, tmp_path):
    _, first = smoke_run
    res = run_study(load_study(SMOKE), tmp_path, "local", workers=2, progress=False)
    assert res["run"] == 4
    again = ledger.index(ledger.read(tmp_path / "ledger.jsonl"))
    assert _outcomes(again) == _outcomes(first)
    # the two seeds trained different policies: the digest tells runs apart
    assert first["smoke-state:bc/fluent:stack_bowls:seed0"]["weights_digest"] != \
        first["smoke-state:bc/fluent:stack_bowls:seed1"]["weights_digest"]  # fmt: skip


def test_the_ray_executor_finds_the_same_per_trial_outcomes(smoke_run, tmp_path):
    pytest.importorskip("ray", reason="the ray extra (pip install -e '.[ray]'); CI installs it with dev")
    _, local = smoke_run
    res = run_study(load_study(SMOKE), tmp_path, "ray", workers=2, progress=False)
    assert res["failed"] == [] and res["run"] == 4
    assert _outcomes(ledger.index(ledger.read(tmp_path / "ledger.jsonl"))) == _outcomes(local)


def test_a_study_resumes_from_a_ledger_copied_to_a_fresh_folder(smoke_run, tmp_path, capsys):
    _, records = smoke_run
    # two of the four cells carried to a new machine in a committed ledger
    kept = [r for k, r in records.items() if k.endswith("seed0")]
    path = tmp_path / "committed.jsonl"
    for r in kept:
        ledger.append(path, r)
    todo, have = plan(load_study(SMOKE), path)
    assert {c.id for c in have} == {r["cell"]["id"] for r in kept} and len(todo) == 2
    assert main(["study", "run", str(SMOKE), "--out", str(tmp_path / "o"), "--ledger", str(path), "--quiet",
                 "--only", "*seed1"]) == 0  # fmt: skip
    assert "2 cells run, 0 already in" in capsys.readouterr().out  # of the two --only chose
    merged = ledger.index(ledger.read(path))
    assert _outcomes(merged) == _outcomes(records)
    assert main(["study", "run", str(SMOKE), "--out", str(tmp_path / "o"), "--ledger", str(path), "--quiet"]) == 0
    assert "0 cells run, 4 already in" in capsys.readouterr().out


def test_dry_run_prints_the_cells_and_their_cost(smoke_run, capsys):
    out, _ = smoke_run
    assert main(["study", "run", str(SMOKE), "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "4 cells, 4 in the ledger, 0 to run" in text and "smoke-state:baseline/fluent" in text


def test_dry_run_estimates_cells_from_measured_ones_on_this_cpu(smoke_run, tmp_path, capsys):
    _, records = smoke_run
    path = tmp_path / "l.jsonl"
    ledger.append(path, records["smoke-state:baseline/fluent:stack_bowls:seed0"])
    study = _write(tmp_path, MINIMAL.replace("seeds = [0]", "seeds = [0, 5]"))
    assert main(["study", "run", str(study), "--out", str(tmp_path), "--ledger", str(path), "--dry-run",
                 "--only", "seed5"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "1 cells to run" not in text and "to run: 1 cells" in text and "1 of 1 cells from measured cells" in text


def test_a_ledger_of_another_spec_and_an_unmatched_only_are_refused(smoke_run, tmp_path):
    out, _ = smoke_run
    other = _write(tmp_path, Path(SMOKE).read_text().replace("trials = 2", "trials = 3"))
    with pytest.raises(ConfigError, match="run to another spec"):
        plan(load_study(other), out / "ledger.jsonl")
    with pytest.raises(ConfigError, match="matches no cell"):
        plan(load_study(SMOKE), out / "ledger.jsonl", only="nothing-like-this")


def test_merge_joins_ledgers_and_refuses_two_records_of_one_cell(smoke_run, tmp_path, capsys):
    _, records = smoke_run
    a, b, c = (tmp_path / f"{x}.jsonl" for x in "abc")
    rs = list(records.values())
    for r in rs[:3]:
        ledger.append(a, r)
    for r in rs[2:]:
        ledger.append(b, r)
    assert main(["study", "merge", str(a), str(b), "--out", str(c)]) == 0
    assert "4 records; 1 duplicates dropped" in capsys.readouterr().out
    changed = json.loads(json.dumps(rs[0]))
    success = changed["outcomes"]["full"]["stack_bowls"]["success"]
    success[0] = 1 - success[0]
    ledger.append(b, changed)
    assert main(["study", "merge", str(a), str(b), "--out", str(tmp_path / "d.jsonl")]) == 2
    err = capsys.readouterr().err
    assert f"cell {rs[0]['cell']['id']} has two different records" in err and not (tmp_path / "d.jsonl").exists()
    # an existing ledger is never overwritten by a merge that does not read it
    assert main(["study", "merge", str(a), "--out", str(c)]) == 2
    assert "exists and is not among the ledgers merged" in capsys.readouterr().err
    assert len(ledger.read(c)) == 4
    # the same cell recorded under another study's name is the same measurement
    renamed = json.loads(json.dumps(rs[0]))
    renamed["cell"]["study"] = "another"
    assert ledger.same(rs[0], renamed)


def test_a_torn_last_line_is_skipped_and_the_next_append_starts_its_own_line(smoke_run, tmp_path):
    _, records = smoke_run
    rs = list(records.values())
    path = tmp_path / "l.jsonl"
    ledger.append(path, rs[0])
    with open(path, "a") as f:
        f.write(json.dumps(rs[1])[:200])  # a kill mid-append
    assert [r["cell"]["id"] for r in ledger.read(path)] == [rs[0]["cell"]["id"]]
    ledger.append(path, rs[2])
    assert [r["cell"]["id"] for r in ledger.read(path)] == [rs[0]["cell"]["id"], rs[2]["cell"]["id"]]
    path.write_text("not json\n" + path.read_text())
    with pytest.raises(ConfigError, match="line 1 is not a ledger record"):
        ledger.read(path)
    # a whole last record whose newline an editor stripped is kept, not cut as torn
    whole = tmp_path / "w.jsonl"
    whole.write_text(json.dumps(rs[0]))
    ledger.append(whole, rs[1])
    assert [r["cell"]["id"] for r in ledger.read(whole)] == [rs[0]["cell"]["id"], rs[1]["cell"]["id"]]


def test_study_report_from_ledgers_alone_shows_archived_rows_apart(smoke_run, tmp_path, capsys):
    out, _ = smoke_run
    archive = REPO / "assets" / "results" / "ledgers" / "v0-archive.jsonl"
    assert main(["study", "report", str(out / "ledger.jsonl"), str(archive), "--out", str(tmp_path / "r")]) == 0
    text = (tmp_path / "r" / "report.md").read_text()
    assert "| smoke-state:baseline/fluent | 1 | 2 |" in text  # one task, two seeds
    assert "## Archived rows" in text and "| v0-state:baseline/fluent | 6 | 105/300 | yes | 22108ea |" in text
    assert "## Profile `v0-state`" in text and (tmp_path / "r" / "rows.png").exists()
    assert not any(p.name.startswith(".r.") for p in tmp_path.iterdir())  # no temporary folder left


def test_the_archived_ledger_holds_every_published_row_and_its_verdicts(tmp_path):
    from stair_bench.harness.claims import claims
    from stair_bench.study.report import pooled_cells

    records = ledger.read(REPO / "assets" / "results" / "ledgers" / "v0-archive.jsonl")
    assert all(r["archived"] and r["benchmark_version"] == 0 and r["commits"] for r in records)
    full, recovery = pooled_cells(records)
    k = sum(t["success"] for t in full["v0-state:baseline/deliberate"]["trials"])
    assert (k, len(full["v0-state:baseline/deliberate"]["trials"])) == (44, 300)
    verdicts = {c["claim"]: c["verdict"] for c in claims(full, recovery) if c["profile"] == "v0-state"}
    assert verdicts["deliberate > fluent (baseline)"] == "contradicted"
    assert verdicts["STAIR / fluent > baseline / fluent"] == "not separable at this scale"


def test_publish_rewrites_the_results_folder_and_the_readme_block_only(smoke_run, tmp_path):
    from stair_bench.study.report import README_BEGIN, README_END, publish

    out, _ = smoke_run
    root = tmp_path / "repo"
    (root / "assets" / "results").mkdir(parents=True)
    (root / "README.md").write_text(f"# title\n\nintro\n\n{README_BEGIN}\nold\n{README_END}\n\ntail\n")
    publish([out / "ledger.jsonl"], root)
    text = (root / "README.md").read_text()
    assert text.startswith("# title\n\nintro\n\n") and text.endswith("\n\ntail\n") and "old" not in text
    assert "| smoke-state:bc/fluent | stack_bowls | 0% [0%, 0%] | 2 |" in text
    assert (root / "assets" / "results" / "ledgers" / "ledger.jsonl").exists()
    assert (root / "assets" / "results" / "study" / "report.md").exists()
    page = (root / "docs" / "results.md").read_text()
    assert page.startswith("# Results") and "](../assets/results/study/rows.png)" in page
    (root / "README.md").write_text("no markers")
    with pytest.raises(ConfigError, match="no results markers"):
        publish([out / "ledger.jsonl"], root)
    (root / "README.md").write_text(f"{README_BEGIN}\n{README_END}\n")
    other = tmp_path / "elsewhere" / "ledger.jsonl"
    other.parent.mkdir()
    shutil.copy(out / "ledger.jsonl", other)
    with pytest.raises(ConfigError, match=r"two ledgers are named ledger\.jsonl; merge them first"):
        publish([out / "ledger.jsonl", other], root)


def test_a_cell_that_faults_is_one_line_with_its_traceback_kept_and_the_others_go_on(tmp_path, monkeypatch):
    from stair_bench.study import executors

    def boom(cell, out, data_dir):
        raise RuntimeError("a fault deep inside")

    monkeypatch.setattr(executors, "run_cell", boom)
    record, error = executors._guarded(load_study(SMOKE).cells()[0], str(tmp_path), str(tmp_path / "data"))
    assert record is None and error.startswith("RuntimeError: a fault deep inside (traceback in ")
    (log,) = (tmp_path / "failed").iterdir()
    assert "Traceback" in log.read_text() and "a fault deep inside" in log.read_text()


def test_a_record_with_wrong_types_is_refused_in_one_line(smoke_run, tmp_path):
    _, records = smoke_run
    bad = json.loads(json.dumps(next(iter(records.values()))))
    bad["cell"]["seed"] = "zero"
    path = tmp_path / "l.jsonl"
    path.write_text(json.dumps(bad) + "\n")
    with pytest.raises(ConfigError, match="seed must be an integer"):
        ledger.read(path)


def test_threads_are_part_of_a_run_and_of_its_evaluation(tmp_path):
    import torch

    from stair_bench.harness.evaluate import evaluate
    from stair_bench.harness.train import train

    before = torch.get_num_threads()
    one = train("bc", "fluent", ["stack_bowls"], "smoke-state", tmp_path / "runs", tmp_path / "data", "cpu",
                progress=False, threads=1)  # fmt: skip
    two = train("bc", "fluent", ["stack_bowls"], "smoke-state", tmp_path / "runs", tmp_path / "data", "cpu",
                progress=False, threads=2)  # fmt: skip
    assert one != two  # another thread count is another run
    assert json.loads((one / "config.json").read_text())["threads"] == 1
    res = json.loads(evaluate(one, 1, "cpu", progress=False).read_text())
    assert res["compute"]["eval"]["threads"] == 1 and res["compute"]["eval"]["cpu"]
    assert torch.get_num_threads() == before  # restored after training and evaluation
    with pytest.raises(ConfigError, match="--threads must be"):
        evaluate(one, 1, "cpu", progress=False, threads=0)
    shutil.rmtree(tmp_path / "runs")


# --- hostile input: each class a fresh adversary found, one test per class ------------------
def test_a_report_never_deletes_what_is_not_an_earlier_report(smoke_run, tmp_path, capsys):
    out, _ = smoke_run
    study = tmp_path / "study"
    shutil.copytree(out, study)
    lg = study / "ledger.jsonl"
    for target, message in ((study, "holds the ledger"), (lg, "is a file")):
        assert main(["study", "report", str(lg), "--out", str(target)]) == 2
        assert message in capsys.readouterr().err
    assert lg.is_file() and (study / "runs").is_dir()  # untouched
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    assert main(["study", "report", str(lg), "--out", str(other)]) == 2
    assert "not a study report" in capsys.readouterr().err and (other / "mine.txt").read_text() == "keep"
    rep = tmp_path / "rep"
    for _ in range(2):  # an earlier report is replaced whole
        assert main(["study", "report", str(lg), "--out", str(rep)]) == 0
    assert (rep / "report.md").exists() and oct(rep.stat().st_mode & 0o777) != "0o700"


def test_a_ledger_flag_on_a_file_that_is_no_ledger_is_refused_and_the_file_kept(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("my precious notes")  # one line, no newline: not the start of a record
    assert main(["study", "run", str(SMOKE), "--out", str(tmp_path / "o"), "--ledger", str(notes), "--quiet"]) == 2
    assert "not a ledger record" in capsys.readouterr().err and notes.read_text() == "my precious notes"
    deep = tmp_path / "deep.jsonl"
    deep.write_text("[" * 100_000 + "]" * 100_000 + "\n")
    assert main(["study", "merge", str(deep), "--out", str(tmp_path / "m.jsonl")]) == 2
    assert "nested too deeply" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "message"),
    [("", "lacks 'name'"), (MINIMAL.replace('policy = "baseline"\n', ""), "lacks 'policy'"),
     (MINIMAL + "\n[[rows]]\n", "lacks 'policy'"), (MINIMAL.replace("seeds = [0]", "seeds = [0]\n[[rows]]"), "lacks")],
)  # fmt: skip
def test_a_study_file_missing_a_required_key_names_it(tmp_path, capsys, text, message):
    path = _write(tmp_path, text)
    assert main(["study", "run", str(path), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_a_pipe_for_a_study_file_or_a_preset_is_refused_not_waited_on(tmp_path, capsys):
    import os

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    assert main(["study", "run", str(fifo), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    assert "not a regular file" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'x = "\xff"\n')
    path = _write(tmp_path, MINIMAL.replace('policy = "baseline"', f'policy = "{bad}"'))
    assert main(["study", "run", str(path), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    assert "not UTF-8" in capsys.readouterr().err


@pytest.mark.parametrize(
    "edit",
    [
        lambda r: r["cell"].pop("policy"),
        lambda r: r["cell"].__setitem__("policy", 5),
        lambda r: r.__setitem__("benchmark_version", "0"),
        lambda r: r["outcomes"]["full"]["stack_bowls"]["reached"].__setitem__("grasped", [1]),
        lambda r: r["outcomes"]["recovery"]["stack_bowls"].__setitem__("m", ["a", "b"]),
        lambda r: r["outcomes"]["recovery"]["stack_bowls"].__setitem__("handover_failed", []),
        lambda r: r["outcomes"].__setitem__("full", {"no_such_task": r["outcomes"]["full"]["stack_bowls"]}),
    ],
)
def test_a_record_a_report_could_not_read_is_refused_when_read(smoke_run, tmp_path, capsys, edit):
    _, records = smoke_run
    bad = json.loads(json.dumps(records["smoke-state:baseline/fluent:stack_bowls:seed0"]))
    edit(bad)
    path = tmp_path / "l.jsonl"
    path.write_text(json.dumps(bad) + "\n")
    assert main(["study", "report", str(path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and not (tmp_path / "r").exists()


def test_ctrl_c_stops_the_driver_and_its_cells_at_once(tmp_path):
    import os
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "stair_bench.cli", "study", "run", str(SMOKE), "--out", str(tmp_path), "--workers", "2",
         "--quiet"], stderr=subprocess.PIPE, text=True, env=dict(os.environ),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list((tmp_path / "runs").glob("*")) and time.monotonic() < deadline:
        time.sleep(0.2)  # until a cell is training
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 130
    assert "interrupted" in proc.stderr.read()
