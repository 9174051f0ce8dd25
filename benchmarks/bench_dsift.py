"""Dense pose verification speed: this library (JAX, one vmap over candidates, query described
once) against kornia's DenseSIFTDescriptor + a torch median, on the same CPU in one run.

    python benchmarks/bench_dsift.py [--candidates 10] [--repeats 5] [--width 672 --height 378]

Both sides use 4x4 bins of 8 px, 8 orientations, a descriptor every 4 px, at equal image size
(scale 1); the library is also timed at its default scale 1/3 (D-InLoc++).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch
from kornia.feature import DenseSIFTDescriptor
from rich.console import Console
from rich.table import Table

from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.scoring import dsift

enable_compilation_cache()


def _images(rng, c, h, w):
    base = rng.random((h // 8 + 1, w // 8 + 1)).astype(np.float32)
    big = np.kron(base, np.ones((8, 8), np.float32))[:h, :w]
    query = big + 0.05 * rng.random((h, w), dtype=np.float32)
    synths = np.stack([np.roll(query, (i, 2 * i), axis=(0, 1)) for i in range(c)])
    valid = np.ones((c, h, w), bool)
    valid[:, : h // 5] = False
    return query, synths, valid


def _median_time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--candidates", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--width", type=int, default=672)
    ap.add_argument("--height", type=int, default=378)
    args = ap.parse_args()
    c, h, w = args.candidates, args.height, args.width
    query, synths, valid = _images(np.random.default_rng(0), c, h, w)
    keep = np.ones((h, w), bool)

    kornia_sift = DenseSIFTDescriptor(num_ang_bins=8, num_spatial_bins=4, spatial_bin_size=8, stride=4, padding=0)

    def kornia_one(s, v):
        with torch.inference_mode():
            q = kornia_sift(torch.from_numpy(query)[None, None])[0]
            d = kornia_sift(torch.from_numpy(s)[None, None])[0]
            hh, ww = d.shape[1:]
            centre = torch.from_numpy(v[12:12 + 4 * hh:4, 12:12 + 4 * ww:4])
            dist = torch.linalg.vector_norm(q - d, dim=0)[centre]
            return float(dist.median())

    kornia_batch = lambda: [kornia_one(s, v) for s, v in zip(synths, valid)]  # noqa: E731

    rows = []
    t_kornia = _median_time(kornia_batch, args.repeats) / c
    rows.append(("kornia DenseSIFT + torch median (scale 1)", t_kornia))
    jq, jk, js, jv = map(jnp.asarray, (query, keep, synths, valid))
    for scale in (1.0, 1 / 3):
        fn = jax.jit(lambda q, k, s, v, scale=scale: dsift.batched_verification_error(q, k, s, v, scale=scale))
        rows.append((f"dinloc-jax batch of {c} (scale {scale:.2g})",
                     _median_time(lambda: fn(jq, jk, js, jv).block_until_ready(), args.repeats) / c))
        one = jax.jit(lambda q, s, v, k, scale=scale: dsift.verification_error(q, s, v, k, scale=scale))
        rows.append((f"dinloc-jax single pair (scale {scale:.2g})",
                     _median_time(lambda: one(jq, js[0], jv[0], jk).block_until_ready(), args.repeats)))

    table = Table(title=f"Dense verification, {w}x{h}, bins 4x4 of 8 px, step 4, {torch.get_num_threads()} "
                        f"torch threads, jax {jax.devices()[0].platform}")
    table.add_column("method")
    table.add_column("ms / candidate", justify="right")
    table.add_column("speed-up vs kornia", justify="right")
    for name, t in rows:
        table.add_row(name, f"{1e3 * t:.2f}", f"{t_kornia / t:.1f}x")
    Console().print(table)


if __name__ == "__main__":
    main()
