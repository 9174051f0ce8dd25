"""Depth registered to the colour image: moved in time (TUM's depth frame is taken up to ~20 ms
before or after its colour frame) or across sensors (7-Scenes' depth comes from the Kinect's
depth camera, a few centimetres beside the colour camera and with another focal length).

- `pose_interpolator(times, values)`: t -> (R_cw, C) between ground-truth samples.
- `reproject_depth(depth, K_from, K_to, R, t)`: a depth image seen from another camera.
- `register_depth_in_time(depth, K, depth_pose, rgb_pose)`: the depth image moved to the colour time.
- `KINECT_DEPTH_TO_COLOUR`: the Kinect v1 depth-to-colour extrinsics 7-Scenes' tools use.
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


# The Kinect v1 depth-to-colour rigid transform (x_colour = R x_depth + t, metres) of the LIRIS
# calibration (projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html), the one the
# 7-Scenes tools of DSAC* and the pseudo-ground-truth study register 7-Scenes depth with: the colour
# camera 2.56 cm beside the depth camera, turned by 0.65 deg.
KINECT_DEPTH_TO_COLOUR = (
    np.array([[9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03],
              [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03],
              [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01]]),
    np.array([-2.5558943178152542e-02, 1.0109636268061706e-04, 2.0318321729487039e-03]),
)


def reproject_depth(depth_mm: np.ndarray, K_from: np.ndarray, K_to: np.ndarray, R: np.ndarray,
                    t: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """Depth (H, W) uint16 mm seen by a camera with intrinsics `K_from`, as seen by another with
    `K_to` whose coordinates are x_to = R x_from + t (metres): every measured pixel back-projected,
    carried over and splatted to the 2 x 2 nearest pixels of the (W', H') = `size` (default the
    same) image with a z-buffer (the nearest surface wins); 0 = no measurement, in and out."""
    H, W = depth_mm.shape
    W2, H2 = size or (W, H)
    v, u = np.nonzero(depth_mm)
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    x = np.stack([(u - K_from[0, 2]) / K_from[0, 0] * z, (v - K_from[1, 2]) / K_from[1, 1] * z, z], 1)
    x = x @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    x = x[x[:, 2] > 0.05]
    pu = K_to[0, 0] * x[:, 0] / x[:, 2] + K_to[0, 2]
    pv = K_to[1, 1] * x[:, 1] / x[:, 2] + K_to[1, 2]
    zmm = np.round(x[:, 2] * 1000.0)
    out = np.full(H2 * W2, np.inf)
    for du in (0, 1):
        for dv in (0, 1):
            iu, iv = np.floor(pu).astype(int) + du, np.floor(pv).astype(int) + dv
            ok = (iu >= 0) & (iu < W2) & (iv >= 0) & (iv < H2)
            np.minimum.at(out, iv[ok] * W2 + iu[ok], zmm[ok])
    out = np.where(np.isfinite(out), out, 0).reshape(H2, W2)
    return np.clip(out, 0, 65535).astype(np.uint16)


def register_depth_in_time(depth_mm: np.ndarray, K: np.ndarray, depth_pose, rgb_pose) -> np.ndarray:
    """Depth (H, W) uint16 mm taken at the camera pose `depth_pose` (R_cw, C), moved to where the
    colour image was taken (`rgb_pose`) by `reproject_depth`. TUM's depth and colour frames are up
    to ~20 ms apart and the fr1 camera turns at a median 26 deg/s: about half a degree of
    misregistration that the map's 3D points would otherwise carry."""
    (R_d, C_d), (R_r, C_r) = depth_pose, rgb_pose
    # x_r = R_r^T (R_d x_d + C_d - C_r)
    return reproject_depth(depth_mm, K, K, R_r.T @ R_d, R_r.T @ (C_d - C_r))
