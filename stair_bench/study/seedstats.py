"""Statistics with the trained policy as the unit of replication.

A row's outcomes are nested: tasks (fixed, the benchmark's design), training seeds within each
task group (one policy each: a task with a per-task profile, all six with a mixture), trials
within each seed. Seeds of one cell vary far more than trials suggest (baseline / fluent on
coin_into_safe: 21, 41 and 31 of 50 at seeds 0-2), so an interval or a test that counts trials
alone is too narrow by that spread. Here:

* a row's rate is the mean over its tasks of the mean over seeds of each seed's success rate;
* its interval is a two-level stratified bootstrap: tasks fixed, seeds resampled with
  replacement within each task group, then trials resampled within each chosen seed;
* a claim "row A > row B" is tested by a stratified permutation test over training seeds:
  within each task group the seeds of A and B are exchangeable under the null, so their labels
  are shuffled there (the statistic: the mean over tasks of A's rate minus B's). Each
  direction is tested at alpha / 2, so two rows equal in truth come out "not separable" at
  least 1 - alpha of the time. Where the two rows share evaluation seeds (the ledger keeps
  them), the difference's interval resamples the same evaluation seeds in both rows (paired);
* the interquartile mean and the probability of improvement are rliable's (Agarwal et al.,
  NeurIPS 2021), over the seeds x tasks score matrix, with the same stratified bootstrap.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

ALPHA = 0.05
REPS = 10_000


class Row:
    """One row's full-protocol outcomes: per task, a (seeds x trials) 0/1 matrix ordered by
    evaluation seed, the seeds' ids, the evaluation seeds, and the task's group (the tasks one
    policy was trained on)."""

    def __init__(self) -> None:
        self.success: dict[str, list[np.ndarray]] = {}
        self.seeds: dict[str, list[int]] = {}
        self.eval_seeds: dict[str, list[tuple[int, ...]]] = {}
        self.group: dict[str, str] = {}
        self.level: dict[str, str] = {}

    def add(self, task: str, level: str, group: str, seed: int, eval_seeds: list[int], success: list[int]) -> None:
        order = np.argsort(eval_seeds, kind="stable")
        self.success.setdefault(task, []).append(np.asarray(success, dtype=float)[order])
        self.seeds.setdefault(task, []).append(seed)
        self.eval_seeds.setdefault(task, []).append(tuple(np.asarray(eval_seeds)[order].tolist()))
        self.group[task] = group
        self.level[task] = level

    @property
    def tasks(self) -> list[str]:
        return sorted(self.success)

    def seed_rates(self, task: str) -> np.ndarray:
        return np.array([s.mean() for s in self.success[task]])

    def rate(self, tasks: list[str] | None = None) -> float:
        tasks = tasks or self.tasks
        return float(np.mean([self.seed_rates(t).mean() for t in tasks]))

    def n_seeds(self, task: str) -> int:
        return len(self.success[task])

    def scores(self, tasks: list[str]) -> np.ndarray | None:
        """(seeds, tasks) success rates, for rliable; None unless every task has as many seeds."""
        counts = {self.n_seeds(t) for t in tasks}
        if len(counts) != 1:
            return None
        return np.stack([self.seed_rates(t) for t in tasks], axis=1)


def _groups(row: Row, tasks: list[str]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for t in tasks:
        out.setdefault(row.group[t], []).append(t)
    return out


def _resampled_rates(row: Row, tasks: list[str], rng: np.random.Generator, reps: int,
                     trial_idx: dict[str, np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
    """(reps, tasks) bootstrap rates: seeds resampled within each group (the same draw for every
    task of a group: one policy), then trials within each seed (`trial_idx[task]`, (reps, n),
    where given: shared with a paired row)."""
    out = np.empty((reps, len(tasks)))
    col = {t: i for i, t in enumerate(tasks)}
    for _, members in _groups(row, tasks).items():
        k = row.n_seeds(members[0])
        pick = rng.integers(0, k, (reps, k))
        for t in members:
            mat = np.stack(row.success[t])  # (seeds, trials)
            n = mat.shape[1]
            idx = trial_idx[t] if trial_idx is not None else rng.integers(0, n, (reps, n))
            # rate of each rep: mean over chosen seeds of mean over chosen trials
            chosen = mat[pick]  # (reps, k, n)
            vals = np.take_along_axis(chosen, np.broadcast_to(idx[:, None, :], chosen.shape), axis=2)
            out[:, col[t]] = vals.mean(axis=(1, 2))
    return out


def _interval(draws: np.ndarray, alpha: float = ALPHA) -> tuple[float, float]:
    return float(np.quantile(draws, alpha / 2)), float(np.quantile(draws, 1 - alpha / 2))


def row_summary(row: Row, tasks: list[str] | None = None, seed: int = 0, reps: int = REPS) -> dict[str, Any]:
    """Mean rate with its seed-then-trial bootstrap interval, the IQM (rliable) where every task
    has as many seeds, and each task's seeds' rates."""
    tasks = tasks or row.tasks
    rng = np.random.default_rng(seed)
    draws = _resampled_rates(row, tasks, rng, reps)
    lo, hi = _interval(draws.mean(axis=1))
    out: dict[str, Any] = {"rate": row.rate(tasks), "lo": lo, "hi": hi, "tasks": len(tasks),
                           "seeds": sorted({row.n_seeds(t) for t in tasks})}  # fmt: skip
    scores = row.scores(tasks)
    if scores is not None:
        from rliable import metrics

        out["iqm"] = float(metrics.aggregate_iqm(scores))
        # the IQM's interval: the same stratified resampling of seeds (trials inside each)
        iqm_draws = _iqm_draws(row, tasks, rng, min(reps, 2000))
        out["iqm_lo"], out["iqm_hi"] = _interval(iqm_draws)
    out["per_task"] = {t: {"level": row.level[t], "rates": row.seed_rates(t).tolist(),
                           "trials": [len(s) for s in row.success[t]]} for t in tasks}  # fmt: skip
    return out


def _iqm_draws(row: Row, tasks: list[str], rng: np.random.Generator, reps: int) -> np.ndarray:
    from rliable import metrics

    k = row.n_seeds(tasks[0])
    out = np.empty(reps)
    for r in range(reps):
        cols = []
        for t in tasks:
            pick = rng.integers(0, k, k)
            cols.append(row.seed_rates(t)[pick])
        out[r] = metrics.aggregate_iqm(np.stack(cols, axis=1))
    return out


def common_tasks(a: Row, b: Row) -> list[str]:
    return sorted(set(a.tasks) & set(b.tasks))


def _units(a: Row, b: Row, tasks: list[str]) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(weight, A's seed values, B's seed values) per task group: a seed's value is its mean
    rate over the group's tasks (one policy), the weight the group's share of the tasks. Where
    the rows group the tasks differently, task by task."""
    out = []
    ga, gb = _groups(a, tasks), _groups(b, tasks)
    for g, members in ga.items():
        groups = [members] if sorted(gb.get(g, [])) == sorted(members) else [[t] for t in members]
        for grp in groups:
            va = np.mean([a.seed_rates(t) for t in grp], axis=0)
            vb = np.mean([b.seed_rates(t) for t in grp], axis=0)
            out.append((len(grp) / len(tasks), va, vb))
    return out


def permutation_test(a: Row, b: Row, tasks: list[str], seed: int = 0, reps: int = REPS) -> tuple[float, float, float]:
    """(observed mean-over-tasks difference A - B, p that A > B, p that B > A): training seeds'
    labels shuffled within each task group (seeds of one mixture policy move together). The
    statistic is the difference over its standard error, the seeds' spread pooled within rows
    and groups (a studentized permutation test: a raw difference would count the gap itself as
    spread under the shuffles and lose power); with one seed per row, the raw difference."""
    rng = np.random.default_rng(seed)
    units = _units(a, b, tasks)
    observed = sum(w * (va.mean() - vb.mean()) for w, va, vb in units)
    df = sum(len(va) + len(vb) - 2 for _, va, vb in units)
    diff = np.zeros(reps + 1)
    ss_res = np.zeros(reps + 1)
    se_scale = 0.0
    for w, va, vb in units:
        pooled = np.concatenate([va, vb])
        ka = len(va)
        perm = np.argsort(rng.random((reps, len(pooled))), axis=1)
        first = np.vstack([va, pooled[perm[:, :ka]]])  # row 0: the observed labels
        second = np.vstack([vb, pooled[perm[:, ka:]]])
        diff += w * (first.mean(axis=1) - second.mean(axis=1))
        ss_res += ((first - first.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
        ss_res += ((second - second.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
        se_scale += w * w * (1 / ka + 1 / len(vb))
    if df > 0:
        se = np.sqrt(np.maximum(ss_res / df, 1e-12) * se_scale)
        stat = diff / se
    else:
        stat = diff
    obs, draws = stat[0], stat[1:]
    eps = 1e-9 * max(1.0, abs(obs))
    p_for = float((1 + np.sum(draws >= obs - eps)) / (reps + 1))
    p_against = float((1 + np.sum(draws <= obs + eps)) / (reps + 1))
    return float(observed), p_for, p_against


def difference_interval(a: Row, b: Row, tasks: list[str], seed: int = 0, reps: int = REPS) -> tuple[float, float, bool]:
    """The difference's bootstrap interval (seeds, then trials), and whether it was paired: the
    same evaluation seeds resampled in both rows where both ran the same ones."""
    rng = np.random.default_rng(seed + 1)
    paired = all(len(set(a.eval_seeds[t] + b.eval_seeds[t])) == 1 for t in tasks)
    idx = None
    if paired:
        idx = {t: rng.integers(0, len(a.eval_seeds[t][0]), (reps, len(a.eval_seeds[t][0]))) for t in tasks}
    da = _resampled_rates(a, tasks, rng, reps, idx).mean(axis=1)
    db = _resampled_rates(b, tasks, rng, reps, idx).mean(axis=1)
    lo, hi = _interval(da - db)
    return lo, hi, paired


def probability_of_improvement(a: Row, b: Row, tasks: list[str]) -> float | None:
    """rliable's P(a policy of A scores above one of B), averaged over tasks."""
    sa, sb = a.scores(tasks), b.scores(tasks)
    if sa is None or sb is None:
        return None
    from rliable import metrics

    return float(metrics.probability_of_improvement(sa, sb))


def verdict(p_for: float, p_against: float, alpha: float = ALPHA) -> str:
    """Each direction at alpha / 2: the pair of one-sided tests is one two-sided test at alpha."""
    if p_for < alpha / 2:
        return "supported"
    if p_against < alpha / 2:
        return "contradicted"
    return "not separable at this scale"


def _pooled(row: Row, tasks: list[str]) -> tuple[int, int]:
    """(successes, trials) over every seed of the tasks: the per-trial view."""
    return (int(sum(s.sum() for t in tasks for s in row.success[t])),
            sum(len(s) for t in tasks for s in row.success[t]))  # fmt: skip


def seed_claim(name: str, a: Row, b: Row, seed: int = 0, reps: int = REPS) -> dict[str, Any] | None:
    """A claim "A > B" at the level of training seeds, with the pooled per-trial Fisher test as
    a secondary line; None where the rows share no task."""
    from stair_bench.harness.claims import fisher_greater

    tasks = common_tasks(a, b)
    if not tasks:
        return None
    diff, p_for, p_against = permutation_test(a, b, tasks, seed, reps)
    lo, hi, paired = difference_interval(a, b, tasks, seed, reps)
    (ka, na), (kb, nb) = (_pooled(r, tasks) for r in (a, b))
    fisher = fisher_greater(ka, na, kb, nb)
    fisher_against = fisher_greater(kb, nb, ka, na)
    on = "" if set(tasks) == set(a.tasks) == set(b.tasks) else f" [on {', '.join(tasks)}]"
    return {
        "claim": name + on,
        "a": a.rate(tasks),
        "b": b.rate(tasks),
        "difference": diff,
        "lo": lo,
        "hi": hi,
        "paired": paired,
        "seeds": [sorted({a.n_seeds(t) for t in tasks}), sorted({b.n_seeds(t) for t in tasks})],
        "p": p_for,
        "p_against": p_against,
        "verdict": verdict(p_for, p_against),
        "poi": probability_of_improvement(a, b, tasks),
        "trials": f"{ka}/{na} vs {kb}/{nb}",
        "fisher_p": fisher,
        "fisher_verdict": verdict(fisher, fisher_against, 2 * ALPHA),  # the per-trial line: one-sided at alpha
    }


def simulate_row(rng: np.random.Generator, base: list[float], logit_sd: float, seeds: int, trials: int,
                 shift: float = 0.0) -> Row:  # fmt: skip
    """A synthetic row (for tests and power figures): per task, each training seed's true rate
    is the task's base rate plus `shift`, moved by a normal seed effect of `logit_sd` on the
    logit scale (rates are bounded: a task at its floor has no spread, as open_lock's 0 of 50 at
    every seed); its trials are Bernoulli draws at that rate on shared evaluation seeds."""
    row = Row()
    for i, p in enumerate(base):
        task = f"task{i}"
        centre = math.log((p + shift) / (1 - p - shift))
        for s in range(seeds):
            q = 1 / (1 + math.exp(-(centre + rng.normal(0.0, logit_sd))))
            row.add(task, "easy", task, s, list(range(trials)), (rng.random(trials) < q).astype(int).tolist())
    return row


def measured_seed_sd(counts: list[int], trials: int) -> float:
    """The between-seed spread of one cell's rate, by moments: the seeds' rates' variance less
    the binomial part (coin_into_safe's 21, 41, 31 of 50 give about 0.19)."""
    rates = np.asarray(counts) / trials
    p = rates.mean()
    return float(math.sqrt(max(0.0, rates.var(ddof=1) - p * (1 - p) / trials)))


def measured_logit_sd(counts: list[int], trials: int) -> float:
    """The same spread on the logit scale, at the cell's mean rate (delta method)."""
    p = float(np.mean(counts)) / trials
    return measured_seed_sd(counts, trials) / (p * (1 - p)) if 0 < p < 1 else 0.0


def rows_from(records: list[dict[str, Any]], protocol: str = "full",
              key: Callable[[dict], str] | None = None) -> dict[str, Row]:  # fmt: skip
    """Rows ("profile:row") of the ledger records' full-protocol outcomes (archived ones skipped)."""
    rows: dict[str, Row] = {}
    for r in records:
        if r.get("archived"):
            continue
        c = r["cell"]
        name = key(r) if key else f"{c['profile']}:{c['row']}"
        group = "+".join(c["tasks"])
        for task, col in r["outcomes"].get(protocol, {}).items():
            rows.setdefault(name, Row()).add(task, col["level"], group, int(c["seed"]), col["seed"], col["success"])
    return rows
