"""The screened exact top k (features.similarity_ranking): equal, index and value bit for bit, to
ranking the exact similarities of every row (`cosine_similarity`), on random databases, on
near-ties that the float32 screening alone orders wrongly, with ties, non-unit rows and non-finite
values, and its argument errors; retrieval through it equals the exact full ranking."""

from __future__ import annotations

import numpy as np
import pytest

from dinloc_jax.features.retrieval import cosine_similarity
from dinloc_jax.features.similarity_ranking import (
    SimilarityPart,
    exact_weighted_similarity,
    max_row_norm,
    top_k_weighted,
)


def _unit(rng, shape):
    x = rng.normal(size=shape).astype(np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _reference(parts, k):
    """The exact weighted sum over all rows by `cosine_similarity`, ranked by a stable sort."""
    total = sum(w * cosine_similarity(np.asarray(q)[None], db)[0] for q, db, w, *_ in parts)
    order = np.argsort(-total, kind="stable")[:k]
    return order, total[order]


def test_equals_the_exact_ranking_of_all_rows(seed):
    rng = np.random.default_rng(seed)
    print("seed", seed)
    for _ in range(12):
        n = int(rng.integers(1, 1500))
        dims = [int(rng.integers(8, 512)), int(rng.integers(64, 4096))]
        parts = [SimilarityPart(_unit(rng, d), _unit(rng, (n, d)), float(w))
                 for d, w in zip(dims, [1.0, rng.uniform(0, 3)])]
        for k in (1, 10, n, n + 7):
            idx, sim = top_k_weighted(parts, k)
            want_idx, want_sim = _reference(parts, k)
            np.testing.assert_array_equal(idx, want_idx)
            np.testing.assert_array_equal(sim, want_sim)            # bit for bit


def test_near_ties_the_float32_screen_misorders(seed):
    """Rows one float32 ulp apart in a few components: their exact similarities differ by ~1e-9,
    below a float32 product's rounding, so the float32 ranking alone is wrong in most draws."""
    rng = np.random.default_rng(seed)
    print("seed", seed)
    wrong = 0
    for _ in range(6):
        d, n = 4096, 400
        base = _unit(rng, d)
        db = np.tile(base, (n, 1))
        for i in range(n):
            j = rng.integers(0, d, 5)
            db[i, j] = np.nextafter(db[i, j], np.float32(np.inf if rng.random() < 0.5 else -np.inf))
        db[7] = db[3]                                                # an exact tie: the lower index first
        q = base + 0.01 * _unit(rng, d)
        parts = [SimilarityPart(q / np.linalg.norm(q), db, 1.0)]
        idx, sim = top_k_weighted(parts, 10)
        want_idx, want_sim = _reference(parts, 10)
        np.testing.assert_array_equal(idx, want_idx)
        np.testing.assert_array_equal(sim, want_sim)
        order = list(np.argsort(-exact_weighted_similarity(parts), kind="stable"))
        assert order.index(3) < order.index(7)
        wrong += not np.array_equal(np.argsort(-(db @ parts[0].query), kind="stable")[:10], want_idx)
    assert wrong >= 3, "the float32 screen ranked these near-ties right: the test no longer tests the exact step"


def test_non_unit_rows_given_norms_and_non_finite_values(seed):
    rng = np.random.default_rng(seed)
    print("seed", seed)
    db = _unit(rng, (300, 64)) * rng.uniform(0.1, 20, (300, 1)).astype(np.float32)
    q = _unit(rng, 64) * np.float32(3.0)
    for norm in (None, max_row_norm(db)):
        idx, sim = top_k_weighted([SimilarityPart(q, db, 0.5, norm)], 25)
        want_idx, want_sim = _reference([(q, db, 0.5)], 25)
        np.testing.assert_array_equal(idx, want_idx)
        np.testing.assert_array_equal(sim, want_sim)
    db[[5, 9]] = np.nan
    idx, _ = top_k_weighted([(q, db, 1.0)], 300)
    np.testing.assert_array_equal(idx, _reference([(q, db, 1.0)], 300)[0])
    assert set(idx[-2:].tolist()) == {5, 9}                          # NaN similarities last


def test_argument_errors_and_empty_cases():
    rng = np.random.default_rng(0)
    db = _unit(rng, (5, 8))
    idx, sim = top_k_weighted([(db[0], db, 1.0)], 0)
    assert idx.shape == (0,) and sim.shape == (0,)
    assert top_k_weighted([(db[0], db[:0], 1.0)], 3)[0].shape == (0,)     # an empty database
    with pytest.raises(ValueError, match="no similarity parts"):
        top_k_weighted([], 3)
    with pytest.raises(ValueError, match="must agree"):
        top_k_weighted([(db[0], db, 1.0), (db[0], db[:4], 1.0)], 3)
    with pytest.raises(ValueError, match="weights"):
        top_k_weighted([(db[0], db, -1.0)], 3)
    assert max_row_norm(db[:0]) == 0.0


def test_retrieval_equals_the_exact_full_ranking(seed):
    """stages.retrieve through the screened path (a VLAD part) against its precomputed-similarity
    path (every row exact, then a stable sort)."""
    from dinloc_jax.localization import stages

    rng = np.random.default_rng(seed)
    print("seed", seed)
    n = 700
    head_db, vlad_db = _unit(rng, (n, 256)), _unit(rng, (n, 4096))
    g, v = _unit(rng, 256), _unit(rng, 4096)
    fast = stages.retrieve(lambda rgb, keep: g, None, None, head_db, 10, local=SimilarityPart(v, vlad_db, 1.0))
    local = 1.0 * cosine_similarity(v[None], vlad_db)[0]
    full = stages.retrieve(lambda rgb, keep: g, None, None, head_db, 10, local_similarity=local)
    np.testing.assert_array_equal(fast.indices, full.indices)
    np.testing.assert_array_equal(fast.similarity, full.similarity)
    plain = stages.retrieve(lambda rgb, keep: g, None, None, head_db, 10)
    want = np.argsort(-cosine_similarity(g[None], head_db)[0], kind="stable")[:10]
    np.testing.assert_array_equal(plain.indices, want)
