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


BOX_ROUND = 16      # voxels: a batch's box edge is rounded up to a multiple of this (fewer compilations)


@partial(jax.jit, static_argnames=("box",))
def _integrate_boxes(tsdf_sum, weight, color_sum, origin, voxel_size, box, starts, K, R, t, depth, rgb, trunc):
    """Fuse a batch of images (B, h, w) into the volume (X, Y, Z) with a scan over images; image b
    updates only the box of `box` voxels at starts[b] (B, 3), which holds every voxel it can update
    (`_frustum_boxes`), so the sums equal a fusion over the whole volume."""
    h, w = depth.shape[1:]
    local = jnp.stack(jnp.meshgrid(*(jnp.arange(n, dtype=jnp.int32) for n in box), indexing="ij"), -1)

    def step(carry, image):
        ts, wt, cs = carry
        Ri, ti, di, ci, st = image
        idx = local + st
        px, py, pz = (origin[k] + (idx[..., k].astype(jnp.float32) + 0.5) * voxel_size for k in range(3))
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
        at3, at4 = (st[0], st[1], st[2]), (st[0], st[1], st[2], 0)
        ts = jax.lax.dynamic_update_slice(ts, jax.lax.dynamic_slice(ts, at3, box) + okf * val, at3)
        wt = jax.lax.dynamic_update_slice(wt, jax.lax.dynamic_slice(wt, at3, box) + okf, at3)
        cs = jax.lax.dynamic_update_slice(
            cs, jax.lax.dynamic_slice(cs, at4, (*box, 3)) + okf[..., None] * ci.reshape(-1, 3)[pix], at4)
        return (ts, wt, cs), None

    (tsdf_sum, weight, color_sum), _ = jax.lax.scan(step, (tsdf_sum, weight, color_sum),
                                                    (R, t, depth, rgb, starts))
    return tsdf_sum, weight, color_sum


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
    none), rgb (B, h, w, 3) uint8. trunc defaults to 3 voxels. Returns the updated volume. Each
    image visits only the box of voxels its frustum reaches (`_frustum_boxes`; the batch's largest,
    rounded up), not the whole grid: the same sums, several times faster in a building."""
    trunc = 3 * volume.voxel_size if trunc is None else trunc
    dims = tuple(int(d) for d in volume.weight.shape)
    lo, hi = _frustum_boxes(K, R, t, np.asarray(depth), trunc, np.asarray(volume.origin, np.float64),
                            float(volume.voxel_size), dims)
    size = (hi - lo).max(0)
    box = tuple(int(min(d, max(BOX_ROUND, -(-int(n) // BOX_ROUND) * BOX_ROUND))) for n, d in zip(size, dims))
    starts = np.minimum(lo, np.asarray(dims) - np.asarray(box)).astype(np.int32)
    out = _integrate_boxes(jnp.asarray(volume.tsdf_sum), jnp.asarray(volume.weight), jnp.asarray(volume.color_sum),
                           jnp.asarray(volume.origin), jnp.float32(volume.voxel_size), box, jnp.asarray(starts),
                           jnp.asarray(K, jnp.float32), jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32),
                           jnp.asarray(depth, jnp.float32), jnp.asarray(rgb, jnp.float32) / 255.0,
                           jnp.float32(trunc))
    ts, wt, cs = (np.asarray(a) for a in out)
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
