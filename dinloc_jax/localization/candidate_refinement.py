"""Batched featuremetric refinement of candidate poses (`refine.refine_pose` over the candidates),
and the PnP-inlier bookkeeping that decides whether a refined pose is kept."""

from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.localization.refine import refine_pose
from dinloc_jax.localization.stage_types import Correspondences, RefinedPoses
from dinloc_jax.localization.texture_views import texture_renders


@lru_cache(maxsize=None)
def _refine_kernel(cfg):

    return jax.jit(jax.vmap(lambda R, t, K, q, keep, g, d, K_r, R_r, t_r, a_uv, a_X, a_v: refine_pose(
        R, t, K, q, keep, g, d, K_r, R_r, t_r, cfg, a_uv, a_X, a_v),
        in_axes=(0, 0, None, None, None, 0, 0, None, 0, 0, 0, 0, 0)))


def refine_candidates(renderer, rgb: np.ndarray, dynamic: np.ndarray | None, R: np.ndarray, t: np.ndarray,
                      K: np.ndarray, size: tuple[int, int], cfg, *, scale: float = 0.5, max_rounds: int = 3,
                      moved_m: float = 0.03, texture_views=None, anchors=None) -> RefinedPoses:
    """Featuremetric refinement (`dinloc_jax.localization.refine`) of m candidate poses R (m, 3, 3), t (m, 3) in
    one vmap'ed call a round: each round renders the map mesh (colour and depth) at the current
    poses at `scale` x the query size, lifts the render's pixels and refines against the query;
    rounds repeat while some pose moves more than `moved_m` (at most `max_rounds`). `dynamic`
    (H, W) bool: query pixels left out (None: none). `cfg`: a `refine.RefineConfig`.
    `texture_views` (None: the mesh's colours): a function of a pose (R, t) giving the database
    images (grey, (n, H, W, 1) in [0, 1]) whose values are projected onto the render (see
    `texture_renders`, K the query's); then only the pixels that took a database value are lifted.
    `anchors` (None: none): 2D-3D matches (uv (m, M, 2) px, X (m, M, 3), valid (m, M)) whose
    reprojection cost joins each candidate's featuremetric cost (`refine.refine_pose`)."""
    import cv2

    W, H = size
    w_s, h_s = max(32, int(round(W * scale))), max(32, int(round(H * scale)))
    K_s = scale_intrinsics(K, (W, H), (w_s, h_s))
    q_grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    keep = np.ones((H, W), bool) if dynamic is None else ~dynamic
    kern = _refine_kernel(cfg)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    m = len(R)
    if anchors is None:
        anchors = (np.zeros((m, 0, 2)), np.zeros((m, 0, 3)), np.zeros((m, 0), bool))
    a_uv, a_X = jnp.asarray(anchors[0], jnp.float32), jnp.asarray(anchors[1], jnp.float32)
    a_valid = jnp.asarray(anchors[2], bool)
    steps, rounds = np.zeros(m, np.int64), np.zeros(m, np.int64)
    success = np.zeros(m, bool)
    cost_before, cost_after = np.full(m, np.nan), np.full(m, np.nan)
    active = np.ones(m, bool)
    for r in range(max_rounds):
        rgb_r, depth_r, valid_r = renderer.render_views(K_s, list(zip(R, t)), w_s, h_s)
        greys = np.stack([cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) for c in rgb_r]).astype(np.float32) / 255.0
        depth_r = np.where(valid_r, depth_r, 0.0).astype(np.float32)
        if texture_views is not None:
            textured, seen = texture_renders(greys[..., None], depth_r, K_s, R, t, texture_views, K)
            greys, depth_r = textured[..., 0], np.where(seen, depth_r, 0.0)
        out = kern(jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32), jnp.asarray(K, jnp.float32),
                   jnp.asarray(q_grey), jnp.asarray(keep), jnp.asarray(greys), jnp.asarray(depth_r),
                   jnp.asarray(K_s, jnp.float32), jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32),
                   a_uv, a_X, a_valid)
        R_new, t_new = np.asarray(out.R, np.float64), np.asarray(out.t, np.float64)
        ok = np.asarray(out.success) & active
        moved = np.linalg.norm(np.einsum("nji,nj->ni", R_new, t_new) - np.einsum("nji,nj->ni", R, t), axis=1)
        if r == 0:
            cost_before = np.where(ok, np.asarray(out.cost_before, np.float64), np.nan)
            success = ok.copy()
        R = np.where(ok[:, None, None], R_new, R)
        t = np.where(ok[:, None], t_new, t)
        steps += np.where(ok, np.asarray(out.steps), 0)
        rounds += active
        cost_after = np.where(ok, np.asarray(out.cost_after, np.float64), cost_after)
        active = ok & (moved > moved_m)
        if not active.any():
            break
    return RefinedPoses(R, t, steps, cost_before, cost_after, success, rounds)


def reprojection_errors(uv: np.ndarray, X: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,) pixel distance between uv (N, 2) and the projection of world points X (N, 3) by the
    world-to-camera pose (R, t) and K (float64; inf for a point behind the camera)."""
    xc = np.asarray(X, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    z = xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = xc[:, :2] / z[:, None] * np.diag(K)[:2] + K[:2, 2]
    return np.where(z > 1e-6, np.linalg.norm(p - uv, axis=1), np.inf)


def inlier_mask(corr: Correspondences, row: int, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                threshold_px: float) -> np.ndarray:
    """(P,) which of retrieved image `row`'s (padded) 2D-3D correspondences are valid and
    re-projected by the world-to-camera pose (R, t) within `threshold_px` (in front of the camera)."""
    return corr.valid[row] & (reprojection_errors(corr.uv[row], np.nan_to_num(corr.X[row]), K, R, t) <= threshold_px)


def count_inliers(corr: Correspondences, row: int, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                  threshold_px: float) -> int:
    """How many of retrieved image `row`'s valid 2D-3D correspondences the world-to-camera pose
    (R, t) re-projects within `threshold_px` (in front of the camera)."""
    return int(np.sum(inlier_mask(corr, row, R, t, K, threshold_px)))
