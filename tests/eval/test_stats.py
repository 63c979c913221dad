"""Known-answer tests for the success statistics (Wilson interval, spread over seeds, aggregation)."""

import math

import pytest

from raea.eval.stats import (
    ALL_TASKS_LABEL,
    Outcome,
    compare,
    difference_interval,
    format_comparison,
    format_table,
    mcnemar_exact,
    paired_difference_interval,
    spread,
    summarise,
    wilson_interval,
)

# Reference values: statsmodels.stats.proportion.proportion_confint(k, n, alpha=0.05, method="wilson").
WILSON_REFERENCE = {
    (0, 10): (0.0, 0.2775327998628892),
    (5, 10): (0.2365930905930009, 0.7634069094069991),
    (10, 10): (0.7224672001371107, 1.0),
}


@pytest.mark.parametrize(("k", "n"), list(WILSON_REFERENCE))
def test_wilson_matches_reference(k, n):
    low, high = wilson_interval(k, n)
    ref_low, ref_high = WILSON_REFERENCE[(k, n)]
    assert low == pytest.approx(ref_low, abs=1e-9)
    assert high == pytest.approx(ref_high, abs=1e-9)


@pytest.mark.parametrize(("k", "n"), [(1, 30), (7, 13), (29, 30)])
def test_wilson_endpoints_solve_the_score_equation(k, n):
    # The Wilson interval is {p : |k/n - p| <= z * sqrt(p (1 - p) / n)}; its ends satisfy it with equality.
    z = 1.959963984540054
    for p in wilson_interval(k, n):
        assert abs(k / n - p) == pytest.approx(z * math.sqrt(p * (1 - p) / n), abs=1e-12)


def test_wilson_is_symmetric_and_narrows_with_n():
    lo, hi = wilson_interval(3, 10)
    lo2, hi2 = wilson_interval(7, 10)
    assert lo == pytest.approx(1 - hi2) and hi == pytest.approx(1 - lo2)
    assert (wilson_interval(50, 100)[1] - wilson_interval(50, 100)[0]) < (hi - lo)


@pytest.mark.parametrize(("k", "n"), [(0, 0), (-1, 10), (11, 10)])
def test_wilson_rejects_impossible_counts(k, n):
    with pytest.raises(ValueError, match=str(n)):
        wilson_interval(k, n)


def test_spread_known_answer():
    s = spread([0.2, 0.4, 0.6])
    assert s.mean == pytest.approx(0.4)
    assert s.std == pytest.approx(0.2)  # sample std (ddof=1)
    assert (s.min, s.max, s.n) == (0.2, 0.6, 3)
    assert spread([0.5]).std == 0.0
    with pytest.raises(ValueError):
        spread([])


def _o(task, seed, k, n, method="mlp", demos=10):
    return Outcome("metaworld", task, demos, method, seed, k, n)


def test_summarise_pools_rollouts_and_spreads_over_seeds():
    outcomes = [
        _o("a-v3", 0, 2, 10),
        _o("a-v3", 1, 4, 10),
        _o("a-v3", 2, 6, 10),
        _o("b-v3", 0, 10, 10),
        _o("b-v3", 1, 10, 10),
        _o("b-v3", 2, 10, 10),
        _o("a-v3", 0, 1, 10, method="vinn"),
    ]
    rows = {(r.method, r.task): r for r in summarise(outcomes)}
    a = rows[("mlp", "a-v3")]
    assert (a.successes, a.rollouts, a.seeds) == (12, 30, (0, 1, 2))
    assert a.rate == pytest.approx(0.4)
    assert (a.ci_low, a.ci_high) == pytest.approx(wilson_interval(12, 30))
    assert a.over_seeds.mean == pytest.approx(0.4) and a.over_seeds.std == pytest.approx(0.2)
    pooled = rows[("mlp", ALL_TASKS_LABEL)]
    assert (pooled.successes, pooled.rollouts) == (42, 60)
    assert pooled.seed_rates == pytest.approx((0.6, 0.7, 0.8))  # per seed: mean of the two tasks
    assert pooled.over_seeds.std == pytest.approx(0.1)
    assert rows[("vinn", "a-v3")].over_seeds.n == 1
    assert math.isclose(rows[("vinn", ALL_TASKS_LABEL)].rate, 0.1)
    table = format_table(list(rows.values()))
    assert "a-v3" in table and "40.0%" in table


def test_summarise_refuses_duplicate_cells():
    with pytest.raises(ValueError, match="duplicate"):
        summarise([_o("a-v3", 0, 1, 2), _o("a-v3", 0, 2, 2)])


# Newcombe (1998), Statistics in Medicine 17:873-890, Table II, method 10 (hybrid score), to 4 decimals.
NEWCOMBE_REFERENCE = {
    (56, 70, 48, 80): (0.0524, 0.3339),
    (9, 10, 3, 10): (0.1705, 0.8090),
    (5, 56, 0, 29): (-0.0381, 0.1926),
    (0, 10, 0, 20): (-0.1611, 0.2775),
    (10, 10, 0, 20): (0.6791, 1.0),
}


@pytest.mark.parametrize("counts", list(NEWCOMBE_REFERENCE))
def test_difference_interval_matches_newcombe(counts):
    low, high = difference_interval(*counts)
    ref_low, ref_high = NEWCOMBE_REFERENCE[counts]
    assert low == pytest.approx(ref_low, abs=5e-5)
    assert high == pytest.approx(ref_high, abs=5e-5)


def test_difference_interval_is_antisymmetric_and_rejects_impossible_counts():
    lo, hi = difference_interval(20, 30, 25, 30)
    lo2, hi2 = difference_interval(25, 30, 20, 30)
    assert (lo, hi) == pytest.approx((-hi2, -lo2))
    assert lo < 20 / 30 - 25 / 30 < hi
    with pytest.raises(ValueError, match="31"):
        difference_interval(31, 30, 0, 30)


def test_paired_difference_interval_matches_published_example():
    # Cavo et al. (2012), complete response before and after consolidation therapy, as worked in
    # Fagerland, Lydersen & Laake, "Statistical Analysis of Contingency Tables", ch. 8: the Newcombe
    # square-and-add interval is -0.0621 (95% CI -0.1186 to -0.0046).
    low, high = paired_difference_interval(59, 6, 16, 80)
    assert low == pytest.approx(-0.1186, abs=5e-5)
    assert high == pytest.approx(-0.0046, abs=5e-5)


def test_paired_difference_interval_against_the_unpaired_one():
    # uncorrelated outcomes (phi = 0 after the correction): the same interval as two independent samples
    assert paired_difference_interval(10, 10, 10, 10) == pytest.approx(difference_interval(20, 40, 20, 40))
    # outcomes that mostly agree, as when the start decides: the same rates, a much narrower interval
    lo, hi = paired_difference_interval(90, 12, 4, 44)
    ulo, uhi = difference_interval(102, 150, 94, 150)
    assert ulo < lo < (12 - 4) / 150 < hi < uhi
    assert hi - lo < 0.6 * (uhi - ulo)
    # a against b is b against a, reflected
    assert paired_difference_interval(90, 4, 12, 44) == pytest.approx((-hi, -lo))
    assert paired_difference_interval(0, 0, 0, 5) == pytest.approx(difference_interval(0, 5, 0, 5))
    for bad in [(-1, 0, 0, 1), (0, 0, 0, 0)]:
        with pytest.raises(ValueError, match="paired"):
            paired_difference_interval(*bad)


def test_mcnemar_exact_known_answers():
    assert mcnemar_exact(1, 9) == pytest.approx(2 * (1 + 10) / 2**10)  # 0.021484375, as statsmodels gives
    assert mcnemar_exact(9, 1) == mcnemar_exact(1, 9)
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(33, 32) == 1.0
    assert mcnemar_exact(0, 8) == pytest.approx(2 / 2**8)
    with pytest.raises(ValueError, match="-1"):
        mcnemar_exact(-1, 3)


def test_compare_pairs_cells_and_starts_both_methods_have():
    a = {0: True, 1: True, 2: True, 3: False}
    b = {0: True, 1: False, 2: False, 3: False, 9: True}  # start 9 only b ran: not a pair
    by_start = {
        ("raea", 10, "t", 0): a,
        ("bc", 10, "t", 0): b,
        ("bc", 10, "t", 1): {0: True},  # a seed raea lacks: left out
        ("raea", 25, "t", 0): {0: True},  # another demo count: left out
    }
    c = compare(by_start, "raea", "bc", 10)
    assert c is not None and c.cells == (("t", 0),)
    assert (c.ours_successes, c.ours_rollouts, c.theirs_successes, c.theirs_rollouts) == (3, 4, 2, 5)
    assert (c.pairs, c.only_ours, c.only_theirs) == (4, 2, 0)
    assert c.p_paired == pytest.approx(0.5)
    # start 9 has no pair, so the interval is the independent-samples one
    assert not c.paired_interval
    assert (c.diff_low, c.diff_high) == pytest.approx(difference_interval(3, 4, 2, 5))
    assert c.verdict == "no clear difference"
    assert compare(by_start, "raea", "mlp", 10) is None
    assert "raea vs bc (1 task×seed cells, seeds 0)" in format_comparison(c)


def test_compare_uses_the_paired_interval_when_every_start_is_paired():
    # 150 starts: both succeed on 90, raea alone on 13, bc alone on 3, neither on 44
    outcomes = [(True, True)] * 90 + [(True, False)] * 13 + [(False, True)] * 3 + [(False, False)] * 44
    by_start = {
        ("raea", 10, "t", 0): {env: a for env, (a, _) in enumerate(outcomes)},
        ("bc", 10, "t", 0): {env: b for env, (_, b) in enumerate(outcomes)},
    }
    c = compare(by_start, "raea", "bc", 10)
    assert c is not None and c.paired_interval and c.pairs == 150
    assert (c.diff_low, c.diff_high) == pytest.approx(paired_difference_interval(90, 13, 3, 44))
    # the unpaired interval would contain 0; the paired one does not, and McNemar agrees
    assert difference_interval(103, 150, 93, 150)[0] < 0 < c.diff_low
    assert c.verdict == "better" and c.p_paired < 0.05
    assert "paired 95% interval" in format_comparison(c)
