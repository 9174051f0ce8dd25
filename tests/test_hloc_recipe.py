"""The hloc-recipe peer (evaluation.hloc_recipe): pooling, pycolmap's pose on an analytic case
and on outliers, too few matches, and a run whose files `dinloc evaluate` reads."""

from __future__ import annotations

import numpy as np
import pytest

from dinloc_jax.evaluation.hloc_recipe import pooled_correspondences, pycolmap_pose
from dinloc_jax.localization.stage_types import RawMatches

pytest.importorskip("pycolmap")


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_pooling_keeps_matched_rows_with_points(seed):
    rng = np.random.default_rng(seed)
    k, m = 3, 6
    uv, X = rng.normal(size=(k, m, 2)).astype(np.float32), rng.normal(size=(k, m, 3)).astype(np.float32)
    has = rng.random((k, m)) < 0.7
    count = np.array([6, 2, 0])
    raw = RawMatches(uv, X, has, np.zeros((k, m), np.int32), np.ones((k, m), np.int32), count,
                     np.zeros((k, 1), np.int32), np.zeros((k, 1), np.int32))
    p_uv, p_X, rows = pooled_correspondences(raw)
    want = [(r, j) for r in range(k) for j in range(count[r]) if has[r, j]]
    assert len(p_uv) == len(want)
    for (r, j), a, b, row in zip(want, p_uv, p_X, rows):
        assert row == r and np.allclose(a, uv[r, j]) and np.allclose(b, X[r, j])


def test_pycolmap_recovers_a_pose_through_outliers(seed):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    R, t = _rotation(rng), rng.normal(size=3)
    cam = np.column_stack([rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(2, 8, 200)])
    X = (cam - t) @ R
    uv = cam[:, :2] / cam[:, 2:] * 500 + [320, 240]
    # 30 % outliers, each moved 20-200 px off its projection: none can pass the 4 px test by chance
    # (a uniform draw can land within 4 px of its own projection, ~1 run in 100, and bend the fit)
    turn = rng.uniform(0, 2 * np.pi, 60)
    uv[:60] += rng.uniform(20, 200, (60, 1)) * np.column_stack([np.cos(turn), np.sin(turn)])
    found = pycolmap_pose(uv, X, K, (640, 480), 4.0)
    assert found is not None
    R_est, t_est, inliers = found
    assert inliers >= 140
    np.testing.assert_allclose(R_est, R, atol=1e-6)
    np.testing.assert_allclose(t_est, t, atol=1e-5)
    assert pycolmap_pose(uv[:3], X[:3], K, (640, 480), 4.0) is None
    noise = rng.uniform([0, 0], [640, 480], (40, 2))
    assert pycolmap_pose(noise, X[:40], K, (640, 480), 1.0) is None             # all outliers
