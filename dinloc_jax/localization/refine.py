"""Featuremetric pose refinement: Levenberg-Marquardt on SE(3) against a reference RGB-D view.

The reference view (a database image with its measured depth and known pose, or a render of the
map mesh with its depth) is lifted to 3D points on a pixel grid; the query pose T = (R, t) is
optimised so that dense features of the query, sampled bilinearly at the re-projections of those
points, agree with the reference's features at the points (PixLoc's residual, Sarlin et al. CVPR
2021, here without a learned network). Features: standardised, smoothed intensity and its two
gradients (or dense RootSIFT), per level of an image pyramid (coarse to fine). Robust loss: Cauchy
on each point's squared residual (IRLS weights 1 / (1 + s / c^2)). Optional anchors: 2D-3D
matches (the PnP inliers) whose Cauchy reprojection cost is added. Step: LM with damping
lambda * diag(H) and the update T <- exp(delta) T (left, world-to-camera), accepted only when the
robust cost decreases (else lambda grows). Query pixels on dynamic masks carry no weight. Pure
JAX: `refine_pose` is jit-able and vmap-able over reference views of one shape.
"""


import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dinloc_jax.geometry.camera import scale_intrinsics, so3_exp
from dinloc_jax.scoring.dsift import dense_rootsift


@dataclass(frozen=True)
class RefineConfig:
    """levels: image scales, coarse to fine; iterations: LM steps a level; grid: reference pixels
    lifted every `grid` pixels (at full resolution); sigma: smoothing (px at each level);
    cauchy: robust scale of a point's squared feature residual; min_points: a level with fewer
    valid points leaves the pose as it is; stop_m / stop_deg: early stop when a step is smaller."""

    levels: tuple[float, ...] = (0.25, 0.5)
    iterations: int = 12
    grid: int = 4
    margin: float = 0.1              # reference pixels this close to the border (x size) are not lifted
    sigma: float = 1.0
    cauchy: float = 0.5
    lost_residual: float = 6.0       # squared feature residual charged to a point that leaves the view
    damping: float = 1e-3
    min_points: int = 10
    stop_m: float = 0.005
    stop_deg: float = 0.05
    features: str = "intensity"      # "intensity" (standardised intensity + gradients) or "dsift" (dense RootSIFT)
    dsift_bin: int = 4               # px at each level: dense RootSIFT's bin size for features="dsift"
    anchor_weight: float = 1.0       # weight of each 2D-3D anchor (a PnP inlier) against one lifted point
    anchor_sigma_px: float = 2.0     # px at full resolution: an anchor's Cauchy scale


class Refined(NamedTuple):
    """R (3, 3), t (3,) refined world-to-camera pose; cost_before / cost_after () mean robust cost
    per lifted point at the finest level (the input pose is returned when the refined one does
    not lower it); steps () accepted LM steps; points () valid points at the finest level;
    success () bool: enough valid points at every level and no non-finite value (on failure
    the input pose is returned unchanged)."""

    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    cost_before: Float[Array, ""]
    cost_after: Float[Array, ""]
    steps: Int[Array, ""]
    points: Int[Array, ""]
    success: Bool[Array, ""]


def _smooth(image: Float[Array, "H W"], sigma: float) -> Float[Array, "H W"]:
    radius = max(1, int(math.ceil(3 * sigma)))
    x = jnp.arange(-radius, radius + 1, dtype=image.dtype)
    k = jnp.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    h, w = image.shape
    p = jnp.pad(image, radius, mode="edge")
    rows = sum(k[i] * p[i:i + h, :] for i in range(2 * radius + 1))
    return sum(k[i] * rows[:, i:i + w] for i in range(2 * radius + 1))


def feature_map(grey: Float[Array, "H W"], keep: Bool[Array, "H W"], scale: float, sigma: float,
                kind: str = "intensity", dsift_bin: int = 4) -> tuple[Float[Array, "h w C"], Bool[Array, "h w"]]:
    """Features (h, w, C) at `scale` x the image size and `keep` at that size. kind "intensity"
    (C = 3): standardised smoothed intensity (over `keep`) and its x and y central differences;
    "dsift" (C = 128): dense RootSIFT at every pixel (`dsift.dense_rootsift`, step 1, bins of
    `dsift_bin` px; pixels too near the border for a descriptor are not kept)."""
    if kind not in ("intensity", "dsift"):
        raise ValueError(f"RefineConfig.features must be 'intensity' or 'dsift', not {kind!r}")
    h, w = grey.shape
    shape = (max(8, int(round(h * scale))), max(8, int(round(w * scale))))
    g = jax.image.resize(grey, shape, method="linear", antialias=True)
    k = jax.image.resize(keep.astype(grey.dtype), shape, method="linear", antialias=True) > 0.99
    if kind == "dsift":

        desc, valid = dense_rootsift(g, bin_size=dsift_bin, step=1)
        b = 3 * dsift_bin // 2
        pad = ((b, shape[0] - b - desc.shape[0]), (b, shape[1] - b - desc.shape[1]))
        desc = jnp.pad(desc, (*pad, (0, 0)))
        return desc, k & jnp.pad(valid, pad)
    g = _smooth(g, sigma)
    n = jnp.maximum(k.sum(), 1)
    mean = jnp.sum(jnp.where(k, g, 0.0)) / n
    std = jnp.sqrt(jnp.sum(jnp.where(k, (g - mean) ** 2, 0.0)) / n + 1e-12)
    g = (g - mean) / jnp.maximum(std, 1e-6)
    gx = jnp.pad((g[:, 2:] - g[:, :-2]) / 2.0, ((0, 0), (1, 1)))
    gy = jnp.pad((g[2:] - g[:-2]) / 2.0, ((1, 1), (0, 0)))
    return jnp.stack([g, 2.0 * gx, 2.0 * gy], -1), k


def _bilinear(fmap: Float[Array, "h w C"], uv: Float[Array, "N 2"]) -> tuple[Float[Array, "N C"], Bool[Array, "N"]]:
    """Bilinear samples of fmap at pixel coordinates uv (N, 2) (pixel centres at integers) and
    whether each lies inside (one pixel from the border)."""
    h, w = fmap.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)
    u, v = jnp.clip(u, 0, w - 1.001), jnp.clip(v, 0, h - 1.001)
    u0, v0 = jnp.floor(u).astype(jnp.int32), jnp.floor(v).astype(jnp.int32)
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    f = (fmap[v0, u0] * (1 - a) * (1 - b) + fmap[v0, u0 + 1] * a * (1 - b)
         + fmap[v0 + 1, u0] * (1 - a) * b + fmap[v0 + 1, u0 + 1] * a * b)
    return f, inside


def lift(depth: Float[Array, "H W"], K: Float[Array, "3 3"], R: Float[Array, "3 3"], t: Float[Array, "3"],
         grid: int, margin: float = 0.0) -> tuple[Float[Array, "N 3"], Float[Array, "N 2"], Bool[Array, "N"]]:
    """World points (N, 3) of the pixels on a `grid`-pixel lattice with depth > 0, at least
    `margin` x the image size from the border; their pixel coordinates (N, 2) in the reference
    view and validity (N,)."""
    H, W = depth.shape
    mh, mw = int(margin * H), int(margin * W)
    v, u = jnp.meshgrid(jnp.arange(mh + grid // 2, H - mh, grid), jnp.arange(mw + grid // 2, W - mw, grid),
                        indexing="ij")
    u, v = u.ravel(), v.ravel()
    z = depth[v, u]
    valid = jnp.isfinite(z) & (z > 0.1)
    z = jnp.where(valid, z, 1.0)
    uv = jnp.stack([u, v], 1).astype(depth.dtype)
    x_cam = jnp.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    X = (x_cam - t) @ R
    return X, uv, valid


def _project(R, t, K_l, X):
    xc = X @ R.T + t
    z = xc[:, 2]
    zs = jnp.where(z > 1e-3, z, 1.0)
    uv = jnp.stack([K_l[0, 0] * xc[:, 0] / zs + K_l[0, 2], K_l[1, 1] * xc[:, 1] / zs + K_l[1, 2]], 1)
    return uv, z > 1e-3


def _retract(R, t, delta):
    dR = so3_exp(delta[:3])
    return dR @ R, dR @ t + delta[3:]


def _level(R, t, K_l, X, f_ref, w_point, fq, keep_q, cfg: RefineConfig, anchors):
    """LM at one level. X (N, 3), f_ref (N, 3) reference features, w_point (N,) 0/1; anchors
    (uv (M, 2) px at this level, X (M, 3), w (M,) 0/1, sigma px at this level): 2D-3D matches
    whose Cauchy reprojection cost joins the featuremetric one (M = 0: none)."""
    c2 = cfg.cauchy ** 2
    uv_a, X_a, w_a, sigma_a = anchors
    lam_a = cfg.anchor_weight

    def anchor_residuals(R, t):
        uv, front = _project(R, t, K_l, X_a)
        return (uv - uv_a) / sigma_a, front & (w_a > 0)

    def anchor_cost(R, t):
        r, ok = anchor_residuals(R, t)
        return lam_a * jnp.sum(jnp.where(ok, jnp.log1p(jnp.sum(r * r, 1)), jnp.where(w_a > 0, 10.0, 0.0)))

    def residuals(R, t):
        uv, front = _project(R, t, K_l, X)
        f, inside = _bilinear(fq, uv)
        k, _ = _bilinear(keep_q[..., None].astype(fq.dtype), uv)
        ok = front & inside & (k[:, 0] > 0.5) & (w_point > 0)
        return f - f_ref, ok

    lost = c2 * math.log1p(cfg.lost_residual / c2)      # the cost of a point that leaves the view
    n_ref = jnp.maximum(jnp.sum(w_point > 0), 1)

    def cost(R, t):
        """Mean robust cost over all lifted points: one that leaves the query view (or falls on a
        dynamic pixel) costs `lost`, so a pose cannot lower the cost by losing points."""
        r, ok = residuals(R, t)
        s = jnp.sum(r * r, 1)
        per_point = jnp.where(ok, c2 * jnp.log1p(s / c2), lost)
        return (jnp.sum(jnp.where(w_point > 0, per_point, 0.0)) + anchor_cost(R, t)) / n_ref, jnp.sum(ok)

    def body(carry):
        i, R, t, lam, c, steps, done = carry
        r, ok = residuals(R, t)
        J = jax.jacfwd(lambda d: residuals(*_retract(R, t, d))[0])(jnp.zeros(6, R.dtype))   # (N, 3, 6)
        s = jnp.sum(r * r, 1)
        w = jnp.where(ok, 1.0 / (1.0 + s / c2), 0.0)
        Jw = J * w[:, None, None]
        H = jnp.einsum("nci,ncj->ij", Jw, J)
        g = jnp.einsum("nci,nc->i", Jw, r)
        # Anchors: the IRLS weight of lam_a log1p(|r|^2) is lam_a / (1 + |r|^2), as that of a
        # feature term c2 log1p(s / c2) is 1 / (1 + s / c2).
        r_a, ok_a = anchor_residuals(R, t)
        J_a = jax.jacfwd(lambda d: anchor_residuals(*_retract(R, t, d))[0])(jnp.zeros(6, R.dtype))
        Jw_a = J_a * jnp.where(ok_a, lam_a / (1.0 + jnp.sum(r_a * r_a, 1)), 0.0)[:, None, None]
        H = H + jnp.einsum("nci,ncj->ij", Jw_a, J_a)
        g = g + jnp.einsum("nci,nc->i", Jw_a, r_a)
        A = H + lam * jnp.diag(jnp.diag(H)) + 1e-9 * jnp.eye(6, dtype=H.dtype)
        delta = -jnp.linalg.solve(A, g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        R_new, t_new = _retract(R, t, delta)
        c_new, n_new = cost(R_new, t_new)
        better = jnp.isfinite(c_new) & (c_new < c) & (n_new >= cfg.min_points)
        R = jnp.where(better, R_new, R)
        t = jnp.where(better, t_new, t)
        small = (jnp.linalg.norm(delta[3:]) < cfg.stop_m) & (jnp.linalg.norm(delta[:3]) < math.radians(cfg.stop_deg))
        return (i + 1, R, t, jnp.where(better, lam * 0.3, lam * 10.0), jnp.where(better, c_new, c),
                steps + better, done | (better & small) | (lam > 1e6))

    c0, n0 = cost(R, t)
    init = (jnp.int32(0), R, t, jnp.asarray(cfg.damping, R.dtype), c0, jnp.int32(0), n0 < cfg.min_points)
    _, R, t, _, c, steps, _ = jax.lax.while_loop(lambda s: (s[0] < cfg.iterations) & ~s[6], body, init)
    return R, t, c0, c, steps, n0


def refine_pose(R: Float[Array, "3 3"], t: Float[Array, "3"], K: Float[Array, "3 3"],
                query_grey: Float[Array, "H W"], query_keep: Bool[Array, "H W"],
                ref_grey: Float[Array, "Hr Wr"], ref_depth: Float[Array, "Hr Wr"], K_ref: Float[Array, "3 3"],
                R_ref: Float[Array, "3 3"], t_ref: Float[Array, "3"], cfg: RefineConfig = RefineConfig(),
                anchor_uv: Float[Array, "M 2"] | None = None, anchor_X: Float[Array, "M 3"] | None = None,
                anchor_valid: Bool[Array, "M"] | None = None) -> Refined:
    """Refines the query's world-to-camera pose (R, t) against one reference RGB-D view.

    query_grey (H, W) in [0, 1] with intrinsics K; query_keep (H, W) bool (False on dynamic
    pixels, left out); ref_grey (Hr, Wr), ref_depth (Hr, Wr) z-depth m (0 = none), K_ref and the
    reference's world-to-camera pose R_ref, t_ref. Optional anchors: query keypoints anchor_uv
    (M, 2) px and their world points anchor_X (M, 3) (e.g. the PnP pose's inliers; anchor_valid
    (M,) bool) whose robust reprojection cost (Cauchy, scale `cfg.anchor_sigma_px`, weight
    `cfg.anchor_weight` each) is added to the featuremetric cost. Returns `Refined` (the input
    pose when fewer than `cfg.min_points` points are valid at a level, or on a non-finite result)."""
    dt = query_grey.dtype
    if anchor_uv is None:
        anchor_uv, anchor_X, anchor_valid = jnp.zeros((0, 2), dt), jnp.zeros((0, 3), dt), jnp.zeros((0,), bool)
    elif anchor_valid is None:
        anchor_valid = jnp.ones(anchor_uv.shape[:1], bool)
    X, uv_ref, valid = lift(ref_depth.astype(dt), K_ref.astype(dt), R_ref.astype(dt), t_ref.astype(dt), cfg.grid,
                            cfg.margin)
    H, W = query_grey.shape
    Hr, Wr = ref_grey.shape
    R0, t0 = R.astype(dt), t.astype(dt)
    Rc, tc = R0, t0
    ok = jnp.bool_(True)
    total_steps = jnp.int32(0)
    c_first = c_last = jnp.asarray(jnp.inf, dt)
    n_last = jnp.int32(0)
    for li, s in enumerate(cfg.levels):
        fq, kq = feature_map(query_grey, query_keep, s, cfg.sigma, cfg.features, cfg.dsift_bin)
        # The reference's features at the query level's pixel size (whatever the reference's own
        # resolution), so that both are smoothed alike and their gradients are in the same units.
        fr, kr = feature_map(ref_grey, jnp.ones_like(ref_grey, bool), s * W / Wr, cfg.sigma, cfg.features,
                             cfg.dsift_bin)
        K_l = scale_intrinsics(K.astype(dt), (W, H), (fq.shape[1], fq.shape[0]))
        sx, sy = fr.shape[1] / Wr, fr.shape[0] / Hr
        uv_level = jnp.stack([(uv_ref[:, 0] + 0.5) * sx - 0.5, (uv_ref[:, 1] + 0.5) * sy - 0.5], 1)
        f_ref, inside = _bilinear(fr, uv_level)
        k_ref, _ = _bilinear(kr[..., None].astype(dt), uv_level)
        w_point = (valid & inside & (k_ref[:, 0] > 0.99)).astype(dt)
        sx_q, sy_q = fq.shape[1] / W, fq.shape[0] / H
        uv_anchor = jnp.stack([(anchor_uv[:, 0] + 0.5) * sx_q - 0.5, (anchor_uv[:, 1] + 0.5) * sy_q - 0.5], 1)
        anchors = (uv_anchor.astype(dt), anchor_X.astype(dt), anchor_valid.astype(dt), cfg.anchor_sigma_px * sx_q)
        Rc, tc, c0, c1, steps, n0 = _level(Rc, tc, K_l, X, f_ref, w_point, fq, kq, cfg, anchors)
        ok = ok & (n0 >= cfg.min_points)
        total_steps = total_steps + steps
        if li == len(cfg.levels) - 1:
            c_last, n_last = c1, n0
            c_first = _level(R0, t0, K_l, X, f_ref, w_point, fq, kq, replace(cfg, iterations=0), anchors)[2]
    ok = ok & jnp.all(jnp.isfinite(Rc)) & jnp.all(jnp.isfinite(tc))
    # The coarse levels lower their own cost; keep their result only if the finest level agrees.
    keep = ok & (c_last <= c_first)
    return Refined(jnp.where(keep, Rc, R0), jnp.where(keep, tc, t0), c_first, jnp.where(keep, c_last, c_first),
                   jnp.where(keep, total_steps, 0), n_last.astype(jnp.int32), ok)
