"""Time of the query's matching against its k retrieved images (mutual nearest neighbours of unit
descriptors, the `xfeat+mnn` backend), against kornia's `match_mnn` (one call per image, as a
peer pipeline would run it) on the same descriptors, in the same run. Every row's matches are
checked equal to the one-image reference (`mutual_nearest_neighbours`) before it is timed.

    python benchmarks/bench_matching.py [--k 10] [--dim 64] [--sizes 2048x2048 1024x1024 2048x1200]
                                        [--repeats 9] [--seed 0]

Beside the peer, the design this library used until session 15 of round 5: one (Na, D) x
(D, k Nmax) product over all k images, padded, in blocks of 128 query rows, and a second product
for the reverse check. The rows alternate within each repeat (quiet machine or not, each repeat
sees the same load). Descriptors: fresh random unit vectors (seed
printed); the cost depends on the sizes, not the values.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from machine import describe
from rich.console import Console
from rich.table import Table

from dinloc_jax.features.local import batched_mutual_nearest_neighbours, mutual_nearest_neighbours
from dinloc_jax.threads import single_threaded_blas


def unit_rows(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    a = rng.standard_normal((n, dim)).astype(np.float32)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def median_seconds(fns: dict, repeats: int) -> dict:
    """{name: median seconds}, the functions run in turn within each repeat (after one warm-up each)."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}


def one_product_in_row_blocks(da: np.ndarray, dbs: list[np.ndarray], row_block: int = 128) -> list[np.ndarray]:
    """The former design: all k images padded into one product, reduced block by block."""
    import torch

    k, sizes, n_max = len(dbs), [len(d) for d in dbs], max(len(d) for d in dbs)
    pad = np.zeros((k, n_max, da.shape[1]), np.float32)
    for i, d in enumerate(dbs):
        pad[i, :len(d)] = d
    ta, tb = torch.from_numpy(da), torch.from_numpy(pad)
    tb_t = tb.reshape(k * n_max, -1).T
    block = np.empty((row_block, k, n_max), np.float32)
    block_t = torch.from_numpy(block).reshape(row_block, k * n_max)
    best_b = np.empty((len(da), k), np.int64)
    for r0 in range(0, len(da), row_block):
        m = min(len(da), r0 + row_block) - r0
        torch.matmul(ta[r0:r0 + m], tb_t, out=block_t[:m])
        for i, n in enumerate(sizes):
            block[:m, i, n:] = -np.inf
        best_b[r0:r0 + m] = block[:m].argmax(2)
    out = []
    for i in range(k):
        qi = np.arange(len(da))
        cols, inv = np.unique(best_b[:, i], return_inverse=True)
        best_a = (tb[i, torch.from_numpy(cols)] @ ta.T).max(1).indices.numpy()
        ok = best_a[inv] == qi
        out.append(np.stack([qi[ok], best_b[ok, i]], 1).astype(np.int32))
    return out


def kornia_mnn(da: np.ndarray, dbs: list[np.ndarray]) -> list[np.ndarray]:
    """kornia.feature.match_mnn per image (it takes distances: L2 of unit vectors)."""
    import torch
    from kornia.feature import match_mnn

    ta = torch.from_numpy(da)
    return [match_mnn(ta, torch.from_numpy(d))[1].numpy().astype(np.int32) for d in dbs]


def sorted_pairs(m: np.ndarray) -> np.ndarray:
    return m[np.lexsort((m[:, 1], m[:, 0]))] if len(m) else m


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--k", type=int, default=10, help="retrieved database images")
    ap.add_argument("--dim", type=int, default=64, help="descriptor dimension (XFeat: 64)")
    ap.add_argument("--sizes", nargs="+", default=["2048x2048", "1024x1024", "2048x1200"],
                    help="query x database keypoints, NaxNb")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--seed", type=int, default=None)
    args = ap.parse_args()
    seed = int(np.random.SeedSequence().entropy % 2**31) if args.seed is None else args.seed
    print(f"seed {seed}; {describe()}")
    rng = np.random.default_rng(seed)
    table = Table(title=f"matching a query against k={args.k} images ({args.dim}-D unit descriptors), "
                        f"median of {args.repeats}, seconds")
    for col in ("Na x Nb", "method", "median s", "ratio vs kornia"):
        table.add_column(col, justify="right")
    for size in args.sizes:
        na, nb = (int(v) for v in size.split("x"))
        da = unit_rows(rng, na, args.dim)
        dbs = [unit_rows(rng, max(1, nb - 37 * i), args.dim) for i in range(args.k)]   # images differ in size
        reference = [sorted_pairs(mutual_nearest_neighbours(da, d)) for d in dbs]
        fns = {"kornia match_mnn, one call per image": lambda: kornia_mnn(da, dbs),
               "dinloc_jax, former: one product for all k, 128-row blocks": lambda: one_product_in_row_blocks(da, dbs),
               "dinloc_jax batched_mutual_nearest_neighbours": lambda: batched_mutual_nearest_neighbours(da, dbs)}
        for name, fn in fns.items():
            if not all(np.array_equal(sorted_pairs(m), r) for m, r in zip(fn(), reference)):
                print(f"{size}, {name}: matches differ from the one-image reference (ties)")
        with single_threaded_blas():                       # as inside `Localizer.localize`
            seconds = median_seconds(fns, args.repeats)
        peer = seconds["kornia match_mnn, one call per image"]
        for name, s in seconds.items():
            table.add_row(size, name, f"{s:.4f}", f"{peer / s:.2f}")
    Console(width=140).print(table)


if __name__ == "__main__":
    main()
