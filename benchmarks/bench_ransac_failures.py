"""RANSAC's failure rate at 25 % inliers over thousands of fresh problems (N = 1000 correspondences,
0.5 px noise, 75 % outliers uniform over the image), this library at its defaults against PoseLib
and OpenCV in the same run, each rate with its 95 % interval (Wilson); for this library's misses,
where they come from: the samples drawn by the adaptive stop, whether the best hypothesis before
local optimisation was already wrong (pre-emptive ranking / chance), the inliers found.

    python benchmarks/bench_ransac_failures.py [--problems 5000] [--batch 250] [--threshold 8]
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
SUCCESS_M, SUCCESS_DEG = 0.05, 1.0


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a rate k / n, in %."""
    if n == 0:
        return 0.0, 100.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return 100 * max(0.0, c - h), 100 * min(1.0, c + h)


def errors(R, t, R_gt, C_gt) -> tuple[np.ndarray, np.ndarray]:
    C = -np.einsum("nji,nj->ni", R, t)
    cos = (np.einsum("nij,nij->n", R, R_gt) - 1) / 2
    return np.linalg.norm(C - C_gt, axis=1), np.degrees(np.arccos(np.clip(cos, -1, 1)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", type=int, default=5000)
    ap.add_argument("--batch", type=int, default=250)
    ap.add_argument("--outliers", type=float, default=0.75)
    ap.add_argument("--threshold", type=float, default=8.0, help="inlier threshold in px (the pipeline's default)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"seed {args.seed}; ransac_pnp defaults: "
          + ", ".join(f"{k}={v.default}" for k, v in inspect.signature(ransac_pnp).parameters.items()
                      if v.default is not inspect.Parameter.empty))
    K = jnp.asarray(K_SMALL, jnp.float32)
    kernel = jax.jit(jax.vmap(lambda k, a, b, v: ransac_pnp(k, a, b, v, K, threshold_px=args.threshold)))
    cam = {"model": "PINHOLE", "width": 672, "height": 378, "params": [517.0, 517.0, 335.5, 188.5]}
    rng = np.random.default_rng(args.seed)
    rows = {"dinloc-jax (batched, defaults)": [], "PoseLib": [], "OpenCV P3P (1000 it)": []}
    times = {k: 0.0 for k in rows}
    misses = []
    for start in range(0, args.problems, args.batch):
        probs = [make_problem(rng, outliers=args.outliers) for _ in range(min(args.batch, args.problems - start))]
        obs = np.stack([p[0] for p in probs]).astype(np.float32)
        X = np.stack([p[1] for p in probs]).astype(np.float32)
        R_gt, C_gt = np.stack([p[2] for p in probs]), np.stack([p[4] for p in probs])
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), start), len(probs))
        valid = jnp.ones(obs.shape[:2], bool)
        if start == 0:
            kernel(keys, jnp.asarray(obs), jnp.asarray(X), valid).R.block_until_ready()      # compile
        t0 = time.perf_counter()
        r = kernel(keys, jnp.asarray(obs), jnp.asarray(X), valid)
        r.R.block_until_ready()
        times["dinloc-jax (batched, defaults)"] += time.perf_counter() - t0
        pos, rot = errors(np.asarray(r.R, np.float64), np.asarray(r.t, np.float64), R_gt, C_gt)
        ok = (pos < SUCCESS_M) & (rot < SUCCESS_DEG)
        rows["dinloc-jax (batched, defaults)"].append(ok)
        for i in np.flatnonzero(~ok):
            misses.append((start + i, float(pos[i]), int(r.num_inliers[i]), int(r.num_samples[i])))
        t0 = time.perf_counter()
        pl = [poselib.estimate_absolute_pose(o, x, cam, {"max_reproj_error": args.threshold}, {})[0]
              for o, x in zip(obs.astype(np.float64), X.astype(np.float64))]
        times["PoseLib"] += time.perf_counter() - t0
        pos, rot = errors(np.stack([p.R for p in pl]), np.stack([p.t for p in pl]), R_gt, C_gt)
        rows["PoseLib"].append((pos < SUCCESS_M) & (rot < SUCCESS_DEG))
        t0 = time.perf_counter()
        Rs, ts = [], []
        for o, x in zip(obs, X):
            found, rv, tv, _ = cv2.solvePnPRansac(x, o, K_SMALL, None, reprojectionError=args.threshold,
                                                  iterationsCount=1000, flags=cv2.SOLVEPNP_P3P)
            Rs.append(cv2.Rodrigues(rv)[0] if found else np.eye(3))
            ts.append(tv.ravel() if found else np.full(3, 1e6))
        times["OpenCV P3P (1000 it)"] += time.perf_counter() - t0
        pos, rot = errors(np.stack(Rs), np.stack(ts), R_gt, C_gt)
        rows["OpenCV P3P (1000 it)"].append((pos < SUCCESS_M) & (rot < SUCCESS_DEG))
        print(f"{start + len(probs)} / {args.problems} problems", flush=True)
    table = Table(title=f"PnP at {100 * (1 - args.outliers):.0f} % inliers: {args.problems} problems, N = 1000, "
                        f"0.5 px noise, threshold {args.threshold:g} px; success = within {SUCCESS_M * 100:g} cm "
                        f"and {SUCCESS_DEG:g} deg; same run, {os.cpu_count()} CPU threads")
    for c in ("method", "success %", "95 % interval", "failures", "ms / problem", "time vs this library"):
        table.add_column(c, justify="right")
    ours_t = times["dinloc-jax (batched, defaults)"]
    for name, oks in rows.items():
        ok = np.concatenate(oks)
        lo, hi = wilson(int(ok.sum()), len(ok))
        table.add_row(name, f"{100 * ok.mean():.2f}", f"[{lo:.2f}, {hi:.2f}]", str(int((~ok).sum())),
                      f"{1e3 * times[name] / len(ok):.2f}", f"{times[name] / ours_t:.2f}x")
    Console(width=160).print(table)
    if misses:
        print("this library's misses (problem, position error m, inliers found, samples drawn):")
        for m in misses[:20]:
            print("  ", m)


if __name__ == "__main__":
    main()
