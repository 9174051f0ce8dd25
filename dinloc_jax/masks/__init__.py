"""Instance masks of moving objects: the small-mask reassignment (gamma), the beta criterion (paper
Eq. 4, delta), and the segmenters (oracle ground truth, none, YOLOv5s-seg)."""

from dinloc_jax.masks.criteria import (  # noqa: F401
    NUM_INSTANCES,
    criterion_from_ids,
    keep_by_ids,
    keep_matches,
    keypoint_instances,
    mask_sizes,
    moving_object_criterion,
    reassign_small_by_size,
    reassign_small_masks,
    reassign_unknown_masks,
)
from dinloc_jax.masks.segmenters import (  # noqa: F401
    CATEGORY_IDS,
    COCO_CATEGORIES,
    SEGMENTERS,
    NoSegmenter,
    OracleSegmenter,
    SegmentationError,
    Segmenter,
    compact_categories,
    make_segmenter,
    segment_compact,
)
from dinloc_jax.masks.yolo import (  # noqa: F401
    CATEGORIES,
    COCO_NAMES,
    WHEEL,
    YoloSegmenter,
    YoloUnavailable,
    checkpoint_path,
    load_checkpoint,
    postprocess,
)
