"""The refinement step of the pipeline (`LocalizeConfig.refine`): the best-scored candidates refined
featuremetrically (`refine.refine_pose` through `stages.refine_candidates`), re-scored with the
variant's scorer and accepted only where they score no worse and keep their PnP inliers; then the
selection runs again."""

from __future__ import annotations

import numpy as np

from dinloc_jax.localization import stages
from dinloc_jax.localization.refine import RefineConfig


def refine_selected(loc, rgb: np.ndarray, dynamic: np.ndarray | None, corr: stages.Correspondences,
                    poses: stages.PoseCandidates, order: np.ndarray, errors: np.ndarray, ranking: np.ndarray,
                    trace: list[dict]) -> stages.Selection:
    """Refines the `refine_top` best-scored candidates of a `Localizer` `loc`, re-scores them and
    keeps a refined pose only where its verification error is lower (within
    `refine_score_tolerance`) and it keeps at least `refine_keep_inliers` of its PnP pose's
    inliers (the 2D-3D matches anchor it: a render-based cost alone lets a pose drift along the
    mesh's blur); then selects again. `ranking`: the selection ranking of `errors`. One dict per
    refined candidate goes to `trace`."""
    cfg = loc.config
    top = [int(i) for i in ranking[:cfg.refine_top]]
    if not top:
        return stages.select_ranked(poses, order, ranking)
    js = order[top]
    pnp_inliers = np.stack([stages.inlier_mask(corr, j, poses.R[j], poses.t[j], loc.K, cfg.pnp_threshold_px)
                            for j in js])
    anchors = (corr.uv[js], np.nan_to_num(corr.X[js]), pnp_inliers) if cfg.refine_anchors else None
    ref = stages.refine_candidates(loc.renderer, rgb, dynamic, poses.R[js], poses.t[js], loc.K, loc.size,
                                   RefineConfig(features=cfg.refine_features), anchors=anchors,
                                   texture_views=loc.texture_views(cfg.refine_texture))
    refined = stages.PoseCandidates(ref.R, ref.t, poses.num_inliers[js], ref.success)
    renders, gate_renders = stages.render_for_scorer(
        loc.renderer, loc.scorer, refined, np.arange(len(js)), loc.K, loc.size, cfg.verification_scale,
        cfg.candidates, loc.texture_views(cfg.verification_texture))
    new_errors = stages.score_candidates(loc.scorer, rgb, dynamic, renders, gate_renders)
    R, t, errs = poses.R.copy(), poses.t.copy(), np.array(errors, np.float64)
    for n, (i, j) in enumerate(zip(top, js)):
        inl_before = int(pnp_inliers[n].sum())
        inl_after = stages.count_inliers(corr, j, ref.R[n], ref.t[n], loc.K, cfg.pnp_threshold_px)
        accepted = bool(ref.success[n] and np.isfinite(new_errors[n])
                        and new_errors[n] < errors[i] + cfg.refine_score_tolerance
                        and inl_after >= cfg.refine_keep_inliers * inl_before)
        trace.append({"candidate": i, "accepted": accepted, "steps": int(ref.steps[n]),
                      "rounds": int(ref.rounds[n]), "cost_before": _num(ref.cost_before[n]),
                      "cost_after": _num(ref.cost_after[n]), "error_before": _num(errors[i]),
                      "error_after": _num(new_errors[n]), "inliers_before": inl_before,
                      "inliers_after": inl_after, "R": ref.R[n].tolist(), "t": ref.t[n].tolist()})
        if accepted:
            R[j], t[j], errs[i] = ref.R[n], ref.t[n], min(errors[i], new_errors[n])
    return stages.select_pose(stages.PoseCandidates(R, t, poses.num_inliers, poses.success), order, errs,
                              loc.selection_tolerance, loc.selection_min_inliers)


def _num(x) -> float | None:
    """A float for the jsonl (None for NaN / inf)."""
    return float(x) if np.isfinite(x) else None
