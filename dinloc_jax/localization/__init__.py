"""Localization: the offline map (build, load), the online stages of Algorithm 1 with typed inputs
and outputs, the variants, per-query records, featuremetric refinement and the `Localizer`."""

from dinloc_jax.localization.candidate_refinement import (  # noqa: F401
    count_inliers,
    inlier_mask,
    refine_candidates,
    reprojection_errors,
)
from dinloc_jax.localization.config import (  # noqa: F401
    LocalizeConfig,
    LocalizeError,
)
from dinloc_jax.localization.localizer import (  # noqa: F401
    CandidatePose,
    Localization,
    Localizer,
    QueryFront,
)
from dinloc_jax.localization.map_store import (  # noqa: F401
    FORMAT_VERSION,
    Map,
    MapConfig,
    MapError,
    cache_dir,
    load_map,
)
from dinloc_jax.localization.mapping import (  # noqa: F401
    TSDF_BATCH,
    TSDF_SHARD_IMAGES,
    build_map,
)
from dinloc_jax.localization.pipeline import (  # noqa: F401
    DatasetQueries,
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
from dinloc_jax.localization.refinement_step import (  # noqa: F401
    refine_selected,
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
from dinloc_jax.localization.stages import (  # noqa: F401
    correspondence_padding,
    correspondences_2d3d,
    correspondences_from_matches,
    estimate_poses,
    match_2d3d,
    poses_from_result,
    query_keypoints,
    read_query,
    retrieve,
    segment_query,
    select_correspondences,
    shortlist,
)
from dinloc_jax.localization.texture_views import (  # noqa: F401
    DatabaseImages,
    nearest_views,
    texture_renders,
)
from dinloc_jax.localization.variants import (  # noqa: F401
    VARIANTS,
    Variant,
    get_variant,
    register_variant,
    variant_names,
)
from dinloc_jax.localization.verification import (  # noqa: F401
    render_candidates,
    render_for_scorer,
    score_candidates,
    select_pose,
    selection_ranking,
)
