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


def project_colours(render_rgb: Float[Array, "h w C"], render_depth: Float[Array, "h w"], K: Float[Array, "3 3"],
                    R: Float[Array, "3 3"], t: Float[Array, "3"], images: Array,
                    depths: Float[Array, "n H W"], K_db: Float[Array, "3 3"], R_db: Float[Array, "n 3 3"],
                    t_db: Float[Array, "n 3"], tolerance_m: float = 0.05, relative: float = 0.02
                    ) -> tuple[Float[Array, "h w C"], Bool[Array, "h w"]]:
    """Colours (h, w, C) of a render (render_rgb, render_depth z-depth m, 0 = none; intrinsics K,
    world-to-camera R, t) replaced where one of n database images (images (n, H, W, C) float, or
    uint8 read as / 255; depths (n, H, W) z-depth m, 0 = none; intrinsics K_db; poses R_db, t_db)
    sees the surface point: its depth there within tolerance_m + relative x distance of the
    point's. Per pixel the seeing image with the smallest angle between its ray and the render's
    is used. Also returns which pixels took a database colour (h, w)."""
    if images.ndim != 4 or images.shape[0] == 0 or depths.shape != images.shape[:3]:
        raise ValueError(f"project_colours: images must be (n >= 1, H, W, C) and depths (n, H, W); got images "
                         f"{tuple(images.shape)}, depths {tuple(depths.shape)}")
    h, w = render_depth.shape
    dt = render_depth.dtype
    v, u = jnp.meshgrid(jnp.arange(h, dtype=dt), jnp.arange(w, dtype=dt), indexing="ij")
    z = render_depth.ravel()
    has = z > 0
    # Component-wise (N,) arrays: XLA fuses these loops; (N, 3) @ (3, 3) products it does not.
    xc = [(u.ravel() - K[0, 2]) / K[0, 0] * z, (v.ravel() - K[1, 2]) / K[1, 1] * z, z]
    d = [xc[k] - t[k] for k in range(3)]
    X = [R[0, k] * d[0] + R[1, k] * d[1] + R[2, k] * d[2] for k in range(3)]     # world, R^T (x_cam - t)
    C = -R.T @ t
    ray = [X[k] - C[k] for k in range(3)]
    norm = jnp.maximum(jnp.sqrt(ray[0] ** 2 + ray[1] ** 2 + ray[2] ** 2), 1e-9)
    ray = [r / norm for r in ray]
    Hd, Wd = depths.shape[1:]

    # A running best over the n database images (strictly greater: the first of equals, as argmax),
    # not (n, N) stacks: ~1.5x faster on a CPU, the same values.
    best_cos = jnp.full(z.shape, -jnp.inf, dt)
    best_u, best_v = jnp.zeros(z.shape, dt), jnp.zeros(z.shape, dt)
    best = jnp.zeros(z.shape, jnp.int32)
    seen = jnp.zeros(z.shape, bool)
    for i in range(images.shape[0]):                           # n is small (a few views)
        dep, R_i, t_i = depths[i].astype(dt).ravel(), R_db[i].astype(dt), t_db[i].astype(dt)
        xi, yi, zi = (R_i[k, 0] * X[0] + R_i[k, 1] * X[1] + R_i[k, 2] * X[2] + t_i[k] for k in range(3))
        zs = jnp.where(zi > 1e-3, zi, 1.0)
        ui, vi = K_db[0, 0] * xi / zs + K_db[0, 2], K_db[1, 1] * yi / zs + K_db[1, 2]
        inside = (zi > 1e-3) & (ui >= 0) & (ui <= Wd - 1) & (vi >= 0) & (vi <= Hd - 1)
        measured = dep[jnp.clip(jnp.rint(vi), 0, Hd - 1).astype(jnp.int32) * Wd
                       + jnp.clip(jnp.rint(ui), 0, Wd - 1).astype(jnp.int32)]
        sees = inside & has & (measured > 0) & (jnp.abs(measured - zi) <= tolerance_m + relative * zi)
        C_i = -R_i.T @ t_i
        ray_i = [X[k] - C_i[k] for k in range(3)]
        cos = ((ray[0] * ray_i[0] + ray[1] * ray_i[1] + ray[2] * ray_i[2])
               / jnp.maximum(jnp.sqrt(ray_i[0] ** 2 + ray_i[1] ** 2 + ray_i[2] ** 2), 1e-9))
        score = jnp.where(sees, cos, -2.0)
        better = score > best_cos
        best_cos, best = jnp.where(better, score, best_cos), jnp.where(better, i, best)
        best_u, best_v = jnp.where(better, ui, best_u), jnp.where(better, vi, best_v)
        seen = seen | sees
    chosen = _bilinear_from(images, best, best_u, best_v, dt)  # one lookup per pixel, in the chosen view only
    if jnp.issubdtype(images.dtype, jnp.integer):
        chosen = chosen / 255.0
    out = jnp.where(seen[:, None], chosen, render_rgb.reshape(-1, render_rgb.shape[-1]).astype(dt))
    return out.reshape(h, w, -1), seen.reshape(h, w)


def _bilinear_from(images: Array, view: Array, u: Float[Array, "N"], v: Float[Array, "N"], dtype
                   ) -> Float[Array, "N C"]:
    """Bilinear samples (N, C) in `dtype` of images[view[k]] (images (n, H, W, C), any dtype) at
    (u[k], v[k]) (pixel centres at integers), clamped to the image like `refine._bilinear`; the taps
    are gathered from the flattened stack (one index per tap)."""
    _, Hd, Wd, channels = images.shape
    u, v = jnp.clip(u, 0, Wd - 1.001), jnp.clip(v, 0, Hd - 1.001)
    u0, v0 = jnp.floor(u).astype(jnp.int32), jnp.floor(v).astype(jnp.int32)
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    flat, corner = images.reshape(-1, channels), (view * Hd + v0) * Wd + u0
    tap = lambda offset: flat[corner + offset].astype(dtype)     # noqa: E731
    return tap(0) * (1 - a) * (1 - b) + tap(1) * a * (1 - b) + tap(Wd) * (1 - a) * b + tap(Wd + 1) * a * b
