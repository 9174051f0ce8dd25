"""Dense RootSIFT and the masked dense pose-verification score (InLoc's DensePV, D-InLoc's
masked variant), as pure, jit-able, vmap-able and differentiable JAX functions.

Descriptor (VLFeat `vl_phow(..., 'sizes', bin_size, 'step', step)` style):
  grey image -> Gaussian smoothing, sigma = sqrt((bin_size / 6)^2 - 0.25) px
  -> central-difference gradients -> 8 orientation channels, each gradient's magnitude split
     linearly between its two nearest orientation bins
  -> 4x4 spatial bins of `bin_size` px; every pixel votes bilinearly into its nearest bin
     centres (a triangular window of half-width `bin_size`, separable, as VLFeat)
  -> L2-normalise, clip at 0.2, L2-normalise, then RootSIFT (L1-normalise, square root).
Descriptor centres lie on a grid of `step` px starting 1.5 * bin_size px from the top-left
pixel centre, so a descriptor's 32 px patch (bin_size 8) lies inside the image.

Speed: the pooled orientation maps are evaluated only at bin centres (every `step` px), with
`bin_size` a multiple of `step`; a descriptor is then a gather of 4x4 pooled cells. Under
`jax.vmap` over candidates with one fixed query, the query's descriptors are computed once.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

NUM_ORIENTATIONS = 8
NUM_BINS = 4
CLIP = 0.2
EPS = 1e-10


def _check(bin_size: int, step: int) -> None:
    if bin_size <= 0 or step <= 0 or bin_size % step:
        raise ValueError(f"bin_size ({bin_size}) must be a positive multiple of step ({step})")


def grid_centres(size: int, bin_size: int = 8, step: int = 4) -> jnp.ndarray:
    """Pixel coordinates (n,) of the descriptor centres along an axis of `size` pixels."""
    first = 3 * bin_size // 2
    n = (size - 1 - 2 * first) // step + 1
    if n < 1:
        raise ValueError(f"image side of {size} px is too small for {NUM_BINS} bins of {bin_size} px")
    return first + step * jnp.arange(n)


def _as_float(x: Array) -> Array:
    """float32, or float64 when given float64 (with jax x64 enabled)."""
    x = jnp.asarray(x)
    return x if x.dtype == jnp.float64 else x.astype(jnp.float32)


def _smooth(image: Float[Array, "H W"], sigma: float) -> Float[Array, "H W"]:
    radius = max(1, int(math.ceil(4 * sigma)))
    x = jnp.arange(-radius, radius + 1, dtype=image.dtype)
    k = jnp.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    padded = jnp.pad(image, radius, mode="edge")
    h, w = image.shape
    rows = sum(k[i] * padded[i:i + h, :] for i in range(2 * radius + 1))
    return sum(k[i] * rows[:, i:i + w] for i in range(2 * radius + 1))


# atan(t) on [0, 1], |error| < 1e-5 rad (Abramowitz & Stegun 4.4.49); XLA's atan2 costs ~2x more
# than this whole orientation stage on the CPU.
_ATAN = (0.9998660, -0.3302995, 0.1801410, -0.0851330, 0.0208351)


def _angle_in_bins(gx: Array, gy: Array) -> Array:
    """Gradient direction in units of 45 degrees, in [0, 8), from the octant and a polynomial atan."""
    ax, ay = jnp.abs(gx), jnp.abs(gy)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = lo / jnp.where(hi > 0, hi, 1.0)
    t2 = t * t
    r = t * (_ATAN[0] + t2 * (_ATAN[1] + t2 * (_ATAN[2] + t2 * (_ATAN[3] + t2 * _ATAN[4])))) * (4 / math.pi)
    r = jnp.where(ay > ax, 2.0 - r, r)
    r = jnp.where(gx < 0, 4.0 - r, r)
    r = jnp.where(gy < 0, 8.0 - r, r)
    return jnp.where(r >= NUM_ORIENTATIONS, r - NUM_ORIENTATIONS, r)


def orientation_maps(image: Float[Array, "H W"], bin_size: int = 8) -> Float[Array, "H W O"]:
    """Per-pixel gradient magnitude split linearly over 8 orientation bins (before pooling);
    bin o is the direction o * 45 deg from +x (image right) towards +y (image down)."""
    sigma = math.sqrt(max((bin_size / 6.0) ** 2 - 0.25, 1e-4))
    im = _smooth(_as_float(image), sigma)
    p = jnp.pad(im, 1, mode="edge")
    gx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    gy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    sq = gx * gx + gy * gy
    mag = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    a = _angle_in_bins(gx, gy)
    d = jnp.abs(a[..., None] - jnp.arange(NUM_ORIENTATIONS, dtype=im.dtype))
    d = jnp.minimum(d, NUM_ORIENTATIONS - d)
    return jnp.maximum(0.0, 1.0 - d) * mag[..., None]


def _pool_axis(maps: Array, bin_size: int, step: int, axis: int) -> Array:
    """Triangular window of half-width bin_size along `axis`, sampled every `step` px from 0."""
    n = maps.shape[axis]
    count = (n - 1) // step + 1
    pad = [(0, 0)] * maps.ndim
    pad[axis] = (bin_size - 1, bin_size - 1 + step)
    padded = jnp.pad(maps, pad)
    out = 0.0
    for d in range(-(bin_size - 1), bin_size):
        weight = (1.0 - abs(d) / bin_size)
        start = d + bin_size - 1
        out = out + weight * jax.lax.slice_in_dim(padded, start, start + step * count, step, axis)
    return out


def _pooled_cells(image: Float[Array, "H W"], bin_size: int, step: int) -> Float[Array, "h w 128"]:
    h_img, w_img = image.shape
    ny, nx = grid_centres(h_img, bin_size, step).shape[0], grid_centres(w_img, bin_size, step).shape[0]
    maps = orientation_maps(image, bin_size)
    cells = _pool_axis(_pool_axis(maps, bin_size, step, 0), bin_size, step, 1)   # (H/step, W/step, O)
    # Bin centres of the descriptor at grid (y, x): (1.5 bin + step y) + (i - 1.5) bin, i = 0..3,
    # i.e. cell index y + i * (bin / step).
    r = bin_size // step
    parts = [cells[i * r:i * r + ny, j * r:j * r + nx] for i in range(NUM_BINS) for j in range(NUM_BINS)]
    return jnp.stack(parts, axis=2).reshape(ny, nx, NUM_BINS * NUM_BINS * NUM_ORIENTATIONS)


def _normalise(raw: Float[Array, "h w 128"]) -> Float[Array, "h w 128"]:
    """SIFT normalisation then RootSIFT. L2-normalise, clip at 0.2, (L2-normalise,) L1-normalise,
    square root: the second L2 step cancels under the L1 step, so it is skipped. A zero
    histogram gives a zero descriptor; the square root is shifted by 1e-12 to keep gradients finite."""
    inv_l2 = jax.lax.rsqrt(jnp.maximum(jnp.sum(raw * raw, axis=-1, keepdims=True), EPS * EPS))
    clipped = jnp.minimum(raw * inv_l2, CLIP)
    inv_l1 = 1.0 / jnp.maximum(jnp.sum(clipped, axis=-1, keepdims=True), EPS)
    return jnp.sqrt(clipped * inv_l1 + 1e-12) - 1e-6


def dense_rootsift(image: Float[Array, "H W"], *, bin_size: int = 8, step: int = 4
                   ) -> tuple[Float[Array, "h w 128"], Bool[Array, "h w"]]:
    """Dense RootSIFT of a grey image (any intensity scale).

    Returns descriptors (h, w, 128) on the grid `grid_centres(H)` x `grid_centres(W)` (layout:
    cell row, cell column, orientation; unit L2 norm) and `valid_grid` (h, w), False where the
    patch has no gradient at all (its descriptor is then all zeros).
    """
    _check(bin_size, step)
    raw = _pooled_cells(image, bin_size, step)
    valid = jnp.sum(raw, axis=-1) > 1e-6
    return jnp.where(valid[..., None], _normalise(raw), 0.0), valid


def _standardise(image: Float[Array, "H W"], mask: Bool[Array, "H W"]) -> Float[Array, "H W"]:
    """Zero mean, unit standard deviation over `mask`; pixels outside the mask set to 0."""
    m = mask.astype(image.dtype)
    n = jnp.maximum(m.sum(), 1.0)
    mean = jnp.sum(image * m) / n
    var = jnp.sum(((image - mean) * m) ** 2) / n
    std = jnp.sqrt(var + 1e-12)
    return jnp.where(mask, (image - mean) / jnp.maximum(std, 1e-6), 0.0)


def _resize(image: Array, scale: float, method: str = "linear") -> Array:
    if scale == 1.0:
        return image
    h, w = image.shape
    shape = (max(1, int(round(h * scale))), max(1, int(round(w * scale))))
    return jax.image.resize(image, shape, method=method, antialias=True)


def _kth_smallest(dist: Float[Array, "P"], mask: Bool[Array, "P"], k: Array, upper: float) -> Array:
    """The k-th smallest (0-based) masked value of `dist` in [0, upper], without a sort: bisection
    on the value (32 counting passes, to below float32 resolution), then the largest masked value
    at or below the bound, so the result is an element of `dist` and its gradient flows to it."""
    d = jax.lax.stop_gradient(dist)

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        enough = jnp.sum(mask & (d <= mid)) >= k + 1
        return jnp.where(enough, lo, mid), jnp.where(enough, mid, hi)

    _, hi = jax.lax.fori_loop(0, 32, body, (jnp.zeros((), d.dtype), jnp.asarray(upper, d.dtype)))
    return jnp.max(jnp.where(mask & (d <= hi), dist, -jnp.inf))


def _reduce(dist: Float[Array, "P"], mask: Bool[Array, "P"], reduction: str, trim: float) -> Array:
    n = jnp.sum(mask)
    if reduction == "median":
        # RootSIFT descriptors have unit L2 norm, so distances lie in [0, 2].
        lo = _kth_smallest(dist, mask, jnp.maximum((n - 1) // 2, 0), 2.0)
        hi = _kth_smallest(dist, mask, jnp.maximum(n // 2, 0), 2.0)
        value = 0.5 * (lo + hi)
        return jnp.where(n > 0, value, jnp.inf)
    s = jnp.sort(jnp.where(mask, dist, jnp.inf))
    if reduction == "trimmed_mean":
        idx = jnp.arange(s.shape[0])
        start = jnp.floor(trim * n).astype(jnp.int32)
        stop = jnp.maximum(jnp.ceil((1.0 - trim) * n).astype(jnp.int32), start + 1)
        keep = (idx >= start) & (idx < stop) & (idx < n)
        value = jnp.sum(jnp.where(keep, s, 0.0)) / jnp.maximum(jnp.sum(keep), 1)
    else:
        raise ValueError(f"reduction must be 'median' or 'trimmed_mean', not {reduction!r}")
    return jnp.where(n > 0, value, jnp.inf)


def query_descriptors(query: Float[Array, "H W"], query_keep: Bool[Array, "H W"], *, bin_size: int = 8,
                      step: int = 4, scale: float = 1 / 3) -> tuple[Float[Array, "h w 128"], Bool[Array, "h w"]]:
    """The query side of `verification_error`: descriptors (h, w, 128) and kept grid points (h, w)."""
    _check(bin_size, step)
    q = _resize(_as_float(query), scale)
    keep = _resize(query_keep.astype(q.dtype), scale) > 0.999
    desc = _normalise(_pooled_cells(_standardise(q, keep), bin_size, step))
    gy, gx = grid_centres(q.shape[0], bin_size, step), grid_centres(q.shape[1], bin_size, step)
    return desc, keep[gy[:, None], gx[None, :]]


def error_against(query_desc: Float[Array, "h w 128"], query_grid_keep: Bool[Array, "h w"],
                  synth: Float[Array, "H W"], synth_valid: Bool[Array, "H W"], *, bin_size: int = 8,
                  step: int = 4, scale: float = 1 / 3, reduction: str = "median", trim: float = 0.25) -> Array:
    """Verification error of one synthetic view against precomputed query descriptors."""
    s = _resize(_as_float(synth), scale)
    valid = _resize(synth_valid.astype(s.dtype), scale) > 0.999
    desc = _normalise(_pooled_cells(_standardise(s, valid), bin_size, step))
    gy, gx = grid_centres(s.shape[0], bin_size, step), grid_centres(s.shape[1], bin_size, step)
    if desc.shape != query_desc.shape:
        raise ValueError(f"synth grid {desc.shape[:2]} differs from the query grid {query_desc.shape[:2]}: "
                         "query and synth must have the same size")
    mask = (valid[gy[:, None], gx[None, :]] & query_grid_keep).reshape(-1)
    diff = (desc - query_desc).reshape(-1, desc.shape[-1])
    sq = jnp.sum(diff * diff, axis=-1)
    dist = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    return _reduce(dist, mask, reduction, trim)


def verification_error(query: Float[Array, "H W"], synth: Float[Array, "H W"], synth_valid: Bool[Array, "H W"],
                       query_keep: Bool[Array, "H W"], *, bin_size: int = 8, step: int = 4, scale: float = 1 / 3,
                       reduction: str = "median", trim: float = 0.25) -> Array:
    """Dense pose-verification error between a query and a synthetic view (lower = more similar).

    query, synth: grey images (H, W), any intensity scale; synth_valid: False where the view
    has no geometry; query_keep: False on dynamic-object pixels. Both images are resized by
    `scale` (antialiased), standardised over their valid/kept pixels (others set to the mean),
    described by `dense_rootsift`, and compared by L2 distance at grid points whose patch
    centre is valid in `synth` and kept in `query`. Returns the median of those distances
    (`reduction="trimmed_mean"`: mean of the central 1 - 2 * trim quantile range, smooth for
    refinement), or +inf when no grid point counts.
    Note: standardised flat regions all give zero descriptors, so a textureless wall matches
    empty background equally well (paper section 4); this score cannot tell them apart.
    """
    q_desc, q_keep = query_descriptors(query, query_keep, bin_size=bin_size, step=step, scale=scale)
    return error_against(q_desc, q_keep, synth, synth_valid, bin_size=bin_size, step=step, scale=scale,
                         reduction=reduction, trim=trim)


def batched_verification_error(query: Float[Array, "H W"], query_keep: Bool[Array, "H W"],
                               synths: Float[Array, "C H W"], synth_valids: Bool[Array, "C H W"], **options
                               ) -> Float[Array, "C"]:
    """`verification_error` of C candidate views against one query (query described once)."""
    q_desc, q_keep = query_descriptors(query, query_keep, **{k: v for k, v in options.items()
                                                             if k in ("bin_size", "step", "scale")})
    return jax.vmap(lambda s, v: error_against(q_desc, q_keep, s, v, **options))(synths, synth_valids)
