"""The pooled PnP candidate (localization.pooled_candidates): the pooled problem against a
row-by-row reference, a pose that no single image's matches give but their pool does, the
extended arrays, and a pool of outliers only."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from dinloc_jax.localization import stages
from dinloc_jax.localization.pooled_candidates import pooled_problem, with_pooled_candidate
from dinloc_jax.localization.stage_types import Correspondences

pytestmark = pytest.mark.slow        # PnP kernels compiled at several problem sizes (~1 min)

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _scene(rng, k: int, n: int, good: int, outliers: tuple[int, int] | None = None):
    """k rows of n padded correspondences: each row `good` exact projections of one pose, the
    rest of its valid ones random pixels (between `outliers` (lo, hi) of them; default: up to n in
    all); returns Correspondences and the true R, t."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R, t = q * np.sign(np.linalg.det(q)), rng.normal(size=3)
    uv, X, valid = np.zeros((k, n, 2), np.float32), np.zeros((k, n, 3), np.float32), np.zeros((k, n), bool)
    lo, hi = outliers if outliers is not None else (20, n - good)
    counts = rng.integers(good + lo, good + hi, size=k)
    for r in range(k):
        m = counts[r]
        cam = np.column_stack([rng.uniform(-2, 2, m), rng.uniform(-1.5, 1.5, m), rng.uniform(2, 8, m)])
        X[r, :m] = (cam - t) @ R
        uv[r, :m] = cam[:, :2] / cam[:, 2:] * 500 + [320, 240]
        uv[r, good:m] = rng.uniform([0, 0], [640, 480], (m - good, 2))
        valid[r, :m] = True
    return Correspondences(uv, X, valid, counts.astype(np.int64)), R, t


def test_pooled_problem_is_the_valid_rows_in_order(seed):
    rng = np.random.default_rng(seed)
    corr, _, _ = _scene(rng, 4, 64, 5)
    uv, X, valid = pooled_problem(corr)
    want_uv = np.concatenate([corr.uv[r][corr.valid[r]] for r in range(4)])
    assert valid.sum() == len(want_uv) and len(uv) == 256 and not valid[len(want_uv):].any()
    np.testing.assert_array_equal(uv[:len(want_uv)], want_uv)
    uv_c, _, valid_c = pooled_problem(corr, cap=10)
    assert valid_c.sum() == 10 and np.array_equal(uv_c[:10], want_uv[:10])


def test_the_pool_finds_what_no_single_image_does(seed):
    rng = np.random.default_rng(seed)
    # 6 right a row (PnP's minimum support), 5-20 wrong; pooled 48 right of ~150 (an all-inlier
    # sample has P ~ 0.03: ~30 expected in 1024 hypotheses, so the test does not hang on luck)
    corr, R, t = _scene(rng, 8, 256, 6, outliers=(5, 20))
    key = jax.random.PRNGKey(seed % (2 ** 31))
    poses = stages.estimate_poses(key, corr, K, threshold_px=2.0, num_hypotheses=256)
    ext, both = with_pooled_candidate(key, corr, poses, K, threshold_px=2.0, num_hypotheses=1024)
    assert ext.uv.shape[0] == 9 and both.R.shape == (9, 3, 3) and ext.num_matches[8] == corr.valid.sum()
    np.testing.assert_array_equal(ext.uv[:8, :256], corr.uv)
    assert both.success[8] and both.num_inliers[8] >= 44
    np.testing.assert_allclose(both.R[8], R, atol=1e-3)
    np.testing.assert_allclose(both.t[8], t, atol=1e-2)
    assert both.num_inliers[8] > both.num_inliers[:8].max()


def test_a_pool_of_outliers_adds_a_failed_candidate(seed):
    rng = np.random.default_rng(seed)
    corr, _, _ = _scene(rng, 2, 64, 0)
    ok = stages.PoseCandidates(np.repeat(np.eye(3)[None], 2, 0), np.zeros((2, 3)), np.array([5, 4]),
                               np.array([True, True]))
    ext, both = with_pooled_candidate(jax.random.PRNGKey(0), corr, ok, K, threshold_px=0.5, num_hypotheses=64)
    assert both.R.shape[0] == 3
    assert not both.success[2] or both.num_inliers[2] < 10
    empty = Correspondences(np.zeros((2, 4, 2), np.float32), np.zeros((2, 4, 3), np.float32), np.zeros((2, 4), bool),
                            np.zeros(2, np.int64))
    ext, both = with_pooled_candidate(jax.random.PRNGKey(0), empty, ok, K, threshold_px=1.0, num_hypotheses=64)
    assert not both.success[2] and both.num_inliers[2] == 0 and ext.uv.shape == (3, 256, 2)
