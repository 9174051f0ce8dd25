"""Calibrating the gate of `learned+dsift`: the authors' fixed-recall threshold, and the threshold
that maximises the gated selection's accuracy on held-out queries (adopted only when its gain is
significant, `training.train_scorer`)."""

from __future__ import annotations

import numpy as np

from dinloc_jax.evaluation.statistics import paired_comparison
from dinloc_jax.localization.stages import selection_ranking

GATE_CORRECT = (0.25, 10.0)       # (m, deg): held-out pairs this close define the gate threshold


GATE_RECALL = 0.95                # share of those that pass the gate


def calibrate_gate(pred: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> float:
    """A recall threshold: the GATE_RECALL quantile of the predictions of the held-out pairs within
    GATE_CORRECT, so that share of good candidates passes (the authors fixed it at 0.18)."""
    good = (pos <= GATE_CORRECT[0]) & (rot <= GATE_CORRECT[1])
    return float(np.quantile(pred[good], GATE_RECALL)) if good.any() else 0.18


def gated_selection_hits(threshold: float, pred: list[np.ndarray], dsift: list[np.ndarray],
                         good: list[np.ndarray], inliers: list[np.ndarray] | None = None,
                         tolerance: float = 0.0) -> np.ndarray:
    """(Q,) bool: whether each query's gated choice is good. Per query, the candidates predicted
    within `threshold` (all when none is, scoring.gated_errors) ranked as the pipeline ranks them,
    `stages.selection_ranking` of their dense RootSIFT errors with PnP `inliers` and `tolerance`
    (0: lowest error wins)."""

    hits = []
    for i, (p, d, g) in enumerate(zip(pred, dsift, good)):
        passed = p <= threshold
        errors = np.where(passed, d, np.inf) if passed.any() else d
        ranking = selection_ranking(errors, np.zeros(len(d)) if inliers is None else inliers[i], tolerance)
        hits.append(bool(ranking.size and g[int(ranking[0])]))
    return np.array(hits, bool)


def gated_selection_accuracy(threshold: float, pred: list[np.ndarray], dsift: list[np.ndarray],
                             good: list[np.ndarray], inliers: list[np.ndarray] | None = None,
                             tolerance: float = 0.0) -> float:
    """Share of queries whose gated choice is good (`gated_selection_hits`; 0 for no query)."""
    return _hit_rate(gated_selection_hits(threshold, pred, dsift, good, inliers, tolerance))


def _hit_rate(hits: np.ndarray) -> float:
    return float(hits.mean()) if hits.size else 0.0


def calibrate_gate_by_selection(pred: list[np.ndarray], dsift: list[np.ndarray], good: list[np.ndarray],
                                inliers: list[np.ndarray] | None = None, tolerance: float = 0.0,
                                require_significant: bool = True) -> tuple[float, dict]:
    """The gate threshold that maximises `gated_selection_accuracy` on held-out training queries
    (their pipeline candidates: predicted errors, dense RootSIFT errors, whether each is within
    GATE_CORRECT, PnP inliers, the selection's tolerance); among equals the largest (the gate that
    drops least). With `require_significant`, a gate is adopted only when its gain over no gate is
    significant (paired bootstrap 95 % interval above 0): a gain of a query or two on a few dozen
    held-out queries is noise, and a gate that drops the good candidate loses the query. Returns
    the threshold (+inf when not adopted) and {"queries", "tolerance", "accuracy_without_gate",
    "accuracy_with_gate", "best_threshold", "gain_pp", "gain_ci_pp", "won", "lost", "adopted"}."""

    grid = np.unique(np.concatenate(pred + [np.array([np.inf])]))           # ascending: +inf (no gate) last
    hits = [gated_selection_hits(float(t), pred, dsift, good, inliers, tolerance) for t in grid]
    acc = np.array([_hit_rate(h) for h in hits])
    i_best = int(np.flatnonzero(acc == acc.max())[-1])
    best, without = float(grid[i_best]), hits[-1]
    gain = paired_comparison(without, hits[i_best])
    adopted = bool(np.isfinite(best) and (not require_significant or gain.ci95[0] > 0))
    return (best if adopted else float("inf")), {
        "queries": len(pred), "tolerance": tolerance,
        "accuracy_without_gate": float(without.mean()) if len(pred) else 0.0,
        "accuracy_with_gate": float(acc.max()), "best_threshold": best, "gain_pp": gain.difference,
        "gain_ci_pp": list(gain.ci95), "won": gain.won, "lost": gain.lost, "adopted": adopted}
