"""Localization: the offline map (build, load), the online stages of Algorithm 1 with typed inputs
and outputs, the variants, per-query records, featuremetric refinement and the `Localizer`."""

from dinloc_jax.localization.mapping import (  # noqa: F401
    FORMAT_VERSION,
    TSDF_BATCH,
    TSDF_SHARD_IMAGES,
    Map,
    MapConfig,
    MapError,
    build_map,
    cache_dir,
    load_map,
)
from dinloc_jax.localization.pipeline import (  # noqa: F401
    LocalizeConfig,
    LocalizeError,
    Localizer,
    localize,
)
from dinloc_jax.localization.records import (  # noqa: F401
    Candidate,
    QueryRecord,
    read_records,
)
from dinloc_jax.localization.refine import (  # noqa: F401
    RefineConfig,
    Refined,
    feature_map,
    lift,
    refine_pose,
)
from dinloc_jax.localization.stages import (  # noqa: F401
    FAILURE_CODES,
    Correspondences,
    DatabaseImages,
    PoseCandidates,
    QueryMasks,
    RawMatches,
    RefinedPoses,
    Renders,
    Retrieved,
    Selection,
    StageFailure,
    correspondence_padding,
    correspondences_2d3d,
    correspondences_from_matches,
    count_inliers,
    estimate_poses,
    inlier_mask,
    match_2d3d,
    nearest_views,
    poses_from_result,
    query_keypoints,
    read_query,
    refine_candidates,
    render_candidates,
    render_for_scorer,
    reprojection_errors,
    retrieve,
    score_candidates,
    segment_query,
    select_correspondences,
    select_pose,
    selection_ranking,
    shortlist,
    texture_renders,
)
from dinloc_jax.localization.variants import (  # noqa: F401
    VARIANTS,
    Variant,
    get_variant,
)
