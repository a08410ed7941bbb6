"""The paper's claims as one-sided tests over evaluated rows (issue 20): a verdict per claim.

Each claim compares rows of one profile (cells "profile:policy/data", as `report` pools them):
two success rates by Fisher's exact test, one-sided in the claim's direction; a difference of
differences (the deliberate gain on hard against easy tasks; the recovery drop from m = 0 to 2)
by a bootstrap over trials (10,000 resamples, fixed seed), resampled within each task: every
row runs a fixed number of trials per task, so a resample keeps that design (one that mixed the
tasks would add their spread in difficulty to the noise). A task at 0/n or n/n resamples to
itself and adds no noise, so near a floor the bootstrap is optimistic; the verdicts there rest
on the Fisher gates below. Verdicts at alpha = 0.05: *supported*
(the claim's direction), *contradicted* (the opposite direction, tested the same way), or *not
separable at this scale*, with the trials per row that Fisher's test would need for 80% power
if the observed rates held (Fleiss' formula with continuity correction), and which way that
would go (to support the claim, or to contradict it). The hard-vs-easy contrast is *not
supported* unless deliberate is also significantly above fluent on the hard tasks (Fisher):
a smaller loss is not the gain the paper claims. Likewise the recovery drop where the
deliberate row does not end significantly above the fluent one at m = 2 (a floor falls less).
The drop is the claim's test pooled over the tasks, at alpha; the levels are exploratory
beside it, each at alpha / (levels + 1), as if the pool were one more test of their family
(the split was added after the pooled result was seen): pooled, a level where the deliberate
row holds up can hide behind one at its floor. The paper's central
result, STAIR on fluent data recovering most of the deliberate gain, is a share of a difference:
it is tested only where the deliberate gain itself is supported, and otherwise says it cannot be
(a share of no gain has no meaning).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from stair_bench.harness.published import LEVELS

ALPHA = 0.05
BOOTSTRAP = 10_000

#: the deliberate data conditions, and how a claim names each: each is tested against fluent
#: (the paper's first claim) and in the contrasts. Not the paper's: `deliberate_random`, the
#: published rows of the style before 1aece1c, whose offsets and side-steps went in random
#: directions; the two ablations of the current style (demos/styles.py).
DELIBERATE_DATA = {
    "deliberate": "deliberate",
    "deliberate_random": "deliberate (random side-steps)",
    "deliberate_no_offset": "deliberate without offset carries",
    "deliberate_no_pause": "deliberate without pauses",
}
#: (name, better row, worse row) over "policy/data"
RATE_CLAIMS = [
    *(
        (f"{label} > fluent (baseline)", f"baseline/{data}", "baseline/fluent")
        for data, label in DELIBERATE_DATA.items()
    ),
    ("resample > fluent", "resample/fluent", "baseline/fluent"),
    ("resample at a matched alignment budget > fluent", "resample_matched/fluent", "baseline/fluent"),
    ("deliberate > resample", "baseline/deliberate", "resample/fluent"),
    # Sec. 4.4: resampling tuned to deliberate's alignment budget still trails it (coverage, not weight)
    ("deliberate > resample at a matched alignment budget", "baseline/deliberate", "resample_matched/fluent"),
    ("STAIR / fluent > baseline / fluent", "stair/fluent", "baseline/fluent"),
    ("STAIR / deliberate > baseline / deliberate", "stair/deliberate", "baseline/deliberate"),
    # Sec. 4.3's third pattern: STAIR on deliberate data is the strongest row (the data-level
    # and model-level remedies are complementary), so above STAIR on fluent data too
    ("STAIR / deliberate > STAIR / fluent (the remedies add up)", "stair/deliberate", "stair/fluent"),
    # the ablation whose clip is the privileged state window (policies/stair_state.toml)
    ("STAIR (state clip) / fluent > baseline / fluent", "stair_state/fluent", "baseline/fluent"),
    ("STAIR (state clip) / deliberate > baseline / deliberate", "stair_state/deliberate", "baseline/deliberate"),
    ("bc: deliberate > fluent (Table 1)", "bc/deliberate", "bc/fluent"),
    ("bc: resample > fluent (Table 1)", "bc_resample/fluent", "bc/fluent"),
    # not the paper's: what kind of correction teaches. The coverage story says deliberate's
    # offsets and recoveries do; a policy without velocities may be misled by its pauses
    ("deliberate > deliberate with random side-steps (baseline)", "baseline/deliberate", "baseline/deliberate_random"),
    (
        "deliberate > deliberate without offset carries (baseline)",
        "baseline/deliberate",
        "baseline/deliberate_no_offset",
    ),
    ("deliberate without pauses > deliberate (baseline)", "baseline/deliberate_no_pause", "baseline/deliberate"),
]


def _successes(trials: list[dict], levels: tuple[str, ...] | None = None) -> np.ndarray:
    return np.array([bool(t["success"]) for t in trials if levels is None or t["level"] in levels], dtype=float)


Strata = list[tuple[int, int]]  # (successes, trials) per task: what a bootstrap resamples within


def _strata(trials: list[dict], levels: tuple[str, ...] | None = None) -> Strata:
    by_task: dict[str, list[bool]] = {}
    for t in trials:
        if levels is None or t["level"] in levels:
            by_task.setdefault(t["task"], []).append(bool(t["success"]))
    return [(sum(v), len(v)) for _, v in sorted(by_task.items())]


def fisher_greater(k1: int, n1: int, k2: int, n2: int) -> float:
    """One-sided p-value that rate 1 > rate 2 (Fisher's exact test)."""
    from scipy.stats import fisher_exact

    return float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]], alternative="greater")[1])


def trials_needed(p1: float, p2: float, alpha: float = ALPHA, power: float = 0.8) -> int | None:
    """Trials per row for a one-sided test to separate p1 from p2 with `power`: Fleiss' formula
    with continuity correction, which tracks Fisher's exact test (the uncorrected z-test size
    leaves Fisher's power at 0.74-0.77 where 0.8 is asked)."""
    if p1 == p2:
        return None
    from scipy.stats import norm

    za, zb, d = norm.ppf(1 - alpha), norm.ppf(power), abs(p1 - p2)
    pbar = (p1 + p2) / 2
    n = (za * math.sqrt(2 * pbar * (1 - pbar)) + zb * math.sqrt(p1 * (1 - p1) + p2 * (1 - p2))) ** 2 / d**2
    return math.ceil(n / 4 * (1 + math.sqrt(1 + 4 / (n * d))) ** 2)


def _verdict(p_for: float, p_against: float, alpha: float = ALPHA) -> str:
    if p_for < alpha:
        return "supported"
    if p_against < alpha:
        return "contradicted"
    return "not separable at this scale"


def _on_common_tasks(*rows: list[dict]) -> tuple:
    """Each row's trials on the tasks all were evaluated on, then a suffix for the claim's name
    that says which (empty where they all share every task): a row of two tasks tested against
    one of six would compare tasks, not data."""
    tasks = [{t["task"] for t in r} for r in rows]
    common = set.intersection(*tasks)
    if all(k == common for k in tasks):
        return (*rows, "")
    return (*([t for t in r if t["task"] in common] for r in rows), f" [on {', '.join(sorted(common))}]")


def rate_claim(name: str, better: np.ndarray, worse: np.ndarray) -> dict[str, Any]:
    k1, n1, k2, n2 = int(better.sum()), len(better), int(worse.sum()), len(worse)
    p_for, p_against = fisher_greater(k1, n1, k2, n2), fisher_greater(k2, n2, k1, n1)
    out = {"claim": name, "a": f"{k1}/{n1}", "b": f"{k2}/{n2}", "test": "Fisher one-sided",
           "p": p_for, "verdict": _verdict(p_for, p_against)}  # fmt: skip
    if out["verdict"].startswith("not"):
        out["trials_needed"] = trials_needed(k1 / n1, k2 / n2)
        out["needed_for"] = "support" if k1 / n1 > k2 / n2 else "contradict"  # where the observed gap points
    return out


def bootstrap_claim(name: str, groups: list[Strata], contrast, seed: int = 0, alpha: float = ALPHA) -> dict[str, Any]:
    """P(contrast <= 0) under resampling each group's trials within each of its tasks: the
    one-sided p of contrast > 0. Resampling n 0/1 outcomes with k successes is a binomial
    draw of (n, k / n), so each task's resampled count is drawn at once."""
    rng = np.random.default_rng(seed)
    rates, observed = [], []
    for strata in groups:
        total = sum(n for _, n in strata)
        rates.append(sum(rng.binomial(n, k / n, BOOTSTRAP) for k, n in strata) / total)
        observed.append(sum(k for k, _ in strata) / total)
    draws = contrast(*rates)
    observed = contrast(*observed)
    p_for, p_against = float((draws <= 0).mean()), float((draws >= 0).mean())
    return {"claim": name, "a": f"{observed:+.3f}", "b": "", "test": "bootstrap over trials within tasks", "p": p_for,
            "verdict": _verdict(p_for, p_against, alpha)}  # fmt: skip


#: the share of the deliberate gain that "most" means (Sec. 4.3: 50.0 to 62.2 of 64.4, 0.85)
MOST = 0.5


def gain_recovered_claim(stair: list[dict], fluent: list[dict], deliberate: list[dict]) -> dict[str, Any] | None:
    """STAIR / fluent recovers most (> MOST) of the deliberate gain over baseline / fluent:
    (S - F) - MOST (D - F) > 0, bootstrapped, once D > F is itself supported (Fisher). None
    where the three rows share no task."""
    *trimmed, on = _on_common_tasks(stair, fluent, deliberate)
    if not trimmed[0]:
        return None
    s, f, d = (_successes(x) for x in trimmed)
    groups = [_strata(x) for x in trimmed]
    name = f"STAIR / fluent recovers most of the deliberate gain (the paper's central result){on}"
    gain = d.mean() - f.mean()
    p_gain = fisher_greater(int(d.sum()), len(d), int(f.sum()), len(f))
    if p_gain >= ALPHA:
        why = "deliberate gains nothing over fluent" if gain <= 0 else "the deliberate gain is not significant"
        return {"claim": name, "a": f"gain {gain:+.3f}", "b": "", "test": "needs deliberate > fluent first",
                "p": None, "verdict": f"not testable as framed: {why}, so there is no gain to share out "
                f"(baseline / deliberate {int(d.sum())}/{len(d)}, / fluent {int(f.sum())}/{len(f)}, "
                f"Fisher p = {p_gain:.2g})"}  # fmt: skip
    row = bootstrap_claim(name, groups, lambda s_, f_, d_: (s_ - f_) - MOST * (d_ - f_))
    row["a"] = f"{(s.mean() - f.mean()) / gain:.2f} of the gain ({s.mean():.2f} vs {f.mean():.2f} to {d.mean():.2f})"
    return row


def claims(cells: dict[str, dict], recovery: dict[str, dict] | None = None) -> list[dict[str, Any]]:
    """Every claim whose rows exist, per profile."""
    out = []
    profiles = sorted({k.split(":", 1)[0] for k in cells})
    for profile in profiles:
        rows = {k.split(":", 1)[1]: c["trials"] for k, c in cells.items() if k.startswith(profile + ":")}
        for name, a, b in RATE_CLAIMS:
            if a in rows and b in rows:
                ta, tb, on = _on_common_tasks(rows[a], rows[b])
                if ta:
                    out.append({"profile": profile, **rate_claim(name + on, _successes(ta), _successes(tb))})
        for data, label in DELIBERATE_DATA.items():
            if f"baseline/{data}" not in rows or "baseline/fluent" not in rows:
                continue
            d, f, on = _on_common_tasks(rows[f"baseline/{data}"], rows["baseline/fluent"])
            parts = [_successes(x, (lv,)) for lv in ("hard", "easy") for x in (d, f)]
            if all(len(p) for p in parts):
                name = f"{label} gain larger on hard than on easy tasks{on}"
                gain = lambda dh, fh, de, fe: (dh - fh) - (de - fe)  # noqa: E731
                row = bootstrap_claim(name, [_strata(x, (lv,)) for lv in ("hard", "easy") for x in (d, f)], gain)
                hard, easy = parts[0].mean() - parts[1].mean(), parts[2].mean() - parts[3].mean()
                row["a"] = f"{row['a']} (hard {hard:+.2f}, easy {easy:+.2f})"
                (kd, nd), (kf, nf) = ((int(x.sum()), len(x)) for x in parts[:2])
                if row["verdict"] == "supported" and (p := fisher_greater(kd, nd, kf, nf)) >= ALPHA:
                    # a smaller loss, or a gain too small to tell, is not the larger gain claimed
                    what = "gains nothing" if hard <= 0 else "is not significantly above fluent"
                    row["verdict"] = f"not supported: deliberate {what} on hard tasks (Fisher p = {p:.2g})"
                out.append({"profile": profile, **row})
        if all(r in rows for r in ("stair/fluent", "baseline/fluent", "baseline/deliberate")):
            row = gain_recovered_claim(rows["stair/fluent"], rows["baseline/fluent"], rows["baseline/deliberate"])
            if row:
                out.append({"profile": profile, **row})
    for profile in sorted({k.split(":", 1)[0] for k in recovery or {}}):
        rows = {k.split(":", 1)[1]: c["trials"] for k, c in (recovery or {}).items() if k.startswith(profile + ":")}
        for policy, (data, label) in itertools.product(
            sorted({r.split("/")[0] for r in rows}), DELIBERATE_DATA.items()
        ):
            d, f = rows.get(f"{policy}/{data}"), rows.get(f"{policy}/fluent")
            if not d or not f:
                continue
            # the tasks both rows ran at both offsets: a task missing at m = 2 in either row
            # (a partial run) would otherwise sit in one end of the drop and not the other
            *at, on = _on_common_tasks(*([t for t in x if t["m"] == m] for x in (d, f) for m in (0, 2)))
            if not at[0]:
                continue
            d, f = at[0] + at[1], at[2] + at[3]
            levels = sorted({t["level"] for t in d} & {t["level"] for t in f}, key=LEVELS.index)
            # the pool (the claim's test, at alpha), then each level apart where there are several:
            # exploratory, each at alpha / (levels + 1), so that the levels together keep a false
            # "supported" below alpha
            for lv in [None, *(levels if len(levels) > 1 else [])]:
                row = _recovery_drop(d, f, lv, ALPHA if lv is None else ALPHA / (len(levels) + 1))
                if row:
                    where = on if lv is None else f" [{lv} tasks]{on}"
                    row["claim"] = f"{policy}: {label} loses less from m = 0 to m = 2 than fluent{where}"
                    out.append({"profile": profile, **row})
    return out


def _recovery_drop(d: list[dict], f: list[dict], level: str | None, alpha: float) -> dict[str, Any] | None:
    """The deliberate row's drop in success from m = 0 to m = 2 is smaller than the fluent row's,
    bootstrapped. A smaller drop is robustness only where that row also ends significantly
    higher at m = 2 (Fisher): otherwise it is a floor's flatness, either way round."""
    lv = None if level is None else (level,)
    at = [[t for t in x if t["m"] == m] for x in (d, f) for m in (0, 2)]
    parts = [_successes(x, lv) for x in at]
    if not all(len(p) for p in parts):
        return None
    less = lambda d0, d2, f0, f2: (f0 - f2) - (d0 - d2)  # noqa: E731
    row = bootstrap_claim("", [_strata(x, lv) for x in at], less, alpha=alpha)
    d0, d2, f0, f2 = (x.mean() for x in parts)
    row["a"] = f"{row['a']} (deliberate {d0:.2f} to {d2:.2f}, fluent {f0:.2f} to {f2:.2f})"
    if level is not None:
        row["test"] += f" (exploratory, each level at alpha {alpha:.3g})"
    (kd, nd), (kf, nf) = ((int(x.sum()), len(x)) for x in (parts[1], parts[3]))
    if row["verdict"] == "supported" and (p := fisher_greater(kd, nd, kf, nf)) >= alpha:
        row["verdict"] = (
            f"not supported: a smaller drop from a lower start (not significantly above at m = 2, p = {p:.2g})"
        )
    elif row["verdict"] == "contradicted" and (p := fisher_greater(kf, nf, kd, nd)) >= alpha:
        row["verdict"] = (
            "not separable at this scale: fluent's smaller drop is from a lower start "
            f"(not significantly above at m = 2, p = {p:.2g})"
        )
    return row


def format_claims(rows: list[dict[str, Any]]) -> list[str]:
    if not rows:
        return ["No claim has both of its rows evaluated yet."]
    lines = ["| profile | claim | a | b | test | p (one-sided) | verdict |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        need = r.get("trials_needed")
        verdict = r["verdict"] + (f" (~{need} trials per row to {r['needed_for']} it)" if need else "")
        p = "-" if r["p"] is None else f"{r['p']:.3g}"  # None: no test was run (its premise failed)
        if r["p"] == 0 and r["test"].startswith("bootstrap"):
            p = f"< {1 / BOOTSTRAP:.0e}"  # no resample crossed zero
        lines.append(f"| {r['profile']} | {r['claim']} | {r['a']} | {r['b']} | {r['test']} | {p} | {verdict} |")
    return lines
