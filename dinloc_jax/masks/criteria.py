"""Moving-object mask logic of D-InLoc (paper section 3): small-mask reassignment (gamma), the
moving-object criterion beta, reassignment of unknown masks (delta) and match filtering.

Masks come as an instance image (H, W) int32 (0 = background, ids < M) and a category per
instance id (M,) int32 with STATIC = 0, DYNAMIC = 1, UNKNOWN = 2 (category[0] is the
background and should be STATIC). Pure, jit-able, vmap-able.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

STATIC, DYNAMIC, UNKNOWN = 0, 1, 2
NUM_INSTANCES = 64   # instance slots per image in the pipeline's mask kernels (static size)


def mask_sizes(instances: Int[Array, "H W"], num_instances: int) -> Int[Array, "M"]:
    """Pixel count of every instance id 0..M-1 (ids outside the range are ignored)."""
    ids = instances.reshape(-1)
    inside = (ids >= 0) & (ids < num_instances)
    return jnp.zeros(num_instances, jnp.int32).at[jnp.where(inside, ids, 0)].add(inside.astype(jnp.int32))


def reassign_small_masks(instances: Int[Array, "H W"], category: Int[Array, "M"], min_pixels,
                         *, include_dynamic: bool = False) -> Int[Array, "M"]:
    """Unknown masks smaller than `min_pixels` (gamma) become STATIC (Algorithm 1,
    reassign_small_masks(gamma, S, U)). With `include_dynamic`, small dynamic masks too."""
    return reassign_small_by_size(mask_sizes(instances, category.shape[0]), category, min_pixels,
                                  include_dynamic=include_dynamic)


def reassign_small_by_size(sizes: Int[Array, "M"], category: Int[Array, "M"], min_pixels, *,
                           include_dynamic: bool = False) -> Int[Array, "M"]:
    """`reassign_small_masks` from the masks' pixel counts (M,) (as the map stores them)."""
    small = sizes < min_pixels
    eligible = (category == UNKNOWN) | (include_dynamic & (category == DYNAMIC))
    return jnp.where(small & eligible, STATIC, category).astype(category.dtype)


def keypoint_instances(instances: Int[Array, "H W"], uv: Float[Array, "N 2"], valid: Bool[Array, "N"]
                       ) -> tuple[Int[Array, "N"], Bool[Array, "N"]]:
    """Instance id under each keypoint (nearest pixel) and whether it lies inside the image."""
    h, w = instances.shape
    finite = jnp.all(jnp.isfinite(uv), axis=1)
    px = jnp.round(jnp.where(finite[:, None], uv, -1.0)).astype(jnp.int32)
    inside = valid & finite & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    ids = instances[jnp.clip(px[:, 1], 0, h - 1), jnp.clip(px[:, 0], 0, w - 1)]
    return jnp.where(inside, ids, 0), inside


def moving_object_criterion(instances: Int[Array, "H W"], uv: Float[Array, "N 2"], valid: Bool[Array, "N"],
                            track_length: Int[Array, "N"], has_query_match: Bool[Array, "N"], *,
                            num_instances: int = 256, min_track_length: int = 3) -> Float[Array, "M"]:
    """beta per instance (M,) = g(u) / num_px(u).

    g(u) counts the keypoints inside mask u whose 3D track has length >= `min_track_length`
    and which have a correspondence in the query. The paper prints beta = g(u) - num_px(u)
    (Eq. 4), which is negative for any mask larger than its keypoint count; the authors'
    released code uses the ratio g(u) / num_px(u), compared against thresholds delta of about
    1e-9 to 3e-5, and so does this function. beta = 0 for empty masks and for id 0.
    """
    ids, inside = keypoint_instances(instances, uv, valid)
    return criterion_from_ids(ids, inside, track_length, has_query_match, mask_sizes(instances, num_instances),
                              min_track_length=min_track_length)


def criterion_from_ids(ids: Int[Array, "N"], inside: Bool[Array, "N"], track_length: Int[Array, "N"],
                       has_query_match: Bool[Array, "N"], sizes: Int[Array, "M"], *,
                       min_track_length: int = 3) -> Float[Array, "M"]:
    """`moving_object_criterion` from the instance id under each keypoint (N,) (0 outside the
    image or off every mask) and the masks' pixel counts (M,), as the map stores them."""
    num_instances = sizes.shape[0]
    good = inside & (track_length >= min_track_length) & has_query_match & (ids < num_instances)
    g = jnp.zeros(num_instances, jnp.float32).at[jnp.where(good, ids, 0)].add(good.astype(jnp.float32))
    px = sizes.astype(jnp.float32)
    beta = jnp.where(px > 0, g / jnp.maximum(px, 1.0), 0.0)
    return beta.at[0].set(0.0)


def reassign_unknown_masks(category: Int[Array, "M"], beta: Float[Array, "M"], delta) -> Int[Array, "M"]:
    """Unknown masks with beta > delta become STATIC, the other unknown masks DYNAMIC."""
    cat = jnp.where((category == UNKNOWN) & (beta > delta), STATIC, category)
    return jnp.where(cat == UNKNOWN, DYNAMIC, cat).astype(category.dtype)


def keep_matches(instances: Int[Array, "H W"], category: Int[Array, "M"], uv: Float[Array, "N 2"],
                 valid: Bool[Array, "N"]) -> Bool[Array, "N"]:
    """valid and not on a DYNAMIC mask (ids >= M count as background)."""
    ids, _ = keypoint_instances(instances, uv, valid)
    return keep_by_ids(ids, category, valid & jnp.all(jnp.isfinite(uv), axis=1))


def keep_by_ids(ids: Int[Array, "N"], category: Int[Array, "M"], valid: Bool[Array, "N"]) -> Bool[Array, "N"]:
    """valid and the keypoint's instance id (N,) not on a DYNAMIC mask (ids >= M: background)."""
    M = category.shape[0]
    cat = jnp.where(ids < M, category[jnp.clip(ids, 0, M - 1)], STATIC)
    return valid & (cat != DYNAMIC)
