"""Projective texturing: the colours of database RGB-D images projected onto a render of the map.

A render of the 5 cm TSDF mesh carries its vertex colours: a blurred copy of the scene. Here each
rendered pixel's surface point is lifted with the render's depth, projected into a few database
images, and takes the colour of the one that sees it (its measured depth agrees within a
tolerance) with the smallest angle between its viewing ray and the render's: real colours at the
render's viewpoint and geometry. Pixels no database image sees keep the render's own colour.
Pure JAX (jit / vmap over views of one shape).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from dinloc_jax.localization.refine import _bilinear


def project_colours(render_rgb: Float[Array, "h w C"], render_depth: Float[Array, "h w"], K: Float[Array, "3 3"],
                    R: Float[Array, "3 3"], t: Float[Array, "3"], images: Float[Array, "n H W C"],
                    depths: Float[Array, "n H W"], K_db: Float[Array, "3 3"], R_db: Float[Array, "n 3 3"],
                    t_db: Float[Array, "n 3"], tolerance_m: float = 0.05, relative: float = 0.02
                    ) -> tuple[Float[Array, "h w C"], Bool[Array, "h w"]]:
    """Colours (h, w, C) of a render (render_rgb, render_depth z-depth m, 0 = none; intrinsics K,
    world-to-camera R, t) replaced where one of n database images (images (n, H, W, C), depths
    (n, H, W) z-depth m, 0 = none; intrinsics K_db; poses R_db, t_db) sees the surface point: its
    depth there within tolerance_m + relative x distance of the point's. Per pixel the seeing image
    with the smallest angle between its ray and the render's is used. Also returns which pixels
    took a database colour (h, w)."""
    if images.ndim != 4 or images.shape[0] == 0 or depths.shape != images.shape[:3]:
        raise ValueError(f"project_colours: images must be (n >= 1, H, W, C) and depths (n, H, W); got images "
                         f"{tuple(images.shape)}, depths {tuple(depths.shape)}")
    h, w = render_depth.shape
    dt = render_depth.dtype
    v, u = jnp.meshgrid(jnp.arange(h, dtype=dt), jnp.arange(w, dtype=dt), indexing="ij")
    z = render_depth.ravel()
    has = z > 0
    x_cam = jnp.stack([(u.ravel() - K[0, 2]) / K[0, 0] * z, (v.ravel() - K[1, 2]) / K[1, 1] * z, z], 1)
    X = (x_cam - t) @ R                                        # (N, 3) world
    C = -R.T @ t
    ray = X - C
    ray = ray / jnp.maximum(jnp.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
    Hd, Wd = depths.shape[1:]

    def one_view(img, dep, R_i, t_i):
        xc = X @ R_i.T + t_i
        zi = xc[:, 2]
        zs = jnp.where(zi > 1e-3, zi, 1.0)
        ui, vi = K_db[0, 0] * xc[:, 0] / zs + K_db[0, 2], K_db[1, 1] * xc[:, 1] / zs + K_db[1, 2]
        inside = (zi > 1e-3) & (ui >= 0) & (ui <= Wd - 1) & (vi >= 0) & (vi <= Hd - 1)
        measured = dep[jnp.clip(jnp.rint(vi), 0, Hd - 1).astype(jnp.int32),
                       jnp.clip(jnp.rint(ui), 0, Wd - 1).astype(jnp.int32)]
        sees = inside & (measured > 0) & (jnp.abs(measured - zi) <= tolerance_m + relative * zi)
        ray_i = X + (R_i.T @ t_i)
        cos = jnp.sum(ray * ray_i, 1) / jnp.maximum(jnp.linalg.norm(ray_i, axis=1), 1e-9)
        return _bilinear(img, jnp.stack([ui, vi], 1))[0], sees, cos

    cols, sees, cos = [], [], []
    for i in range(images.shape[0]):                           # n is small (a few views)
        c, s, a = one_view(images[i].astype(dt), depths[i].astype(dt), R_db[i].astype(dt), t_db[i].astype(dt))
        cols.append(c), sees.append(s & has), cos.append(jnp.where(s & has, a, -2.0))
    cos = jnp.stack(cos)                                       # (n, N)
    best = jnp.argmax(cos, 0)
    seen = jnp.any(jnp.stack(sees), 0)
    chosen = jnp.take_along_axis(jnp.stack(cols), best[None, :, None], 0)[0]
    out = jnp.where(seen[:, None], chosen, render_rgb.reshape(-1, render_rgb.shape[-1]).astype(dt))
    return out.reshape(h, w, -1), seen.reshape(h, w)

