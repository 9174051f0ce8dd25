"""Candidate scoring (the verification step of Algorithm 1): the `Scorer` contract and its registry,
dense RootSIFT, the learned CNN scorer and its training."""

from dinloc_jax.scoring.dsift import (  # noqa: F401
    CLIP,
    EPS,
    NUM_BINS,
    NUM_ORIENTATIONS,
    batched_verification_error,
    dense_rootsift,
    error_against,
    grid_centres,
    orientation_maps,
    query_descriptors,
    verification_error,
)
from dinloc_jax.scoring.gate import (  # noqa: F401
    GATE_CORRECT,
    GATE_RECALL,
    calibrate_gate,
    calibrate_gate_by_selection,
    gated_selection_accuracy,
    gated_selection_hits,
)
from dinloc_jax.scoring.learned import (  # noqa: F401
    CHECKPOINT_VERSION,
    DEFAULT_CHECKPOINT,
    HEADS,
    CheckpointError,
    ScorerConfig,
    apply_head,
    encoder_spec,
    init_params,
    load_checkpoint,
    load_default_or,
    prepare,
    save_checkpoint,
    score,
    score_many,
    target_error,
)
from dinloc_jax.scoring.pairs import (  # noqa: F401
    PLACE_CELL_M,
    SCHEDULE,
    concatenate_pairs,
    make_pairs,
    perturbations,
    place_of,
    pose_errors,
    split_by_place,
)
from dinloc_jax.scoring.scorer import (  # noqa: F401
    DSIFT_RESOLUTION,
    Scorer,
    dsift_scorer,
    gated_errors,
    make_scorer,
    register_scorer,
    scorer_names,
)
from dinloc_jax.scoring.training import (  # noqa: F401
    RANK_MARGIN,
    RANK_TEMPERATURE,
    pairwise_ranking_loss,
    predict_from_prefix,
    sources_from_arguments,
    train,
    train_scorer,
)
