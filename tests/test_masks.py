"""Mask criteria on hand-built label images with known answers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.masks.criteria import (
    DYNAMIC,
    STATIC,
    UNKNOWN,
    keep_matches,
    moving_object_criterion,
    reassign_small_masks,
    reassign_unknown_masks,
)


def _labels():
    img = np.zeros((40, 60), np.int32)
    img[0:10, 0:10] = 1      # 100 px unknown
    img[20:22, 20:22] = 2    # 4 px unknown (small)
    img[10:30, 30:50] = 3    # 400 px dynamic
    img[30:40, 0:20] = 4     # 200 px unknown
    cat = np.array([STATIC, UNKNOWN, UNKNOWN, DYNAMIC, UNKNOWN, UNKNOWN], np.int32)   # id 5 absent
    return img, cat


def test_reassign_small_masks():
    img, cat = _labels()
    out = np.asarray(reassign_small_masks(jnp.asarray(img), jnp.asarray(cat), 50))
    assert out.tolist() == [STATIC, UNKNOWN, STATIC, DYNAMIC, UNKNOWN, STATIC]   # empty id 5 is small too
    out = np.asarray(reassign_small_masks(jnp.asarray(img), jnp.asarray(cat), 500, include_dynamic=True))
    assert out.tolist() == [STATIC] * 6


def test_moving_object_criterion_counts_long_tracks_with_query_matches():
    img, cat = _labels()
    uv = np.array([[5, 5], [6, 6], [7, 2], [8, 8], [40, 20], [5, 35], [5, 36], [59.4, 39.4], [-3, 4], [np.nan, 1]],
                  np.float32)
    track = np.array([3, 5, 2, 4, 9, 3, 3, 3, 9, 9])
    qmatch = np.array([1, 1, 1, 0, 1, 1, 1, 1, 1, 1], bool)
    valid = np.ones(10, bool)
    valid[6] = False
    beta = np.asarray(moving_object_criterion(jnp.asarray(img), jnp.asarray(uv), jnp.asarray(valid),
                                              jnp.asarray(track), jnp.asarray(qmatch), num_instances=6))
    # mask 1: keypoints 0, 1 qualify (2 has a short track, 3 no query match) -> 2 / 100
    np.testing.assert_allclose(beta, [0, 2 / 100, 0, 1 / 400, 1 / 200, 0], rtol=1e-6)
    cat2 = np.asarray(reassign_unknown_masks(jnp.asarray(cat), jnp.asarray(beta), 0.01))
    assert cat2.tolist() == [STATIC, STATIC, DYNAMIC, DYNAMIC, DYNAMIC, DYNAMIC]
    cat3 = np.asarray(reassign_unknown_masks(jnp.asarray(cat), jnp.asarray(beta), 1e-9))
    assert cat3.tolist() == [STATIC, STATIC, DYNAMIC, DYNAMIC, STATIC, DYNAMIC]


def test_keep_matches_drops_dynamic_only():
    img, cat = _labels()
    cat = np.asarray(reassign_unknown_masks(jnp.asarray(cat), jnp.zeros(6), 0.5))   # all unknown -> dynamic
    uv = np.array([[5, 5], [40, 20], [55, 5], [21, 21], [np.nan, 0], [100, 100]], np.float32)
    valid = np.array([1, 1, 1, 1, 1, 0], bool)
    keep = np.asarray(keep_matches(jnp.asarray(img), jnp.asarray(cat), jnp.asarray(uv), jnp.asarray(valid)))
    assert keep.tolist() == [False, False, True, False, False, False]


def test_empty_masks_and_vmap():
    img = np.zeros((2, 8, 8), np.int32)
    cat = np.zeros((2, 4), np.int32)
    uv = np.zeros((2, 0, 2), np.float32)
    beta = jax.vmap(lambda i, u: moving_object_criterion(i, u, jnp.zeros(0, bool), jnp.zeros(0, jnp.int32),
                                                         jnp.zeros(0, bool), num_instances=4))(
        jnp.asarray(img), jnp.asarray(uv))
    assert np.asarray(beta).shape == (2, 4) and not np.asarray(beta).any()
    out = jax.vmap(lambda i, c: reassign_small_masks(i, c, 10))(jnp.asarray(img), jnp.asarray(cat))
    assert np.asarray(out).tolist() == [[0] * 4] * 2
