"""Thread pools of the libraries one query uses together.

NumPy's OpenBLAS keeps its worker threads spinning for a while after each call; when torch's
matching product runs next on the same 2 cores, the spinning workers take a core from it
(measured: the batched mutual-nearest-neighbour stage ran 2x slower inside the pipeline than
alone). The query path's NumPy products are tiny (one global descriptor against the database),
so they lose nothing on one thread. Splitting a product over threads splits its output, never
its sums, so the results are bit-identical."""

from __future__ import annotations

from contextlib import AbstractContextManager
from functools import lru_cache


@lru_cache(maxsize=1)
def _controller():
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def single_threaded_blas() -> AbstractContextManager:
    """Context in which NumPy's BLAS (OpenBLAS, MKL, ...) uses one thread; restores the previous
    limits on exit. Costs ~10 us."""
    return _controller().limit(limits=1, user_api="blas")
