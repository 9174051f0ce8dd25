"""single_threaded_blas: NumPy's BLAS runs on one thread inside the context and is restored after;
the library's retrieval similarities do not depend on the BLAS thread count or the CPU's kernels.

(A raw float32 `a @ b` is *not* bit-identical across thread counts on every CPU: OpenBLAS's
Haswell kernels on AMD EPYC split the sums differently when threaded. The library therefore
ranks with `retrieval.cosine_similarity`, which uses no BLAS.)"""

import numpy as np
from threadpoolctl import threadpool_info

from dinloc_jax.features.retrieval import cosine_similarity, top_k
from dinloc_jax.threads import single_threaded_blas


def _blas_threads() -> list[int]:
    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


def _unit(rng, n: int, d: int) -> np.ndarray:
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_single_threaded_blas_limits_and_restores():
    before = _blas_threads()
    assert before, "NumPy links no BLAS threadpoolctl can see"
    with single_threaded_blas():
        assert _blas_threads() == [1] * len(before)
    assert _blas_threads() == before


def test_similarity_independent_of_blas_threads(seed):
    rng = np.random.default_rng(seed)
    q, db = _unit(rng, 300, 1280), _unit(rng, 900, 1280)
    threaded, threaded_top = cosine_similarity(q, db), top_k(q, db, 25)
    with single_threaded_blas():
        single, single_top = cosine_similarity(q, db), top_k(q, db, 25)
    assert np.array_equal(threaded, single)
    assert np.array_equal(threaded_top, single_top)


def test_similarity_matches_float64_reference(seed):
    rng = np.random.default_rng(seed)
    q, db = _unit(rng, 7, 1280), _unit(rng, 50, 1280)
    ref = q.astype(np.float64) @ db.astype(np.float64).T
    np.testing.assert_allclose(cosine_similarity(q, db), ref, rtol=0, atol=1e-12)
    assert cosine_similarity(q[:0], db).shape == (0, 50)          # no queries
    order = top_k(q, db, 5)
    np.testing.assert_array_equal(order, np.argsort(-ref, axis=1, kind="stable")[:, :5])


def test_top_k_ties_by_index_and_exclude_self():
    db = np.eye(4, 8, dtype=np.float32)
    q = np.zeros((1, 8), np.float32)
    q[0, :4] = 0.5                                                 # equal similarity to all four
    np.testing.assert_array_equal(top_k(q, db, 3), [[0, 1, 2]])
    np.testing.assert_array_equal(top_k(db, db, 1, exclude_self=True)[:, 0] != np.arange(4), True)
    assert top_k(q, db, 10).shape == (1, 4)                        # k capped by the database
