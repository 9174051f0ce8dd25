"""Photos turned about the camera's optical axis (held tilted; TUM fr1/rpy's roll): neither the
global descriptor nor XFeat's descriptors are invariant to an in-plane rotation, so a rolled query
retrieves and matches worse (fr1/desk test queries turned by 30 deg: 100 -> 84 % within (10 cm,
5 deg), docs/results/real-data.md). `--roll-search A` (`LocalizeConfig.roll_search`, with
`roll_steps` S) also tries the photo turned by +-A, +-2A, .. +-SA deg, each attempt through
retrieval, matching and PnP; the attempt whose best PnP candidate has the most inliers (ties: the
smaller turn) goes on to verification and selection, and its poses are turned back.

A turn by `a` of the camera about its optical axis is exact on the image: the pixel u of the photo
lands at K Rz(a) K^-1 u (`roll_homography`), the intrinsics stay, and a pose (R, t) of the turned
camera (world-to-camera) is (Rz(a)^T R, Rz(a)^T t) of the photo's (`unroll_pose`).
"""

from __future__ import annotations

import numpy as np


def roll_rotation(degrees: float) -> np.ndarray:
    """(3, 3) Rz: the turned camera's frame from the photo's, x_turned = Rz x_camera."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def roll_homography(K: np.ndarray, degrees: float) -> np.ndarray:
    """(3, 3) H = K Rz K^-1 taking the photo's pixels (homogeneous) to the turned camera's."""
    K = np.asarray(K, np.float64)
    return K @ roll_rotation(degrees) @ np.linalg.inv(K)


def roll_image(image: np.ndarray, K: np.ndarray, degrees: float, nearest: bool = False) -> np.ndarray:
    """The turned camera's view of `image` (H, W, ...) at the same size and intrinsics: bilinear
    (`nearest` for labels), zero where the photo does not reach."""
    import cv2

    if degrees == 0:
        return image
    h, w = image.shape[:2]
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpPerspective(image, roll_homography(K, degrees), (w, h), flags=flags,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def unroll_pose(R: np.ndarray, t: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """The photo's world-to-camera pose from the turned camera's (R (3, 3), t (3,))."""
    Rz = roll_rotation(degrees)
    return Rz.T @ np.asarray(R, np.float64), Rz.T @ np.asarray(t, np.float64)


def roll_angles(step_deg: float, steps: int) -> list[float]:
    """The turns tried, upright first, then by size: [0, +A, -A, +2A, -2A, ...] (deg)."""
    if not np.isfinite(step_deg) or step_deg < 0 or steps < 1 or step_deg * steps >= 180:
        raise ValueError(f"roll_search {step_deg}, roll_steps {steps}: need 0 <= roll_search, roll_steps >= 1 and "
                         f"roll_search x roll_steps < 180 deg")
    if step_deg == 0:
        return [0.0]
    return [0.0] + [s * k * float(step_deg) for k in range(1, steps + 1) for s in (1, -1)]


def roll_masks(masks, K: np.ndarray, degrees: float):
    """`Localizer.localize`'s masks argument for the turned image: a `QueryMasks` or (instances,
    table) turned (nearest), None as is (the segmenter then runs on the turned image)."""
    from dinloc_jax.localization.stage_types import QueryMasks

    if masks is None or degrees == 0:
        return masks
    if isinstance(masks, QueryMasks):
        return QueryMasks(roll_image(masks.instances, K, degrees, nearest=True), masks.category,
                          roll_image(masks.dynamic.astype(np.uint8), K, degrees, nearest=True).astype(bool))
    instances, table = masks
    return roll_image(np.asarray(instances), K, degrees, nearest=True), table


def front_by_roll(loc, rgb: np.ndarray, masks, features, retrieved, key, timings: dict):
    """(front, (correspondences, poses), turn in deg) of the attempt, among `roll_angles(config)`,
    whose best PnP candidate has the most inliers (ties: the earlier, smaller turn). `features`
    (the photo's, when given) serve the upright attempt only. Raises the upright attempt's
    `StageFailure` when every attempt fails."""
    from dinloc_jax.localization.stage_types import StageFailure

    cfg = loc.config
    best, first_failure = None, None
    for degrees in roll_angles(cfg.roll_search, cfg.roll_steps):
        try:
            front = loc.front(roll_image(rgb, loc.K, degrees), masks=roll_masks(masks, loc.K, degrees),
                              features=features if degrees == 0 else None, timings=timings, retrieved=retrieved)
            solved = loc.solve(front, key, timings)
        except StageFailure as e:
            first_failure = first_failure or e
            continue
        inliers = int(np.max(solved[1].num_inliers, initial=0))
        if best is None or inliers > best[0]:
            best = (inliers, front, solved, degrees)
    if best is None:
        raise first_failure
    return best[1], best[2], best[3]


def unroll_localization(out):
    """`out` (a `Localization` made under the turn `out.roll_deg`) with its pose and candidates'
    poses turned back to the photo's camera."""
    from dataclasses import replace

    from dinloc_jax.geometry.pose import Pose

    def back(pose):
        return None if pose is None else Pose(*unroll_pose(pose.R, pose.t, out.roll_deg))

    out.pose = back(out.pose)
    out.candidates = [replace(c, pose=back(c.pose)) for c in out.candidates]
    return out
