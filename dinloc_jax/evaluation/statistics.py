"""Uncertainty of accuracy figures: bootstrap confidence intervals over queries and the paired
comparison of two methods on the same queries.

A percentage on Q queries moves 100/Q points per query (2.1 on 48); the interval says how far
the true rate of the generating process may lie from the measured one. Percentile bootstrap
(Efron & Tibshirani 1993, ch. 13): resample the queries with replacement, recompute the rate,
take the 2.5 and 97.5 percentiles. The paired version resamples the queries once for both
methods, so the interval of the difference reflects only the queries on which they disagree.
Seeded: the same inputs and seed give the same interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOOTSTRAP_SAMPLES = 10_000


def _resample_means(values: np.ndarray, num: int, seed: int) -> np.ndarray:
    """(num,) means of `values` (Q,) over bootstrap resamples of its entries."""
    rng = np.random.default_rng(seed)
    q = len(values)
    out = np.empty(num)
    for s in range(0, num, 2000):                       # (2000, Q) index blocks bound the memory
        n = min(2000, num - s)
        out[s:s + n] = values[rng.integers(0, q, (n, q))].mean(1)
    return out


def _percentile_interval(means: np.ndarray, level: float) -> tuple[float, float]:
    """The central `level` interval of bootstrap means."""
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return float(lo), float(hi)


def bootstrap_ci(hits: np.ndarray, level: float = 0.95, num: int = BOOTSTRAP_SAMPLES, seed: int = 0
                 ) -> tuple[float, float]:
    """Percentile-bootstrap interval (lo, hi) in percent of the rate of `hits` (Q,) bool.
    An empty input gives (nan, nan); all hits or all misses give a zero-width interval (the
    bootstrap cannot see beyond the sample: read it as 'Q of Q')."""
    hits = np.asarray(hits, bool)
    if hits.size == 0:
        return float("nan"), float("nan")
    lo, hi = _percentile_interval(_resample_means(hits.astype(np.float64), num, seed), level)
    return 100 * lo, 100 * hi


def bootstrap_mean_ci(values: np.ndarray, level: float = 0.95, num: int = BOOTSTRAP_SAMPLES, seed: int = 0
                      ) -> tuple[float, float]:
    """Percentile-bootstrap interval (lo, hi) of the mean of real `values` (Q,), in their units."""
    values = np.asarray(values, np.float64)
    if values.size == 0:
        return float("nan"), float("nan")
    lo, hi = _percentile_interval(_resample_means(values, num, seed), level)
    return float(lo), float(hi)


@dataclass(frozen=True)
class PairedComparison:
    """B minus A on the same queries: difference in percentage points with its paired-bootstrap
    interval, queries only B gets right (`won`) and only A gets right (`lost`)."""

    difference: float
    ci95: tuple[float, float]
    won: int
    lost: int
    queries: int

    @property
    def significant(self) -> bool:
        """True when the 95 % interval excludes zero."""
        return self.ci95[0] > 0 or self.ci95[1] < 0

    def describe(self) -> str:
        verdict = "significant" if self.significant else "within noise"
        return (f"{self.difference:+.1f} pp [{self.ci95[0]:+.1f}, {self.ci95[1]:+.1f}], won {self.won}, "
                f"lost {self.lost} of {self.queries} ({verdict})")


def paired_comparison(hits_a: np.ndarray, hits_b: np.ndarray, level: float = 0.95,
                      num: int = BOOTSTRAP_SAMPLES, seed: int = 0) -> PairedComparison:
    """Paired bootstrap of rate(B) - rate(A) over the same queries; `hits_a`, `hits_b` (Q,) bool."""
    a, b = np.asarray(hits_a, bool), np.asarray(hits_b, bool)
    if a.shape != b.shape:
        raise ValueError(f"paired comparison needs the same queries: {a.shape} vs {b.shape}")
    if a.size == 0:
        return PairedComparison(float("nan"), (float("nan"), float("nan")), 0, 0, 0)
    d = b.astype(np.float64) - a.astype(np.float64)
    lo, hi = _percentile_interval(_resample_means(d, num, seed), level)
    return PairedComparison(float(100 * d.mean()), (float(100 * lo), float(100 * hi)),
                            int(np.sum(b & ~a)), int(np.sum(a & ~b)), int(a.size))
