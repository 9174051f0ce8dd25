"""The online steps of Algorithm 1 (paper, lines 12-37), one function each, in the paper's order:

    read_query -> segment_query -> query_keypoints -> retrieve -> correspondences_2d3d
    -> estimate_poses -> shortlist -> render_candidates -> score_candidates -> select_pose

(correspondences_2d3d = match_2d3d, the mask-independent matches, then
correspondences_from_matches, the mask filter and packing; an ablation over the filter's and
PnP's settings calls the halves separately, see `dinloc_jax.evaluation.ablation`.)

Each takes and returns small typed values (NamedTuples of NumPy arrays; shapes below) so a
stage can be called, tested or replaced on its own. A stage that cannot go on raises
`StageFailure(code, message)` with a code from `FAILURE_CODES`. The JAX kernels they call are
compiled once per static shape (padded sizes) and option set and cached at module level.
"""

from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.features.local import Features, match_many
from dinloc_jax.geometry import ransac as pnp
from dinloc_jax.geometry.pose import scale_intrinsics
from dinloc_jax.masks import criteria as masks

FAILURE_CODES = ("unreadable_image", "wrong_size", "no_masks", "too_few_keypoints", "no_consensus", "error")


class StageFailure(Exception):
    """A query cannot be localized: `code` (one of FAILURE_CODES) and a human-readable message."""

    def __init__(self, code: str, message: str):
        if code not in FAILURE_CODES:
            raise ValueError(f"unknown failure code {code!r}")
        super().__init__(message)
        self.code, self.message = code, message


class QueryMasks(NamedTuple):
    """instances (H, W) uint8 compact ids (0 = background); category (M,) int32 after the small-mask
    reassignment (masks.STATIC / DYNAMIC / UNKNOWN); dynamic (H, W) bool, pixels on DYNAMIC masks."""
    instances: np.ndarray
    category: np.ndarray
    dynamic: np.ndarray


class Retrieved(NamedTuple):
    """indices (k,) int64 of the database images, best first; similarity (k,) float32 (cosine)."""
    indices: np.ndarray
    similarity: np.ndarray


class Correspondences(NamedTuple):
    """2D-3D correspondences of the k retrieved images, padded to a power-of-two bucket n:
    uv (k, n, 2) float32 query pixels, X (k, n, 3) float32 world points (m), valid (k, n) bool;
    num_matches (k,) int, the valid count per image (after the mask filter)."""
    uv: np.ndarray
    X: np.ndarray
    valid: np.ndarray
    num_matches: np.ndarray


class RawMatches(NamedTuple):
    """The query's matches with each of the k retrieved images before any mask filter (the
    first `max_correspondences` of each), padded to m: uv (k, m, 2) float32 query pixels;
    X (k, m, 3) float32 world points (m), 0 where the match has none; has_point (k, m) bool;
    ids (k, m) int32 the database instance id under the matched keypoint; track_length (k, m)
    int32; count (k,) int matches per image; db_sizes (k, M) int32 and db_category (k, M) int32
    the retrieved images' mask pixel counts and categories (map side). Everything a setting
    of gamma, delta, min_track_length needs, so an ablation computes it once."""
    uv: np.ndarray
    X: np.ndarray
    has_point: np.ndarray
    ids: np.ndarray
    track_length: np.ndarray
    count: np.ndarray
    db_sizes: np.ndarray
    db_category: np.ndarray


class PoseCandidates(NamedTuple):
    """One PnP pose per retrieved image: R (k, 3, 3), t (k, 3) float64 world-to-camera;
    num_inliers (k,) int (0 on failure); success (k,) bool."""
    R: np.ndarray
    t: np.ndarray
    num_inliers: np.ndarray
    success: np.ndarray


class Renders(NamedTuple):
    """Candidate views at the verification resolution (h, w): grey (l, h, w) float32 in [0, 1],
    valid (l, h, w) bool (geometry hit), zero-padded to the static count l; count = real views;
    K (3, 3) their intrinsics; rgb (l, h, w, 3) uint8 (0 on padding)."""
    grey: np.ndarray
    valid: np.ndarray
    count: int
    K: np.ndarray
    rgb: np.ndarray


class RefinedPoses(NamedTuple):
    """Refined candidates (m of them): R (m, 3, 3), t (m, 3) float64 world-to-camera; steps (m,)
    accepted LM steps over all rounds; cost_before / cost_after (m,) the featuremetric cost of
    the first and the last round; success (m,) bool (False: the refinement could not run and the
    pose is the input's); rounds (m,) renders used."""
    R: np.ndarray
    t: np.ndarray
    steps: np.ndarray
    cost_before: np.ndarray
    cost_after: np.ndarray
    success: np.ndarray
    rounds: np.ndarray


class Selection(NamedTuple):
    """The chosen candidate: index into the shortlist, R (3, 3), t (3,), its inlier count."""
    index: int
    R: np.ndarray
    t: np.ndarray
    num_inliers: int


# ----------------------------------------------------------------------------------- kernels
_reassign_small = jax.jit(masks.reassign_small_masks)
_keep_matches = jax.jit(masks.keep_matches)


def select_correspondences(q_inst, q_cat, uv, X, has_point, ids, track_length, count, db_sizes, db_cat, delta,
                           min_track_length, *, n_pad: int, use_masks: bool):
    """Algorithm 1, lines 21-25, for the k retrieved images (pure JAX; arrays as `RawMatches`,
    q_inst (H, W), q_cat (M,) after the small-mask reassignment): with `use_masks` the beta
    criterion on the query and on each database image, reassignment of unknown masks (delta)
    and match filtering; then the kept matches with a 3D point packed to the front, in match
    order, n_pad a image. Returns uv (k, n_pad, 2), X (k, n_pad, 3), valid (k, n_pad), the
    kept count (k,) and keep (k, m) before packing. delta and min_track_length may be traced
    (vmapped over an ablation grid)."""
    m = uv.shape[1]

    def one(uv_r, X_r, has_r, ids_r, len_r, count_r, sizes_r, cat_r):
        matched = jnp.arange(m) < count_r
        keep = has_r & matched
        if use_masks:
            M = q_cat.shape[0]
            beta_q = masks.moving_object_criterion(q_inst, uv_r, matched, len_r, matched, num_instances=M,
                                                   min_track_length=min_track_length)
            beta_db = masks.criterion_from_ids(ids_r, matched, len_r, matched, sizes_r,
                                               min_track_length=min_track_length)
            cq = masks.reassign_unknown_masks(q_cat, beta_q, delta)
            cdb = masks.reassign_unknown_masks(cat_r, beta_db, delta)
            keep = keep & masks.keep_matches(q_inst, cq, uv_r, matched) & masks.keep_by_ids(ids_r, cdb, matched)
        order = jnp.argsort(~keep, stable=True)[:n_pad]
        num = jnp.minimum(jnp.sum(keep), n_pad)
        valid = jnp.arange(n_pad) < num
        return (jnp.where(valid[:, None], uv_r[order], 0.0), jnp.where(valid[:, None], X_r[order], 0.0), valid, num,
                keep)

    return jax.vmap(one)(uv, X, has_point, ids, track_length, count, db_sizes, db_cat)


_select_kernel = jax.jit(select_correspondences, static_argnames=("n_pad", "use_masks"))


def _pnp_hypotheses(keys, uv, X, valid, K, num_hypotheses):
    return jax.vmap(lambda k, a, b, c: pnp.pnp_hypotheses(k, a, b, c, K, num_hypotheses=num_hypotheses))(
        keys, uv, X, valid)


def _pnp_finish(hyp, uv, X, valid, K, threshold_px):
    return jax.vmap(lambda h, a, b, c: pnp.ransac_from_hypotheses(h, a, b, c, K, threshold_px=threshold_px))(
        hyp, uv, X, valid)


# The fixed-sample PnP of the pipeline as two kernels (samples solved once, then finished for a
# threshold), so an ablation over thresholds runs the very same compiled code.
pnp_hypotheses_kernel = jax.jit(_pnp_hypotheses, static_argnames=("num_hypotheses",))
pnp_finish_kernel = jax.jit(_pnp_finish)


@lru_cache(maxsize=None)
def _pnp_kernel(threshold_px: float, num_hypotheses: int, confidence: float):
    """The adaptive path (one kernel; K traced)."""
    return jax.jit(jax.vmap(lambda k, uv, X, v, K: pnp.ransac_pnp(
        k, uv, X, v, K, threshold_px=threshold_px, num_hypotheses=num_hypotheses, adaptive=True,
        confidence=confidence), in_axes=(0, 0, 0, 0, None)))


@lru_cache(maxsize=None)
def _refine_kernel(cfg):
    from dinloc_jax.localization.refine import refine_pose

    return jax.jit(jax.vmap(lambda R, t, K, q, keep, g, d, K_r, R_r, t_r, a_uv, a_X, a_v: refine_pose(
        R, t, K, q, keep, g, d, K_r, R_r, t_r, cfg, a_uv, a_X, a_v),
        in_axes=(0, 0, None, None, None, 0, 0, None, 0, 0, 0, 0, 0)))


@lru_cache(maxsize=None)
def _texture_kernel(tolerance_m: float):
    from dinloc_jax.rendering.texturing import project_colours

    return jax.jit(jax.vmap(lambda c, d, K, R, t, im, dp, K_db, R_db, t_db: project_colours(
        c, d, K, R, t, im, dp, K_db, R_db, t_db, tolerance_m), in_axes=(0, 0, None, 0, 0, 0, 0, None, 0, 0)))


# ------------------------------------------------------------------------------------ stages
def read_query(dataset, split: str, name: str, size: tuple[int, int]) -> np.ndarray:
    """The query photo (H, W, 3) uint8; size = (W, H) the map's. Fails with `unreadable_image`
    or `wrong_size`."""
    from dinloc_jax.data.dataset import DatasetError

    try:
        rgb = dataset.read_rgb(split, name)
    except DatasetError as e:
        raise StageFailure("unreadable_image", f"unreadable query image: {e}") from None
    if rgb.shape[1::-1] != tuple(size):
        raise StageFailure("wrong_size", f"query image size {rgb.shape[1::-1]} differs from intrinsics {tuple(size)}")
    return rgb


def segment_query(segmenter, dataset, split: str, name: str, rgb: np.ndarray, gamma: int,
                  num_instances: int = masks.NUM_INSTANCES) -> QueryMasks:
    """Instance masks of the query (Algorithm 1, lines 13-14): segment, relabel compactly, small
    unknown masks (< gamma px) made static. Fails with `no_masks`."""
    from dinloc_jax.masks.segmenters import SegmentationError, segment_compact

    try:
        inst, cat = segment_compact(segmenter, dataset, split, name, rgb, num_instances)
    except SegmentationError as e:
        raise StageFailure("no_masks", f"no masks: {e}") from None
    cat = np.asarray(_reassign_small(jnp.asarray(inst), jnp.asarray(cat), gamma))
    return QueryMasks(inst, cat, cat[inst] == masks.DYNAMIC)


def query_keypoints(features: Features, query_masks: QueryMasks | None, pad_to: int) -> Features:
    """Query keypoints (line 15), without those on dynamic masks when `query_masks` is given
    (padded to `pad_to` inside the kernel so it compiles once). Fails with `too_few_keypoints`
    below 4."""
    if query_masks is not None and len(features):
        n = len(features)
        size = max(pad_to, n)
        kp = np.zeros((size, 2), np.float32)
        kp[:n] = features.keypoints
        keep = np.asarray(_keep_matches(jnp.asarray(query_masks.instances), jnp.asarray(query_masks.category),
                                         jnp.asarray(kp), jnp.asarray(np.arange(size) < n)))[:n]
        features = Features(features.keypoints[keep], features.descriptors[keep], features.scores[keep])
    if len(features) < 4:
        raise StageFailure("too_few_keypoints", "fewer than 4 query keypoints"
                           + (" off dynamic masks" if query_masks is not None else ""))
    return features


def retrieve(describer, rgb: np.ndarray, keep: np.ndarray | None, database_desc: np.ndarray, k: int) -> Retrieved:
    """Top-k database images by the global descriptor (line 16); `keep` (H, W) bool leaves the
    other pixels out of the query's descriptor (None: the whole image)."""
    from dinloc_jax.features.retrieval import cosine_similarity, top_k

    g = describer(rgb, keep)[None]
    idx = top_k(g, database_desc, k)[0]
    return Retrieved(idx, cosine_similarity(g, database_desc[idx])[0].astype(np.float32))


def match_2d3d(extractor, query: Features, retrieved: Retrieved, db_features: list[Features], map_, *,
               image_size: tuple[int, int], max_correspondences: int) -> RawMatches:
    """The query's matches with all k retrieved images (line 19; one batched call) and, for each
    matched database keypoint, its 3D point (its own depth, else its track's point), instance id
    and track length: the mask-independent half of `correspondences_2d3d`."""
    N = max_correspondences
    k = len(retrieved.indices)
    all_matches = match_many(extractor, query, db_features, image_size)
    count = np.array([min(len(m), N) for m in all_matches], np.int64)
    m_pad = _bucket(int(count.max(initial=1)), N)                    # few shapes to compile
    uv = np.zeros((k, m_pad, 2), np.float32)
    X = np.zeros((k, m_pad, 3), np.float32)
    has_point = np.zeros((k, m_pad), bool)
    ids = np.zeros((k, m_pad), np.int32)
    length = np.zeros((k, m_pad), np.int32)
    for r, (i, m) in enumerate(zip(retrieved.indices, all_matches)):
        m = m[:N]
        n = len(m)
        sl = map_.image_slice(int(i))
        xyz = map_.kp_xyz[sl][m[:, 1]]
        track = map_.kp_track[sl][m[:, 1]]
        fallback = np.where(track[:, None] >= 0, map_.track_xyz[np.maximum(track, 0)], np.nan)
        xyz = np.where(np.isfinite(xyz), xyz, fallback)
        ok = np.all(np.isfinite(xyz), 1)
        uv[r, :n] = query.keypoints[m[:, 0]]
        X[r, :n] = np.where(ok[:, None], xyz, 0.0)
        has_point[r, :n] = ok
        ids[r, :n] = map_.kp_instance[sl][m[:, 1]]
        length[r, :n] = map_.kp_track_length[sl][m[:, 1]]
    idx = np.asarray(retrieved.indices)
    return RawMatches(uv, X, has_point, ids, length, count, np.asarray(map_.mask_pixels[idx], np.int32),
                      np.asarray(map_.mask_category[idx], np.int32))


def correspondence_padding(raw: RawMatches, max_correspondences: int) -> int:
    """The padded size of each PnP problem: the power-of-two bucket (>= 256, <= max) of the most
    matches with a 3D point in one image, before the mask filter (so every setting of the
    filter gives problems of the same shape)."""
    return _bucket(int(raw.has_point.sum(1).max(initial=1)), max_correspondences)


def _bucket(n: int, cap: int) -> int:
    """The power of two >= n, at least 256 and at most `cap` (padded sizes: few compilations)."""
    return min(cap, max(256, 1 << (max(n, 1) - 1).bit_length()))


def correspondences_from_matches(raw: RawMatches, query_masks: QueryMasks | None, *, max_correspondences: int,
                                 min_track_length: int, delta: float) -> Correspondences:
    """Lines 21-25 on `RawMatches`: with `query_masks` the beta criterion on both images,
    reassignment of unknown masks (delta) and match filtering (one jit call for all k images),
    then the kept matches with a 3D point packed into problems of `correspondence_padding`."""
    n_pad = correspondence_padding(raw, max_correspondences)
    if query_masks is None:
        q_inst, q_cat = jnp.zeros((1, 1), jnp.int32), jnp.zeros(1, jnp.int32)
    else:
        q_inst, q_cat = jnp.asarray(query_masks.instances, jnp.int32), jnp.asarray(query_masks.category, jnp.int32)
    uv, X, valid, num, _ = _select_kernel(q_inst, q_cat, *map(jnp.asarray, raw), jnp.float32(delta),
                                          jnp.int32(min_track_length), n_pad=n_pad,
                                          use_masks=query_masks is not None)
    return Correspondences(np.asarray(uv), np.asarray(X), np.asarray(valid), np.asarray(num).astype(np.int64))


def correspondences_2d3d(extractor, query: Features, retrieved: Retrieved, db_features: list[Features], map_,
                         query_masks: QueryMasks | None, *, image_size: tuple[int, int], max_correspondences: int,
                         min_track_length: int, delta: float) -> Correspondences:
    """2D-3D correspondences for all k retrieved images (lines 19-25): `match_2d3d` then
    `correspondences_from_matches`. At most `max_correspondences` a image."""
    raw = match_2d3d(extractor, query, retrieved, db_features, map_, image_size=image_size,
                     max_correspondences=max_correspondences)
    return correspondences_from_matches(raw, query_masks, max_correspondences=max_correspondences,
                                        min_track_length=min_track_length, delta=delta)


def estimate_poses(key: jax.Array, corr: Correspondences, K: np.ndarray, *, threshold_px: float,
                   num_hypotheses: int, adaptive: bool = False, confidence: float = 0.999) -> PoseCandidates:
    """Absolute poses of all k retrieved images in vmap'ed LO-RANSAC PnP calls (lines 26-28);
    `key` is split into one key a problem. Fails with `no_consensus` when no pose succeeds.
    The fixed-sample path runs `pnp_hypotheses_kernel` then `pnp_finish_kernel`."""
    keys = jax.random.split(key, corr.uv.shape[0])
    Kj = jnp.asarray(np.asarray(K, np.float32))
    uv, X, valid = jnp.asarray(corr.uv), jnp.asarray(corr.X), jnp.asarray(corr.valid)
    if adaptive:
        res = _pnp_kernel(float(threshold_px), int(num_hypotheses), float(confidence))(keys, uv, X, valid, Kj)
    else:
        hyp = pnp_hypotheses_kernel(keys, uv, X, valid, Kj, num_hypotheses=int(num_hypotheses))
        res = pnp_finish_kernel(hyp, uv, X, valid, Kj, jnp.float32(threshold_px))
    return poses_from_result(res, corr.num_matches)


def poses_from_result(res: pnp.PnPResult, num_matches: np.ndarray) -> PoseCandidates:
    """PoseCandidates from a batched PnPResult; `no_consensus` when no pose succeeds."""
    succ = np.asarray(res.success)
    inl = np.where(succ, np.asarray(res.num_inliers), 0).astype(np.int64)
    if not succ.any():
        raise StageFailure("no_consensus",
                           f"no PnP consensus (matches per retrieved image: {np.asarray(num_matches).tolist()})")
    return PoseCandidates(np.asarray(res.R, np.float64), np.asarray(res.t, np.float64), inl, succ)


def shortlist(poses: PoseCandidates, l: int) -> np.ndarray:
    """Indices (<= l,) of the successful poses with most inliers, descending (line 31; ties keep
    retrieval order)."""
    order = np.argsort(-np.where(poses.success, poses.num_inliers, -1), kind="stable")
    return np.array([int(j) for j in order if poses.success[j]][:l], np.int64)


def render_candidates(renderer, poses: PoseCandidates, order: np.ndarray, K: np.ndarray, size: tuple[int, int],
                      scale: float, pad_to: int, out_size: tuple[int, int] | None = None,
                      texture_views=None) -> Renders:
    """Renders the shortlisted poses from the map mesh at `scale` x the query size (line 34), or
    at `out_size` (w, h) when given (a scorer's own input size), zero-padded to `pad_to` views so
    the scorer compiles once. `texture_views` (None: the mesh's colours): the grey renders take
    the values of the database images it gives for each pose where they see the surface
    (`texture_renders`; the colour renders stay the mesh's)."""
    import cv2

    W, H = size
    w_s, h_s = out_size or (max(32, int(round(W * scale))), max(32, int(round(H * scale))))
    K_s = scale_intrinsics(K, (W, H), (w_s, h_s))
    R, t = poses.R[order], poses.t[order]
    rgb, depth, valid = renderer.render_views(K_s, list(zip(R, t)), w_s, h_s)
    greys = np.stack([cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) for c in rgb]).astype(np.float32) / 255.0
    if texture_views is not None and len(order):
        greys = texture_renders(greys[..., None], np.where(valid, depth, 0.0), K_s, R, t, texture_views, K)[0][..., 0]
    pad = pad_to - len(order)
    greys = np.concatenate([greys, np.zeros((pad, h_s, w_s), np.float32)])
    valid = np.concatenate([valid, np.zeros((pad, h_s, w_s), bool)])
    rgb = np.concatenate([np.asarray(rgb, np.uint8).reshape(-1, h_s, w_s, 3), np.zeros((pad, h_s, w_s, 3), np.uint8)])
    return Renders(greys, valid, len(order), K_s, rgb)


def score_candidates(scorer, rgb: np.ndarray, dynamic: np.ndarray | None, renders: Renders,
                     gate_renders: Renders | None = None) -> np.ndarray:
    """Errors (count,) of the rendered candidates against the query, lower = better, +inf when
    nothing could be compared (line 35). `dynamic` (H, W) bool: query pixels left out
    (D-InLoc); None compares every pixel. `scorer`: a `scoring.Scorer` (`make_scorer`); one with a
    `gate` needs the same candidates rendered at the gate's size as `gate_renders` (unless its
    threshold is infinite: then the gate cannot change the errors and is not run)."""
    from dinloc_jax.scoring.scorer import gated_errors

    errors = _score(scorer, rgb, dynamic, renders)
    gate = scorer.active_gate
    if gate is None:
        return errors
    if gate_renders is None:
        raise ValueError(f"scorer {scorer.name!r} has a gate: pass the candidates rendered at {gate.size}")
    pred = _score(gate, rgb, dynamic, gate_renders)
    return np.asarray(gated_errors(jnp.asarray(pred), jnp.asarray(errors), jnp.float32(scorer.threshold)))


def _score(scorer, rgb: np.ndarray, dynamic: np.ndarray | None, renders: Renders) -> np.ndarray:
    import cv2

    h_s, w_s = renders.grey.shape[1:]
    keep = np.ones((h_s, w_s), bool)
    if dynamic is not None:
        keep = cv2.resize(dynamic.astype(np.float32), (w_s, h_s), interpolation=cv2.INTER_AREA) == 0
    if scorer.colour:
        q = cv2.resize(rgb, (w_s, h_s), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        synths = renders.rgb.astype(np.float32) / 255.0
    else:
        q = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (w_s, h_s), interpolation=cv2.INTER_AREA)
        q, synths = q.astype(np.float32) / 255.0, renders.grey
    errors = scorer.fn(jnp.asarray(q), jnp.asarray(keep), jnp.asarray(synths), jnp.asarray(renders.valid))
    return np.asarray(errors)[:renders.count]


def render_for_scorer(renderer, scorer, poses: PoseCandidates, order: np.ndarray, K: np.ndarray,
                      size: tuple[int, int], scale: float, pad_to: int, texture_views=None
                      ) -> tuple[Renders, Renders | None]:
    """`render_candidates` for a scorer: at its own size (or `scale`), and for a gated scorer also
    at the gate's size when the gate is active (`Scorer.active_gate`); returns (renders, gate
    renders or None)."""
    renders = render_candidates(renderer, poses, order, K, size, scale, pad_to, scorer.size, texture_views)
    gate = scorer.active_gate
    gate_renders = None if gate is None else render_candidates(renderer, poses, order, K, size, scale, pad_to,
                                                               gate.size)
    return renders, gate_renders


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
    """Grey and depth images of a dataset's database views (names (N,), world-to-camera R (N, 3, 3),
    t (N, 3)) read on demand, the last `keep` kept in memory: the source of projected textures."""

    def __init__(self, dataset, names: list[str], R: np.ndarray, t: np.ndarray, keep: int = 128):
        self.dataset, self.names, self.R, self.t, self.keep = dataset, list(names), R, t, keep
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def grey_depth(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Grey (H, W, 1) float32 in [0, 1] and depth (H, W) m of database view i."""
        import cv2

        if i in self._cache:
            self._cache.move_to_end(i)
        else:
            name = self.names[i]
            grey = cv2.cvtColor(self.dataset.read_rgb("db", name), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
            self._cache[i] = (grey[..., None], self.dataset.read_depth("db", name))
            if len(self._cache) > self.keep:
                self._cache.popitem(last=False)
        return self._cache[i]

    def nearest(self, n: int):
        """A `texture_views` function: the n views nearest a pose (`nearest_views`) as (greys
        (n, H, W, 1), depths (n, H, W), R (n, 3, 3), t (n, 3))."""
        def views(R: np.ndarray, t: np.ndarray):
            idx = nearest_views(self.R, self.t, R, t, n)
            images = [self.grey_depth(int(i)) for i in idx]
            return np.stack([g for g, _ in images]), np.stack([d for _, d in images]), self.R[idx], self.t[idx]
        return views


def texture_renders(images: np.ndarray, depth: np.ndarray, K_render: np.ndarray, R: np.ndarray, t: np.ndarray,
                    views, K_db: np.ndarray, tolerance_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Projective texturing (`dinloc_jax.rendering.texturing`) of m renders images (m, h, w, C) float,
    depth (m, h, w) m at poses R (m, 3, 3), t (m, 3): `views(R_i, t_i)` gives the database images
    to take values from, (images (n, H, W, C) float, depths (n, H, W) m, R (n, 3, 3), t (n, 3)).
    Returns the textured images (m, h, w, C) float32 and which pixels took a database value (m, h, w)."""
    src = [views(R_i, t_i) for R_i, t_i in zip(R, t)]
    f32 = lambda a: jnp.asarray(np.asarray(a), jnp.float32)     # noqa: E731
    out, seen = _texture_kernel(float(tolerance_m))(
        f32(images), f32(depth), f32(K_render), f32(R), f32(t), f32(np.stack([s[0] for s in src])),
        f32(np.stack([s[1] for s in src])), f32(K_db), f32(np.stack([s[2] for s in src])),
        f32(np.stack([s[3] for s in src])))
    return np.asarray(out), np.asarray(seen)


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


def selection_ranking(errors: np.ndarray, inliers: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
    """Candidate indices (into `errors`, (C,)) best first: those scored within `tolerance` of the
    lowest error are ties of the scorer and come first by most PnP `inliers` (C,) (then lower
    error), the other scored ones follow by error; unscored (inf / NaN) ones are left out.
    tolerance 0: by error alone (paper line 37, sort_poses_ascending)."""
    errors = np.asarray(errors, np.float64)
    scored = np.flatnonzero(np.isfinite(errors))
    if scored.size == 0:
        return scored
    tied = errors[scored] <= errors[scored].min() + tolerance
    key_inliers = np.where(tied, -np.asarray(inliers, np.float64)[scored], 0.0)
    return scored[np.lexsort((errors[scored], key_inliers, ~tied))]


def select_pose(poses: PoseCandidates, order: np.ndarray, errors: np.ndarray, tolerance: float = 0.0) -> Selection:
    """The first of `selection_ranking` over the shortlisted candidates (`order` (C,) indexes
    `poses`; errors (C,)): the lowest error, or with `tolerance` > 0 the one with most inliers
    among those within it of the lowest; when no candidate could be scored, the one with most
    inliers (the shortlist's first)."""
    ranking = selection_ranking(errors, poses.num_inliers[np.asarray(order)], tolerance)
    i = int(ranking[0]) if ranking.size else 0
    j = int(order[i])
    return Selection(i, poses.R[j], poses.t[j], int(poses.num_inliers[j]))
