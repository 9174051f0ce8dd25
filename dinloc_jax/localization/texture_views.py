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

    return jax.jit(jax.vmap(lambda c, d, K, R, t, im, dp, K_db, R_db, t_db: project_colours(
        c, d, K, R, t, im, dp, K_db, R_db, t_db, tolerance_m), in_axes=(0, 0, None, 0, 0, 0, 0, None, 0, 0)))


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
    Returns the textured images (m, h, w, C) float32 and which pixels took a database value (m, h, w)."""
    src = [views(R_i, t_i) for R_i, t_i in zip(R, t)]
    f32 = lambda a: jnp.asarray(np.asarray(a), jnp.float32)     # noqa: E731
    out, seen = _texture_kernel(float(tolerance_m))(
        f32(images), f32(depth), f32(K_render), f32(R), f32(t), jnp.asarray(np.stack([s[0] for s in src])),
        f32(np.stack([s[1] for s in src])), f32(K_db), f32(np.stack([s[2] for s in src])),
        f32(np.stack([s[3] for s in src])))
    return np.asarray(out), np.asarray(seen)
