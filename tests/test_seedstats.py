"""Seed-level statistics on synthetic rows whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from stair_bench.study import seedstats as ss

#: the spread of baseline / fluent on coin_into_safe over training seeds 0-2 (21, 41, 31 of 50),
#: on the logit scale at that cell's rate (the simulated seeds' rates spread 0.19 there)
SEED_SD = ss.measured_logit_sd([21, 41, 31], 50)
BASE = [0.6, 0.5, 0.4, 0.4, 0.3, 0.2]  # six tasks, room for a 20-point gain below 1


def test_the_measured_seed_spread():
    assert 0.17 < ss.measured_seed_sd([21, 41, 31], 50) < 0.21 and 0.7 < SEED_SD < 0.9


def _verdicts(shift: float, draws: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    out = []
    for d in range(draws):
        a = ss.simulate_row(rng, BASE, SEED_SD, 3, 50, shift)
        b = ss.simulate_row(rng, BASE, SEED_SD, 3, 50)
        _, p_for, p_against = ss.permutation_test(a, b, a.tasks, seed=d, reps=500)
        out.append(ss.verdict(p_for, p_against))
    return {v: out.count(v) / draws for v in set(out)}


DRAWS = 4000


def test_equal_rows_with_the_measured_seed_spread_are_not_separable_95_percent_of_the_time():
    """The permutation test is exact, so equal rows are separable (either way) in at most 5% of
    draws: what the simulation must not contradict beyond its own Monte Carlo error (3 SE;
    10,000 draws gave 95.1% not separable)."""
    got = _verdicts(0.0, DRAWS, seed=11)
    separable = 1 - got.get("not separable at this scale", 0)
    assert separable <= 0.05 + 3 * (0.05 * 0.95 / DRAWS) ** 0.5
    assert got.get("supported", 0) > 0.01 and got.get("contradicted", 0) > 0.01  # both tails are used


def test_a_true_20_point_gap_over_six_tasks_is_found_with_power_above_08_at_3_seeds_x_50_trials():
    got = _verdicts(0.2, DRAWS, seed=12)  # 10,000 draws gave 0.83
    assert got.get("supported", 0) > 0.8 and got.get("contradicted", 0) == 0


def test_a_per_trial_test_on_the_same_rows_is_overconfident():
    """Why the trial is not the unit: pooled Fisher on equal rows calls a difference far more
    often than its nominal 10% (5% each way)."""
    from stair_bench.harness.claims import fisher_greater

    rng = np.random.default_rng(3)
    wrong = 0
    for _ in range(200):
        a = ss.simulate_row(rng, BASE, SEED_SD, 3, 50)
        b = ss.simulate_row(rng, BASE, SEED_SD, 3, 50)
        (ka, na), (kb, nb) = ss._pooled(a, a.tasks), ss._pooled(b, b.tasks)
        wrong += fisher_greater(ka, na, kb, nb) < 0.05 or fisher_greater(kb, nb, ka, na) < 0.05
    assert wrong / 200 > 0.2


def test_the_interval_widens_with_the_seed_spread_and_is_paired_on_shared_evaluation_seeds():
    rng = np.random.default_rng(5)
    tight = ss.simulate_row(rng, BASE, 0.0, 3, 50)
    wide = ss.simulate_row(rng, BASE, 1.5, 3, 50)
    st, sw = ss.row_summary(tight, reps=2000), ss.row_summary(wide, reps=2000)
    assert (sw["hi"] - sw["lo"]) > 1.5 * (st["hi"] - st["lo"])
    assert st["lo"] <= st["rate"] <= st["hi"] and "iqm" in st and st["seeds"] == [3]
    claim = ss.seed_claim("a > b", wide, tight, reps=2000)
    assert claim["paired"] and claim["lo"] <= claim["difference"] <= claim["hi"]
    assert 0.0 <= claim["poi"] <= 1.0


def test_seeds_of_one_mixture_policy_move_together():
    """With one policy for every task, a seed is resampled (and permuted) across all its tasks
    at once: a seed good on every task is one draw, not six."""
    row = ss.Row()
    for seed, q in enumerate([1, 0, 0]):
        for t in ("a", "b"):
            row.add(t, "easy", "a+b", seed, list(range(4)), [q] * 4)
    draws = ss._resampled_rates(row, ["a", "b"], np.random.default_rng(0), 500)
    assert np.allclose(draws[:, 0], draws[:, 1])  # the two tasks share each draw's seeds


@pytest.mark.parametrize("counts", [[0, 0, 0], [50, 50, 50]])
def test_floors_and_ceilings_have_no_seed_spread(counts):
    assert ss.measured_seed_sd(counts, 50) == 0.0


def test_one_policy_for_several_tasks_at_three_seeds_is_not_testable_rather_than_not_separable():
    """A mixture row's seeds are one unit over its tasks: at 3 seeds a row there are 20 splits,
    so no p can fall below alpha / 2, whatever the gap; the verdict says so."""

    def mixture(q: float) -> ss.Row:
        row = ss.Row()
        for seed in range(3):
            for t in ("a", "b", "c"):
                row.add(t, "easy", "a+b+c", seed, list(range(50)), [1] * int(50 * q) + [0] * (50 - int(50 * q)))
        return row

    claim = ss.seed_claim("a > b", mixture(0.9), mixture(0.1), reps=1000)
    assert claim["verdict"].startswith("not testable with these seeds") and claim["p"] >= 0.05


def test_seeds_with_other_trial_counts_are_resampled_apart():
    row = ss.Row()
    row.add("t", "easy", "t", 0, list(range(4)), [1, 1, 0, 0])
    row.add("t", "easy", "t", 1, list(range(6)), [1, 1, 1, 1, 1, 1])
    s = ss.row_summary(row, reps=500)
    assert s["rate"] == 0.75 and s["lo"] <= 0.75 <= s["hi"] and s["per_task"]["t"]["trials"] == [4, 6]
