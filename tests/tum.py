"""Reads frames of ../shared/data/tum_fr1_desk with ground-truth poses (world-to-camera) for tests."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from conftest import SHARED

TUM_DESK = SHARED / "data" / "tum_fr1_desk"
K_FR1 = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])


def tum_frames() -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """[(rgb path, depth path, R (3,3), t (3,))] in time order; pose nearest in time, world-to-camera."""
    gt = np.loadtxt(TUM_DESK / "groundtruth.txt", comments="#")
    out = []
    for line in (TUM_DESK / "associations.txt").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        ts, rgb, _, depth = line.split()
        row = gt[np.argmin(np.abs(gt[:, 0] - float(ts)))]
        R_wc = Rotation.from_quat(row[4:8]).as_matrix()        # camera-to-world, (qx qy qz qw)
        out.append((str(TUM_DESK / rgb), str(TUM_DESK / depth), R_wc.T, -R_wc.T @ row[1:4]))
    return out


def read_rgb(path: str) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imread(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def read_depth(path: str) -> np.ndarray:
    """Depth (H, W) float64 metres, 0 = none."""
    import cv2

    return cv2.imread(path, cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0
