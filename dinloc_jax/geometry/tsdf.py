"""TSDF fusion of RGB-D images in JAX and a coloured mesh by marching cubes (scikit-image).

The volume is a dense voxel grid (origin (3,) m, voxel size m, dims (3,) voxels); every image
updates the voxels of its frustum's bounding box in one vectorised step (projective TSDF,
truncation `trunc` m, weight 1 per observation, colours averaged with the same weights).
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


BOX_SIZES = (16, 32, 64, 128, 256, 512, 1024)    # voxels: a box edge is rounded up to one of these (few compilations)


@partial(jax.jit, static_argnames=("box",))
def _box_update(origin, voxel_size, box, start, K, R, t, depth, rgb, trunc):
    """One image's additions to the voxels of the box of `box` voxels at `start` (3,): (tsdf (box),
    weight (box), colour (*box, 3)), zero where the image says nothing (`_frustum_boxes` makes the
    box hold every voxel it can update). depth (h, w) m, rgb (h, w, 3) in [0, 1]."""
    h, w = depth.shape
    idx = jnp.stack(jnp.meshgrid(*(jnp.arange(n, dtype=jnp.int32) for n in box), indexing="ij"), -1) + start
    px, py, pz = (origin[k] + (idx[..., k].astype(jnp.float32) + 0.5) * voxel_size for k in range(3))
    x = R[0, 0] * px + R[0, 1] * py + R[0, 2] * pz + t[0]
    y = R[1, 0] * px + R[1, 1] * py + R[1, 2] * pz + t[1]
    z = R[2, 0] * px + R[2, 1] * py + R[2, 2] * pz + t[2]
    zs = jnp.where(z > 1e-3, z, 1.0)
    u = jnp.round(K[0, 0] * x / zs + K[0, 2]).astype(jnp.int32)
    v = jnp.round(K[1, 1] * y / zs + K[1, 2]).astype(jnp.int32)
    inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    pix = jnp.where(inside, v * w + u, 0)
    d = depth.reshape(-1)[pix]
    sdf = d - z
    okf = (inside & (d > 0) & (sdf > -trunc)).astype(jnp.float32)
    return okf * jnp.clip(sdf / trunc, -1.0, 1.0), okf, okf[..., None] * rgb.reshape(-1, 3)[pix]


def _frustum_boxes(K: np.ndarray, R: np.ndarray, t: np.ndarray, depth: np.ndarray, trunc: float,
                   origin: np.ndarray, voxel_size: float, dims: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per image (R (B, 3, 3), t (B, 3), depth (B, h, w) m) the voxel index range [lo, hi) (B, 3) each
    that holds every voxel the image can update: those on a ray through a pixel with depth d, short of
    d + trunc, lie between the camera centre and the pixel's point at d + trunc (widened by half a
    pixel's footprint there and 1.5 voxels for rounding). Empty (lo = hi) without valid depth."""
    lo_all, hi_all = np.zeros((len(R), 3), np.int64), np.zeros((len(R), 3), np.int64)
    Kinv = np.linalg.inv(np.asarray(K, np.float64))
    for b in range(len(R)):
        v, u = np.nonzero(depth[b] > 0)
        if len(u) == 0:
            continue
        z = depth[b][v, u].astype(np.float64) + trunc
        rays = np.stack([u, v, np.ones_like(u)], 1).astype(np.float64) @ Kinv.T * z[:, None]
        Rb, tb = np.asarray(R[b], np.float64), np.asarray(t[b], np.float64)
        C = -Rb.T @ tb
        X = (rays - tb) @ Rb
        margin = z.max() * 0.5 * np.sqrt(2.0) * np.abs(Kinv[:2, :2]).max() + 1.5 * voxel_size
        lo = np.minimum(X.min(0), C) - margin
        hi = np.maximum(X.max(0), C) + margin
        lo_i = np.clip(np.floor((lo - origin) / voxel_size - 0.5), 0, np.asarray(dims) - 1).astype(np.int64)
        hi_i = np.clip(np.ceil((hi - origin) / voxel_size - 0.5) + 1, 0, np.asarray(dims)).astype(np.int64)
        lo_all[b], hi_all[b] = lo_i, np.maximum(hi_i, lo_i)
    return lo_all, hi_all


def integrate(volume: Volume, K: np.ndarray, R: np.ndarray, t: np.ndarray, depth: np.ndarray, rgb: np.ndarray,
              trunc: float | None = None) -> Volume:
    """Fuse images: K (3, 3), R (B, 3, 3), t (B, 3) world-to-camera, depth (B, h, w) m (0 =
    none), rgb (B, h, w, 3) uint8. trunc defaults to 3 voxels. Returns the updated volume (the
    input's arrays are not changed). Image by image, in order, each visits only the box of voxels
    its frustum reaches (`_frustum_boxes`, edges rounded up to BOX_SIZES), not the whole grid, and
    its additions are summed into the volume in NumPy: the sums of a whole-grid fusion, float32
    addition for addition, several times faster in a building."""
    trunc = 3 * volume.voxel_size if trunc is None else trunc
    dims = np.asarray(volume.weight.shape)
    lo, hi = _frustum_boxes(K, R, t, np.asarray(depth), trunc, np.asarray(volume.origin, np.float64),
                            float(volume.voxel_size), tuple(int(d) for d in dims))
    ts, wt, cs = (np.array(a, np.float32) for a in (volume.tsdf_sum, volume.weight, volume.color_sum))
    origin, voxel, K32 = jnp.asarray(volume.origin), jnp.float32(volume.voxel_size), jnp.asarray(K, jnp.float32)
    colours = np.asarray(jnp.asarray(rgb, jnp.float32) / 255.0)
    for b in range(len(R)):
        if np.any(hi[b] <= lo[b]):
            continue                                        # no valid depth: nothing to add
        box = tuple(int(min(d, next((e for e in BOX_SIZES if e >= n), d))) for n, d in zip(hi[b] - lo[b], dims))
        start = np.minimum(lo[b], dims - np.asarray(box))
        add_t, add_w, add_c = _box_update(origin, voxel, box, jnp.asarray(start, jnp.int32), K32,
                                          jnp.asarray(R[b], jnp.float32), jnp.asarray(t[b], jnp.float32),
                                          jnp.asarray(depth[b], jnp.float32), jnp.asarray(colours[b]),
                                          jnp.float32(trunc))
        at = tuple(slice(int(s), int(s) + n) for s, n in zip(start, box))
        ts[at] += np.asarray(add_t)
        wt[at] += np.asarray(add_w)
        cs[at] += np.asarray(add_c)
    return Volume(volume.origin, volume.voxel_size, ts, wt, cs)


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
