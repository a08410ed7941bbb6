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

import itertools
import math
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


def _draws(row: Row, tasks: list[str], rng: np.random.Generator, reps: int,
           trial_idx: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """Per task, (reps, k) bootstrap rates of the k chosen seeds. Seeds are resampled within
    each task group (one draw for every task of a group: one policy). Each seed's trials are
    resampled by position, the same positions for every seed that ran the task's evaluation
    seeds (a crossed design; `trial_idx[task]` shares them with a paired row); a seed with
    another trial count resamples its own. Before the seeds are drawn, their deviations from
    the mean of the k are widened by sqrt(k / (k - 1)): a bootstrap over k seeds otherwise
    shrinks their variance by (k - 1) / k, which at 3 seeds left the interval at 92-93%
    coverage (docs/statistics.md)."""
    out = {}
    for _, members in _groups(row, tasks).items():
        k = row.n_seeds(members[0])
        pick = rng.integers(0, k, (reps, k))
        widen = math.sqrt(k / (k - 1)) if k > 1 else 1.0
        for t in members:
            arrays = row.success[t]
            if len({len(a) for a in arrays}) == 1:
                mat = np.stack(arrays)  # (k, n)
                n = mat.shape[1]
                given = trial_idx.get(t) if trial_idx is not None else None
                idx = given if given is not None and given.shape[1] == n else rng.integers(0, n, (reps, n))
                per_seed = mat[:, idx].mean(axis=2).T  # (reps, k)
            else:
                per_seed = np.stack([a[rng.integers(0, len(a), (reps, len(a)))].mean(axis=1) for a in arrays], axis=1)
            centre = per_seed.mean(axis=1, keepdims=True)
            per_seed = centre + widen * (per_seed - centre)
            out[t] = np.take_along_axis(per_seed, pick, axis=1)
    return out


def _resampled_rates(row: Row, tasks: list[str], rng: np.random.Generator, reps: int,
                     trial_idx: dict[str, np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
    """(reps, tasks) bootstrap rates (`_draws`, each task's chosen seeds averaged)."""
    d = _draws(row, tasks, rng, reps, trial_idx)
    return np.stack([d[t].mean(axis=1) for t in tasks], axis=1)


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
    """The IQM of each bootstrap draw of the (seeds x tasks) scores, drawn as `_draws` draws."""
    from rliable import metrics

    d = _draws(row, tasks, rng, reps)
    scores = np.stack([d[t] for t in tasks], axis=2)  # (reps, k, tasks)
    return np.array([metrics.aggregate_iqm(scores[r]) for r in range(reps)])


def common_tasks(a: Row, b: Row) -> list[str]:
    return sorted(set(a.tasks) & set(b.tasks))


def _seed_values(row: Row, tasks: list[str]) -> np.ndarray:
    """Each training seed's mean rate over `tasks` (the seeds that ran all of them, by id)."""
    by_seed = [dict(zip(row.seeds[t], row.seed_rates(t), strict=True)) for t in tasks]
    ids = sorted(set.intersection(*(set(d) for d in by_seed)))
    return np.array([np.mean([d[i] for d in by_seed]) for i in ids])


def _units(a: Row, b: Row, tasks: list[str]) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(weight, A's seed values, B's seed values) per unit of exchangeable seeds: the tasks that
    either row trained one policy on are one unit (their seeds move together), each other task
    a unit of its own. A seed's value is its mean rate over the unit's tasks, the weight the
    unit's share of the tasks."""
    parent = {t: t for t in tasks}

    def find(t: str) -> str:
        while parent[t] != t:
            t = parent[t]
        return t

    for row in (a, b):
        for members in _groups(row, tasks).values():
            for t in members[1:]:
                parent[find(t)] = find(members[0])
    units: dict[str, list[str]] = {}
    for t in tasks:
        units.setdefault(find(t), []).append(t)
    return [(len(u) / len(tasks), _seed_values(a, u), _seed_values(b, u)) for u in units.values()]


def smallest_p(a: Row, b: Row, tasks: list[str]) -> float:
    """The smallest one-sided p the permutation test can give these rows: one over the number
    of ways to split each unit's seeds. At 3 seeds a row, one unit (a mixture policy, or one
    task) has 20 splits: p >= 0.05, so no verdict at alpha / 2 is possible."""
    return float(np.prod([1.0 / math.comb(len(va) + len(vb), len(va)) for _, va, vb in _units(a, b, tasks)]))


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
    total = math.prod(math.comb(len(va) + len(vb), len(va)) for _, va, vb in units)
    exact = total <= reps  # few enough splits: every one of them, not a sample
    if exact:
        splits = [list(itertools.combinations(range(len(va) + len(vb)), len(va))) for _, va, vb in units]
        chosen = [np.array(c) for c in zip(*itertools.product(*splits), strict=True)]  # per unit (total, ka)
    n = total if exact else reps
    diff, ss_res, se_scale = np.zeros(n), np.zeros(n), 0.0
    for u, (w, va, vb) in enumerate(units):
        pooled = np.concatenate([va, vb])
        ka = len(va)
        if exact:
            first_idx = chosen[u]
            mask = np.ones((n, len(pooled)), bool)
            np.put_along_axis(mask, first_idx, False, axis=1)
            second_idx = np.nonzero(mask)[1].reshape(n, -1)
        else:
            perm = np.argsort(rng.random((n, len(pooled))), axis=1)
            first_idx, second_idx = perm[:, :ka], perm[:, ka:]
            first_idx = np.vstack([np.arange(ka), first_idx[1:]])  # draw 0: the observed labels
            second_idx = np.vstack([np.arange(ka, len(pooled)), second_idx[1:]])
        first, second = pooled[first_idx], pooled[second_idx]
        diff += w * (first.mean(axis=1) - second.mean(axis=1))
        ss_res += ((first - first.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
        ss_res += ((second - second.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
        se_scale += w * w * (1 / ka + 1 / len(vb))
    stat = diff / np.sqrt(np.maximum(ss_res / df, 1e-12) * se_scale) if df > 0 else diff
    # the observed statistic: the split that keeps every seed in its own row
    obs_diff = observed
    if df > 0:
        obs_ss = sum(((va - va.mean()) ** 2).sum() + ((vb - vb.mean()) ** 2).sum() for _, va, vb in units)
        obs = obs_diff / math.sqrt(max(obs_ss / df, 1e-12) * se_scale)
    else:
        obs = obs_diff
    eps = 1e-9 * max(1.0, abs(obs))
    # the observed split is among the draws (exactly once when enumerated; draw 0 when sampled)
    p_for = float(np.sum(stat >= obs - eps) / n)
    p_against = float(np.sum(stat <= obs + eps) / n)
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
    floor = smallest_p(a, b, tasks)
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
        "verdict": verdict(p_for, p_against)
        if floor < ALPHA / 2
        else (
            f"not testable with these seeds: the smallest p their splits allow is {floor:.2g}, above alpha / 2; "
            "add training seeds (one policy for several tasks gives one unit, not one per task)"
        ),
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


def rows_from(records: list[dict[str, Any]]) -> dict[str, Row]:
    """Rows ("profile:row") of the ledger records' full-protocol outcomes (archived ones skipped)."""
    rows: dict[str, Row] = {}
    for r in records:
        if r.get("archived"):
            continue
        c = r["cell"]
        group = "+".join(c["tasks"])
        for task, col in r["outcomes"].get("full", {}).items():
            rows.setdefault(f"{c['profile']}:{c['row']}", Row()).add(
                task, col["level"], group, int(c["seed"]), col["seed"], col["success"]
            )
    return rows
