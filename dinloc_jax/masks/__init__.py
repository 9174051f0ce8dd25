"""Instance masks of moving objects: the small-mask reassignment (gamma), the beta criterion (paper
Eq. 4, delta), and the segmenters (oracle ground truth, none, YOLOv5s-seg).

Every public name of the submodules is available here (imported on first use)."""

from dinloc_jax._lazy import attach

_SUBMODULES = (
    "criteria",
    "segmenters",
    "yolo",
)
_EXPORTS = {
    "NUM_INSTANCES": "dinloc_jax.masks.criteria",
    "mask_sizes": "dinloc_jax.masks.criteria",
    "reassign_small_masks": "dinloc_jax.masks.criteria",
    "reassign_small_by_size": "dinloc_jax.masks.criteria",
    "keypoint_instances": "dinloc_jax.masks.criteria",
    "moving_object_criterion": "dinloc_jax.masks.criteria",
    "criterion_from_ids": "dinloc_jax.masks.criteria",
    "reassign_unknown_masks": "dinloc_jax.masks.criteria",
    "keep_matches": "dinloc_jax.masks.criteria",
    "keep_by_ids": "dinloc_jax.masks.criteria",
    "CATEGORY_IDS": "dinloc_jax.masks.segmenters",
    "COCO_CATEGORIES": "dinloc_jax.masks.segmenters",
    "SegmentationError": "dinloc_jax.masks.segmenters",
    "Segmenter": "dinloc_jax.masks.segmenters",
    "OracleSegmenter": "dinloc_jax.masks.segmenters",
    "NoSegmenter": "dinloc_jax.masks.segmenters",
    "SEGMENTERS": "dinloc_jax.masks.segmenters",
    "make_segmenter": "dinloc_jax.masks.segmenters",
    "compact_categories": "dinloc_jax.masks.segmenters",
    "segment_compact": "dinloc_jax.masks.segmenters",
    "WHEEL": "dinloc_jax.masks.yolo",
    "CATEGORIES": "dinloc_jax.masks.yolo",
    "COCO_NAMES": "dinloc_jax.masks.yolo",
    "YoloUnavailable": "dinloc_jax.masks.yolo",
    "checkpoint_path": "dinloc_jax.masks.yolo",
    "load_checkpoint": "dinloc_jax.masks.yolo",
    "postprocess": "dinloc_jax.masks.yolo",
    "YoloSegmenter": "dinloc_jax.masks.yolo",
}
__all__ = [
    "CATEGORIES",
    "CATEGORY_IDS",
    "COCO_CATEGORIES",
    "COCO_NAMES",
    "NUM_INSTANCES",
    "NoSegmenter",
    "OracleSegmenter",
    "SEGMENTERS",
    "SegmentationError",
    "Segmenter",
    "WHEEL",
    "YoloSegmenter",
    "YoloUnavailable",
    "checkpoint_path",
    "compact_categories",
    "criterion_from_ids",
    "keep_by_ids",
    "keep_matches",
    "keypoint_instances",
    "load_checkpoint",
    "make_segmenter",
    "mask_sizes",
    "moving_object_criterion",
    "postprocess",
    "reassign_small_by_size",
    "reassign_small_masks",
    "reassign_unknown_masks",
    "segment_compact",
]

__getattr__, __dir__ = attach(__name__, _EXPORTS, _SUBMODULES)
