"""Time per PnP problem (N = 1000 correspondences, 50 % outliers, 0.5 px noise): PoseLib,
OpenCV P3P-RANSAC, this library single and batched (vmap), after compilation; with accuracy.

    python benchmarks/bench_pnp.py [--problems 64] [--repeats 3]
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import poselib
from rich.console import Console
from rich.table import Table

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from dinloc_jax.geometry.ransac import ransac_pnp  # noqa: E402
from dinloc_jax.jax_setup import enable_compilation_cache  # noqa: E402

from test_pnp import K_SMALL, make_problem  # noqa: E402

enable_compilation_cache()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    library_default = inspect.signature(ransac_pnp).parameters["num_hypotheses"].default
    ap.add_argument("--hypotheses", type=int, default=library_default,
                    help="P3P samples per problem (the maximum on the adaptive path); default: the library's")
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.5, 0.75])
    args = ap.parse_args()
    cam = {"model": "PINHOLE", "width": 672, "height": 378, "params": [517.0, 517.0, 335.5, 188.5]}
    K = jnp.asarray(K_SMALL, jnp.float32)
    H = args.hypotheses
    kernels = {
        "single": jax.jit(lambda k, a, b, v: ransac_pnp(k, a, b, v, K, num_hypotheses=H)),
        "batched": jax.jit(jax.vmap(lambda k, a, b, v: ransac_pnp(k, a, b, v, K, num_hypotheses=H))),
        "batched_fixed": jax.jit(jax.vmap(lambda k, a, b, v: ransac_pnp(k, a, b, v, K, num_hypotheses=H,
                                                                        adaptive=False))),
    }
    console = Console(width=160)
    for outliers in args.outliers:
        rng = np.random.default_rng(0)
        probs = [make_problem(rng, outliers=outliers) for _ in range(args.problems)]
        C_gt = np.stack([p[4] for p in probs])
        obs = np.stack([p[0] for p in probs]).astype(np.float32)
        X = np.stack([p[1] for p in probs]).astype(np.float32)
        jo, jx = jnp.asarray(obs), jnp.asarray(X)
        keys = jax.random.split(jax.random.PRNGKey(0), args.problems)
        valid = jnp.ones(obs.shape[:2], bool)
        for name in ("batched", "batched_fixed"):
            kernels[name](keys, jo, jx, valid).R.block_until_ready()
        kernels["single"](keys[0], jo[0], jx[0], valid[0]).R.block_until_ready()

        def timed(fn):
            ts, out = [], None
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                out = fn()
                ts.append(time.perf_counter() - t0)
            return float(np.median(ts)) / args.problems, out

        def run_poselib():
            return np.stack([poselib.estimate_absolute_pose(o, x, cam, {"max_reproj_error": 8.0}, {})[0].center()
                             for o, x in zip(obs.astype(np.float64), X.astype(np.float64))])

        def run_cv():
            out = []
            for o, x in zip(obs, X):
                ok, rv, tv, _ = cv2.solvePnPRansac(x, o, K_SMALL, None, reprojectionError=8.0, iterationsCount=1000,
                                                   flags=cv2.SOLVEPNP_P3P)
                R = cv2.Rodrigues(rv)[0] if ok else np.eye(3)
                out.append(-R.T @ tv.ravel() if ok else np.full(3, np.inf))
            return np.stack(out)

        def run_single():
            out = []
            for i in range(args.problems):
                r = kernels["single"](keys[i], jo[i], jx[i], valid[i])
                out.append(-np.asarray(r.R).T @ np.asarray(r.t))
            return np.stack(out)

        def run_batched(name):
            r = kernels[name](keys, jo, jx, valid)
            r.R.block_until_ready()
            return -np.einsum("nji,nj->ni", np.asarray(r.R), np.asarray(r.t))

        rows = []
        for name, fn in (("PoseLib estimate_absolute_pose", run_poselib),
                         ("OpenCV solvePnPRansac P3P (1000 it)", run_cv),
                         (f"dinloc-jax adaptive, single problem (max {H})", run_single),
                         (f"dinloc-jax adaptive, batched x{args.problems} (max {H})", lambda: run_batched("batched")),
                         (f"dinloc-jax fixed {H} samples, batched x{args.problems}",
                          lambda: run_batched("batched_fixed"))):
            t, C = timed(fn)
            err = np.linalg.norm(C - C_gt, axis=1)
            rows.append((name, t * 1e3, float(np.median(err)), float((err < 0.05).mean())))
        pl, cv = rows[0][1], rows[1][1]
        table = Table(title=f"PnP: N=1000, {100 * (1 - outliers):.0f}% inliers, 0.5 px noise, {args.problems} "
                            f"problems, median of {args.repeats} runs, {os.cpu_count()} CPU threads, same run")
        for c in ("method", "ms / problem", "PoseLib / this", "OpenCV / this", "median pos. err (m)",
                  "success (<5 cm)"):
            table.add_column(c, justify="right")
        for name, t, e, s in rows:
            table.add_row(name, f"{t:.2f}", f"{pl / t:.2f}", f"{cv / t:.2f}", f"{e:.5f}", f"{s:.0%}")
        console.print(table)


if __name__ == "__main__":
    main()
