"""Verification, Algorithm 1 lines 32-37: render the shortlisted poses from the map mesh, score
them against the query with a `Scorer`, and select (ties of the scorer's resolution go to the
candidate with most PnP inliers)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.localization.stage_types import PoseCandidates, Renders, Selection
from dinloc_jax.localization.texture_views import texture_renders
from dinloc_jax.scoring.scorer import gated_errors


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
    (D-InLoc); None compares every pixel. `scorer`: a `scoring.Scorer` (`plugins.make_scorer`); one with a
    `gate` needs the same candidates rendered at the gate's size as `gate_renders` (unless its
    threshold is infinite: then the gate cannot change the errors and is not run)."""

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


def selection_ranking(errors: np.ndarray, inliers: np.ndarray, tolerance: float = 0.0,
                      min_inlier_share: float = 0.0) -> np.ndarray:
    """Candidate indices (into `errors`, (C,)) best first: those scored within `tolerance` of the
    lowest error are ties of the scorer and come first by most PnP `inliers` (C,) (then lower
    error), the other scored ones follow by error; unscored (inf / NaN) ones are left out.
    tolerance 0: by error alone (paper line 37, sort_poses_ascending). With `min_inlier_share` > 0
    the candidates with fewer inliers than that share of the most among the scored ones rank after
    all others (the same order among themselves): a pose on a handful of inliers does not win on
    its render alone."""
    errors = np.asarray(errors, np.float64)
    scored = np.flatnonzero(np.isfinite(errors))
    if scored.size == 0:
        return scored
    inl = np.asarray(inliers, np.float64)[scored]
    eligible = inl >= min_inlier_share * inl.max()
    err = errors[scored]
    tied = eligible & (err <= err[eligible].min() + tolerance)
    key_inliers = np.where(tied, -inl, 0.0)
    return scored[np.lexsort((err, key_inliers, ~tied, ~eligible))]


def select_pose(poses: PoseCandidates, order: np.ndarray, errors: np.ndarray, tolerance: float = 0.0,
                min_inlier_share: float = 0.0) -> Selection:
    """The first of `selection_ranking` over the shortlisted candidates (`order` (C,) indexes
    `poses`; errors (C,)): the lowest error, or with `tolerance` > 0 the one with most inliers
    among those within it of the lowest (among those with at least `min_inlier_share` of the most
    inliers); when no candidate could be scored, the one with most inliers (the shortlist's first)."""
    return select_ranked(poses, order, selection_ranking(errors, poses.num_inliers[np.asarray(order)], tolerance,
                                                         min_inlier_share))


def select_ranked(poses: PoseCandidates, order: np.ndarray, ranking: np.ndarray) -> Selection:
    """The first of a `selection_ranking` (indices into `order`); the shortlist's first when it is
    empty (nothing scored)."""
    i = int(ranking[0]) if ranking.size else 0
    j = int(order[i])
    return Selection(i, poses.R[j], poses.t[j], int(poses.num_inliers[j]))
