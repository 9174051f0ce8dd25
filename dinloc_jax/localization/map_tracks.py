"""Tracks of the map: connected components of the verified database matches, and a 3D point per
track (the median of its keypoints' depth points)."""

from __future__ import annotations

import numpy as np


def union_tracks(num_points: int, image_of: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Tracks of num_points keypoints (image_of (P,) their image) joined by verified matches
    (edges (E, 2) keypoint indices): track (P,) int32 (-1 for a keypoint in no match), length (P,)
    int32 (distinct images of its track; 1 without one) and the number of tracks, numbered in
    order of their first keypoint."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(edges) == 0:
        return np.full(num_points, -1, np.int32), np.ones(num_points, np.int32), 0
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_points, num_points))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    in_track = sizes[labels] > 1
    # Renumber components with more than one keypoint 0..T-1 in order of first appearance.
    uniq, first = np.unique(labels[in_track], return_index=True)
    order = np.argsort(first, kind="stable")
    remap = np.full(labels.max() + 1, -1, np.int64)
    remap[uniq[order]] = np.arange(len(uniq))
    track = np.where(in_track, remap[labels], -1).astype(np.int32)
    # Track length: distinct images per track.
    pairs = np.unique(np.stack([track[in_track], image_of[in_track]], 1), axis=0)
    per_track = np.bincount(pairs[:, 0], minlength=len(uniq))
    length = np.where(track >= 0, per_track[np.maximum(track, 0)], 1).astype(np.int32)
    return track, length, len(uniq)


def track_medians(track: np.ndarray, xyz: np.ndarray, num_tracks: int) -> np.ndarray:
    """Per track the median (num_tracks, 3) float32 of its keypoints' world points (xyz (N, 3) float32,
    a keypoint without depth NaN in all three; track (N,) id or -1), coordinate by coordinate, of
    the finite ones (the mean of the two middle values for an even count, as np.nanmedian); NaN
    for a track with none. Sorted once per coordinate instead of a median per track."""
    out = np.full((num_tracks, 3), np.nan, np.float32)
    keep = (track >= 0) & np.isfinite(xyz).all(1)
    tr, X = track[keep], xyz[keep].astype(np.float32)
    n = np.bincount(tr, minlength=num_tracks)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    has = n > 0
    lo, hi = (start + (n - 1) // 2)[has], (start + n // 2)[has]
    for c in range(3):
        v = X[np.lexsort((X[:, c], tr)), c]
        out[has, c] = (v[lo] + v[hi]) / np.float32(2)
    return out
