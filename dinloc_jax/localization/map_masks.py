"""Database masks of map building (Algorithm 1, lines 7-8): per image the instance id under each
keypoint, the mask sizes and categories; images known to have no masks skip the segmenter."""

from __future__ import annotations

import numpy as np

from dinloc_jax.localization.map_store import MapConfig, MapError
from dinloc_jax.masks.criteria import NUM_INSTANCES, keypoint_instances, mask_sizes, reassign_small_by_size
from dinloc_jax.masks.segmenters import SegmentationError, compact_categories, make_segmenter, segment_compact


def segment_database(ds, names: list[str], keypoints_of, config: MapConfig, progress: bool,
                      empty: frozenset[str] = frozenset()) -> dict:
    """Database masks once per image (Algorithm 1, lines 7-8): segment, relabel compactly, apply
    the small-mask reassignment (gamma), and keep what the online stage needs: the instance id
    under every keypoint, the mask sizes and the categories. A database image whose masks
    cannot be made is an error naming the file (never a silent all-static image). The images in
    `empty` have no masks by construction (`maskless_images`) and are neither read nor segmented."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm


    segmenter = make_segmenter(config.segmenter)
    sizes_fn = jax.jit(mask_sizes, static_argnums=1)
    ids_fn = jax.jit(keypoint_instances)
    small_fn = jax.jit(reassign_small_by_size)
    kp_ids, pixels, raw, cats = [], [], [], []
    blank = None
    shape = (ds.intrinsics.height, ds.intrinsics.width, 3)
    # the oracle reads its masks, not the photo: a stand-in of the photo's shape (no PNG decoded)
    photo = (lambda name: ds.read_rgb("db", name)) if getattr(segmenter, "reads_pixels", True) \
        else (lambda name: np.broadcast_to(np.zeros((), np.uint8), shape))
    for name in tqdm(names, desc=f"masks db ({config.segmenter})", unit="img", disable=not progress):
        kp = keypoints_of(name)
        if name in empty:
            if blank is None:       # every pixel background: sizes and categories of an all-zero map
                inst, cat = compact_categories(np.zeros(shape[:2], np.int32), {}, {}, NUM_INSTANCES)
                px = sizes_fn(jnp.asarray(inst, jnp.int32), NUM_INSTANCES)
                blank = (np.asarray(px, np.int32), cat.astype(np.int8),
                         np.asarray(small_fn(px, jnp.asarray(cat), config.gamma)).astype(np.int8))
            kp_ids.append(np.zeros(len(kp), np.uint8))
            pixels.append(blank[0]), raw.append(blank[1]), cats.append(blank[2])
            continue
        try:
            inst, cat = segment_compact(segmenter, ds, "db", name, photo(name), NUM_INSTANCES)
        except SegmentationError as e:
            raise MapError(f"database masks of {name}: {e}") from None
        pad = np.zeros((max(config.max_keypoints, len(kp)), 2), np.float32)   # static size: one compilation
        pad[:len(kp)] = kp
        px = sizes_fn(jnp.asarray(inst, jnp.int32), NUM_INSTANCES)
        ids, _ = ids_fn(jnp.asarray(inst, jnp.int32), jnp.asarray(pad), jnp.asarray(np.arange(len(pad)) < len(kp)))
        kp_ids.append(np.asarray(ids)[:len(kp)].astype(np.uint8))
        pixels.append(np.asarray(px, np.int32))
        raw.append(cat.astype(np.int8))
        cats.append(np.asarray(small_fn(px, jnp.asarray(cat), config.gamma)).astype(np.int8))
    return dict(kp_instance=np.concatenate(kp_ids) if kp_ids else np.zeros(0, np.uint8),
                mask_pixels=np.stack(pixels), mask_category_raw=np.stack(raw), mask_category=np.stack(cats))


def maskless_images(db, segmenter: str) -> frozenset[str]:
    """The database images whose masks are empty without segmenting them: every image with `none`;
    with `oracle`, the rendered views (`dinloc densify` writes them empty instance maps). A real
    segmenter (yolo) segments every image, rendered ones too (their colours are real photographs')."""
    if segmenter == "none":
        return frozenset(db.names)
    return frozenset(db.virtual) if segmenter == "oracle" else frozenset()
