"""Pinhole camera: projection, back-projection, camera centres and pose errors.

Conventions (library-wide): a pose is world-to-camera, x_cam = R @ X + t; the camera centre is
C = -R^T t (paper Eq. 1); camera axes as OpenCV (x right, y down, z forward); pixel (u, v) =
(column, row) with the centre of the top-left pixel at (0, 0). Units: metres, radians inside,
degrees in reports. All functions are pure, jit-able and vmap-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


def project(K: Float[Array, "3 3"], R: Float[Array, "3 3"], t: Float[Array, "3"],
            X: Float[Array, "N 3"]) -> tuple[Float[Array, "N 2"], Float[Array, "N"]]:
    """World points X (N, 3) m -> pixels uv (N, 2) and camera depth z (N,) m.

    Points with z <= 0 (behind the camera) get uv computed with |z| clamped away from 0:
    check `z > 0` before using their uv.
    """
    x_cam = X @ R.T + t
    z = x_cam[:, 2]
    z_safe = jnp.where(jnp.abs(z) < 1e-12, 1e-12, z)
    xn = x_cam[:, :2] / z_safe[:, None]
    uv = xn @ K[:2, :2].T + K[:2, 2]
    return uv, z


def backproject(K: Float[Array, "3 3"], uv: Float[Array, "N 2"], z: Float[Array, "N"]) -> Float[Array, "N 3"]:
    """Pixels uv (N, 2) with depth z (N,) m (along the optical axis) -> camera-frame points (N, 3)."""
    ones = jnp.ones_like(uv[:, :1])
    rays = jnp.linalg.solve(K, jnp.concatenate([uv, ones], axis=1).T).T
    return rays * z[:, None]


def camera_center(R: Float[Array, "3 3"], t: Float[Array, "3"]) -> Float[Array, "3"]:
    """C = -R^T t (m)."""
    return -R.T @ t


def rotation_angle(R_a: Float[Array, "3 3"], R_b: Float[Array, "3 3"]) -> Float[Array, ""]:
    """Angle (rad) of R_a^T R_b: arccos((trace - 1) / 2), evaluated as the equivalent atan2 of
    the skew and trace parts, which stays accurate near 0 and pi in float32."""
    M = R_a.T @ R_b
    c = (jnp.trace(M) - 1.0) / 2.0
    w = jnp.stack([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]) / 2.0
    s = jnp.sqrt(jnp.sum(w * w) + 1e-30)
    return jnp.arctan2(s, jnp.clip(c, -1.0, 1.0))


def pose_error(R_est: Float[Array, "3 3"], t_est: Float[Array, "3"], R_gt: Float[Array, "3 3"],
               t_gt: Float[Array, "3"]) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(position error |C_est - C_gt| in m, rotation error in degrees)."""
    dc = camera_center(R_est, t_est) - camera_center(R_gt, t_gt)
    return jnp.linalg.norm(dc), jnp.rad2deg(rotation_angle(R_est, R_gt))


def skew(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """[v]_x, the cross-product matrix: skew(a) @ b = a x b."""
    return jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]], dtype=v.dtype)


def so3_exp(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rodrigues: rotation matrix of the axis-angle vector w (rad), safe at w = 0."""
    th2 = jnp.sum(w * w)
    th = jnp.sqrt(th2 + 1e-30)
    small = th2 < 1e-8
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / (th2 + 1e-30))
    W = skew(w)
    return jnp.eye(3, dtype=w.dtype) + a * W + b * (W @ W)


def scale_intrinsics(K, old_size: tuple[float, float], new_size: tuple[float, float]):
    """(3, 3) intrinsics of an image resized from old_size = (width, height) to new_size, with pixel
    centres at integers: f' = f s and c' = (c + 0.5) s - 0.5 per axis (s = new / old). The one home
    of this rule: a NumPy K gives NumPy float64, a JAX K (traceable) a JAX array of its dtype."""
    (W, H), (w, h) = old_size, new_size
    is_jax = isinstance(K, jax.Array)
    K = K if is_jax else np.asarray(K, np.float64)
    sx, sy = w / W, h / H
    rows = [[sx * K[0, 0], sx * K[0, 1], (K[0, 2] + 0.5) * w / W - 0.5],
            [sy * K[1, 0], sy * K[1, 1], (K[1, 2] + 0.5) * h / H - 0.5],
            [K[2, 0], K[2, 1], K[2, 2]]]
    return jnp.stack([jnp.stack(r) for r in rows]) if is_jax else np.array(rows, np.float64)
