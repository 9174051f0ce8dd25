"""Camera poses of cutouts (yaw/pitch from a sweep position) and preset intrinsics.

Pose convention (library-wide): world-to-camera, x_cam = R X + t, OpenCV camera axes
(x right, y down, z forward); world z is up.
"""

from __future__ import annotations

import numpy as np

DB_YAWS = tuple(range(0, 360, 30))
DB_PITCHES = (-30, 0, 30)


def cutout_pose(center, yaw_deg: float, pitch_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (3, 3), t (3,)) of a camera at `center` (3,) m looking along yaw
    (about +z, 0 = +x) and pitch (positive looks up)."""
    psi, th = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    forward = np.array([np.cos(th) * np.cos(psi), np.cos(th) * np.sin(psi), np.sin(th)])
    right = np.array([np.sin(psi), -np.cos(psi), 0.0])
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])          # rows: camera axes in world coordinates
    t = -R @ np.asarray(center, float)
    return R, t


def image_name(sweep: int, yaw: int, pitch: int) -> str:
    """e.g. s012_y090_p-30."""
    return f"s{sweep:03d}_y{yaw:03d}_p{pitch:03d}"


def intrinsics(width: int, height: int, focal: float) -> dict:
    """Pinhole intrinsics with the principal point at the image centre. Pixel centres are at
    integer coordinates, so the centre of a W-pixel-wide image is (W - 1) / 2 (the paper's
    p = (672, 378) for 1344 x 756 is the same point in corner-origin coordinates)."""
    return {"width": int(width), "height": int(height), "fx": float(focal), "fy": float(focal),
            "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0}


def K_matrix(intr: dict) -> np.ndarray:
    return np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
