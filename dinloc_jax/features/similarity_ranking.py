"""The top k of a weighted sum of dot-product similarities, fast and the same on any CPU.

`cosine_similarity` computes every similarity without BLAS (fixed-order float64 sums), so that
rankings do not depend on the CPU's BLAS kernels or thread count; over a whole database that is
memory-bound (a 1296 x 4096 VLAD database: tens of ms a query). `top_k_weighted` screens with one
float32 BLAS product per part, bounds its rounding error, and recomputes exactly (as
`cosine_similarity` does) only the rows that could be in the top k: the indices and values it
returns are those of the exact computation over all rows, bit for bit.

Why it is exact: a float32 dot product of D terms, in any order, is within gamma_D |q| |d| of the
true one (gamma_D = D u / (1 - D u), u = 2^-24). With M the sum of the parts' weighted bounds and
a_k the k-th largest screened score, k rows have exact scores >= a_k - M, so every row of the exact
top k (ties included) has a screened score >= a_k - 2 M: those rows are recomputed and ranked.
"""

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from dinloc_jax.features.retrieval import cosine_similarity

_U32 = 2.0 ** -24


class SimilarityPart(NamedTuple):
    """One term of a weighted similarity: query (D,), database (N, D), weight >= 0, and the largest
    database row norm (None: computed on each call, a pass over the database; give it when the
    database is reused)."""
    query: np.ndarray
    database: np.ndarray
    weight: float = 1.0
    max_row_norm: float | None = None


def max_row_norm(database: np.ndarray) -> float:
    """The largest L2 norm (float64) of the rows of `database` (N, D); 0 for no rows."""
    d = np.asarray(database, np.float64)
    return float(np.sqrt((d * d).sum(1).max(initial=0.0)))


def _float32_bound(dim: int, query_norm: float, max_row_norm: float) -> float:
    """Largest error of a float32 dot product of `dim` terms (any summation order, FMA or not)."""
    n_u = (dim + 2) * _U32
    return n_u / (1.0 - n_u) * query_norm * max_row_norm + 1e-30


def exact_weighted_similarity(parts: Sequence[SimilarityPart], rows: np.ndarray | None = None) -> np.ndarray:
    """(n,) float64: sum over parts of weight x the exact similarity (`cosine_similarity`) of the
    query with the database `rows` (all when None), added in part order."""
    total = None
    for q, db, w, _ in parts:
        d = db if rows is None else db[rows]
        s = w * cosine_similarity(np.asarray(q)[None], d)[0]
        total = s if total is None else total + s
    return total


def top_k_weighted(parts: Sequence[SimilarityPart], k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k database rows of largest `exact_weighted_similarity`, best first, ties by index:
    indices (min(k, N),) int64 and their scores (float64), equal to ranking the exact scores of all
    rows (module docstring). Every part's database has the same N rows."""
    parts = [SimilarityPart(*p) for p in parts]
    if not parts:
        raise ValueError("top_k_weighted: no similarity parts")
    n = parts[0].database.shape[0]
    if any(p.database.shape[0] != n for p in parts):
        raise ValueError(f"top_k_weighted: databases of {[p.database.shape[0] for p in parts]} rows: they must agree")
    if any(not p.weight >= 0 for p in parts):
        raise ValueError(f"top_k_weighted: weights {[p.weight for p in parts]} must be >= 0")
    k = min(int(k), n)
    if k <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float64)
    approx = np.zeros(n, np.float64)
    margin = 0.0
    for q, db, w, norm in parts:
        q32, db32 = np.asarray(q, np.float32), np.asarray(db, np.float32)
        approx += w * (db32 @ q32).astype(np.float64)
        norm = max_row_norm(db32) if norm is None else float(norm)
        margin += w * _float32_bound(q32.shape[0], float(np.linalg.norm(q32.astype(np.float64))), norm)
    if not np.all(np.isfinite(approx)):
        rows = np.arange(n)                               # non-finite similarities: no bound holds
    else:
        a_k = np.partition(approx, n - k)[n - k]
        rows = np.flatnonzero(approx >= a_k - 2.0 * margin - 1e-9)   # 1e-9: the float64 sums' own rounding
    exact = exact_weighted_similarity(parts, rows)
    order = np.argsort(-exact, kind="stable")[:k]        # rows ascending: ties by index
    return rows[order].astype(np.int64), exact[order]
