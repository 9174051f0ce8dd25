"""Where to put virtual database cameras: a grid between the database's camera centres.

A query photographed between two database stations sees every surface from 1-2 m away from
where the database saw it; local features often fail across such baselines (the `pose` losses of
docs/results/candidates.md). Rendered views at positions the database never occupied close the
gap (RenderNet, InLoc's "virtual views"). This module chooses the positions and orientations,
NumPy only; `data.virtual_views` renders them.

Conventions: world-to-camera poses (x_cam = R X + t), OpenCV camera axes (y down).
"""

from __future__ import annotations

import numpy as np


class VirtualCameraError(ValueError):
    """The database poses cannot place virtual cameras (too few, no consistent up direction)."""


def up_direction(R: np.ndarray) -> np.ndarray:
    """(3,) unit world up: the mean of the database cameras' up axes -R[i, 1, :] (R (N, 3, 3)
    world-to-camera; OpenCV y points down). Pitched views above and below level average out."""
    R = np.asarray(R, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) == 0:
        raise VirtualCameraError(f"up_direction: R must be (N >= 1, 3, 3); got {R.shape}")
    up = -R[:, 1, :].mean(0)
    n = np.linalg.norm(up)
    if n < 0.5:
        raise VirtualCameraError(f"the database cameras share no up direction (mean up axis has length {n:.2f} "
                                 "< 0.5): a hand-held map tilted every way; virtual views need a level database")
    return up / n


def station_share(R: np.ndarray, t: np.ndarray, radius: float = 0.02, min_views: int = 3,
                  min_spread_deg: float = 90.0) -> float:
    """Share of the database images (R (N, 3, 3), t (N, 3) world-to-camera) taken at a station: at
    least `min_views` - 1 other camera centres within `radius` m, one of them looking at least
    `min_spread_deg` away (a panorama's cutouts, a scanner's sweep). Consecutive frames of a
    hand-held recording share a place but not a sweep of headings."""
    R = np.asarray(R, np.float64)
    centres = -np.einsum("nji,nj->ni", R, np.asarray(t, np.float64))
    if len(centres) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    axes, cos_max = R[:, 2, :], np.cos(np.radians(min_spread_deg))
    near = cKDTree(centres).query_ball_point(centres, radius)
    at = [len(n) >= min_views and float(np.min(axes[n] @ axes[i])) <= cos_max + 1e-9 for i, n in enumerate(near)]
    return float(np.mean(at))


def placement_problem(R: np.ndarray, t: np.ndarray, min_station_share: float = 0.5) -> str | None:
    """Why virtual views cannot be placed between these database cameras (R (N, 3, 3), t (N, 3)), or
    None: they need a level database (`up_direction`) taken at stations (`station_share` at least
    `min_station_share`), whose rotations each virtual camera copies."""
    try:
        up_direction(R)
    except VirtualCameraError as e:
        return str(e)
    share = station_share(R, t)
    if share < min_station_share:
        return (f"only {100 * share:.0f} % of the database images were taken at a station (>= 3 views within 2 cm, "
                "headings >= 90 deg apart); virtual views copy stations' headings and need a database of stations")
    return None


def _plane_basis(up: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal vectors perpendicular to `up`."""
    a = np.eye(3)[np.argmin(np.abs(up))]
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1)])


def tilt_degrees(R: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(N,) angle in degrees between each camera's optical axis (R[i, 2, :]) and the horizontal plane
    of `up`: 0 for a level camera, positive looking up."""
    return np.degrees(np.arcsin(np.clip(np.asarray(R)[:, 2, :] @ up, -1.0, 1.0)))


def grid_positions(centres: np.ndarray, up: np.ndarray, spacing: float, max_from_db: float) -> np.ndarray:
    """(P, 3) world points of a square grid (`spacing` m) in the horizontal plane of `up` over the
    bounding box of the database centres (N, 3), kept where the nearest database centre lies in
    [spacing / 2, max_from_db] m (horizontally); each at the height of that nearest centre."""
    centres = np.asarray(centres, np.float64)
    if spacing <= 0 or max_from_db <= 0:
        raise VirtualCameraError(f"spacing ({spacing}) and max_from_db ({max_from_db}) must be positive")
    if len(centres) == 0:
        return np.zeros((0, 3))
    basis = _plane_basis(up)
    flat = centres @ basis.T                                     # (N, 2) plane coordinates
    lo, hi = flat.min(0), flat.max(0)
    a = np.arange(lo[0], hi[0] + 1e-9, spacing)
    b = np.arange(lo[1], hi[1] + 1e-9, spacing)
    grid = np.stack(np.meshgrid(a, b, indexing="ij"), -1).reshape(-1, 2)
    dist = np.linalg.norm(grid[:, None, :] - flat[None], axis=2)  # (P, N)
    nearest = np.argmin(dist, 1)
    d = dist[np.arange(len(grid)), nearest]
    keep = (d >= spacing / 2) & (d <= max_from_db)
    grid, nearest = grid[keep], nearest[keep]
    height = centres[nearest] @ up
    return grid @ basis + height[:, None] * up


def station_rotations(R: np.ndarray, centres: np.ndarray, position: np.ndarray, up: np.ndarray,
                      max_tilt_deg: float, station_radius: float = 0.05, yaw_step_deg: float = 0.0) -> np.ndarray:
    """(M, 3, 3) rotations for a virtual camera at `position`: those of the database images at the
    nearest station (centres within `station_radius` m of the nearest database centre), whose tilt
    (`tilt_degrees`) is at most `max_tilt_deg`; duplicates (within 1e-6) dropped. With
    `yaw_step_deg` > 0, thinned in order of yaw (heading in the plane of `up`, from the station's
    first kept rotation): a rotation is kept when its yaw is at least yaw_step_deg - 0.5 from every
    one kept before it (30 deg stations with a 60 deg step keep every other heading)."""
    d = np.linalg.norm(np.asarray(centres) - position, axis=1)
    at = np.nonzero(np.linalg.norm(centres - centres[np.argmin(d)], axis=1) <= station_radius)[0]
    at = at[np.abs(tilt_degrees(R[at], up)) <= max_tilt_deg]
    out: list[np.ndarray] = []
    for i in at:
        if not any(np.abs(R[i] - r).max() < 1e-6 for r in out):
            out.append(np.asarray(R[i], np.float64))
    if not out:
        return np.zeros((0, 3, 3))
    rots = np.stack(out)
    if yaw_step_deg > 0:
        axes = rots[:, 2, :] @ _plane_basis(up).T                  # (M, 2) optical axes in the plane
        yaw = np.degrees(np.arctan2(axes[:, 1], axes[:, 0]))
        yaw = np.mod(yaw - yaw[0], 360.0)
        kept: list[int] = []
        for i in np.argsort(yaw, kind="stable"):
            gap = [min(abs(yaw[i] - yaw[j]), 360.0 - abs(yaw[i] - yaw[j])) for j in kept]
            if all(g >= yaw_step_deg - 0.5 for g in gap):
                kept.append(int(i))
        rots = rots[np.sort(kept)]
    return rots


def virtual_cameras(R_db: np.ndarray, t_db: np.ndarray, spacing: float = 0.8, max_from_db: float = 2.0,
                    max_tilt_deg: float = 15.0, yaw_step_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Virtual cameras between the database's (R_db (N, 3, 3), t_db (N, 3) world-to-camera):
    at every `grid_positions` point, the rotations of the nearest station (`station_rotations`,
    thinned to headings `yaw_step_deg` apart).
    Returns R (V, 3, 3), t (V, 3) world-to-camera and point (V,) int64, the grid point of each."""
    R_db, t_db = np.asarray(R_db, np.float64), np.asarray(t_db, np.float64)
    if R_db.shape != (len(t_db), 3, 3) or t_db.shape[1:] != (3,):
        raise VirtualCameraError(f"R_db must be (N, 3, 3) and t_db (N, 3); got {R_db.shape}, {t_db.shape}")
    up = up_direction(R_db)
    centres = -np.einsum("nji,nj->ni", R_db, t_db)
    Rs, ts, point = [], [], []
    for k, p in enumerate(grid_positions(centres, up, spacing, max_from_db)):
        for r in station_rotations(R_db, centres, p, up, max_tilt_deg, yaw_step_deg=yaw_step_deg):
            Rs.append(r), ts.append(-r @ p), point.append(k)
    if not Rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.stack(Rs), np.stack(ts), np.asarray(point, np.int64)
