"""Segmenters: instance ids and class names per image, and the class -> category tables.

A segmenter is any callable `(dataset, split, name, rgb) -> (instances (H, W) int32, {id: class})`
with a `name`; 0 is the background. `OracleSegmenter` reads the dataset's instance masks; a
learned segmenter for real photographs plugs in with the same signature.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from dinloc_jax.data.dataset import DatasetError, instance_ids
from dinloc_jax.masks.criteria import DYNAMIC, STATIC, UNKNOWN
from dinloc_jax.masks.yolo import YoloSegmenter, checkpoint_path

CATEGORY_IDS = {"static": STATIC, "dynamic": DYNAMIC, "unknown": UNKNOWN}
# The paper's table for COCO classes: person dynamic; background, tv, refrigerator static; the rest unknown.
COCO_CATEGORIES = {"person": "dynamic", "background": "static", "tv": "static", "refrigerator": "static"}


class SegmentationError(ValueError):
    """An image's masks cannot be made (missing or malformed mask files, wrong size); names the file."""


class Segmenter(Protocol):
    name: str

    def __call__(self, dataset, split: str, name: str, rgb: np.ndarray) -> tuple[np.ndarray, dict[int, str]]: ...


class OracleSegmenter:
    """The dataset's own instance masks (ground truth of the generator)."""
    name = "oracle"
    reads_pixels = False       # the photo passed in is used for its shape only

    def __call__(self, dataset, split, name, rgb):
        if dataset is None:
            raise SegmentationError("the oracle segmenter reads a dataset's ground-truth masks, and this photo "
                                    "comes from no dataset: pass masks=(instances, classes) to Localizer.localize, "
                                    "or use segmenter 'none' or 'yolo'")
        folder = dataset[split].root / "instances"
        if not folder.is_dir():
            raise SegmentationError(f"{folder} does not exist: this dataset has no ground-truth masks (real data?); "
                                    f"use --segmenter none, or a real segmenter ({', '.join(SEGMENTERS)})")
        return dataset.read_instances(split, name)


class NoSegmenter:
    """No masks at all: every pixel is background (static). For data without ground-truth masks
    and the variants that do not use masks (`inloc`)."""
    name = "none"

    def __call__(self, dataset, split, name, rgb):
        return np.zeros(rgb.shape[:2], np.int32), {}


# Segmenters by name (`LocalizeConfig.segmenter`); a real segmenter registers a factory here.
def _yolo():

    checkpoint_path()          # fails now, with how to install the extra, rather than at the first image
    return YoloSegmenter()


SEGMENTERS = {"oracle": OracleSegmenter, "none": NoSegmenter, "yolo": _yolo}


def make_segmenter(name: str) -> Segmenter:
    if name not in SEGMENTERS:
        raise ValueError(f"unknown segmenter {name!r}; choose one of {', '.join(SEGMENTERS)}")
    return SEGMENTERS[name]()


def compact_categories(instances: np.ndarray, table: dict[int, str], class_to_category: dict[str, str],
                       num_instances: int, default: str = "unknown") -> tuple[np.ndarray, np.ndarray]:
    """Relabels instance ids to 0..m-1 (0 = background) and returns (instances (H, W) int32,
    category (num_instances,) int32). Classes missing from the table get `default`; ids
    beyond `num_instances` - 1 (more instances than the kernels' static size) become background."""
    ids = instance_ids(instances)
    ids = ids[ids != 0]
    lut = np.zeros(int(instances.max(initial=0)) + 1, np.int32)
    lut[ids] = np.arange(1, len(ids) + 1)
    compact = lut[instances]
    compact[compact >= num_instances] = 0
    category = np.full(num_instances, STATIC, np.int32)
    for new, old in enumerate(ids, 1):
        if new < num_instances:
            category[new] = CATEGORY_IDS[class_to_category.get(table.get(int(old), ""), default)]
    return compact, category


def segment_compact(segmenter: Segmenter, dataset, split: str, name: str, rgb: np.ndarray,
                    num_instances: int, classes: dict[str, str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Segments one image and relabels it: (instances (H, W) uint8 compact ids, 0 = background,
    category (num_instances,) int32 before any reassignment). `classes` (class -> category):
    default the dataset's. Raises SegmentationError naming the image when its masks cannot be
    made or do not have the image's size."""

    try:
        inst, table = segmenter(dataset, split, name, rgb)
    except DatasetError as e:
        raise SegmentationError(str(e)) from None
    if inst.shape != rgb.shape[:2]:
        raise SegmentationError(f"{split}/{name}: instance mask size {inst.shape} differs from the image "
                                f"{rgb.shape[:2]} (segmenter {segmenter.name!r})")
    # a segmenter with its own class vocabulary (COCO for yolo) brings its class -> category table
    base = classes if classes is not None else (dataset.classes if dataset is not None else {})
    classes = {**base, **getattr(segmenter, "categories", {})}
    compact, category = compact_categories(inst, table, classes, num_instances)
    return compact.astype(np.uint8), category
