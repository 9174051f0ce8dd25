"""TSDF fusion of RGB-D images in JAX and a coloured mesh by marching cubes (scikit-image).

The volume is a dense voxel grid (origin (3,) m, voxel size m, dims (3,) voxels); every image
updates every voxel in one vectorised step (projective TSDF, truncation `trunc` m, weight 1 per
observation, colours averaged with the same weights).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np


@dataclass
class Volume:
    origin: np.ndarray       # (3,) m, corner of voxel (0, 0, 0)
    voxel_size: float        # m
    tsdf_sum: np.ndarray     # (X, Y, Z) sum of weighted truncated SDF in [-1, 1]
    weight: np.ndarray       # (X, Y, Z)
    color_sum: np.ndarray    # (X, Y, Z, 3) weighted RGB in [0, 1]


def empty_volume(lower: np.ndarray, upper: np.ndarray, voxel_size: float) -> Volume:
    dims = np.maximum(np.ceil((np.asarray(upper) - np.asarray(lower)) / voxel_size).astype(int), 2)
    return Volume(np.asarray(lower, np.float32), float(voxel_size), np.zeros(dims, np.float32),
                  np.zeros(dims, np.float32), np.zeros((*dims, 3), np.float32))


@partial(jax.jit, static_argnames=("dims",))
def _integrate(tsdf_sum, weight, color_sum, origin, voxel_size, dims, K, R, t, depth, rgb, trunc):
    """Fuse a batch of images (B, h, w) into flat voxel arrays (N,), with a scan over images.
    Voxel centres are recomputed from the flat index inside the fused loop (no (N, 3) array)."""
    h, w = depth.shape[1:]
    flat = jnp.arange(dims[0] * dims[1] * dims[2], dtype=jnp.int32)
    iz = flat % dims[2]
    iy = (flat // dims[2]) % dims[1]
    ix = flat // (dims[1] * dims[2])

    def step(carry, image):
        ts, wt, cs = carry
        Ri, ti, di, ci = image
        px = origin[0] + (ix.astype(jnp.float32) + 0.5) * voxel_size
        py = origin[1] + (iy.astype(jnp.float32) + 0.5) * voxel_size
        pz = origin[2] + (iz.astype(jnp.float32) + 0.5) * voxel_size
        x = Ri[0, 0] * px + Ri[0, 1] * py + Ri[0, 2] * pz + ti[0]
        y = Ri[1, 0] * px + Ri[1, 1] * py + Ri[1, 2] * pz + ti[1]
        z = Ri[2, 0] * px + Ri[2, 1] * py + Ri[2, 2] * pz + ti[2]
        zs = jnp.where(z > 1e-3, z, 1.0)
        u = jnp.round(K[0, 0] * x / zs + K[0, 2]).astype(jnp.int32)
        v = jnp.round(K[1, 1] * y / zs + K[1, 2]).astype(jnp.int32)
        inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        pix = jnp.where(inside, v * w + u, 0)
        d = di.reshape(-1)[pix]
        sdf = d - z
        ok = inside & (d > 0) & (sdf > -trunc)
        okf = ok.astype(jnp.float32)
        val = jnp.clip(sdf / trunc, -1.0, 1.0)
        return (ts + okf * val, wt + okf, cs + okf[:, None] * ci.reshape(-1, 3)[pix]), None

    (tsdf_sum, weight, color_sum), _ = jax.lax.scan(step, (tsdf_sum, weight, color_sum), (R, t, depth, rgb))
    return tsdf_sum, weight, color_sum


def integrate(volume: Volume, K: np.ndarray, R: np.ndarray, t: np.ndarray, depth: np.ndarray, rgb: np.ndarray,
              trunc: float | None = None) -> Volume:
    """Fuse images: K (3, 3), R (B, 3, 3), t (B, 3) world-to-camera, depth (B, h, w) m (0 =
    none), rgb (B, h, w, 3) uint8. trunc defaults to 3 voxels. Returns the updated volume."""
    trunc = 3 * volume.voxel_size if trunc is None else trunc
    dims = tuple(int(d) for d in volume.weight.shape)
    out = _integrate(jnp.asarray(volume.tsdf_sum.reshape(-1)), jnp.asarray(volume.weight.reshape(-1)),
                     jnp.asarray(volume.color_sum.reshape(-1, 3)), jnp.asarray(volume.origin),
                     jnp.float32(volume.voxel_size), dims, jnp.asarray(K, jnp.float32), jnp.asarray(R, jnp.float32),
                     jnp.asarray(t, jnp.float32), jnp.asarray(depth, jnp.float32),
                     jnp.asarray(rgb, jnp.float32) / 255.0, jnp.float32(trunc))
    ts, wt, cs = (np.asarray(a) for a in out)
    return Volume(volume.origin, volume.voxel_size, ts.reshape(dims), wt.reshape(dims), cs.reshape(*dims, 3))


def extract_mesh(volume: Volume) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero level set of the fused TSDF: vertices (V, 3) m, faces (F, 3) int32, colours (V, 3)
    uint8. Only observed voxels take part (no surface against unobserved space)."""
    from scipy.ndimage import map_coordinates
    from skimage.measure import marching_cubes

    observed = volume.weight > 0
    if observed.sum() < 8:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8)
    tsdf = np.where(observed, volume.tsdf_sum / np.maximum(volume.weight, 1e-6), 1.0)
    try:
        verts, faces, _, _ = marching_cubes(tsdf, level=0.0, mask=observed)
    except (ValueError, RuntimeError):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8)
    color = volume.color_sum / np.maximum(volume.weight, 1e-6)[..., None]
    cols = np.stack([map_coordinates(color[..., c], verts.T, order=1, mode="nearest") for c in range(3)], -1)
    vertices = (volume.origin + (verts + 0.5) * volume.voxel_size).astype(np.float32)
    return vertices, faces.astype(np.int32), np.clip(np.rint(cols * 255), 0, 255).astype(np.uint8)
