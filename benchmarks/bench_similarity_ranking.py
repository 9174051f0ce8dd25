"""Retrieval ranking a query: the screened exact top k (`features.similarity_ranking.top_k_weighted`)
against the exact full ranking it replaces (every row by fixed-order float64 sums, then a sort)
and a plain float32 BLAS ranking (fast, but its order depends on the CPU's BLAS), on databases of
the sizes the presets give (head 256-D + VLAD 4096-D, unit rows), in the same run.

    python benchmarks/bench_similarity_ranking.py [--sizes 684 1296 3636] [--repeats 30] [--seed 0]

Prints one row a size: median ms a query over the repeats, the ratios, and whether the screened
top k equalled the exact one on every repeat.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from dinloc_jax.features.retrieval import cosine_similarity
from dinloc_jax.features.similarity_ranking import SimilarityPart, max_row_norm, top_k_weighted


def _unit(rng, shape) -> np.ndarray:
    x = rng.normal(size=shape).astype(np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _median_ms(fn, repeats: int) -> tuple[float, list]:
    times, outs = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        outs.append(fn())
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), outs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[684, 1296, 3636])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    table = Table(title=f"top {a.k} of head (256-D) + VLAD (4096-D) similarity, ms a query (median of {a.repeats})")
    for col in ("database rows", "exact full (float64, before)", "screened exact (now)", "float32 BLAS only",
                "full / screened", "same top k"):
        table.add_column(col, justify="right")
    for n in a.sizes:
        head, vlad = _unit(rng, (n, 256)), _unit(rng, (n, 4096))
        norms = max_row_norm(head), max_row_norm(vlad)
        # queries near one database row, as a retrieval query is near its place
        rows = rng.integers(0, n, a.repeats)
        qs = [(_unit(rng, 256) * 0.3 + head[i], _unit(rng, 4096) * 0.3 + vlad[i]) for i in rows]
        qs = [(g / np.linalg.norm(g), v / np.linalg.norm(v)) for g, v in qs]
        it = iter(qs * 3)

        def full():
            g, v = next(it)
            s = cosine_similarity(g[None], head)[0] + 1.0 * cosine_similarity(v[None], vlad)[0]
            idx = np.argsort(-s, kind="stable")[:a.k]
            return idx, s[idx]

        def screened():
            g, v = next(it)
            return top_k_weighted([SimilarityPart(g, head, 1.0, norms[0]), SimilarityPart(v, vlad, 1.0, norms[1])],
                                  a.k)

        def blas():
            g, v = next(it)
            return np.argsort(-(head @ g + vlad @ v), kind="stable")[:a.k]

        t_full, out_full = _median_ms(full, a.repeats)
        t_screen, out_screen = _median_ms(screened, a.repeats)
        t_blas, _ = _median_ms(blas, a.repeats)
        same = all(np.array_equal(f[0], s[0]) and np.array_equal(f[1], s[1]) for f, s in zip(out_full, out_screen))
        table.add_row(str(n), f"{t_full:.2f}", f"{t_screen:.2f}", f"{t_blas:.2f}", f"{t_full / t_screen:.1f}x",
                      "yes" if same else "NO")
    Console().print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
