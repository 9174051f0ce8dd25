"""How much of one camera's view another camera sees, from depth: the ground truth of retrieval.

`view_overlap(K, R, t, depth, R_db, t_db, depth_db)`: the query's depth, sampled on a grid, is
lifted to world points at its pose; each point counts as seen by a database camera when it
projects inside that image, in front of it, and agrees with that image's own depth there (within
`tolerance`: not hidden behind a nearer surface). The overlap is the share of the query's valid
samples each database image sees, (N,) in [0, 1]. NumPy, float64; ~1 ms per query and 100
database images at the default sampling.
"""

from __future__ import annotations

import numpy as np

SAMPLE_STRIDE_PX = 16        # query depth sampled every 16 px (40 x 30 points at 640 x 480)
DEPTH_TOLERANCE = 0.05       # relative: a point within 5 % of the database depth there is visible


def sample_points(K: np.ndarray, R: np.ndarray, t: np.ndarray, depth: np.ndarray,
                  stride: int = SAMPLE_STRIDE_PX) -> np.ndarray:
    """World points (P, 3) of the valid depth (H, W, metres; 0 = none) on a `stride`-px grid of a
    camera with world-to-camera pose R (3, 3), t (3,) and intrinsics K (3, 3)."""
    H, W = depth.shape
    v, u = np.mgrid[stride // 2:H:stride, stride // 2:W:stride]
    z = depth[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    u, v, z = u[ok], v[ok], z[ok]
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return (cam - t) @ R                                   # R^T (x - t), row-wise


def view_overlap(K: np.ndarray, points: np.ndarray, R_db: np.ndarray, t_db: np.ndarray, depth_db: np.ndarray,
                 depth_stride: int, tolerance: float = DEPTH_TOLERANCE) -> np.ndarray:
    """Share (N,) of `points` (P, 3) world that each database camera (R_db (N, 3, 3), t_db (N, 3)
    world-to-camera, intrinsics K) sees: inside its image, in front, and within `tolerance` x z of
    its depth `depth_db` (N, h, w) metres, sampled every `depth_stride` px (nearest). 0 when there
    are no points."""
    N, h, w = depth_db.shape
    if len(points) == 0:
        return np.zeros(N)
    cam = np.einsum("nij,pj->npi", R_db, points) + t_db[:, None, :]          # (N, P, 3)
    z = cam[..., 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = K[0, 0] * cam[..., 0] / zs + K[0, 2]
    v = K[1, 1] * cam[..., 1] / zs + K[1, 2]
    iu, iv = np.floor(u / depth_stride).astype(np.int64), np.floor(v / depth_stride).astype(np.int64)
    inside = front & (u >= 0) & (v >= 0) & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    d = depth_db[np.arange(N)[:, None], np.clip(iv, 0, h - 1), np.clip(iu, 0, w - 1)]
    seen = inside & (d > 0) & (np.abs(d - z) <= tolerance * z)
    return seen.mean(axis=1)
