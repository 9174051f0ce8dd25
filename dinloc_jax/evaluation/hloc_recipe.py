"""The peer a user would pick instead: hloc's InLoc recipe (Sarlin et al., CVPR 2019 / the
Hierarchical-Localization toolbox) on the same map, features, retrieval and queries.

Per query: the k retrieved database images (the same retrieval as the pipeline's), the
query's matches with each (the same matcher), each matched database keypoint's 3D point; all
k images' 2D-3D matches pooled into one problem; pycolmap's `estimate_and_refine_absolute_pose`
(LO-RANSAC, then non-linear refinement of the inliers); no masks, no rendering, no
verification. Results are written like `dinloc localize`'s (a results file, per-query jsonl
records with timings), so `dinloc evaluate` compares them with the pipeline's.

    python experiments/hloc_recipe.py MAP DATASET --split query_static --out OUT/hloc.txt
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from dinloc_jax.geometry.pose import Pose, write_pose_file
from dinloc_jax.localization import stages
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.records import Candidate, QueryRecord

MIN_INLIERS = 6       # fewer LO-RANSAC inliers than this: no pose (the query fails)


def pooled_correspondences(raw: stages.RawMatches) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All retrieved images' matches that have a 3D point, pooled: uv (M, 2) px, X (M, 3) world
    m, and the retrieved image (M,) each came from."""
    k, m = raw.has_point.shape
    within = np.arange(m)[None] < np.asarray(raw.count)[:, None]
    use = raw.has_point & within
    rows = np.broadcast_to(np.arange(k)[:, None], (k, m))
    return raw.uv[use].astype(np.float64), raw.X[use].astype(np.float64), rows[use]


def pycolmap_pose(uv: np.ndarray, X: np.ndarray, K: np.ndarray, size: tuple[int, int], threshold_px: float
                  ) -> tuple[np.ndarray, np.ndarray, int] | None:
    """pycolmap's LO-RANSAC + refinement on uv (M, 2) px and X (M, 3) world m with a pinhole
    camera K (3, 3), size (W, H): (R (3, 3), t (3,) world-to-camera, inliers), or None with
    fewer than 4 matches or `MIN_INLIERS` inliers."""
    import pycolmap

    if len(uv) < 4:
        return None
    cam = pycolmap.Camera(model="PINHOLE", width=int(size[0]), height=int(size[1]),
                          params=[float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = float(threshold_px)
    ret = pycolmap.estimate_and_refine_absolute_pose(uv, X, cam, opts)
    if ret is None or int(ret["num_inliers"]) < MIN_INLIERS:
        return None
    T = ret["cam_from_world"]
    return np.asarray(T.rotation.matrix(), np.float64), np.asarray(T.translation, np.float64), int(ret["num_inliers"])


def run_hloc_recipe(map_root: str | Path, dataset_root: str | Path, split: str, out: str | Path, *,
                    retrieval: str = "global", k: int = 10, threshold_px: float = 8.0, progress: bool = True) -> dict:
    """The recipe on every query of `split`; writes `out` (results), `out`.jsonl (records) and
    `out`.config.json. Returns {"queries", "localized", "median_seconds"} (retrieval + matching
    + pose a query, the features read from the map's cache as the pipeline's are)."""
    from tqdm import tqdm

    from dinloc_jax.data.dataset import load
    from dinloc_jax.localization.localizer import Localizer
    from dinloc_jax.localization.pipeline import DatasetQueries
    from dinloc_jax.threads import single_threaded_blas

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    config = LocalizeConfig(variant="inloc", retrieval=retrieval, retrieval_k=k, pnp_threshold_px=threshold_px)
    loc = Localizer(map_root, config)
    ds = load(dataset_root, splits=(split,), check_files=False)
    queries = DatasetQueries(loc, ds, split)
    records, poses, seconds = [], [], []
    for name in tqdm(ds[split].names, desc=f"hloc recipe {split}", unit="query", disable=not progress):
        rec = QueryRecord(name)
        try:
            rgb, _, feat = queries.inputs(name)
            t0 = time.perf_counter()
            with single_threaded_blas():
                given = queries.oracle.retrieve(name, k) if queries.oracle else None
                front = loc.front(rgb, features=feat, timings=rec.timings, retrieved=given)
                uv, X, _ = pooled_correspondences(front.raw)
                t1 = time.perf_counter()
                found = pycolmap_pose(uv, X, loc.K, loc.size, threshold_px)
            rec.timings["pnp"] = time.perf_counter() - t1
            seconds.append(time.perf_counter() - t0)
            rec.retrieved = [loc.db_names[int(i)] for i in front.retrieved.indices]
            rec.matches = np.asarray(front.raw.count).tolist()
            if found is None:
                rec.failure, rec.reason = "no_consensus", f"pycolmap found no pose from {len(uv)} pooled matches"
            else:
                R, t, inliers = found
                rec.R, rec.t, rec.num_inliers, rec.selected = R.tolist(), t.tolist(), inliers, 0
                rec.candidates = [Candidate(rec.retrieved[0], inliers, None, R.tolist(), t.tolist())]
                poses.append((name, Pose(R, t)))
        except stages.StageFailure as e:
            rec.failure, rec.reason = e.code, e.message
        records.append(rec)
    log = out.with_name(out.name + ".jsonl")
    tmp = log.with_name(log.name + ".tmp")
    tmp.write_text("".join(r.to_json() + "\n" for r in records))
    tmp.replace(log)
    meta = {"method": "hloc InLoc recipe (pooled matches, pycolmap LO-RANSAC + refinement)", "k": k,
            "retrieval": retrieval, "threshold_px": threshold_px, "map": str(Path(map_root).resolve()),
            "dataset": str(ds.root.resolve()), "split": split}
    out.with_name(out.name + ".config.json").write_text(json.dumps(meta, indent=1))
    write_pose_file(out, poses)
    return {"queries": len(records), "localized": len(poses),
            "median_seconds": float(np.median(seconds)) if seconds else float("nan")}
