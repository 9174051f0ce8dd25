"""Time per query by stage of Algorithm 1, and each stage's share, after compilation: the queries
are localized twice and the second pass is timed (steady state: every kernel shape the queries
need compiled once, and the retrieved database images' features in memory, as in a long run).
The first pass's median and mean are printed beside it: they include compiling (or loading from
the persistent cache) each new shape's kernels and reading each database image's features from
the map's cache the first time, one-off costs of a run. (Before session 17 one warm-up query was
run, and the timed queries still compiled the padding buckets and candidate counts the first had
not needed.) The PnP stage is compared in the same run with OpenCV's P3P-RANSAC on the same 2D-3D
correspondences, one call per retrieved image (as a NumPy/OpenCV pipeline such as hloc or InLoc
would run it), and the whole query with hloc's InLoc recipe on the same retrieval and matches
(pooled correspondences, pycolmap's LO-RANSAC + refinement, no verification:
`evaluation.hloc_recipe`).

    python benchmarks/bench_pipeline.py [--map out/small_map --data out/small] [--split query_dynamic]
                                        [--variant d-inloc] [--queries 12] [--k 10] [--candidates 10]
                                        [--correct 0] [--no-refit] [--retrieval-vlad-weight 1]
                                        [--retrieval-colour-weight 2]

Without a map at --map (run `make demo` first for the `small` numbers), it generates `tiny`
and builds its map in a temporary folder (~2 minutes).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from machine import describe
from rich.console import Console
from rich.table import Table
from tqdm import tqdm

from dinloc_jax import LocalizeConfig, Localizer
from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.hloc_recipe import pycolmap_pose
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.mapping import MapError, build_map, load_map
from dinloc_jax.localization.pipeline import DatasetQueries

enable_compilation_cache()
STAGES = ("segmentation", "features", "retrieval", "matching", "pnp", "correction", "render", "verification",
          "refit")


def opencv_pnp(uv_all, X_all, valid_all, K, threshold_px: float) -> float:
    """Seconds for cv2.solvePnPRansac (P3P, 1000 iterations) on every retrieved image's problem."""
    t0 = time.perf_counter()
    for uv, X, v in zip(uv_all, X_all, valid_all):
        if v.sum() >= 4:
            cv2.solvePnPRansac(X[v].astype(np.float64), uv[v].astype(np.float64), K, None,
                               iterationsCount=1000, reprojectionError=threshold_px, flags=cv2.SOLVEPNP_P3P)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", type=Path, default=Path("out/small_map"))
    ap.add_argument("--data", type=Path, default=Path("out/small"))
    ap.add_argument("--split", default="query_dynamic")
    ap.add_argument("--variant", default="d-inloc")
    ap.add_argument("--queries", type=int, default=12)
    ap.add_argument("--k", type=int, default=10, help="retrieved database images")
    ap.add_argument("--candidates", type=int, default=10, help="poses verified by rendering (l)")
    ap.add_argument("--correct", type=int, default=0, help="candidates corrected by guided matching (--correct)")
    ap.add_argument("--refit", action=argparse.BooleanOptionalAction, default=LocalizeConfig().refit,
                    help="re-fit the selected pose on all k images' matches (default: on; --no-refit: off)")
    ap.add_argument("--retrieval-vlad-weight", type=float, default=LocalizeConfig().retrieval_vlad_weight,
                    help="weight of the local features' VLAD in learned retrieval (0: the head alone)")
    ap.add_argument("--retrieval-colour-weight", type=float, default=LocalizeConfig().retrieval_colour_weight,
                    help="weight of the colour layouts in learned retrieval (0: none)")
    args = ap.parse_args()
    try:
        map_ = load_map(args.map)
        data = args.data
    except MapError:
        from render.generate import generate

        tmp = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
        print(f"no map at {args.map}; generating tiny and building its map in {tmp}")
        data = tmp / "tiny"
        generate("tiny", 0, data, progress=True)
        map_ = build_map(data, tmp / "tiny_map")
    ds = load(data, splits=(args.split,), check_files=False)
    cfg = LocalizeConfig(variant=args.variant, retrieval_k=args.k, candidates=args.candidates, correct=args.correct,
                         refit=args.refit, retrieval_vlad_weight=args.retrieval_vlad_weight,
                         retrieval_colour_weight=args.retrieval_colour_weight)
    queries = DatasetQueries(Localizer(map_, cfg), ds, args.split)
    loc = queries.loc
    names = ds[args.split].names[: args.queries]
    first = []
    for k, name in enumerate(tqdm(names, desc="first pass (compiling)", unit="query")):
        t0 = time.perf_counter()
        queries.localize(k, name)
        first.append(time.perf_counter() - t0)
    per_stage = {s: [] for s in STAGES}
    totals, cv_pnp, hloc = [], [], []
    for k, name in enumerate(tqdm(names, desc="timed pass", unit="query")):
        t0 = time.perf_counter()
        rec = queries.localize(k, name)
        totals.append(time.perf_counter() - t0)
        for s in STAGES:
            per_stage[s].append(rec.timings.get(s, 0.0))
        if "pnp" in rec.timings:
            c = rec.correspondences
            cv_pnp.append((rec.timings["pnp"], opencv_pnp(c.uv, c.X, c.valid, loc.K, cfg.pnp_threshold_px)))
            t1 = time.perf_counter()
            pycolmap_pose(c.uv[c.valid].astype(np.float64), c.X[c.valid].astype(np.float64), loc.K, loc.size,
                          cfg.pnp_threshold_px)
            front = sum(rec.timings.get(s, 0.0) for s in ("segmentation", "features", "retrieval", "matching"))
            hloc.append((totals[-1], front + time.perf_counter() - t1))

    total_mean = float(np.mean(totals))
    table = Table(title=f"{args.variant} on {data.name}/{args.split}: {len(totals)} queries, "
                        f"k={cfg.retrieval_k} retrieved, l={cfg.candidates} candidates, {cfg.correct} corrected, "
                        f"refit {'on' if cfg.refit else 'off'}, "
                        f"VLAD weight {cfg.retrieval_vlad_weight}, colour weight {cfg.retrieval_colour_weight}")
    for col in ("stage", "median s/query", "mean s/query", "share of mean"):
        table.add_column(col, justify="right")
    for s in STAGES:
        v = np.asarray(per_stage[s])
        table.add_row(s, f"{np.median(v):.3f}", f"{v.mean():.3f}", f"{100 * v.mean() / total_mean:.1f}%")
    table.add_row("total", f"{np.median(totals):.3f}", f"{total_mean:.3f}", "100%")
    table.add_row("total, first pass (compiling)", f"{np.median(first):.3f}", f"{np.mean(first):.3f}", "")
    console = Console(width=160)
    console.print(describe())
    console.print(table)
    if cv_pnp:
        ours, cv = np.median(np.asarray(cv_pnp), axis=0)
        peer = Table(title=f"PnP stage per query ({cfg.retrieval_k} problems of up to {cfg.max_correspondences} "
                           "correspondences), same correspondences")
        for col in ("method", "median s/query", "ratio vs ours"):
            peer.add_column(col, justify="right")
        peer.add_row(f"dinloc_jax ransac_pnp, one vmap call ({cfg.pnp_hypotheses} hypotheses)", f"{ours:.3f}", "1.00")
        peer.add_row("OpenCV solvePnPRansac P3P, 1000 iterations, loop", f"{cv:.3f}", f"{cv / ours:.2f}")
        console.print(peer)
    if hloc:
        ours, peer_s = np.median(np.asarray(hloc), axis=0)
        whole = Table(title="the whole query against hloc's InLoc recipe (its retrieval and matching are ours)")
        for col in ("method", "median s/query", "ratio vs ours"):
            whole.add_column(col, justify="right")
        whole.add_row(f"dinloc_jax {args.variant} (k {cfg.retrieval_k}, l {cfg.candidates}, rendering + verification)",
                      f"{ours:.3f}", "1.00")
        whole.add_row("hloc recipe: pooled matches, pycolmap LO-RANSAC + refinement", f"{peer_s:.3f}",
                      f"{peer_s / ours:.2f}")
        console.print(whole)


if __name__ == "__main__":
    main()
