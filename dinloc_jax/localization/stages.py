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


from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.data.dataset import DatasetError
from dinloc_jax.features.local import Features, match_many
from dinloc_jax.features.retrieval import cosine_similarity
from dinloc_jax.features.similarity_ranking import SimilarityPart, exact_weighted_similarity, top_k_weighted
from dinloc_jax.geometry import ransac as pnp

# The stages' typed values and the later steps live in their own modules; `stages` is the one
# namespace of Algorithm 1's online steps, so it re-exports them.
from dinloc_jax.localization.candidate_refinement import (  # noqa: F401
    count_inliers,
    inlier_mask,
    refine_candidates,
    reprojection_errors,
)
from dinloc_jax.localization.stage_types import (  # noqa: F401
    FAILURE_CODES,
    Correspondences,
    PoseCandidates,
    QueryMasks,
    RawMatches,
    RefinedPoses,
    Renders,
    Retrieved,
    Selection,
    StageFailure,
)
from dinloc_jax.localization.texture_views import DatabaseImages, nearest_views, texture_renders  # noqa: F401
from dinloc_jax.localization.verification import (  # noqa: F401
    render_candidates,
    render_for_scorer,
    score_candidates,
    select_pose,
    select_ranked,
    selection_ranking,
)
from dinloc_jax.masks import criteria as masks
from dinloc_jax.masks.segmenters import SegmentationError, segment_compact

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


def _pnp_samples(keys, uv, X, valid, K, num_hypotheses):
    return jax.vmap(lambda k, a, b, c: pnp.pnp_samples(k, a, b, c, K, num_hypotheses=num_hypotheses))(
        keys, uv, X, valid)


def _pnp_finish(hyp, uv, X, valid, K, threshold_px):
    return jax.vmap(lambda h, a, b, c: pnp.ransac_from_hypotheses(h, a, b, c, K, threshold_px=threshold_px))(
        hyp, uv, X, valid)


_pnp_hypotheses_small = jax.jit(_pnp_hypotheses, static_argnames=("num_hypotheses",))   # padding < 3: no samples
_pnp_samples_kernel = jax.jit(_pnp_samples, static_argnames=("num_hypotheses",))
_p3p_kernel = jax.jit(jax.vmap(pnp.hypotheses_from_samples))


def pnp_hypotheses_kernel(keys: jax.Array, uv: jax.Array, X: jax.Array, valid: jax.Array, K: jax.Array, *,
                          num_hypotheses: int) -> pnp.PnPHypotheses:
    """`pnp_hypotheses` of B problems (keys (B,), uv (B, N, 2), X (B, N, 3), valid (B, N), K (3, 3)) as
    two kernels: the sampling, compiled for each padding N, and P3P, compiled once for all N (the
    larger part: ~4.6 of ~7 s of XLA compilation a new N on a 2-core CPU without the cache)."""
    if uv.shape[1] < 3:
        return _pnp_hypotheses_small(keys, uv, X, valid, K, num_hypotheses=num_hypotheses)
    return _p3p_kernel(_pnp_samples_kernel(keys, uv, X, valid, K, num_hypotheses=num_hypotheses))


# The fixed-sample PnP of the pipeline as kernels (samples solved once, then finished for a
# threshold), so an ablation over thresholds runs the very same compiled code.
pnp_finish_kernel = jax.jit(_pnp_finish)


@lru_cache(maxsize=None)
def _pnp_kernel(threshold_px: float, num_hypotheses: int, confidence: float):
    """The adaptive path (one kernel; K traced)."""
    return jax.jit(jax.vmap(lambda k, uv, X, v, K: pnp.ransac_pnp(
        k, uv, X, v, K, threshold_px=threshold_px, num_hypotheses=num_hypotheses, adaptive=True,
        confidence=confidence), in_axes=(0, 0, 0, 0, None)))


# ------------------------------------------------------------------------------------ stages
def read_query(dataset, split: str, name: str, size: tuple[int, int]) -> np.ndarray:
    """The query photo (H, W, 3) uint8; size = (W, H) the map's. Fails with `unreadable_image`
    or `wrong_size`."""

    try:
        rgb = dataset.read_rgb(split, name)
    except DatasetError as e:
        raise StageFailure("unreadable_image", f"unreadable query image: {e}") from None
    if rgb.shape[1::-1] != tuple(size):
        path = dataset[split].root / "rgb" / f"{name}.png"
        raise StageFailure("wrong_size", f"{path}: query image size {rgb.shape[1::-1]} differs from intrinsics "
                                         f"{tuple(size)}")
    return rgb


def segment_query(segmenter, dataset, split: str, name: str, rgb: np.ndarray, gamma: int,
                  num_instances: int = masks.NUM_INSTANCES, classes: dict[str, str] | None = None) -> QueryMasks:
    """Instance masks of the query (Algorithm 1, lines 13-14): segment, relabel compactly, small
    unknown masks (< gamma px) made static. `dataset` None: a photo outside any dataset (its class
    -> category table is `classes`, the map's). Fails with `no_masks`."""

    try:
        inst, cat = segment_compact(segmenter, dataset, split, name, rgb, num_instances, classes=classes)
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


def retrieve(describer, rgb: np.ndarray, keep: np.ndarray | None, database_desc: np.ndarray, k: int,
             local_similarity: np.ndarray | None = None, *, local: SimilarityPart | None = None,
             colour: SimilarityPart | None = None, database_norm: float | None = None) -> Retrieved:
    """Top-k database images by the global descriptor (line 16); `keep` (H, W) bool leaves the
    other pixels out of the query's descriptor (None: the whole image). The VLAD cue of learned
    retrieval, optional, is added to the descriptor's cosine similarity before ranking: `local`, a
    `SimilarityPart` (query VLAD, database VLADs, weight), or `local_similarity` (N,) precomputed;
    the similarities returned are the sums; `colour`, the colour-layout cue's `SimilarityPart`, is
    added the same way. `database_norm`: the largest row norm of `database_desc` (None: computed).
    Ties by index; the same on any CPU (`top_k_weighted`)."""
    g = describer(rgb, keep)
    if local_similarity is None:
        parts = [SimilarityPart(g, database_desc, 1.0, database_norm), local, colour]
        idx, sim = top_k_weighted([p for p in parts if p is not None], k)
        return Retrieved(idx, sim.astype(np.float32))
    sim = cosine_similarity(g[None], database_desc)[0] + np.asarray(local_similarity, np.float64)
    if colour is not None:
        sim = sim + exact_weighted_similarity([colour])
    idx = np.argsort(-sim, kind="stable")[:k]
    return Retrieved(idx, sim[idx].astype(np.float32))


def match_2d3d(extractor, query: Features, retrieved: Retrieved, db_features: list[Features], map_, *,
               image_size: tuple[int, int], max_correspondences: int,
               matches: list[np.ndarray] | None = None) -> RawMatches:
    """The query's matches with all k retrieved images (line 19; one batched call) and, for each
    matched database keypoint, its 3D point (its own depth, else its track's point), instance id
    and track length: the mask-independent half of `correspondences_2d3d`. `matches`: the k
    images' (M_i, 2) matches when already computed (`retrieval_rerank`), else matched here."""
    N = max_correspondences
    k = len(retrieved.indices)
    all_matches = match_many(extractor, query, db_features, image_size) if matches is None else matches
    count = np.array([min(len(m), N) for m in all_matches], np.int64)
    m_pad = bucket_size(int(count.max(initial=1)), N)                    # few shapes to compile
    uv = np.zeros((k, m_pad, 2), np.float32)
    X = np.zeros((k, m_pad, 3), np.float32)
    has_point = np.zeros((k, m_pad), bool)
    ids = np.zeros((k, m_pad), np.int32)
    length = np.zeros((k, m_pad), np.int32)
    for r, (i, m) in enumerate(zip(retrieved.indices, all_matches)):
        m = m[:N]
        n = len(m)
        sl = map_.image_slice(int(i))
        xyz = map_.keypoint_points(int(i))[m[:, 1]]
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
    return bucket_size(int(raw.has_point.sum(1).max(initial=1)), max_correspondences)


def bucket_size(n: int, cap: int) -> int:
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


