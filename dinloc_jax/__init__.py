"""dinloc-jax: D-InLoc++ indoor visual localization in dynamic environments, in JAX.

The user's API (imported on first use, so `import dinloc_jax` stays light):

    from dinloc_jax import LocalizeConfig, Localizer, load_map
    loc = Localizer(load_map("out/small_map"), LocalizeConfig(variant="d-inloc"))
    result = loc.localize(rgb)                  # (H, W, 3) uint8 -> Localization (pose, candidates, ...)

Algorithm 1 of the paper, line by line, and the function that implements each step
(`stages` = `dinloc_jax.localization.stages`):

| lines | step | function |
|---|---|---|
| 1-11 | offline map: features, pair matching, epipolar check (Eq. 3), tracks, points, mesh | `build_map` |
| (1-11) | the same with virtual views rendered between the stations and indexed | `build_virtual_map` |
| 13-14 | query instance masks, small unknown masks made static (gamma) | `stages.segment_query` |
| 15 | query keypoints, dynamic ones dropped | `stages.query_keypoints` |
| 16 | top-k database images by the global descriptor | `stages.retrieve` |
| 17-20 | 2D-2D matches with each retrieved image, lifted to 2D-3D | `stages.match_2d3d` |
| 21-25 | beta criterion (Eq. 4), unknown masks by delta, match filter | `stages.correspondences_from_matches` |
| 26-30 | LO-RANSAC PnP per retrieved image | `stages.estimate_poses` (`geometry.ransac`) |
| 31 | the l poses with most inliers | `stages.shortlist` |
| 32-34 | render each candidate from the map mesh | `stages.render_candidates` |
| 35 | verification error, dynamic pixels left out (DensePV / learned) | `stages.score_candidates` (`scoring`) |
| 36-37 | the pose with the lowest error (ties: most inliers) | `stages.select_pose` |
| all, one photo | the online part | `Localizer.localize` |
| all, a dataset | every query of a split, resumable, Ray | `localize` |
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dinloc_jax._lazy import attach
from dinloc_jax.jax_setup import pin_cpu_kernels

pin_cpu_kernels()            # before numpy, torch and jax load their kernels: results the same on any x86-64 CPU
__version__ = "0.1.0"

_EXPORTS = {
    "load_map": "dinloc_jax.localization.mapping",
    "build_map": "dinloc_jax.localization.mapping",
    "build_virtual_map": "dinloc_jax.localization.virtual_map",
    "Map": "dinloc_jax.localization.mapping",
    "MapConfig": "dinloc_jax.localization.mapping",
    "load_dataset": ("dinloc_jax.data.dataset", "load"),
    "densify": "dinloc_jax.data.virtual_views",
    "DensifyConfig": "dinloc_jax.data.virtual_views",
    "LocalizeConfig": "dinloc_jax.localization.config",
    "LocalizeError": "dinloc_jax.localization.config",
    "Localizer": "dinloc_jax.localization.localizer",
    "Localization": "dinloc_jax.localization.localizer",
    "CandidatePose": "dinloc_jax.localization.localizer",
    "localize": "dinloc_jax.localization.pipeline",
    "Pose": "dinloc_jax.geometry.pose",
    "Scorer": "dinloc_jax.scoring.scorer",
    "register_scorer": "dinloc_jax.scoring.scorer",
    "make_scorer": "dinloc_jax.plugins",
    "scorer_names": "dinloc_jax.plugins",
    "Variant": "dinloc_jax.localization.variants",
    "register_variant": "dinloc_jax.localization.variants",
    "variant_names": "dinloc_jax.plugins",
    "evaluate": "dinloc_jax.evaluation.evaluate",
}
__all__ = [
    "CandidatePose",
    "DensifyConfig",
    "Localization",
    "LocalizeConfig",
    "LocalizeError",
    "Localizer",
    "Map",
    "MapConfig",
    "Pose",
    "Scorer",
    "Variant",
    "build_map",
    "build_virtual_map",
    "densify",
    "evaluate",
    "load_dataset",
    "load_map",
    "localize",
    "make_scorer",
    "register_scorer",
    "register_variant",
    "scorer_names",
    "variant_names",
]

if TYPE_CHECKING:
    from dinloc_jax.data.dataset import load as load_dataset
    from dinloc_jax.evaluation.evaluate import evaluate
    from dinloc_jax.geometry.pose import Pose
    from dinloc_jax.localization.config import LocalizeConfig, LocalizeError
    from dinloc_jax.localization.localizer import CandidatePose, Localization, Localizer
    from dinloc_jax.localization.mapping import Map, MapConfig, build_map, load_map
    from dinloc_jax.localization.pipeline import localize
    from dinloc_jax.localization.variants import Variant, register_variant
    from dinloc_jax.localization.virtual_map import build_virtual_map
    from dinloc_jax.plugins import make_scorer, scorer_names, variant_names
    from dinloc_jax.scoring.scorer import Scorer, register_scorer


__getattr__, __dir__ = attach(__name__, _EXPORTS)
