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


def rows_of(corr: Correspondences, rows: list[int]) -> Correspondences:
    """The correspondences of the given rows only."""
    r = np.asarray(rows, np.int64)
    return Correspondences(corr.uv[r], corr.X[r], corr.valid[r], corr.num_matches[r])


def append_pooled_rows(key: jax.Array, corr: Correspondences, poses: PoseCandidates, K: np.ndarray,
                       groups: list[list[int]], *, threshold_px: float, num_hypotheses: int, cap: int = POOLED_CAP,
                       min_width: int = 0) -> tuple[Correspondences, PoseCandidates]:
    """`corr` and `poses` with one more row a group of their rows (in `groups` order): the group's
    pooled problem (`pooled_problem`, at most `cap` correspondences, padded to >= `min_width`
    columns) and its PnP pose (failed, 0 inliers, where RANSAC finds none), all solved in one
    batched call keyed by `key` (the group count padded to a power of two with empty problems, so
    few shapes compile). The other rows are unchanged (zero-padded to the new width)."""
    problems = [pooled_problem(rows_of(corr, g), cap) for g in groups]
    n = max(max(len(p[0]) for p in problems), min_width)
    c = len(groups)
    uv, X, valid = (np.stack([pad_columns(p[i][None], n)[0] for p in problems]) for i in range(3))
    pooled = Correspondences(uv, X, valid, valid.sum(1).astype(np.int64))
    batch = 1 << (c - 1).bit_length()
    padded = Correspondences(*(np.concatenate([a, np.zeros((batch - c,) + a.shape[1:], a.dtype)]) for a in pooled))
    try:
        found = stages.estimate_poses(key, padded, K, threshold_px=threshold_px, num_hypotheses=num_hypotheses)
        found = PoseCandidates(*(a[:c] for a in found))
    except stages.StageFailure:
        found = PoseCandidates(np.tile(np.eye(3), (c, 1, 1)), np.zeros((c, 3)), np.zeros(c, np.int64),
                               np.zeros(c, bool))
    n = max(corr.uv.shape[1], n)
    ext = Correspondences(*(np.concatenate([pad_columns(a, n), pad_columns(b, n)])
                            for a, b in zip((corr.uv, corr.X, corr.valid), (uv, X, valid))),
                          np.concatenate([corr.num_matches, pooled.num_matches]))
    both = PoseCandidates(*(np.concatenate([a, b]) for a, b in zip(poses, found)))
    return ext, both


def with_pooled_candidate(key: jax.Array, corr: Correspondences, poses: PoseCandidates, K: np.ndarray, *,
                          threshold_px: float, num_hypotheses: int) -> tuple[Correspondences, PoseCandidates]:
    """`corr` and `poses` with one more row, k: the pooled problem of all rows and its PnP pose
    (`append_pooled_rows`)."""
    return append_pooled_rows(jax.random.fold_in(key, 1 << 20), corr, poses, K, [list(range(corr.uv.shape[0]))],
                              threshold_px=threshold_px, num_hypotheses=num_hypotheses)
