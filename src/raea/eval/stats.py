"""Aggregating rollout outcomes into success rates with honest uncertainty (paper §4, "Evaluation").

The paper reports mean success over runs; we add what a reader needs to judge it (the evaluation
protocol): the mean and spread (sample std, min, max) of the per-training-seed success rates, and a 95%
Wilson score interval on the rollouts pooled over seeds; comparisons get Newcombe's 95% interval on the
difference of two rates (the paired form where two policies ran from the same starts) and an exact
McNemar test on the paired outcomes. Never a single lucky seed.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

Z95 = 1.959963984540054
"""Two-sided 95% normal quantile."""

ALL_TASKS_LABEL = "all"
"""``Summary.task`` of the row that pools every task of a (suite, demos, method) group."""


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Args:
        successes: number of successful rollouts (0 <= successes <= n).
        n: number of rollouts (> 0).
        z: normal quantile (default: 95% two-sided).

    Returns:
        (low, high), both in [0, 1].

    Raises:
        ValueError: if the counts are impossible.
    """
    if n <= 0:
        raise ValueError(f"Wilson interval needs at least one trial, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in 0..n={n}, got successes={successes}")
    if z <= 0:
        raise ValueError(f"z must be positive, got z={z}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def difference_interval(
    successes_a: int, n_a: int, successes_b: int, n_b: int, z: float = Z95
) -> tuple[float, float]:
    """95% interval for the difference of two independent success rates, ``a - b``.

    Newcombe's hybrid score interval (Newcombe 1998, "Interval estimation for the difference between
    independent proportions", method 10): it combines the two Wilson intervals, so it stays inside
    [-1, 1] and behaves at 0 and n successes, where the plain normal (Wald) interval does not.
    "RAEA is better than BC" needs this interval to exclude 0; two overlapping Wilson intervals do not
    show that the rates are equal.

    Raises:
        ValueError: if either count is impossible (see :func:`wilson_interval`).
    """
    la, ha = wilson_interval(successes_a, n_a, z)
    lb, hb = wilson_interval(successes_b, n_b, z)
    pa, pb = successes_a / n_a, successes_b / n_b
    d = pa - pb
    return d - math.hypot(pa - la, hb - pb), d + math.hypot(ha - pa, pb - lb)


def paired_difference_interval(
    both: int, only_a: int, only_b: int, neither: int, z: float = Z95
) -> tuple[float, float]:
    """95% interval for ``a - b`` when a and b ran from the same starts (a paired 2x2 table).

    Newcombe's square-and-add interval for paired proportions (Newcombe 1998, "Improved confidence
    intervals for the difference between binomial proportions based on paired data", method 10, with
    the correction to the correlation that Altman et al., "Statistics with Confidence", use). It is the
    independent-samples interval of :func:`difference_interval` less the covariance of the two rates:
    where the start decides much of a rollout's outcome, as in Meta-World, the two rates rise and fall
    together, and the unpaired interval is far too wide.

    Args:
        both, only_a, only_b, neither: the starts where both, a alone, b alone and neither succeeded.

    Raises:
        ValueError: on a negative count or no start at all.
    """
    counts = {"both": both, "only_a": only_a, "only_b": only_b, "neither": neither}
    if min(counts.values()) < 0:
        raise ValueError(f"paired counts must be >= 0, got {counts}")
    n = both + only_a + only_b + neither
    if n == 0:
        raise ValueError("a paired interval needs at least one start, got none")
    ka, kb = both + only_a, both + only_b
    la, ha = wilson_interval(ka, n, z)
    lb, hb = wilson_interval(kb, n, z)
    pa, pb = ka / n, kb / n
    margins = ka * (n - ka) * kb * (n - kb)
    cross = both * neither - only_a * only_b
    # the correlation of the two outcomes, shrunk towards 0 by n/2 when positive (a continuity correction)
    if margins == 0 or 0 <= cross <= n / 2:
        phi = 0.0
    else:
        phi = (cross - n / 2 if cross > 0 else cross) / math.sqrt(margins)
    d = pa - pb
    low = d - math.sqrt(max(0.0, (pa - la) ** 2 - 2 * phi * (pa - la) * (hb - pb) + (hb - pb) ** 2))
    high = d + math.sqrt(max(0.0, (pb - lb) ** 2 - 2 * phi * (pb - lb) * (ha - pa) + (ha - pa) ** 2))
    return max(-1.0, low), min(1.0, high)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes (e.g. two policies from the same starts).

    Only the discordant pairs count: ``only_a`` starts where a alone succeeded, ``only_b`` where b alone
    did. Under "a and b are equally good" each discordant pair goes either way with probability 1/2, so
    the p-value is twice the binomial tail of the smaller count (at most 1; 1.0 with no discordant pair).
    """
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got only_a={only_a}, only_b={only_b}")
    n, k = only_a + only_b, min(only_a, only_b)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


@dataclass(frozen=True)
class Spread:
    """Mean and spread of per-seed success rates.

    Attributes:
        mean: mean over seeds.
        std: sample standard deviation (ddof=1); 0.0 with a single seed.
        min: lowest per-seed rate.
        max: highest per-seed rate.
        n: number of seeds.
    """

    mean: float
    std: float
    min: float
    max: float
    n: int


def spread(values: Sequence[float]) -> Spread:
    """Mean, sample std, min and max of ``values`` (at least one)."""
    if len(values) == 0:
        raise ValueError("spread() needs at least one value, got an empty sequence")
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return Spread(mean=mean, std=std, min=min(values), max=max(values), n=n)


@dataclass(frozen=True)
class Outcome:
    """Pooled outcome of one evaluated cell: what :func:`summarise` consumes.

    Attributes:
        suite, task, demos, method: the group the cell belongs to.
        train_seed: the policy's training seed.
        successes: successful rollouts.
        rollouts: rollouts run.
    """

    suite: str
    task: str
    demos: int | None
    method: str
    train_seed: int
    successes: int
    rollouts: int


@dataclass(frozen=True)
class Summary:
    """Success of one (suite, task, demos, method) group over its training seeds.

    Attributes:
        suite, task, demos, method: the group; ``task == "all"`` pools every task.
        successes, rollouts: pooled over seeds (and tasks for the "all" row).
        rate: pooled success rate.
        ci_low, ci_high: 95% Wilson interval on the pooled rollouts.
        seeds: the training seeds, sorted.
        seed_rates: success rate per seed, in ``seeds`` order.
        over_seeds: mean and spread of ``seed_rates``.
    """

    suite: str
    task: str
    demos: int | None
    method: str
    successes: int
    rollouts: int
    rate: float
    ci_low: float
    ci_high: float
    seeds: tuple[int, ...]
    seed_rates: tuple[float, ...]
    over_seeds: Spread


def _summary(group: tuple[str, str, int | None, str], per_seed: dict[int, list[int]]) -> Summary:
    seeds = tuple(sorted(per_seed))
    k = sum(per_seed[s][0] for s in seeds)
    n = sum(per_seed[s][1] for s in seeds)
    rates = tuple(per_seed[s][0] / per_seed[s][1] for s in seeds)
    low, high = wilson_interval(k, n)
    suite, task, demos, method = group
    return Summary(suite, task, demos, method, k, n, k / n, low, high, seeds, rates, spread(rates))


def summarise(outcomes: Iterable[Outcome], *, pool_tasks: bool = True) -> list[Summary]:
    """Groups cell outcomes by (suite, task, demos, method) and summarises each over training seeds.

    Args:
        outcomes: one per evaluated cell; a (group, seed) pair may appear once only.
        pool_tasks: also add, per (suite, demos, method), a ``task="all"`` row whose per-seed rate pools
            that seed's rollouts over every task (with equal rollouts per task this is the task mean).

    Returns:
        Summaries sorted by (suite, demos, method, task), the "all" row last within its group.

    Raises:
        ValueError: on a duplicated (group, seed) cell or a cell with no rollouts.
    """
    per_task: dict[tuple[str, str, int | None, str], dict[int, list[int]]] = defaultdict(dict)
    pooled: dict[tuple[str, str, int | None, str], dict[int, list[int]]] = defaultdict(dict)
    for o in outcomes:
        if o.rollouts <= 0:
            raise ValueError(
                f"cell {o.task}/{o.method}/seed {o.train_seed} has no rollouts (rollouts={o.rollouts})"
            )
        group = (o.suite, o.task, o.demos, o.method)
        if o.train_seed in per_task[group]:
            raise ValueError(f"duplicate cell for {group} at train seed {o.train_seed}")
        per_task[group][o.train_seed] = [o.successes, o.rollouts]
        acc = pooled[(o.suite, ALL_TASKS_LABEL, o.demos, o.method)].setdefault(o.train_seed, [0, 0])
        acc[0] += o.successes
        acc[1] += o.rollouts
    rows = [_summary(g, s) for g, s in per_task.items()]
    if pool_tasks:
        rows += [_summary(g, s) for g, s in pooled.items()]

    def order(r: Summary) -> tuple:
        return (r.suite, -1 if r.demos is None else r.demos, r.method, r.task == ALL_TASKS_LABEL, r.task)

    return sorted(rows, key=order)


def format_table(rows: Sequence[Summary]) -> str:
    """A plain-text table of summaries: one line per row, percentages with intervals and seed spread."""
    header = f"{'task':<28} {'method':<18} {'demos':>5} {'seeds':>5} {'success':>9} {'rate':>6}  95% Wilson      mean±std over seeds"
    lines = [header, "-" * len(header)]
    for r in rows:
        demos = "-" if r.demos is None else str(r.demos)
        s = r.over_seeds
        lines.append(
            f"{r.task:<28} {r.method:<18} {demos:>5} {s.n:>5} {r.successes:>4}/{r.rollouts:<4} "
            f"{100 * r.rate:5.1f}%  [{100 * r.ci_low:5.1f}, {100 * r.ci_high:5.1f}]  "
            f"{100 * s.mean:5.1f} ± {100 * s.std:4.1f} (min {100 * s.min:.0f}, max {100 * s.max:.0f})"
        )
    return "\n".join(lines)


CellId = tuple[str, int | None, str, int]
"""(method, demos, task, training seed): one evaluated cell."""


@dataclass(frozen=True)
class Comparison:
    """One method against another on the (task, training seed) cells both have, at one demo count.

    Attributes:
        ours, theirs: the two methods; ``demos`` their demo count.
        cells: the (task, training seed) pairs both have, sorted.
        ours_successes, ours_rollouts, theirs_successes, theirs_rollouts: pooled over ``cells``.
        diff_low, diff_high: Newcombe's 95% interval on ``ours`` rate minus ``theirs``: the paired form
            (:func:`paired_difference_interval`) when every rollout of both was paired
            (``paired_interval``), else the independent-samples one (:func:`difference_interval`).
        per_seed: the per-training-seed difference of rates (the pooled interval leaves training noise
            out; this spread holds it).
        pairs: rollouts both ran from one start (same task, seed and environment seed).
        only_ours, only_theirs: paired starts where that method alone succeeded.
        p_paired: exact McNemar p-value of the paired starts (1.0 without pairs).
    """

    ours: str
    theirs: str
    demos: int | None
    cells: tuple[tuple[str, int], ...]
    ours_successes: int
    ours_rollouts: int
    theirs_successes: int
    theirs_rollouts: int
    diff_low: float
    diff_high: float
    per_seed: Spread
    pairs: int
    only_ours: int
    only_theirs: int
    p_paired: float
    paired_interval: bool

    @property
    def diff(self) -> float:
        return self.ours_successes / self.ours_rollouts - self.theirs_successes / self.theirs_rollouts

    @property
    def verdict(self) -> str:
        """ "better"/"worse" only where the difference's interval excludes 0."""
        if self.diff_low <= 0 <= self.diff_high:
            return "no clear difference"
        return "better" if self.diff > 0 else "worse"


def compare(
    by_start: Mapping[CellId, Mapping[int, bool]], ours: str, theirs: str, demos: int | None
) -> Comparison | None:
    """``ours`` against ``theirs`` from every rollout (cell -> environment seed -> success).

    Only the (task, training seed) cells both methods have count, so a method with more finished seeds is
    not compared on cells the other lacks. ``None`` if they share no cell.
    """

    def tasks_seeds(method: str) -> set[tuple[str, int]]:
        return {(t, s) for (m, d, t, s) in by_start if m == method and d == demos}

    common = tuple(sorted(tasks_seeds(ours) & tasks_seeds(theirs)))
    if not common:
        return None

    def pooled(method: str, seed: int | None = None) -> tuple[int, int]:
        runs = [by_start[(method, demos, t, s)] for t, s in common if seed is None or s == seed]
        return sum(sum(r.values()) for r in runs), sum(len(r) for r in runs)

    (ka, na), (kb, nb) = pooled(ours), pooled(theirs)
    per_seed = []
    for seed in sorted({s for _, s in common}):
        (ka_s, na_s), (kb_s, nb_s) = pooled(ours, seed), pooled(theirs, seed)
        per_seed.append(ka_s / na_s - kb_s / nb_s)
    pairs = [
        (ok, by_start[(theirs, demos, t, s)][env])
        for t, s in common
        for env, ok in by_start[(ours, demos, t, s)].items()
        if env in by_start[(theirs, demos, t, s)]
    ]
    only_ours = sum(a and not b for a, b in pairs)
    only_theirs = sum(b and not a for a, b in pairs)
    paired_interval = len(pairs) == na == nb
    if paired_interval:
        both = sum(a and b for a, b in pairs)
        low, high = paired_difference_interval(
            both, only_ours, only_theirs, na - both - only_ours - only_theirs
        )
    else:
        low, high = difference_interval(ka, na, kb, nb)
    return Comparison(
        ours=ours,
        theirs=theirs,
        demos=demos,
        cells=common,
        ours_successes=ka,
        ours_rollouts=na,
        theirs_successes=kb,
        theirs_rollouts=nb,
        diff_low=low,
        diff_high=high,
        per_seed=spread(per_seed),
        pairs=len(pairs),
        only_ours=only_ours,
        only_theirs=only_theirs,
        p_paired=mcnemar_exact(only_ours, only_theirs),
        paired_interval=paired_interval,
    )


def format_comparison(c: Comparison) -> str:
    """One line: pooled rates with Wilson intervals, the difference with its interval, per-seed spread,
    the paired starts and the verdict."""
    (la, ha) = wilson_interval(c.ours_successes, c.ours_rollouts)
    (lb, hb) = wilson_interval(c.theirs_successes, c.theirs_rollouts)
    ra, rb = c.ours_successes / c.ours_rollouts, c.theirs_successes / c.theirs_rollouts
    seeds = sorted({s for _, s in c.cells})
    text = (
        f"{c.ours} vs {c.theirs} ({len(c.cells)} task×seed cells, seeds {','.join(map(str, seeds))}): "
        f"{100 * ra:.1f}% [{100 * la:.0f}–{100 * ha:.0f}] vs {100 * rb:.1f}% [{100 * lb:.0f}–{100 * hb:.0f}] "
        f"({100 * c.diff:+.1f} points, {'paired ' if c.paired_interval else ''}95% interval "
        f"[{100 * c.diff_low:+.1f}, {100 * c.diff_high:+.1f}]"
    )
    if c.per_seed.n > 1:
        text += f"; per-seed difference {100 * c.per_seed.mean:+.1f} ± {100 * c.per_seed.std:.1f}"
    if c.pairs:
        pv = "p < 0.001" if c.p_paired < 0.001 else f"p = {c.p_paired:.3f}"
        text += (
            f"; from the same {c.pairs} starts {c.ours} alone succeeded on {c.only_ours}, {c.theirs} alone "
            f"on {c.only_theirs} (exact McNemar {pv})"
        )
    word = c.verdict if c.verdict == "no clear difference" else f"{c.ours} {c.verdict}"
    return f"{text}; {word})"
