"""Pose correction by guided matching (PCLoc, Hyeon et al. 2021; issue 25 step 4): the map points
seen by the database images nearest a candidate pose are projected into the query with that
pose and matched to the query keypoints within a radius of their projections; PnP on these
matches gives a corrected pose, and a second round starts from it.

Retrieval gives the k images the query resembles, not those nearest its pose; a candidate pose
from one far-off image rests on few inliers. The database views nearest the candidate see the
same surface from close by, and the pose prior turns matching into a local search, so matches
that global mutual-nearest-neighbour matching loses (repeated texture, weak descriptors) are
found. A corrected pose joins the candidates as an extra row (next to its source, which stays),
so a wrong correction is rejected by verification like any other candidate.

- `guided_matches(...)`: the kernel (pure JAX, vmapped over candidates): projected map points
  against query keypoints, mutual best descriptor match within `radius_px`.
- `map_points(loc, R, t, views, drop_dynamic)`: the 3D points and descriptors of the `views`
  database images nearest a pose, padded to `MAP_POINTS`.
- `with_corrected_candidates(...)`: `Correspondences` / `PoseCandidates` extended by one row per
  corrected candidate, and the rows' names (`CORRECTED` + the source's database image).
"""

from __future__ import annotations

from functools import lru_cache, partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.localization import stages
from dinloc_jax.localization.pooled_candidates import pad_columns
from dinloc_jax.localization.stage_types import Correspondences, PoseCandidates
from dinloc_jax.localization.texture_views import nearest_views

CORRECTED = "(corrected) "     # prefix of a corrected candidate's `db` name in records
MAP_POINTS = 4096              # map points a candidate (the first, nearest view first)


class CorrectionSettings(NamedTuple):
    """candidates: how many (most PnP inliers first) are corrected; rounds: guided match + PnP
    rounds each; views: database images nearest the pose whose points are projected; radius_px:
    search radius around each projection; min_similarity: descriptor dot product a match needs."""
    candidates: int = 3
    rounds: int = 2
    views: int = 3
    radius_px: float = 16.0
    min_similarity: float = 0.7


def _cell_table(q_uv: jax.Array, q_valid: jax.Array, cell_px: float, grid: tuple[int, int], per_cell: int
                ) -> jax.Array:
    """(cells, per_cell) int32: the indices of the valid keypoints q_uv (n, 2) in each cell of a
    grid (gx, gy) of cell_px squares over the image, -1 where empty (a cell's keypoints past
    per_cell, in index order, are left out)."""
    gx, gy = grid
    n = q_uv.shape[0]
    cx = jnp.clip(jnp.floor(q_uv[:, 0] / cell_px), 0, gx - 1).astype(jnp.int32)
    cy = jnp.clip(jnp.floor(q_uv[:, 1] / cell_px), 0, gy - 1).astype(jnp.int32)
    cell = jnp.where(q_valid, cy * gx + cx, gx * gy)
    order = jnp.argsort(cell, stable=True)
    sorted_cell = cell[order]
    rank = jnp.arange(n) - jnp.searchsorted(sorted_cell, sorted_cell, side="left")
    table = jnp.full((gx * gy + 1, per_cell), -1, jnp.int32)
    table = table.at[sorted_cell, rank].set(order.astype(jnp.int32), mode="drop")
    return table[:-1]


def guided_matches(R: jax.Array, t: jax.Array, K: jax.Array, q_uv: jax.Array, q_desc: jax.Array,
                   q_valid: jax.Array, X: jax.Array, desc: jax.Array, X_valid: jax.Array, min_similarity: float, *,
                   size: tuple[int, int], radius_px: float, per_cell: int = 8) -> tuple[jax.Array, jax.Array]:
    """Matches of map points X (m, 3) world, desc (m, D) unit, X_valid (m,) to query keypoints
    q_uv (n, 2) px, q_desc (n, D) unit, q_valid (n,), under the world-to-camera pose R (3, 3),
    t (3,) and intrinsics K (3, 3) of an image of size (W, H): a pair matches when the point
    projects in front of the camera and inside the image within `radius_px` of the keypoint,
    their descriptors' dot product is >= `min_similarity`, and each is the other's best such
    partner. Returns uv (m, 2) the matched keypoint of each point and matched (m,) bool.

    The search is local: keypoints are binned in radius-sized cells (at most `per_cell` each) and
    each point is compared with those of the 3 x 3 cells around its projection (m x 9 per_cell
    pairs, not m x n)."""
    W, H = size
    gx, gy = int(np.ceil(W / radius_px)), int(np.ceil(H / radius_px))
    m = X.shape[0]
    Xc = X @ R.T + t
    z = Xc[:, 2]
    proj = Xc @ K.T
    uv = proj[:, :2] / jnp.where(z > 1e-6, z, 1.0)[:, None]
    seen = X_valid & (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    table = _cell_table(q_uv, q_valid, radius_px, (gx, gy), per_cell)
    cx = jnp.floor(uv[:, 0] / radius_px).astype(jnp.int32)
    cy = jnp.floor(uv[:, 1] / radius_px).astype(jnp.int32)
    off = jnp.array([-1, 0, 1], jnp.int32)
    nx = cx[:, None, None] + off[None, None, :]                           # (m, 3, 3)
    ny = cy[:, None, None] + off[None, :, None]
    inside = (nx >= 0) & (nx < gx) & (ny >= 0) & (ny < gy)
    cand = table[jnp.clip(ny * gx + nx, 0, gx * gy - 1)]                 # (m, 3, 3, per_cell)
    cand = jnp.where(inside[..., None], cand, -1).reshape(m, -1)          # (m, c)
    j = jnp.maximum(cand, 0)
    d2 = jnp.sum((uv[:, None, :] - q_uv[j]) ** 2, axis=-1)
    sim = jnp.take_along_axis(desc @ q_desc.T, j, axis=1)                # one product, then the local pairs
    ok = seen[:, None] & (cand >= 0) & (d2 <= radius_px ** 2) & (sim >= min_similarity)
    score = jnp.where(ok, sim, -jnp.inf)
    best = jnp.argmax(score, axis=1)
    rows = jnp.arange(m)
    kp = j[rows, best]                                                    # each point's best keypoint
    n = q_uv.shape[0]
    seg = jnp.where(ok, j, n).ravel()                                     # every local pair, by keypoint
    kp_best = jax.ops.segment_max(score.ravel(), seg, num_segments=n + 1)  # each keypoint's best score
    top = ok & (score >= kp_best[j])
    pair_rows = jnp.broadcast_to(rows[:, None], j.shape)
    first = jax.ops.segment_min(jnp.where(top, pair_rows, m).ravel(), jnp.where(top, j, n).ravel(),
                                num_segments=n + 1)                       # ... its best point, ties to the first
    matched = ok[rows, best] & (first[kp] == rows)
    return q_uv[kp], matched


@lru_cache(maxsize=None)
def _guided_kernel(size: tuple[int, int], radius_px: float):
    """`guided_matches` jit-compiled and vmapped over candidates (poses and map points)."""
    return jax.jit(jax.vmap(partial(guided_matches, size=size, radius_px=radius_px),
                            in_axes=(0, 0, None, None, None, None, 0, 0, 0, None)))


def map_points(loc, R: np.ndarray, t: np.ndarray, views: int, drop_dynamic: bool
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """X (m, 3) float32, desc (m, D) float32, valid (m,) bool: the keypoints with a 3D point (their
    own depth, else their track's) of the `views` database images of `loc.map` (a `Localizer`'s)
    nearest the pose (R, t), nearest first, that project into the query image under it (the
    others cannot match); without those on dynamic database masks when `drop_dynamic`. Padded to
    a power of two >= 512 (few shapes to compile), at most MAP_POINTS."""
    m = loc.map
    Xs, Ds = [], []
    for i in nearest_views(m.R, m.t, R, t, views):
        xyz = m.keypoint_points(int(i))
        keep = np.all(np.isfinite(xyz), 1)
        if drop_dynamic:
            keep &= ~m.keypoint_dynamic(int(i))
        keep &= in_view(np.nan_to_num(xyz), loc.K, loc.size, R, t)
        Xs.append(xyz[keep])
        Ds.append(loc.db_features(int(i)).descriptors[keep])
    X, D = np.concatenate(Xs), np.concatenate(Ds)
    return padded_points(X, D, min(MAP_POINTS, max(512, 1 << max(len(X) - 1, 1).bit_length())))


def in_view(X: np.ndarray, K: np.ndarray, size: tuple[int, int], R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(p,) bool: the points X (p, 3) in front of the camera (R, t; depth > 5 cm) that project into
    the image of size (W, H), as `guided_matches` tests it."""
    Xc = X @ np.asarray(R).T + t
    z = Xc[:, 2]
    uv = (Xc @ np.asarray(K).T)[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None]
    return (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[1])


def padded_points(X: np.ndarray, desc: np.ndarray, size: int = MAP_POINTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first `size` of X (p, 3), desc (p, D), zero-padded to `size` rows, and valid (size,)."""
    n = min(len(X), size)
    out_X = np.zeros((size, 3), np.float32)
    out_D = np.zeros((size, desc.shape[1]), np.float32)
    out_X[:n], out_D[:n] = X[:n], desc[:n]
    return out_X, out_D, np.arange(size) < n


def padded_keypoints(features, pad_to: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uv (n, 2), desc (n, D), valid (n,) of `features` zero-padded to n = max(pad_to, len)."""
    n = len(features)
    size = max(pad_to, n)
    uv = np.zeros((size, 2), np.float32)
    desc = np.zeros((size, features.descriptors.shape[1]), np.float32)
    uv[:n], desc[:n] = features.keypoints, features.descriptors
    return uv, desc, np.arange(size) < n


def _stacked(point_sets: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
    """(X, desc, valid) sets of different lengths stacked, each zero-padded to the longest."""
    m = max(len(p[0]) for p in point_sets)
    return tuple(np.stack([np.pad(a, [(0, m - len(a))] + [(0, 0)] * (a.ndim - 1)) for a in arrays])
                 for arrays in zip(*point_sets))


def _rows_where(take: np.ndarray, a: Correspondences, b: Correspondences) -> Correspondences:
    """Row i of `a` where take[i], else of `b` (both zero-padded to the wider)."""
    n = max(a.uv.shape[1], b.uv.shape[1])
    return Correspondences(*(np.where(take.reshape((-1,) + (1,) * (x.ndim - 1)), *(pad_columns(v, n) if v.ndim > 1
                                                                                    else v for v in (x, y)))
                             for x, y in zip(a, b)))


PointsNear = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def correct_poses(key: jax.Array, points_near: PointsNear, keypoints: tuple[np.ndarray, np.ndarray, np.ndarray],
                  K: np.ndarray, size: tuple[int, int], R: np.ndarray, t: np.ndarray, settings: CorrectionSettings,
                  *, threshold_px: float, num_hypotheses: int) -> tuple[Correspondences, PoseCandidates]:
    """The corrected poses of c start poses R (c, 3, 3), t (c, 3) (world-to-camera) and the guided
    matches of their last accepted round (`Correspondences` rows of m points). points_near(R, t):
    the map points to project for a pose, X (m, 3), desc (m, D), valid (m,) (`map_points`);
    keypoints: the query's (uv (n, 2), desc (n, D), valid (n,)); K (3, 3), size (W, H). Each round
    matches (`guided_matches`) and solves PnP (LO-RANSAC, `stages.estimate_poses`); a round's pose
    is taken when it has at least the previous round's inliers. A row no round found a pose for
    has success False and 0 inliers."""
    q_uv, q_desc, q_valid = (jnp.asarray(a) for a in keypoints)
    Kj = jnp.asarray(np.asarray(K, np.float32))
    kernel = _guided_kernel(tuple(int(v) for v in size), float(settings.radius_px))
    c = len(R)
    success, inliers = np.zeros(c, bool), np.zeros(c, np.int64)
    R, t = np.array(R, np.float64), np.array(t, np.float64)
    corr = None
    for r in range(settings.rounds):
        X, D, Xv = _stacked([points_near(R[i], t[i]) for i in range(c)])
        uv, matched = kernel(jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32), Kj, q_uv, q_desc, q_valid,
                             jnp.asarray(X), jnp.asarray(D), jnp.asarray(Xv), jnp.float32(settings.min_similarity))
        matched = np.asarray(matched)
        found_corr = Correspondences(np.asarray(uv), X, matched, matched.sum(1).astype(np.int64))
        try:
            found = stages.estimate_poses(jax.random.fold_in(key, r), found_corr, K, threshold_px=threshold_px,
                                          num_hypotheses=num_hypotheses)
        except stages.StageFailure:
            break
        take = found.success & (found.num_inliers >= inliers)
        R[take], t[take], inliers[take] = found.R[take], found.t[take], found.num_inliers[take]
        success |= take
        corr = found_corr if corr is None else _rows_where(take, found_corr, corr)
    if corr is None:
        m = MAP_POINTS
        corr = Correspondences(np.zeros((c, m, 2), np.float32), np.zeros((c, m, 3), np.float32),
                               np.zeros((c, m), bool), np.zeros(c, np.int64))
    return corr, PoseCandidates(R, t, np.where(success, inliers, 0), success)


def with_corrected_candidates(key: jax.Array, loc, features, corr: Correspondences, poses: PoseCandidates,
                              names: list[str], settings: CorrectionSettings, drop_dynamic: bool
                              ) -> tuple[Correspondences, PoseCandidates, list[str]]:
    """`corr`, `poses` (one row per candidate, named by `names`) with one row more for each of the
    `settings.candidates` successful candidates with most inliers, corrected (`correct_poses`
    against the map of `loc`, a `Localizer`; query `features`), named CORRECTED + its source's
    name. The other rows are unchanged (zero-padded to the wider problem)."""
    start = stages.shortlist(poses, settings.candidates)
    if len(start) == 0:
        return corr, poses, names
    cfg = loc.config
    c_corr, c_poses = correct_poses(
        key, lambda R, t: map_points(loc, R, t, settings.views, drop_dynamic),
        padded_keypoints(features, loc.map.config.max_keypoints), loc.K, loc.size, poses.R[start], poses.t[start],
        settings, threshold_px=cfg.pnp_threshold_px, num_hypotheses=cfg.pnp_hypotheses)
    n = max(corr.uv.shape[1], c_corr.uv.shape[1])
    ext = Correspondences(*(np.concatenate([pad_columns(a, n), pad_columns(b, n)]) if a.ndim > 1
                            else np.concatenate([a, b]) for a, b in zip(corr, c_corr)))
    both = PoseCandidates(*(np.concatenate([a, b]) for a, b in zip(poses, c_poses)))
    return ext, both, list(names) + [CORRECTED + names[int(j)] for j in start]
