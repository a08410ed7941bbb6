"""The claims table: one-sided tests and verdicts over synthetic rows."""

from __future__ import annotations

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
