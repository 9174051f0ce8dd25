"""A pooled PnP candidate: the 2D-3D correspondences of all k retrieved images (after the mask
filter) in one problem, as hloc's InLoc recipe solves it, added to the k per-image candidates.

One image's matches can be too few for PnP when the query sees its surface from far off, while
the k images together hold enough; pooled, the largest consistent set wins RANSAC and its pose
rests on many more inliers (its position is more precise). The pooled candidate then goes
through the same shortlist, verification and selection as the others, so a wrong pooled pose
(matches from two places) is rejected like any other. It is row k of the extended
`Correspondences` / `PoseCandidates` (`with_pooled_candidate`); `POOLED` names its database image.
"""

from __future__ import annotations

import jax
import numpy as np

from dinloc_jax.localization import stages
from dinloc_jax.localization.stage_types import Correspondences, PoseCandidates

POOLED = "(pooled)"            # the candidate's `db` name in records
POOLED_CAP = 8192              # at most this many pooled correspondences (the first, in retrieval order)


def pooled_problem(corr: Correspondences, cap: int = POOLED_CAP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The valid correspondences of all rows in row order, the first `cap`, padded to a power of
    two >= 256: uv (n, 2), X (n, 3) float32, valid (n,) bool."""
    uv, X = corr.uv[corr.valid], corr.X[corr.valid]
    m = min(len(uv), cap)
    n = max(256, 1 << max(m - 1, 1).bit_length())
    out_uv, out_X, valid = np.zeros((n, 2), np.float32), np.zeros((n, 3), np.float32), np.zeros(n, bool)
    out_uv[:m], out_X[:m], valid[:m] = uv[:m], X[:m], True
    return out_uv, out_X, valid


def pad_columns(a: np.ndarray, n: int) -> np.ndarray:
    """a (k, m, ...) zero-padded to (k, n, ...) along its second axis."""
    if a.shape[1] >= n:
        return a
    pad = [(0, 0), (0, n - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
    return np.pad(a, pad)


def with_pooled_candidate(key: jax.Array, corr: Correspondences, poses: PoseCandidates, K: np.ndarray, *,
                          threshold_px: float, num_hypotheses: int) -> tuple[Correspondences, PoseCandidates]:
    """`corr` and `poses` with one more row, k: the pooled problem and its PnP pose (failed, 0
    inliers, when RANSAC finds none). The other rows are unchanged (zero-padded to the pooled
    problem's size when it is larger)."""
    uv, X, valid = pooled_problem(corr)
    one = Correspondences(uv[None], X[None], valid[None], np.array([int(valid.sum())]))
    try:
        pooled = stages.estimate_poses(jax.random.fold_in(key, 1 << 20), one, K, threshold_px=threshold_px,
                                       num_hypotheses=num_hypotheses)
    except stages.StageFailure:
        pooled = PoseCandidates(np.eye(3)[None], np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(1, bool))
    n = max(corr.uv.shape[1], len(uv))
    ext = Correspondences(np.concatenate([pad_columns(corr.uv, n), pad_columns(uv[None], n)]),
                          np.concatenate([pad_columns(corr.X, n), pad_columns(X[None], n)]),
                          np.concatenate([pad_columns(corr.valid, n), pad_columns(valid[None], n)]),
                          np.concatenate([corr.num_matches, one.num_matches]))
    both = PoseCandidates(*(np.concatenate([a, b]) for a, b in zip(poses, pooled)))
    return ext, both
