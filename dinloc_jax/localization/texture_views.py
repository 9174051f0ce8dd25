"""Database images as textures: the views nearest a pose, and their values projected onto renders
of the map where they see the same surface (`rendering.texturing`)."""

from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.rendering.texturing import project_colours


@lru_cache(maxsize=None)
def _texture_kernel(tolerance_m: float):

    return jax.jit(lambda c, d, K, R, t, im, dp, K_db, R_db, t_db: project_colours(
        c, d, K, R, t, im, dp, K_db, R_db, t_db, tolerance_m))


def nearest_views(R_db: np.ndarray, t_db: np.ndarray, R: np.ndarray, t: np.ndarray, n: int,
                  metres_per_degree: float = 0.02) -> np.ndarray:
    """Indices (n,) of the database views (R_db (N, 3, 3), t_db (N, 3) world-to-camera) nearest
    the pose (R, t): camera-centre distance plus `metres_per_degree` x the angle between the
    optical axes (so the cutouts of one panorama rank by direction)."""
    centres = -np.einsum("nji,nj->ni", R_db, t_db)
    angle = np.degrees(np.arccos(np.clip(R_db[:, 2] @ R[2], -1.0, 1.0)))
    cost = np.linalg.norm(centres - (-R.T @ t), axis=1) + metres_per_degree * angle
    return np.argsort(cost, kind="stable")[:n]


class DatabaseImages:
    """Grey (or, with `colour`, uint8 RGB) and depth images of a dataset's database views (names (N,),
    world-to-camera R (N, 3, 3), t (N, 3)) read on demand, the last `keep` kept in memory: the
    source of projected textures."""

    def __init__(self, dataset, names: list[str], R: np.ndarray, t: np.ndarray, keep: int = 128,
                 colour: bool = False):
        self.dataset, self.names, self.R, self.t, self.keep = dataset, list(names), R, t, keep
        self.colour = colour
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def grey_depth(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Grey (H, W, 1) float32 in [0, 1] (with `colour`: RGB (H, W, 3) uint8, a quarter of the
        memory) and depth (H, W) m of database view i."""
        import cv2

        if i in self._cache:
            self._cache.move_to_end(i)
        else:
            name = self.names[i]
            rgb = self.dataset.read_rgb("db", name)
            image = rgb if self.colour else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None].astype(np.float32) / 255.0
            self._cache[i] = (image, self.dataset.read_depth("db", name))
            if len(self._cache) > self.keep:
                self._cache.popitem(last=False)
        return self._cache[i]

    def nearest(self, n: int):
        """A `texture_views` function: the n views nearest a pose (`nearest_views`) as (images
        (n, H, W, 1), or (n, H, W, 3) with `colour`, depths (n, H, W), R (n, 3, 3), t (n, 3))."""
        def views(R: np.ndarray, t: np.ndarray):
            idx = nearest_views(self.R, self.t, R, t, n)
            images = [self.grey_depth(int(i)) for i in idx]
            return np.stack([g for g, _ in images]), np.stack([d for _, d in images]), self.R[idx], self.t[idx]
        return views


def texture_renders(images: np.ndarray, depth: np.ndarray, K_render: np.ndarray, R: np.ndarray, t: np.ndarray,
                    views, K_db: np.ndarray, tolerance_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Projective texturing (`dinloc_jax.rendering.texturing`) of m renders images (m, h, w, C) float,
    depth (m, h, w) m at poses R (m, 3, 3), t (m, 3): `views(R_i, t_i)` gives the database images
    to take values from, (images (n, H, W, C) float in [0, 1] or uint8, depths (n, H, W) m, R (n, 3, 3), t (n, 3)).
    Returns the textured images (m, h, w, C) float32 and which pixels took a database value (m, h, w).
    One kernel call per render (one compilation per image size, whatever m; faster on a CPU than a
    vmap over the renders)."""
    kernel = _texture_kernel(float(tolerance_m))
    f32 = lambda a: jnp.asarray(np.asarray(a), jnp.float32)     # noqa: E731
    K_r, K_d = f32(K_render), f32(K_db)
    out, seen = [], []
    for i, (R_i, t_i) in enumerate(zip(R, t)):
        src_images, src_depths, src_R, src_t = views(R_i, t_i)
        o, s = kernel(f32(images[i]), f32(depth[i]), K_r, f32(R_i), f32(t_i), jnp.asarray(src_images),
                      f32(src_depths), K_d, f32(src_R), f32(src_t))
        out.append(np.asarray(o)), seen.append(np.asarray(s))
    if not out:
        return np.zeros((0, *np.shape(images)[1:]), np.float32), np.zeros((0, *np.shape(depth)[1:]), bool)
    return np.stack(out), np.stack(seen)
