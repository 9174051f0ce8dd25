"""The PnP candidates a `Localizer` adds beside the k per-image ones, and the pose fusion after
selection; each is off unless its `LocalizeConfig` field is set:

- `--pool` (`config.pool`): one candidate from all k images' matches pooled (`pooled_candidates`);
- `--covisible N` (`config.covisible`): one per covisible cluster of the retrieved images
  (`covisible_candidates`);
- `--correct N` (`config.correct`): the N best re-solved by guided matching (`pose_correction`);
- `--fuse` (`config.fuse`): the selected pose averaged with the scored candidates that agree with it
  (`pose_fusion`);
- `--refit` (`config.refit`): the selected pose re-fitted on its inliers among all k retrieved images'
  matches (`geometry.inlier_refit`), after `--fuse`; a pose `--refine` accepted is kept as refined
  (unless `config.refit_refined`).

Candidates are rows of (`Correspondences`, `PoseCandidates`) with one name each (the database image,
or a prefixed name for the pooled ones), as the shortlist, verification and records read them.
`loc` is the calling `Localizer` (its config, K and map), `front` its `QueryFront` (not imported
here: the localizer imports this module).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.geometry.inlier_refit import refit_on_inliers
from dinloc_jax.localization import stages
from dinloc_jax.localization.covisible_candidates import (
    COVISIBLE,
    covisibility_clusters,
    image_tracks,
    with_covisible_candidates,
)
from dinloc_jax.localization.pooled_candidates import POOLED, with_pooled_candidate
from dinloc_jax.localization.pose_correction import CorrectionSettings, with_corrected_candidates
from dinloc_jax.localization.pose_fusion import fuse_agreeing
from dinloc_jax.localization.stage_types import Correspondences, PoseCandidates


def with_pooled_and_covisible(loc, key: jax.Array, retrieved: stages.Retrieved, corr: Correspondences,
                              poses: PoseCandidates, names: list[str]
                              ) -> tuple[Correspondences, PoseCandidates, list[str]]:
    """The k per-image rows, then the all-k pooled row (`config.pool`), then one row a covisible
    cluster (`config.covisible`); `names` grows with them."""
    cfg = loc.config
    if cfg.pool:
        corr, poses = with_pooled_candidate(key, corr, poses, loc.K, threshold_px=cfg.pnp_threshold_px,
                                            num_hypotheses=cfg.pnp_hypotheses)
        names = names + [POOLED]
    if cfg.covisible:
        k = len(retrieved.indices)
        tracks = image_tracks(loc.map.kp_track, [loc.map.image_slice(int(i)) for i in retrieved.indices])
        clusters = covisibility_clusters(tracks, cfg.covisible)
        corr, poses, rows = with_covisible_candidates(key, corr, poses, loc.K, clusters,
                                                      threshold_px=cfg.pnp_threshold_px,
                                                      num_hypotheses=cfg.pnp_hypotheses)
        names = names + [COVISIBLE + "+".join(names[r] for r in c if r < k) for c in rows]
    return corr, poses, names


def with_corrected(loc, key: jax.Array, front, corr: Correspondences, poses: PoseCandidates,
                   names: list[str]) -> tuple[Correspondences, PoseCandidates, list[str]]:
    """The `config.correct` best candidates corrected by guided matching, as more rows (`pose_correction`)."""
    cfg = loc.config
    return with_corrected_candidates(
        jax.random.fold_in(key, 1 << 21), loc, front.features, corr, poses, names,
        CorrectionSettings(cfg.correct, cfg.correct_rounds, cfg.correct_views, cfg.correct_radius_px,
                           cfg.correct_min_similarity), drop_dynamic=loc.variant.masks_in_matching)


def fused_selection(best: stages.Selection, poses: PoseCandidates, order: np.ndarray, errors: np.ndarray,
                    radius_m: float, radius_deg: float) -> stages.Selection:
    """`best` averaged with the scored shortlisted candidates (`order` (l,), `errors` (l,)) within
    (`radius_m`, `radius_deg`) of it, weighted by inliers (`fuse_agreeing`); `best` itself when
    fewer than two were scored."""
    scored = order[np.isfinite(errors)]
    if scored.size < 2:
        return best
    R = np.concatenate([best.R[None], poses.R[scored]])
    t = np.concatenate([best.t[None], poses.t[scored]])
    w = np.concatenate([[best.num_inliers], poses.num_inliers[scored]]).astype(np.float64)
    w[1:][scored == order[best.index]] = 0.0           # the selected one counts once (refined or not)
    Rf, tf, _ = fuse_agreeing(R, t, w, 0, radius_m, radius_deg)
    return stages.Selection(best.index, Rf, tf, best.num_inliers)


def final_selection(loc, best: stages.Selection, poses: PoseCandidates, order: np.ndarray, errors: np.ndarray,
                    corr: Correspondences, tick, refinement: Sequence[dict] = ()) -> stages.Selection:
    """The selection after `--fuse` (`fused_selection`) and then `--refit` (`refitted_selection`
    on `corr`, the k retrieved images' rows), each where its config field is on; `tick(stage)`
    times the refit. `refinement`: the refinement step's trace (`refine_selected`); the refit
    leaves a selected pose whose refinement was accepted as it is (a dense fit it would replace
    by an 8 px one), unless `refit_refined`."""
    cfg = loc.config
    if cfg.fuse:
        best = fused_selection(best, poses, order, errors, cfg.fuse_radius_m, cfg.fuse_radius_deg)
    if cfg.refit and (cfg.refit_refined or not refined_accepted(refinement, best.index)):
        best = refitted_selection(best, corr, loc.K, cfg.pnp_threshold_px, cfg.refit_rounds, cfg.refit_steps)
        tick("refit")
    return best


def refined_accepted(refinement: Sequence[dict], index: int) -> bool:
    """Whether the refinement trace (`refine_selected`'s dicts) accepted candidate `index` (a
    position in the shortlist's `order`)."""
    return any(e["accepted"] and e["candidate"] == index for e in refinement)


def refitted_selection(best: stages.Selection, corr: Correspondences, K: np.ndarray, threshold_px: float,
                       rounds: int, steps: int) -> stages.Selection:
    """`best` re-fitted on the valid matches of all rows of `corr` pooled (`refit_on_inliers`; padded
    to a power of two, few shapes to compile): the index and inlier count stay the selected
    candidate's, the pose is the re-fitted one."""
    valid = corr.valid.reshape(-1)
    uv, X = corr.uv.reshape(-1, 2)[valid], corr.X.reshape(-1, 3)[valid]
    n = len(uv)
    size = stages.bucket_size(n, valid.size)
    pad = ((0, size - n), (0, 0))
    res = refit_on_inliers(jnp.asarray(best.R, jnp.float32), jnp.asarray(best.t, jnp.float32), jnp.asarray(K),
                           jnp.asarray(np.pad(X, pad)), jnp.asarray(np.pad(uv, pad)), jnp.asarray(np.arange(size) < n),
                           threshold_px, rounds=rounds, steps=steps)
    return stages.Selection(best.index, np.asarray(res.R, np.float64), np.asarray(res.t, np.float64),
                            best.num_inliers)
