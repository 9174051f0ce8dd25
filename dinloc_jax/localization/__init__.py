"""Localization: the offline map (build, load), the online stages of Algorithm 1 with typed inputs
and outputs, the variants, per-query records, featuremetric refinement and the `Localizer`.

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use)."""

from importlib import import_module

_SUBMODULES = (
    "variants",
    "config",
    "records",
    "stage_types",
    "texture_views",
    "verification",
    "candidate_refinement",
    "stages",
    "map_store",
    "map_workers",
    "mapping",
    "refine",
    "refinement_step",
    "localizer",
    "pipeline",
)
_EXPORTS = {
    "Variant": "dinloc_jax.localization.variants",
    "VARIANTS": "dinloc_jax.localization.variants",
    "register_variant": "dinloc_jax.localization.variants",
    "variant_names": "dinloc_jax.localization.variants",
    "get_variant": "dinloc_jax.localization.variants",
    "LocalizeConfig": "dinloc_jax.localization.config",
    "LocalizeError": "dinloc_jax.localization.config",
    "Candidate": "dinloc_jax.localization.records",
    "QueryRecord": "dinloc_jax.localization.records",
    "read_records": "dinloc_jax.localization.records",
    "FAILURE_CODES": "dinloc_jax.localization.stage_types",
    "StageFailure": "dinloc_jax.localization.stage_types",
    "QueryMasks": "dinloc_jax.localization.stage_types",
    "Retrieved": "dinloc_jax.localization.stage_types",
    "Correspondences": "dinloc_jax.localization.stage_types",
    "RawMatches": "dinloc_jax.localization.stage_types",
    "PoseCandidates": "dinloc_jax.localization.stage_types",
    "Renders": "dinloc_jax.localization.stage_types",
    "RefinedPoses": "dinloc_jax.localization.stage_types",
    "Selection": "dinloc_jax.localization.stage_types",
    "nearest_views": "dinloc_jax.localization.texture_views",
    "DatabaseImages": "dinloc_jax.localization.texture_views",
    "texture_renders": "dinloc_jax.localization.texture_views",
    "render_candidates": "dinloc_jax.localization.verification",
    "score_candidates": "dinloc_jax.localization.verification",
    "render_for_scorer": "dinloc_jax.localization.verification",
    "selection_ranking": "dinloc_jax.localization.verification",
    "select_pose": "dinloc_jax.localization.verification",
    "refine_candidates": "dinloc_jax.localization.candidate_refinement",
    "reprojection_errors": "dinloc_jax.localization.candidate_refinement",
    "inlier_mask": "dinloc_jax.localization.candidate_refinement",
    "count_inliers": "dinloc_jax.localization.candidate_refinement",
    "select_correspondences": "dinloc_jax.localization.stages",
    "read_query": "dinloc_jax.localization.stages",
    "segment_query": "dinloc_jax.localization.stages",
    "query_keypoints": "dinloc_jax.localization.stages",
    "retrieve": "dinloc_jax.localization.stages",
    "match_2d3d": "dinloc_jax.localization.stages",
    "correspondence_padding": "dinloc_jax.localization.stages",
    "correspondences_from_matches": "dinloc_jax.localization.stages",
    "correspondences_2d3d": "dinloc_jax.localization.stages",
    "estimate_poses": "dinloc_jax.localization.stages",
    "poses_from_result": "dinloc_jax.localization.stages",
    "shortlist": "dinloc_jax.localization.stages",
    "FORMAT_VERSION": "dinloc_jax.localization.map_store",
    "MapError": "dinloc_jax.localization.map_store",
    "MapConfig": "dinloc_jax.localization.map_store",
    "Map": "dinloc_jax.localization.map_store",
    "cache_dir": "dinloc_jax.localization.map_store",
    "load_map": "dinloc_jax.localization.map_store",
    "TSDF_SHARD_IMAGES": "dinloc_jax.localization.map_workers",
    "TSDF_BATCH": "dinloc_jax.localization.map_workers",
    "build_map": "dinloc_jax.localization.mapping",
    "RefineConfig": "dinloc_jax.localization.refine",
    "Refined": "dinloc_jax.localization.refine",
    "feature_map": "dinloc_jax.localization.refine",
    "lift": "dinloc_jax.localization.refine",
    "refine_pose": "dinloc_jax.localization.refine",
    "refine_selected": "dinloc_jax.localization.refinement_step",
    "CandidatePose": "dinloc_jax.localization.localizer",
    "Localization": "dinloc_jax.localization.localizer",
    "QueryFront": "dinloc_jax.localization.localizer",
    "Localizer": "dinloc_jax.localization.localizer",
    "DatasetQueries": "dinloc_jax.localization.pipeline",
    "localize": "dinloc_jax.localization.pipeline",
}
__all__ = [
    "Candidate",
    "CandidatePose",
    "Correspondences",
    "DatabaseImages",
    "DatasetQueries",
    "FAILURE_CODES",
    "FORMAT_VERSION",
    "Localization",
    "LocalizeConfig",
    "LocalizeError",
    "Localizer",
    "Map",
    "MapConfig",
    "MapError",
    "PoseCandidates",
    "QueryFront",
    "QueryMasks",
    "QueryRecord",
    "RawMatches",
    "RefineConfig",
    "Refined",
    "RefinedPoses",
    "Renders",
    "Retrieved",
    "Selection",
    "StageFailure",
    "TSDF_BATCH",
    "TSDF_SHARD_IMAGES",
    "VARIANTS",
    "Variant",
    "build_map",
    "cache_dir",
    "correspondence_padding",
    "correspondences_2d3d",
    "correspondences_from_matches",
    "count_inliers",
    "estimate_poses",
    "feature_map",
    "get_variant",
    "inlier_mask",
    "lift",
    "load_map",
    "localize",
    "match_2d3d",
    "nearest_views",
    "poses_from_result",
    "query_keypoints",
    "read_query",
    "read_records",
    "refine_candidates",
    "refine_pose",
    "refine_selected",
    "register_variant",
    "render_candidates",
    "render_for_scorer",
    "reprojection_errors",
    "retrieve",
    "score_candidates",
    "segment_query",
    "select_correspondences",
    "select_pose",
    "selection_ranking",
    "shortlist",
    "texture_renders",
    "variant_names",
]


def __getattr__(name: str):
    # Submodules are imported on first use: importing the package stays light and no package
    # import can close a cycle between the layers.
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
