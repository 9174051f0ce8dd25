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

from dinloc_jax.localization.pooled_candidates import POOLED_CAP, append_pooled_rows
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


def with_covisible_candidates(key: jax.Array, corr: Correspondences, poses: PoseCandidates, K: np.ndarray,
                              clusters: list[list[int]], *, threshold_px: float, num_hypotheses: int,
                              cap: int = POOLED_CAP) -> tuple[Correspondences, PoseCandidates, list[list[int]]]:
    """`corr` and `poses` with one more row a cluster of >= 2 rows (in `clusters` order): that cluster's
    pooled problem and its PnP pose (`append_pooled_rows`, at most `cap` correspondences, solved in
    one batched call). Returns them and the clusters that became rows (k + c rows in all; nothing
    added without such a cluster)."""
    multi = [c for c in clusters if len(c) >= 2]
    if not multi:
        return corr, poses, []
    ext, both = append_pooled_rows(jax.random.fold_in(key, 1 << 22), corr, poses, K, multi, threshold_px=threshold_px,
                                   num_hypotheses=num_hypotheses, cap=cap, min_width=corr.uv.shape[1])
    return ext, both, multi
