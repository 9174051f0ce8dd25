"""The colour camera's focal length from a recording's own poses: 7-Scenes gives the depth camera's
intrinsics only (f = 585) and the colour camera's f is quoted as 525 by some and estimated per scene
by others, while 2 % of focal length moves a PnP pose by centimetres once the query is a few frames
from the map. Matches between map frames whose relative pose is known fix it: the right f is the
one whose epipolar geometry the matches follow best.

- `focal_from_matches(pairs, cx, cy, ...)`: f (px) minimizing the median Sampson error over pairs.
- `colour_focal_from_frames(grays, poses, cx, cy, ...)`: SIFT matches of frame pairs, then the above.
"""

from __future__ import annotations

import numpy as np

FOCAL_RANGE = (400.0, 700.0)     # px, the search interval for 640 x 480 Kinect-class cameras


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def sampson_errors(pa: np.ndarray, pb: np.ndarray, R: np.ndarray, t: np.ndarray, f: float, cx: float,
                   cy: float) -> np.ndarray:
    """(N,) Sampson distances (px) of matches pa -> pb (N, 2) under the relative pose x_b = R x_a + t
    and the pinhole camera (f, cx, cy) shared by both images."""
    Ki = np.linalg.inv(np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]))
    F = Ki.T @ _skew(t) @ R @ Ki
    xa, xb = np.c_[pa, np.ones(len(pa))], np.c_[pb, np.ones(len(pb))]
    Fa, Ftb = xa @ F.T, xb @ F
    num = np.einsum("ij,ij->i", xb, Fa) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def focal_from_matches(pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], cx: float, cy: float,
                       focal_range: tuple[float, float] = FOCAL_RANGE) -> tuple[float, float]:
    """(f, cost): the focal length (px) minimizing the mean over `pairs` (pa (N, 2), pb (N, 2), R, t
    with x_b = R x_a + t) of the median Sampson error (robust to the outliers of the matches), by a
    1 px grid over `focal_range` and golden-section refinement around its minimum. ValueError when
    no pair has 8 matches."""
    pairs = [p for p in pairs if len(p[0]) >= 8]
    if not pairs:
        raise ValueError("no frame pair with 8 matches: the focal length cannot be estimated")

    def cost(f: float) -> float:
        return float(np.mean([np.median(sampson_errors(pa, pb, R, t, f, cx, cy)) for pa, pb, R, t in pairs]))

    grid = np.arange(focal_range[0], focal_range[1] + 1.0, 1.0)
    costs = np.array([cost(f) for f in grid])
    k = int(np.argmin(costs))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (np.sqrt(5.0) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    ca, cb = cost(a), cost(b)
    for _ in range(30):                       # golden section: one new evaluation a step
        if ca < cb:
            hi, b, cb = b, a, ca
            a = hi - g * (hi - lo)
            ca = cost(a)
        else:
            lo, a, ca = a, b, cb
            b = lo + g * (hi - lo)
            cb = cost(b)
    f = (lo + hi) / 2
    return float(f), cost(f)


def colour_focal_from_frames(grays: list[np.ndarray], poses: list[tuple[np.ndarray, np.ndarray]], cx: float,
                             cy: float, gaps: tuple[int, ...] = (3, 6), max_pairs: int = 120,
                             min_baseline_m: float = 0.01) -> tuple[float, float, int]:
    """(f, cost, pairs used) from frames in time order: grays (H, W) uint8, poses (R_cw, C)
    camera-to-world rotation and centre (metres). Pairs `gaps` frames apart whose centres are at
    least `min_baseline_m` apart (evenly thinned to `max_pairs`), SIFT matches with the ratio test."""
    import cv2

    candidates = [(i, i + g) for g in gaps for i in range(len(grays) - g)
                  if np.linalg.norm(poses[i][1] - poses[i + g][1]) >= min_baseline_m]
    if len(candidates) > max_pairs:
        candidates = [candidates[int(k)] for k in np.linspace(0, len(candidates) - 1, max_pairs)]
    sift, matcher, feats = cv2.SIFT_create(2000), cv2.BFMatcher(), {}

    def features(i):
        if i not in feats:
            feats[i] = sift.detectAndCompute(grays[i], None)
        return feats[i]

    pairs = []
    for i, j in candidates:
        (ka, da), (kb, db) = features(i), features(j)
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            continue
        good = [m for m, n in matcher.knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
        pa = np.float64([ka[m.queryIdx].pt for m in good]).reshape(-1, 2)
        pb = np.float64([kb[m.trainIdx].pt for m in good]).reshape(-1, 2)
        (Ra, Ca), (Rb, Cb) = poses[i], poses[j]
        R = Rb.T @ Ra                                   # x_b = Rb^T (Ra x_a + Ca - Cb)
        pairs.append((pa, pb, R, Rb.T @ (Ca - Cb)))
    f, c = focal_from_matches(pairs, cx, cy)
    return f, c, len(pairs)
