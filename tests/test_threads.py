"""single_threaded_blas: NumPy's BLAS runs on one thread inside the context, restored after,
and a product is bit-identical either way."""

import numpy as np
from threadpoolctl import threadpool_info

from dinloc_jax.threads import single_threaded_blas


def _blas_threads() -> list[int]:
    return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]


def test_single_threaded_blas_limits_and_restores(seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(300, 1280)).astype(np.float32), rng.normal(size=(1280, 900)).astype(np.float32)
    before = _blas_threads()
    assert before, "NumPy links no BLAS threadpoolctl can see"
    threaded = a @ b
    with single_threaded_blas():
        assert _blas_threads() == [1] * len(before)
        single = a @ b
    assert _blas_threads() == before
    assert np.array_equal(threaded, single)        # threads split the output, not the sums
