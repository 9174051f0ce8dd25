"""Re-ranking of a retrieval shortlist by local-feature matches (issue 25, optional step of
"retrieval learned on the map"): the top L database images by retrieval similarity are matched
with the query's keypoints (mutual nearest neighbours, one batched product), and the k with the
most matches that land on a known 3D point are kept: the matches a PnP problem could use.

The matches of the k kept images are returned too, so `stages.match_2d3d` does not match them again.
"""

from __future__ import annotations

import numpy as np

from dinloc_jax.features.local import Features, match_many
from dinloc_jax.localization.stage_types import Retrieved


def usable_match_counts(matches: list[np.ndarray], has_point: list[np.ndarray]) -> np.ndarray:
    """(L,) int64: for each image, its matches (M_i, 2) (query index, database index) whose
    database keypoint has a 3D point (`has_point[i]` (P_i,) bool)."""
    return np.array([int(h[m[:, 1]].sum()) if len(m) else 0 for m, h in zip(matches, has_point)], np.int64)


def order_by_counts(counts: np.ndarray, k: int) -> np.ndarray:
    """(min(k, L),) int64 positions into the shortlist: most `counts` first, ties by shortlist
    position (the retrieval order); deterministic on any CPU."""
    counts = np.asarray(counts, np.int64)
    return np.lexsort((np.arange(len(counts)), -counts))[:k].astype(np.int64)


def strongest(features: Features, n: int | None) -> tuple[Features, np.ndarray]:
    """The `n` keypoints of highest score (all when n is None or >= len), ties by index, and their
    (n,) int64 indices into `features`."""
    if n is None or n >= len(features):
        return features, np.arange(len(features), dtype=np.int64)
    idx = np.sort(np.argsort(-np.asarray(features.scores), kind="stable")[:n]).astype(np.int64)
    return Features(features.keypoints[idx], features.descriptors[idx], features.scores[idx]), idx


def rerank_by_matches(extractor, query: Features, shortlist: Retrieved, db_features: list[Features],
                      has_point: list[np.ndarray], k: int, image_size: tuple[int, int], keypoints: int | None = None
                      ) -> tuple[Retrieved, list[np.ndarray] | None, np.ndarray]:
    """The k images of `shortlist` (L >= k images, best first) with the most usable matches with
    `query`, most first; returns (kept `Retrieved` with their retrieval similarities, their matches
    [(M_i, 2) int32] as `match_many` gives them, or None when `keypoints` left some out, usable counts (L,)
    of the whole shortlist).

    db_features / has_point: the shortlist's database features and (P_i,) bool "keypoint has a
    3D point", in shortlist order; image_size (W, H) px for matchers that need it; keypoints: match
    only the this-many strongest keypoints of the query and of each image (a coarse count at
    ~(keypoints / N)^2 of the cost; the kept images are then matched in full by the caller)."""
    if len(db_features) != len(shortlist.indices) or len(has_point) != len(shortlist.indices):
        raise ValueError(f"rerank_by_matches: {len(shortlist.indices)} shortlisted images but "
                         f"{len(db_features)} feature sets and {len(has_point)} point masks")
    if k < 1:
        raise ValueError(f"rerank_by_matches: k {k} must be >= 1")
    if keypoints is not None and keypoints < 1:
        raise ValueError(f"rerank_by_matches: keypoints {keypoints} must be >= 1 (None: all)")
    q, _ = strongest(query, keypoints)
    picked = [strongest(f, keypoints) for f in db_features]
    matches = match_many(extractor, q, [f for f, _ in picked], image_size)
    counts = usable_match_counts(matches, [h[idx] for h, (_, idx) in zip(has_point, picked)])
    keep = order_by_counts(counts, k)
    kept = Retrieved(np.asarray(shortlist.indices)[keep], np.asarray(shortlist.similarity)[keep])
    whole = keypoints is None or keypoints >= max([len(query)] + [len(f) for f in db_features])
    return kept, ([matches[int(i)] for i in keep] if whole else None), counts
