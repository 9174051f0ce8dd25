"""Bootstrap intervals: coverage of the true rate on synthetic Bernoulli data (an independent
check: the data's true rate is known), the paired comparison on hand-built cases, seeding."""

import numpy as np
import pytest

from dinloc_jax.evaluation.statistics import bootstrap_ci, paired_comparison


@pytest.mark.parametrize("rate, queries", [(0.7, 48), (0.5, 180)])
def test_bootstrap_interval_covers_the_true_rate_at_about_95_percent(rate, queries, seed):
    rng = np.random.default_rng(seed)
    trials = 400
    covered = 0
    for i in range(trials):
        hits = rng.random(queries) < rate
        lo, hi = bootstrap_ci(hits, num=2000, seed=i)
        covered += lo <= 100 * rate <= hi
    coverage = covered / trials
    # Percentile bootstrap of a proportion under-covers slightly at small Q (~93-94 % at Q = 48);
    # 400 trials give a binomial standard error of ~1.1 points.
    assert 0.90 <= coverage <= 0.985, coverage


def test_bootstrap_edge_cases_and_seeding(seed):
    rng = np.random.default_rng(seed)
    hits = rng.random(48) < 0.6
    assert bootstrap_ci(hits, seed=3) == bootstrap_ci(hits, seed=3)
    lo, hi = bootstrap_ci(hits)
    assert lo <= 100 * hits.mean() <= hi and hi - lo > 10            # ~ +-14 points on 48 queries
    assert bootstrap_ci(np.ones(10, bool)) == (100.0, 100.0)
    assert bootstrap_ci(np.zeros(10, bool)) == (0.0, 0.0)
    assert all(np.isnan(bootstrap_ci(np.zeros(0, bool))))


def test_paired_comparison_counts_and_interval(seed):
    rng = np.random.default_rng(seed)
    a = rng.permutation(np.arange(100) < 60)          # 60 hits, 40 misses
    same = paired_comparison(a, a)
    assert same.difference == 0 and same.ci95 == (0.0, 0.0) and same.won == same.lost == 0 and not same.significant
    b = a.copy()
    flip = np.flatnonzero(~a)[:30]
    b[flip] = True                                   # B wins 30 queries, loses none
    c = paired_comparison(a, b)
    assert c.won == 30 and c.lost == 0 and c.difference == pytest.approx(30.0)
    assert c.significant and c.ci95[0] > 15
    # One query either way on 48: within noise, and the interval straddles zero.
    x = np.zeros(48, bool)
    y = x.copy()
    x[0], y[1] = True, True
    n = paired_comparison(x, y)
    assert n.difference == 0 and n.won == 1 and n.lost == 1 and not n.significant
    with pytest.raises(ValueError, match="same queries"):
        paired_comparison(a, a[:10])
