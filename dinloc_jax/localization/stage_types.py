"""The typed values the stages of Algorithm 1 pass on (NamedTuples of NumPy arrays; shapes in each
docstring), and the failure a stage raises when a query cannot go on."""


from typing import NamedTuple

import numpy as np

FAILURE_CODES = ("unreadable_image", "wrong_size", "no_masks", "too_few_keypoints", "no_consensus", "no_ground_truth",
                 "error")


class StageFailure(Exception):
    """A query cannot be localized: `code` (one of FAILURE_CODES) and a human-readable message."""

    def __init__(self, code: str, message: str):
        if code not in FAILURE_CODES:
            raise ValueError(f"unknown failure code {code!r}")
        super().__init__(message)
        self.code, self.message = code, message


class QueryMasks(NamedTuple):
    """instances (H, W) uint8 compact ids (0 = background); category (M,) int32 after the small-mask
    reassignment (masks.STATIC / DYNAMIC / UNKNOWN); dynamic (H, W) bool, pixels on DYNAMIC masks."""
    instances: np.ndarray
    category: np.ndarray
    dynamic: np.ndarray


class Retrieved(NamedTuple):
    """indices (k,) int64 of the database images, best first; similarity (k,) float32 (cosine; with
    the VLAD cue of learned retrieval, the sum of both)."""
    indices: np.ndarray
    similarity: np.ndarray


class Correspondences(NamedTuple):
    """2D-3D correspondences of the k retrieved images, padded to a power-of-two bucket n:
    uv (k, n, 2) float32 query pixels, X (k, n, 3) float32 world points (m), valid (k, n) bool;
    num_matches (k,) int, the valid count per image (after the mask filter)."""
    uv: np.ndarray
    X: np.ndarray
    valid: np.ndarray
    num_matches: np.ndarray


class RawMatches(NamedTuple):
    """The query's matches with each of the k retrieved images before any mask filter (the
    first `max_correspondences` of each), padded to m: uv (k, m, 2) float32 query pixels;
    X (k, m, 3) float32 world points (m), 0 where the match has none; has_point (k, m) bool;
    ids (k, m) int32 the database instance id under the matched keypoint; track_length (k, m)
    int32; count (k,) int matches per image; db_sizes (k, M) int32 and db_category (k, M) int32
    the retrieved images' mask pixel counts and categories (map side). Everything a setting
    of gamma, delta, min_track_length needs, so an ablation computes it once."""
    uv: np.ndarray
    X: np.ndarray
    has_point: np.ndarray
    ids: np.ndarray
    track_length: np.ndarray
    count: np.ndarray
    db_sizes: np.ndarray
    db_category: np.ndarray


class PoseCandidates(NamedTuple):
    """One PnP pose per retrieved image: R (k, 3, 3), t (k, 3) float64 world-to-camera;
    num_inliers (k,) int (0 on failure); success (k,) bool."""
    R: np.ndarray
    t: np.ndarray
    num_inliers: np.ndarray
    success: np.ndarray


class Renders(NamedTuple):
    """Candidate views at the verification resolution (h, w): grey (l, h, w) float32 in [0, 1],
    valid (l, h, w) bool (geometry hit), zero-padded to the static count l; count = real views;
    K (3, 3) their intrinsics; rgb (l, h, w, 3) uint8 (0 on padding)."""
    grey: np.ndarray
    valid: np.ndarray
    count: int
    K: np.ndarray
    rgb: np.ndarray


class RefinedPoses(NamedTuple):
    """Refined candidates (m of them): R (m, 3, 3), t (m, 3) float64 world-to-camera; steps (m,)
    accepted LM steps over all rounds; cost_before / cost_after (m,) the featuremetric cost of
    the first and the last round; success (m,) bool (False: the refinement could not run and the
    pose is the input's); rounds (m,) renders used."""
    R: np.ndarray
    t: np.ndarray
    steps: np.ndarray
    cost_before: np.ndarray
    cost_after: np.ndarray
    success: np.ndarray
    rounds: np.ndarray


class Selection(NamedTuple):
    """The chosen candidate: index into the shortlist, R (3, 3), t (3,), its inlier count."""
    index: int
    R: np.ndarray
    t: np.ndarray
    num_inliers: int
