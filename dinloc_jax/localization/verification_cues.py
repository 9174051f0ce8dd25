"""The verification cues of each candidate, recorded with it (`records.Candidate.cues`) so that a
learned ranker can be trained from results files without running the pipeline again.

- `CUE_NAMES`: the cues, in a fixed order (a ranker's feature vector).
- `candidate_cues(...)`: one {cue: value} dict per shortlisted candidate.

Cues (None where a cue does not apply): `dense_error` (the scorer's verification error, lower is
better), `inliers` (PnP inliers), `inlier_ratio` (inliers / 2D-3D matches of its image),
`coverage` (share of the cells of an 8 x 8 grid over the query holding an inlier), `residual_median_px`
and `residual_p90_px` (reprojection error quantiles of the inliers), `retrieval_rank` (0 = the most
similar image) and `retrieval_similarity`, `dynamic_share` (share of the query's pixels masked
dynamic), `render_valid_share` (share of the render's pixels the map covers), `agreement` (other
shortlisted candidates within 0.25 m and 10 deg), `refine_cost_change` (featuremetric cost after minus
before, where refined).
"""

from __future__ import annotations

import numpy as np

from dinloc_jax.localization.candidate_refinement import reprojection_errors

CUE_NAMES = ("dense_error", "inliers", "inlier_ratio", "coverage", "residual_median_px", "residual_p90_px",
             "retrieval_rank", "retrieval_similarity", "dynamic_share", "render_valid_share", "agreement",
             "refine_cost_change")
GRID = 8                      # coverage cells per side
AGREE_M, AGREE_DEG = 0.25, 10.0


def _num(x) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def coverage(uv: np.ndarray, size: tuple[int, int], grid: int = GRID) -> float:
    """Share of the grid x grid cells over an image of size (W, H) holding at least one of uv (N, 2)."""
    if len(uv) == 0:
        return 0.0
    W, H = size
    cx = np.clip((uv[:, 0] / W * grid).astype(int), 0, grid - 1)
    cy = np.clip((uv[:, 1] / H * grid).astype(int), 0, grid - 1)
    return float(len(np.unique(cy * grid + cx)) / grid ** 2)


def agreement_counts(R: np.ndarray, t: np.ndarray, radius_m: float = AGREE_M, radius_deg: float = AGREE_DEG
                     ) -> np.ndarray:
    """(C,) for each world-to-camera pose R (C, 3, 3), t (C, 3): how many others lie within radius_m
    (camera centres) and radius_deg (relative rotation)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    C = -np.einsum("nji,nj->ni", R, t)
    dist = np.linalg.norm(C[:, None] - C[None], axis=2)
    cos = np.clip((np.einsum("aij,bij->ab", R, R) - 1.0) / 2.0, -1.0, 1.0)
    near = (dist <= radius_m) & (np.degrees(np.arccos(cos)) <= radius_deg)
    return near.sum(1) - 1


def candidate_cues(corr, poses, order: np.ndarray, errors: np.ndarray, similarity: np.ndarray | None,
                   K: np.ndarray, size: tuple[int, int], threshold_px: float, dynamic: np.ndarray | None,
                   render_valid: np.ndarray | None, refinement: list[dict]) -> list[dict]:
    """One dict of CUE_NAMES per shortlisted candidate `order` (C,) (indices of `poses`, one per
    retrieved image: `stages.Correspondences` rows, `stages.PoseCandidates`), with errors (C,),
    similarity (k,) of the retrieved images, dynamic (H, W) bool or None, render_valid (>= C, h, w)
    bool or None and the refinement trace (dicts with `candidate`, `cost_before`, `cost_after`)."""
    order = np.asarray(order)
    dyn = float(np.mean(dynamic)) if dynamic is not None and np.size(dynamic) else 0.0
    agree = agreement_counts(poses.R[order], poses.t[order]) if len(order) else np.zeros(0, int)
    refined = {int(r["candidate"]): r for r in refinement}
    out = []
    for i, j in enumerate(order):
        j = int(j)
        uv, X, valid = corr.uv[j], np.nan_to_num(corr.X[j]), corr.valid[j]
        res = reprojection_errors(uv, X, K, poses.R[j], poses.t[j])
        inl = valid & (res <= threshold_px)
        matches = int(valid.sum())
        ref = refined.get(i)
        change = None
        if ref is not None and ref.get("cost_before") is not None and ref.get("cost_after") is not None:
            change = ref["cost_after"] - ref["cost_before"]
        out.append({
            "dense_error": _num(errors[i]),
            "inliers": int(poses.num_inliers[j]),
            "inlier_ratio": float(inl.sum() / matches) if matches else 0.0,
            "coverage": coverage(uv[inl], size),
            "residual_median_px": _num(np.median(res[inl])) if inl.any() else None,
            "residual_p90_px": _num(np.percentile(res[inl], 90)) if inl.any() else None,
            "retrieval_rank": j,
            "retrieval_similarity": _num(similarity[j]) if similarity is not None and j < len(similarity) else None,
            "dynamic_share": dyn,
            "render_valid_share": _num(np.mean(render_valid[i])) if render_valid is not None
            and i < len(render_valid) else None,
            "agreement": int(agree[i]),
            "refine_cost_change": _num(change),
        })
    return out
