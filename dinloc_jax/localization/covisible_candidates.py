"""Covisible candidates (issue 25, step 3): the k retrieved images clustered by the map tracks they
share, and one pooled PnP problem per cluster of two or more images, added to the k per-image
candidates.

hloc's SfM localizer clusters the retrieved images by covisibility before PnP, so that the matches
of images that see the same place are solved together while those of a look-alike elsewhere are
kept apart; the all-k pool (`pooled_candidates`) mixes them. Two retrieved images are joined when
they observe at least `min_shared` common tracks of the map (`Map.kp_track`); clusters are the
connected components. A cluster's pooled pose then goes through the same shortlist, verification
and selection as any other candidate. Its `db` name in records is COVISIBLE + its images' names
joined by "+".
"""

from __future__ import annotations

import jax
import numpy as np

from dinloc_jax.localization import stages
from dinloc_jax.localization.pooled_candidates import POOLED_CAP, pad_columns, pooled_problem
from dinloc_jax.localization.stage_types import Correspondences, PoseCandidates

COVISIBLE = "(covisible) "     # prefix of a covisible candidate's `db` name in records


def image_tracks(kp_track: np.ndarray, slices: list[slice]) -> list[np.ndarray]:
    """The sorted unique track ids (>= 0) each image sees: kp_track (P,) int32 (-1 = none), one slice a
    image into it."""
    out = []
    for sl in slices:
        t = np.unique(kp_track[sl])
        out.append(t[t >= 0])
    return out


def covisibility_clusters(tracks: list[np.ndarray], min_shared: int) -> list[list[int]]:
    """Connected components of the images joined where two share >= `min_shared` (>= 1) tracks:
    `tracks` one sorted unique id array an image; each cluster's rows ascending, clusters ordered
    by their first row (singletons included)."""
    if min_shared < 1:
        raise ValueError(f"min_shared {min_shared}: must be >= 1")
    n = len(tracks)
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if np.intersect1d(tracks[i], tracks[j], assume_unique=True).size >= min_shared:
                parent[max(root(i), root(j))] = min(root(i), root(j))
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def rows_of(corr: Correspondences, rows: list[int]) -> Correspondences:
    """The correspondences of the given rows only."""
    r = np.asarray(rows, np.int64)
    return Correspondences(corr.uv[r], corr.X[r], corr.valid[r], corr.num_matches[r])


def with_covisible_candidates(key: jax.Array, corr: Correspondences, poses: PoseCandidates, K: np.ndarray,
                              clusters: list[list[int]], *, threshold_px: float, num_hypotheses: int,
                              cap: int = POOLED_CAP) -> tuple[Correspondences, PoseCandidates, list[list[int]]]:
    """`corr` and `poses` with one more row a cluster of >= 2 rows (in `clusters` order): that cluster's
    pooled problem (`pooled_problem`, at most `cap` correspondences) and its PnP pose (failed, 0
    inliers, where RANSAC finds none), solved in one batched call. Returns them and the clusters
    that became rows (k + c rows in all; nothing added without such a cluster)."""
    multi = [c for c in clusters if len(c) >= 2]
    if not multi:
        return corr, poses, []
    problems = [pooled_problem(rows_of(corr, c), cap) for c in multi]
    n = max(max(len(p[0]) for p in problems), corr.uv.shape[1])
    c = len(multi)
    uv = np.stack([pad_columns(p[0][None], n)[0] for p in problems])
    X = np.stack([pad_columns(p[1][None], n)[0] for p in problems])
    valid = np.stack([pad_columns(p[2][None], n)[0] for p in problems])
    pooled = Correspondences(uv, X, valid, valid.sum(1).astype(np.int64))
    batch = 1 << (c - 1).bit_length()           # empty problems up to a power of two: few compiled shapes
    padded = Correspondences(*(np.concatenate([a, np.zeros((batch - c,) + a.shape[1:], a.dtype)]) for a in pooled))
    try:
        found = stages.estimate_poses(jax.random.fold_in(key, 1 << 22), padded, K, threshold_px=threshold_px,
                                      num_hypotheses=num_hypotheses)
        found = PoseCandidates(*(a[:c] for a in found))
    except stages.StageFailure:
        found = PoseCandidates(np.tile(np.eye(3), (c, 1, 1)), np.zeros((c, 3)), np.zeros(c, np.int64),
                               np.zeros(c, bool))
    ext = Correspondences(np.concatenate([pad_columns(corr.uv, n), uv]), np.concatenate([pad_columns(corr.X, n), X]),
                          np.concatenate([pad_columns(corr.valid, n), valid]),
                          np.concatenate([corr.num_matches, pooled.num_matches]))
    both = PoseCandidates(*(np.concatenate([a, b]) for a, b in zip(poses, found)))
    return ext, both, multi
