"""The claims table: one-sided tests and verdicts over synthetic rows."""

from __future__ import annotations

import pytest

from stair_bench.harness.claims import claims, trials_needed


def _trials(k: int, n: int, level: str = "easy", m: int | None = None) -> list[dict]:
    out = [{"success": i < k, "level": level, "task": "t"} for i in range(n)]
    if m is not None:
        for t in out:
            t["m"] = m
    return out


def _cells(rows: dict[str, list[dict]]) -> dict[str, dict]:
    return {f"state:{k}": {"trials": v} for k, v in rows.items()}


def test_a_clear_gain_is_supported_its_reverse_contradicted_and_a_tie_not_separable():
    got = {c["claim"]: c for c in claims(_cells({
        "baseline/deliberate": _trials(30, 50), "baseline/fluent": _trials(10, 50),
        "resample/fluent": _trials(2, 50), "stair/fluent": _trials(11, 50)}))}  # fmt: skip
    assert got["deliberate > fluent (baseline)"]["verdict"] == "supported"
    assert got["deliberate > fluent (baseline)"]["p"] < 1e-4
    assert got["resample > fluent"]["verdict"] == "contradicted"
    tie = got["STAIR / fluent > baseline / fluent"]
    assert tie["verdict"] == "not separable at this scale" and tie["trials_needed"] > 1000
    assert "STAIR / deliberate > baseline / deliberate" not in got  # its rows do not exist
    assert "resample at a matched alignment budget > fluent" not in got
    got = {c["claim"]: c for c in claims(_cells({
        "baseline/deliberate": _trials(30, 50), "baseline/fluent": _trials(10, 50),
        "resample_matched/fluent": _trials(25, 50)}))}  # fmt: skip
    assert got["resample at a matched alignment budget > fluent"]["verdict"] == "supported"
    assert got["deliberate > resample at a matched alignment budget"]["verdict"] == "not separable at this scale"


def test_the_hard_easy_contrast_and_the_recovery_drop_are_bootstrapped():
    rows = {"baseline/deliberate": _trials(25, 30, "hard") + _trials(20, 30, "easy"),
            "baseline/fluent": _trials(5, 30, "hard") + _trials(18, 30, "easy")}  # fmt: skip
    got = {c["claim"]: c for c in claims(_cells(rows))}
    assert got["deliberate gain larger on hard than on easy tasks"]["verdict"] == "supported"
    rec = {"baseline/deliberate": _trials(18, 20, m=0) + _trials(16, 20, m=2),
           "baseline/fluent": _trials(18, 20, m=0) + _trials(3, 20, m=2)}  # fmt: skip
    got = {c["claim"]: c for c in claims({}, _cells(rec))}
    assert got["baseline: deliberate loses less from m = 0 to m = 2 than fluent"]["verdict"] == "supported"


def test_trials_needed_grows_as_the_gap_shrinks():
    assert trials_needed(0.5, 0.3) < trials_needed(0.5, 0.45)
    assert trials_needed(0.2, 0.2) is None


def _results(run, policy: str, data: str, wins: dict[str, int], n: int, protocol: str = "full") -> None:
    import json

    levels = {"stack_bowls": "easy", "open_lock": "hard"}
    offsets = (0, 2) if protocol == "recovery" else (None,)
    trials = [{"task": t, "level": levels[t], "seed": 10**9 + i, "success": i < k, "steps": 5,
               **({"m": m} if m is not None else {})}
              for t, k in wins.items() for m in offsets for i in range(n)]  # fmt: skip
    run.mkdir(parents=True)
    name = "results.json" if protocol == "full" else "results_recovery.json"
    (run / name).write_text(json.dumps({"profile": "state", "policy": policy, "data": data, "trials": trials}))


def test_published_rows_round_trip_into_the_same_claims_and_runs_take_precedence(tmp_path):
    import json

    from stair_bench.harness.report import report

    runs = tmp_path / "runs"
    _results(runs / "a", "baseline", "deliberate", {"stack_bowls": 18, "open_lock": 12}, 20)
    _results(runs / "b", "baseline", "fluent", {"stack_bowls": 15, "open_lock": 2}, 20)
    _results(runs / "c", "baseline", "fluent", {"stack_bowls": 9, "open_lock": 1}, 10, "recovery")
    direct = json.loads((report(runs, tmp_path / "r1", figures=False).parent / "report.json").read_text())
    rows = tmp_path / "r1" / "rows.json"
    empty = tmp_path / "empty"
    empty.mkdir()
    again = json.loads((report(empty, tmp_path / "r2", figures=False, published=(rows,)).parent
                        / "report.json").read_text())  # fmt: skip
    assert again["claims"] == direct["claims"] and again["state"] == direct["state"]
    assert again["recovery"] == direct["recovery"]
    assert "published counts" in (tmp_path / "r2" / "report.md").read_text()
    # a new run of a published cell replaces it; the published rest stays
    _results(empty / "new", "baseline", "fluent", {"stack_bowls": 20, "open_lock": 20}, 20)
    mixed = json.loads((report(empty, tmp_path / "r3", figures=False, published=(rows,)).parent
                        / "report.json").read_text())  # fmt: skip
    assert mixed["state"]["baseline/fluent"]["overall"]["k"] == 40
    assert mixed["state"]["baseline/deliberate"]["overall"]["k"] == 30


def test_a_broken_published_file_is_one_line_naming_the_row(tmp_path):
    import json

    import pytest

    from stair_bench.errors import ConfigError
    from stair_bench.harness.published import load_rows

    row = {"profile": "state", "policy": "bc", "data": "fluent", "protocol": "full",
           "tasks": {"stack_bowls": {"level": "easy", "k": 7, "n": 5}}}  # fmt: skip
    bad = tmp_path / "rows.json"
    bad.write_text(json.dumps({"format": 1, "rows": [row]}))
    with pytest.raises(ConfigError, match=r"row 0, stack_bowls: \[7, 5\] is not \[successes, trials\]"):
        load_rows(bad)
    bad.write_text(json.dumps({"format": 1, "rows": [{**row, "tasks": {"stack_bowls": {"k": 1}}}]}))
    with pytest.raises(ConfigError, match="row 0: incomplete"):
        load_rows(bad)
    rec = {"profile": "state", "policy": "bc", "data": "fluent", "protocol": "recovery",
           "tasks": {"stack_bowls": {"level": "easy", "m": {"1": [2, 20], "1.0": [3, 20]}}}}  # fmt: skip
    bad.write_text(json.dumps({"format": 1, "rows": [rec]}))
    with pytest.raises(ConfigError, match=r"m='1\.0' is negative, not finite or given twice"):
        load_rows(bad)
    bad.write_text(json.dumps({"format": 1, "rows": [{**row, "tasks": {"stack_bowls": {"level": 3, "k": 1, "n": 2}}}]}))
    with pytest.raises(ConfigError, match="level 3 is not one of"):
        load_rows(bad)
    bad.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ConfigError, match="not a published-rows file"):
        load_rows(bad)
    bad.write_text("{")
    with pytest.raises(ConfigError, match="not a published-rows file"):
        load_rows(bad)
    with pytest.raises(ConfigError, match="no such published-rows file"):
        load_rows(tmp_path / "missing.json")


def test_a_bootstrap_claim_does_not_depend_on_the_order_of_trials():
    import random

    rows = {"baseline/deliberate": _trials(12, 30, "hard") + _trials(20, 30, "easy"),
            "baseline/fluent": _trials(5, 30, "hard") + _trials(18, 30, "easy")}  # fmt: skip
    name = "deliberate gain larger on hard than on easy tasks"
    first = next(c for c in claims(_cells(rows)) if c["claim"] == name)
    for v in rows.values():
        random.Random(3).shuffle(v)
    assert next(c for c in claims(_cells(rows)) if c["claim"] == name) == first


def test_the_report_prints_the_held_out_probe_beside_the_training_one(tmp_path):
    import json

    from stair_bench.harness.report import feature_lines

    row = {"spread": 0.4, "true_error": 0.002, "shuffled_error": 0.03, "predicted_error": 0.004, "match": 0.98}
    for name, spread in (("probe.json", 0.4), ("probe_heldout.json", 0.5)):
        result = {"tasks": {"stack_bowls": {**row, "spread": spread}},
                  "snapshots": {"stage1": {"tasks": {"stack_bowls": row}}}}  # fmt: skip
        (tmp_path / name).write_text(json.dumps(result))
    lines = feature_lines({"stair_state/fluent": {"encoder": "clip:state", "runs": [str(tmp_path)]}})
    by_phase = {x.split("|")[2].strip(): x for x in lines[2:]}
    assert set(by_phase) == {"final", "stage1", "final (held out)", "stage1 (held out)"}
    assert "| 0.500 |" in by_phase["final (held out)"] and "| 30.0 |" in by_phase["final"]


def test_a_smaller_loss_on_hard_tasks_is_not_a_larger_gain():
    rows = {"baseline/deliberate": _trials(0, 100, "hard") + _trials(24, 100, "easy"),
            "baseline/fluent": _trials(9, 100, "hard") + _trials(53, 100, "easy")}  # fmt: skip
    got = next(c for c in claims(_cells(rows)) if c["claim"].startswith("deliberate gain larger"))
    assert got["p"] < 0.05 and got["verdict"].startswith("not supported")
    assert "hard -0.09, easy -0.29" in got["a"]


def test_a_smaller_recovery_drop_from_a_floor_is_not_robustness():
    rec = {"baseline/deliberate": _trials(23, 120, m=0) + _trials(18, 120, m=2),
           "baseline/fluent": _trials(80, 120, m=0) + _trials(40, 120, m=2)}  # fmt: skip
    got = next(iter(claims({}, _cells(rec))))
    assert got["p"] < 0.05 and got["verdict"].startswith("not supported")
    assert "deliberate 0.19 to 0.15, fluent 0.67 to 0.33" in got["a"]


def test_runs_of_the_old_deliberate_style_are_reported_apart_and_tested_against_the_new(tmp_path):
    """A deliberate run whose demo files predate DEMONSTRATOR_VERSION 2 trained on the style with
    random side-steps: it is its own cell (`deliberate_random`), never pooled with the new style,
    and the contrasts are tested for both."""
    import json

    from stair_bench.harness.report import collect

    runs = tmp_path / "runs"
    for name, header in (("old", {"seed": 0}), ("new", {"seed": 0, "demonstrator": 2})):
        _results(runs / name, "baseline", "deliberate", {"stack_bowls": 18, "open_lock": 12}, 20)
        files = [{"task": "stack_bowls", "style": "deliberate", "config": header}]
        (runs / name / "config.json").write_text(json.dumps({"data_files": files}))
    _results(runs / "f", "baseline", "fluent", {"stack_bowls": 15, "open_lock": 2}, 20)
    cells = collect(runs)
    assert sorted(cells) == ["state:baseline/deliberate", "state:baseline/deliberate_random", "state:baseline/fluent"]
    assert len(cells["state:baseline/deliberate"]["runs"]) == 1
    got = {c["claim"] for c in claims(cells)}
    assert {"deliberate gain larger on hard than on easy tasks",
            "deliberate (random side-steps) gain larger on hard than on easy tasks",
            "deliberate > deliberate with random side-steps (baseline)"} <= got  # fmt: skip


def test_the_deliberate_ablations_are_tested_against_deliberate_and_fluent():
    """The ablation styles' rows (demos/styles.py) give the benchmark's own claims: which part
    of deliberate data teaches. Each is tested in its stated direction and against fluent."""
    rows = {
        "baseline/fluent": _trials(20, 60),
        "baseline/deliberate": _trials(10, 60),
        "baseline/deliberate_no_offset": _trials(30, 60),
        "baseline/deliberate_no_pause": _trials(11, 60),
    }
    got = {c["claim"]: c for c in claims(_cells(rows))}
    assert got["deliberate > deliberate without offset carries (baseline)"]["verdict"] == "contradicted"
    assert got["deliberate without pauses > deliberate (baseline)"]["verdict"] == "not separable at this scale"
    assert got["deliberate without offset carries > fluent (baseline)"]["verdict"] == "supported"
    assert got["deliberate without pauses > fluent (baseline)"]["verdict"] == "contradicted"


def test_rows_evaluated_on_different_tasks_are_compared_on_the_tasks_they_share():
    """A row of one task against a row of two: the claim counts the shared task only, and says so."""

    def row(wins: dict[str, int]) -> list[dict]:
        return [{"success": i < k, "level": "easy", "task": t} for t, k in wins.items() for i in range(20)]

    got = claims(_cells({"baseline/deliberate": row({"a": 5}), "baseline/fluent": row({"a": 5, "b": 20})}))
    rate = next(c for c in got if c["claim"].startswith("deliberate > fluent (baseline)"))
    assert rate["claim"] == "deliberate > fluent (baseline) [on a]"
    assert (rate["a"], rate["b"]) == ("5/20", "5/20") and rate["verdict"] == "not separable at this scale"


def test_the_central_result_is_a_share_of_a_gain_and_needs_the_gain_first():
    name = "STAIR / fluent recovers most of the deliberate gain (the paper's central result)"
    base = {"baseline/fluent": _trials(10, 100), "baseline/deliberate": _trials(40, 100)}
    most = {c["claim"]: c for c in claims(_cells({**base, "stair/fluent": _trials(36, 100)}))}[name]
    assert most["verdict"] == "supported" and most["a"].startswith("0.87 of the gain"), most
    little = {c["claim"]: c for c in claims(_cells({**base, "stair/fluent": _trials(12, 100)}))}[name]
    assert little["verdict"] == "contradicted", little
    # no gain to share: the test is not run, whatever STAIR scores, and the table says why
    flat = {"baseline/fluent": _trials(35, 100), "baseline/deliberate": _trials(15, 100),
            "stair/fluent": _trials(60, 100)}  # fmt: skip
    rows = claims(_cells(flat))
    none = {c["claim"]: c for c in rows}[name]
    assert none["verdict"].startswith("not testable as framed") and none["p"] is None, none
    assert "15/100" in none["verdict"] and "35/100" in none["verdict"]
    from stair_bench.harness.claims import format_claims

    (line,) = [x for x in format_claims(rows) if name in x]
    assert "| - |" in line


def test_the_recovery_drop_is_tested_per_level_too_and_a_flat_floor_is_not_robustness():
    """Pooled, a level where deliberate holds up can hide behind one where it is at the floor;
    each level is tested apart, at alpha / (levels + 1), and the smaller drop must end significantly higher."""
    rec = {"baseline/deliberate": _trials(27, 40, "middle", m=0) + _trials(20, 40, "middle", m=2)
           + _trials(0, 40, "hard", m=0) + _trials(0, 40, "hard", m=2),
           "baseline/fluent": _trials(37, 40, "middle", m=0) + _trials(5, 40, "middle", m=2)
           + _trials(15, 40, "hard", m=0) + _trials(14, 40, "hard", m=2)}  # fmt: skip
    got = {c["claim"]: c for c in claims({}, _cells(rec))}
    name = "baseline: deliberate loses less from m = 0 to m = 2 than fluent"
    assert got[name + " [middle tasks]"]["verdict"] == "supported"
    assert "alpha 0.0167" in got[name + " [middle tasks]"]["test"]  # the pool and two levels
    assert got[name + " [hard tasks]"]["verdict"] == "not separable at this scale"
    assert got[name]["verdict"].startswith("not supported")  # 20/80 against 19/80 at m = 2
    assert name + " [easy tasks]" not in got
    # a smaller drop that ends barely above the fluent row is a floor's flatness
    flat = {"baseline/deliberate": _trials(7, 40, "middle", m=0) + _trials(6, 40, "middle", m=2),
            "baseline/fluent": _trials(37, 40, "middle", m=0) + _trials(5, 40, "middle", m=2)}  # fmt: skip
    (one,) = claims({}, _cells(flat))  # one level: no per-level rows
    assert one["p"] < 0.05 and one["verdict"].startswith("not supported"), one


def test_a_level_is_held_to_the_family_alpha_and_a_floor_cannot_contradict():
    """p = 0.023 passes alone (one level: the pool) and fails as one of a pool and two levels;
    a fluent row whose smaller drop starts at its floor does not contradict the claim either."""
    name = "baseline: deliberate loses less from m = 0 to m = 2 than fluent"
    middle = {"baseline/deliberate": _trials(16, 20, "middle", m=0) + _trials(16, 20, "middle", m=2),
              "baseline/fluent": _trials(16, 20, "middle", m=0) + _trials(8, 20, "middle", m=2)}  # fmt: skip
    (alone,) = claims({}, _cells(middle))
    assert alone["verdict"] == "supported" and 0.0167 < alone["p"] < 0.05, alone
    easy = {k: v + _trials(10, 20, "easy", m=0) + _trials(10, 20, "easy", m=2) for k, v in middle.items()}
    got = {c["claim"]: c for c in claims({}, _cells(easy))}
    assert got[name + " [middle tasks]"]["verdict"] == "not separable at this scale"
    floor = {"baseline/deliberate": _trials(38, 40, "middle", m=0) + _trials(25, 40, "middle", m=2),
             "baseline/fluent": _trials(6, 40, "middle", m=0) + _trials(5, 40, "middle", m=2)}  # fmt: skip
    (row,) = claims({}, _cells(floor))
    assert row["p"] > 0.95 and row["verdict"].startswith("not separable"), row
    assert "lower start" in row["verdict"]


def test_the_central_result_needs_a_significant_gain_and_weighs_it_by_half():
    name = "STAIR / fluent recovers most of the deliberate gain (the paper's central result)"
    small = {"baseline/fluent": _trials(10, 100), "baseline/deliberate": _trials(15, 100),
             "stair/fluent": _trials(15, 100)}  # fmt: skip
    row = {c["claim"]: c for c in claims(_cells(small))}[name]
    assert row["p"] is None and "not significant" in row["verdict"], row
    # 0.57 of the gain: near the half, so not separable (a weight of 1 would contradict, 0 support)
    near = {"baseline/fluent": _trials(10, 100), "baseline/deliberate": _trials(40, 100),
            "stair/fluent": _trials(27, 100)}  # fmt: skip
    row = {c["claim"]: c for c in claims(_cells(near))}[name]
    assert row["verdict"] == "not separable at this scale" and row["a"].startswith("0.57"), row
    # rows on disjoint tasks share nothing to compare: no row at all
    apart = {"baseline/fluent": _trials(10, 100), "baseline/deliberate": _trials(40, 100),
             "stair/fluent": [dict(t, task="other") for t in _trials(30, 100)]}  # fmt: skip
    assert name not in {c["claim"][: len(name)] for c in claims(_cells(apart))}


def test_a_bootstrap_p_of_zero_prints_as_a_bound():
    from stair_bench.harness.claims import format_claims

    rec = {"baseline/deliberate": _trials(20, 20, m=0) + _trials(20, 20, m=2),
           "baseline/fluent": _trials(20, 20, m=0) + _trials(0, 20, m=2)}  # fmt: skip
    rows = claims({}, _cells(rec))
    assert rows[0]["p"] == 0 and "| < 1e-04 |" in format_claims(rows)[2]


def test_the_bootstrap_resamples_within_tasks():
    """Each row runs fixed trials per task: a gap that holds task by task is not drowned by the
    spread between an easy and a hard task (resampling the pool of both would give p ~ 0.09)."""
    from stair_bench.harness.claims import bootstrap_claim, fisher_greater

    a, b = [(20, 20), (2, 20)], [(16, 20), (0, 20)]  # 22/40 against 16/40
    row = bootstrap_claim("a > b", [a, b], lambda x, y: x - y)
    assert row["p"] < 0.02 and row["verdict"] == "supported"
    assert fisher_greater(22, 40, 16, 40) > 0.1  # the pooled rate test cannot see it
    assert bootstrap_claim("a > b", [a, b], lambda x, y: x - y) == row  # fixed seed


def test_trials_needed_says_which_way_the_observed_gap_points():
    from stair_bench.harness.claims import format_claims

    got = {c["claim"]: c for c in claims(_cells({
        "baseline/fluent": _trials(30, 100), "resample/fluent": _trials(27, 100),
        "stair/fluent": _trials(33, 100)}))}  # fmt: skip
    lines = "\n".join(format_claims(list(got.values())))
    assert got["resample > fluent"]["needed_for"] == "contradict"
    assert got["STAIR / fluent > baseline / fluent"]["needed_for"] == "support"
    assert "trials per row to contradict it" in lines and "trials per row to support it" in lines
    # continuity-corrected: more than the z-test's size, which leaves Fisher short of 80% power
    assert trials_needed(0.5, 0.3) == 83  # exact Fisher power at 83 per row: 0.80 (at the z-test's 74: 0.77)


def test_a_hard_task_gain_must_itself_be_significant():
    """A large contrast made by a loss on easy tasks, with a hard-task gain too small to tell
    (7/50 against 5/50), is not the larger gain on hard tasks the paper claims."""
    rows = {"baseline/deliberate": _trials(7, 50, "hard") + _trials(10, 50, "easy"),
            "baseline/fluent": _trials(5, 50, "hard") + _trials(40, 50, "easy")}  # fmt: skip
    got = next(c for c in claims(_cells(rows)) if c["claim"].startswith("deliberate gain larger"))
    assert got["p"] < 1e-3 and got["verdict"].startswith("not supported: deliberate is not significantly above")


def test_a_seed_without_a_hand_over_is_no_policy_failure(tmp_path):
    """Where the scripted plan fails before the hand-over the policy never acts: that seed is
    counted apart, not as a failed trial, in the results table and in the report's cells."""
    import json

    from stair_bench.harness.recovery import _no_handover, recovery_table
    from stair_bench.harness.report import collect

    _results(tmp_path / "r", "baseline", "fluent", {"stack_bowls": 3}, 4, "recovery")
    path = tmp_path / "r" / "results_recovery.json"
    res = json.loads(path.read_text())
    res["trials"].append(_no_handover("stack_bowls", "easy", 10**9 + 9, 2, RuntimeError("grasp slipped")))
    path.write_text(json.dumps(res))
    table = recovery_table(res["trials"])
    assert table["no_handover"] == 1 and table["per_task"]["stack_bowls"]["2"]["trials"] == 4
    (cell,) = collect(tmp_path, "results_recovery.json").values()
    assert len(cell["trials"]) == 8 and cell["no_handover"] == 1
    # the count survives publishing and reloading, and the report prints it
    from stair_bench.harness.published import load_rows, rows_record
    from stair_bench.harness.report import recovery_section

    (tmp_path / "rows.json").write_text(json.dumps(rows_record({}, {"state:baseline/fluent": cell})))
    _, back = load_rows(tmp_path / "rows.json")
    assert back["state:baseline/fluent"]["no_handover"] == 1 and len(back["state:baseline/fluent"]["trials"]) == 8
    text = "\n".join(recovery_section(back, None))
    assert "hand-over (no trial, not counted above): state:baseline/fluent 1." in text


def test_the_recovery_drop_compares_the_tasks_both_rows_ran_at_both_offsets():
    """A partial deliberate row (open_lock rolled out at m = 0 only) is tested on stack_bowls
    alone, and the claim says so: its m = 0 and m = 2 must cover the same tasks."""

    def trials(task: str, level: str, k: int, m: int) -> list[dict]:
        return [{**t, "task": task} for t in _trials(k, 20, level, m)]

    rec = {"baseline/deliberate": trials("stack_bowls", "easy", 18, 0) + trials("stack_bowls", "easy", 17, 2)
           + trials("open_lock", "hard", 0, 0),
           "baseline/fluent": trials("stack_bowls", "easy", 18, 0) + trials("stack_bowls", "easy", 4, 2)
           + trials("open_lock", "hard", 10, 0) + trials("open_lock", "hard", 10, 2)}  # fmt: skip
    (got,) = claims({}, _cells(rec))
    assert got["claim"].endswith("[on stack_bowls]")
    assert "deliberate 0.90 to 0.85, fluent 0.90 to 0.20" in got["a"] and got["verdict"] == "supported"


def test_a_trial_whose_level_is_not_its_tasks_is_refused_and_a_torn_log_line_is_skipped(tmp_path):
    """A results trial filed under another level would move a row's easy/middle/hard rates:
    `check_results` refuses it by name. A run's log.jsonl cut mid-line (a kill) still plots."""
    import json

    from stair_bench.harness.report import check_results, plot_losses

    run = tmp_path / "runs" / "a"
    _results(run, "baseline", "fluent", {"stack_bowls": 3, "open_lock": 1}, 4)
    res = json.loads((run / "results.json").read_text())
    check_results(res)  # as written: fine
    res["trials"][0]["level"] = "hard"  # stack_bowls is easy
    with pytest.raises(TypeError, match="but stack_bowls is 'easy'"):
        check_results(res)
    res["trials"][0]["level"] = "easy"
    res["trials"].append(dict(res["trials"][0]))  # the same trial twice would count twice
    with pytest.raises(TypeError, match=r"are both stack_bowls seed .*: a trial counted twice"):
        check_results(res)
    (run / "log.jsonl").write_text('{"step": 10, "loss": 1.0}\n{"step": 20, "loss": 0.5}\n{"step": 30, "lo')
    cells = {"state:baseline/fluent": {"runs": [str(run)], "policy": "baseline", "data": "fluent"}}
    assert plot_losses(cells, tmp_path / "loss.png", "t") and (tmp_path / "loss.png").stat().st_size > 0


def test_a_results_file_edited_after_eval_is_refused_by_its_digest(tmp_path, capsys):
    """A trial flipped to a success by hand was counted: results files now carry the digest of
    their content, as checkpoints and demo files do, and the report refuses one that differs."""
    import json

    from stair_bench.cli import main
    from stair_bench.harness.seal import sealed

    run = tmp_path / "runs" / "a"
    _results(run, "baseline", "fluent", {"stack_bowls": 1, "open_lock": 0}, 3)
    path = run / "results.json"
    path.write_text(json.dumps(sealed(json.loads(path.read_text())), indent=2))
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")]) == 0
    edited = json.loads(path.read_text())
    edited["trials"][-1]["success"] = True
    path.write_text(json.dumps(edited, indent=2))
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")]) == 2
    assert "does not match its sha256 digest (edited or damaged)" in capsys.readouterr().err
