"""Depth registered to the colour image in time: TUM's depth frame is taken up to ~20 ms before
or after its colour frame, so it is moved to the colour camera's pose (interpolated ground truth).

- `pose_interpolator(times, values)`: t -> (R_cw, C) between ground-truth samples.
- `register_depth_in_time(depth, K, depth_pose, rgb_pose)`: the depth image re-projected.
"""

from __future__ import annotations

import numpy as np


def pose_interpolator(times: np.ndarray, values: np.ndarray):
    """t -> (R_cw, C) interpolated between the ground-truth samples around t (rotation by slerp,
    centre linearly); None outside the samples' time range (then the rgb pose is used)."""
    from scipy.spatial.transform import Rotation, Slerp

    if len(times) < 2:
        return lambda t: None
    slerp = Slerp(times, Rotation.from_quat(values[:, 3:7]))

    def at(t: float):
        if not times[0] <= t <= times[-1]:
            return None
        return slerp([t]).as_matrix()[0], np.array([np.interp(t, times, values[:, k]) for k in range(3)])

    return at


def register_depth_in_time(depth_mm: np.ndarray, K: np.ndarray, depth_pose, rgb_pose) -> np.ndarray:
    """Depth (H, W) uint16 mm taken at the camera pose `depth_pose` (R_cw, C), moved to where the
    colour image was taken (`rgb_pose`): every pixel back-projected, carried to the rgb camera and
    splatted to the 2 x 2 nearest pixels with a z-buffer. TUM's depth and colour frames are up to
    ~20 ms apart and the fr1 camera turns at a median 26 deg/s: about half a degree of
    misregistration that the map's 3D points would otherwise carry."""
    H, W = depth_mm.shape
    v, u = np.nonzero(depth_mm)
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    x_d = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    (R_d, C_d), (R_r, C_r) = depth_pose, rgb_pose
    x_r = (x_d @ R_d.T + C_d - C_r) @ R_r                    # world, then the rgb camera (R_cw^T (X - C))
    front = x_r[:, 2] > 0.05
    x_r = x_r[front]
    pu = K[0, 0] * x_r[:, 0] / x_r[:, 2] + K[0, 2]
    pv = K[1, 1] * x_r[:, 1] / x_r[:, 2] + K[1, 2]
    zmm = np.round(x_r[:, 2] * 1000.0)
    out = np.full(H * W, np.inf)
    for du in (0, 1):
        for dv in (0, 1):
            iu, iv = np.floor(pu).astype(int) + du, np.floor(pv).astype(int) + dv
            ok = (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
            np.minimum.at(out, iv[ok] * W + iu[ok], zmm[ok])
    out = np.where(np.isfinite(out), out, 0).reshape(H, W)
    return np.clip(out, 0, 65535).astype(np.uint16)
