"""TSDF fusion (`geometry.tsdf`): the frustum-box kernel against a whole-grid NumPy float64
reference on random cameras and depth, an analytic plane, and edge cases."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dinloc_jax.geometry.tsdf import _frustum_boxes, empty_volume, extract_mesh, integrate

K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
W, H = 64, 48


def _reference(volume, K, R, t, depth, rgb, trunc):
    """Projective TSDF over every voxel, float64, one image after another."""
    ts, wt, cs = (np.asarray(a, np.float64).copy() for a in (volume.tsdf_sum, volume.weight, volume.color_sum))
    dims = ts.shape
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in dims), indexing="ij"), -1).reshape(-1, 3)
    P = volume.origin + (idx + 0.5) * volume.voxel_size
    for Ri, ti, di, ci in zip(R, t, depth, rgb):
        x = P @ Ri.T + ti
        z = x[:, 2]
        zs = np.where(z > 1e-3, z, 1.0)
        u = np.round(K[0, 0] * x[:, 0] / zs + K[0, 2]).astype(int)
        v = np.round(K[1, 1] * x[:, 1] / zs + K[1, 2]).astype(int)
        inside = (z > 1e-3) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = np.where(inside, di[np.clip(v, 0, H - 1), np.clip(u, 0, W - 1)], 0.0)
        ok = inside & (d > 0) & (d - z > -trunc)
        val = np.clip((d - z) / trunc, -1, 1)
        ts.reshape(-1)[ok] += val[ok]
        wt.reshape(-1)[ok] += 1
        cs.reshape(-1, 3)[ok] += ci.reshape(-1, 3)[(v * W + u)[ok]] / 255.0
    return ts, wt, cs


def _look_at(C, target, rng):
    f = (target - C) / np.linalg.norm(target - C)
    up = np.array([0.0, 0.0, 1.0]) + 0.1 * rng.normal(size=3)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f])          # rows: camera x, y (down), z (forward) in the world
    return R, -R @ C


def test_fusion_equals_the_whole_grid_reference(seed):
    rng = np.random.default_rng(seed)
    vol = empty_volume(np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 1.0]), 0.1)
    Rs, ts = zip(*[_look_at(rng.uniform(-1.5, 1.5, 3) * [1, 1, 0.5], rng.uniform(-0.5, 0.5, 3), rng)
                   for _ in range(5)])
    R, t = np.stack(Rs), np.stack(ts)
    depth = rng.uniform(0.5, 3.0, (5, H, W)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0                   # missing depth
    depth[3] = 0.0                                               # an image without any
    rgb = rng.integers(0, 256, (5, H, W, 3), dtype=np.uint8)
    out = integrate(vol, K, R, t, depth, rgb)
    ref = _reference(vol, K, R, t, depth, rgb, 0.3)
    # float32 against float64: a voxel whose centre projects onto a pixel border may take the
    # neighbouring pixel (random depth: a different value); such voxels are rare, dropped updates are not
    differ = (out.weight != ref[1]) | ~np.isclose(out.tsdf_sum, ref[0], atol=1e-4) | ~np.isclose(
        out.color_sum, ref[2], atol=1e-4).all(-1)
    assert differ.mean() < 1e-3, f"{differ.mean():.2%} of the voxels differ (pixel-border rounding only)"
    assert ref[1].sum() > 1000                                   # the test fuses something
    # each image's box holds every voxel it updates
    lo, hi = _frustum_boxes(K, R, t, depth, 0.3, vol.origin.astype(np.float64), 0.1, vol.weight.shape)
    for b in range(5):
        alone = _reference(vol, K, R[b:b + 1], t[b:b + 1], depth[b:b + 1], rgb[b:b + 1], 0.3)[1]
        ix = np.argwhere(alone > 0)
        assert len(ix) == 0 or (np.all(ix >= lo[b]) and np.all(ix < hi[b])), f"image {b} updates outside its box"
    assert np.all(lo[3] == hi[3])                                # no depth: an empty box


def test_a_plane_fuses_to_a_mesh_on_the_plane():
    vol = empty_volume(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 3.0]), 0.05)
    R = np.diag([1.0, -1.0, -1.0])                               # looking down -z from z = 3 m
    views = [(R, -R @ np.array([dx, dy, 3.0])) for dx, dy in [(0, 0), (0.2, 0), (0, 0.2), (-0.2, -0.1)]]
    R_b, t_b = np.stack([r for r, _ in views]), np.stack([t for _, t in views])
    # depth of the plane z = 1 seen from height 3: 2 m everywhere
    depth = np.full((4, H, W), 2.0, np.float32)
    rgb = np.full((4, H, W, 3), 200, np.uint8)
    v, f, c = extract_mesh(integrate(vol, K, R_b, t_b, depth, rgb))
    assert len(f) > 100
    on = np.abs(v[:, 2] - 1.0) <= 0.026                          # within half a voxel of the plane
    assert on.mean() > 0.4
    # the rest is the truncation's back boundary (observed voxels end 3 voxels behind the surface,
    # and marching cubes closes them there): never in front of the plane, never past trunc
    assert np.all(v[:, 2] <= 1.026) and np.all(v[:, 2] >= 1.0 - 0.15 - 0.026)
    assert np.mean(np.abs(c[on].astype(int) - 200) <= 1) > 0.9   # (the rim blends with unobserved voxels)


def test_nothing_to_fuse_leaves_the_volume_alone(seed):
    rng = np.random.default_rng(seed)
    vol = empty_volume(np.zeros(3), np.ones(3), 0.1)
    R = Rotation.random(2, random_state=rng).as_matrix()
    t = -np.einsum("nij,nj->ni", R, rng.uniform(5, 6, (2, 3)))  # far away
    out = integrate(vol, K, R, t, np.zeros((2, H, W), np.float32), np.zeros((2, H, W, 3), np.uint8))
    assert not out.weight.any() and not out.tsdf_sum.any() and not out.color_sum.any()
    assert len(extract_mesh(out)[1]) == 0
