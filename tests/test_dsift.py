"""Dense RootSIFT and the verification score: kornia as the independent descriptor reference,
analytic properties of the score, masks, edge cases and gradients (float64 finite differences)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from kornia.feature import DenseSIFTDescriptor
from PIL import Image

from dinloc_jax.scoring import dsift

from conftest import SHARED

TUM = SHARED / "data" / "tum_fr1_desk" / "rgb"


def _grey(path, size=None) -> np.ndarray:
    im = Image.open(path).convert("L")
    if size is not None:
        im = im.resize(size, Image.BILINEAR)
    return np.asarray(im, np.float32) / 255.0


def _tum(rng, size=None) -> np.ndarray:
    files = sorted(TUM.glob("*.png"))
    return _grey(files[int(rng.integers(len(files)))], size)


def _kornia_grid(image: np.ndarray, bin_size: int = 8) -> np.ndarray:
    """kornia DenseSIFT (same bins/orientations, RootSIFT) at our grid, in our (cy, cx, o) layout.

    kornia's descriptor centres lie half a pixel before ours for an even bin size, and its
    triangular cell window is half as wide as VLFeat's, so agreement is high but not exact."""
    sift = DenseSIFTDescriptor(num_ang_bins=8, num_spatial_bins=4, spatial_bin_size=bin_size, stride=1, padding=0)
    with torch.inference_mode():
        d = sift(torch.from_numpy(np.array(image))[None, None])[0].numpy()
    gy = np.asarray(dsift.grid_centres(image.shape[0], bin_size)) - 3 * bin_size // 2
    gx = np.asarray(dsift.grid_centres(image.shape[1], bin_size)) - 3 * bin_size // 2
    d = d[:, gy][:, :, gx]
    return d.reshape(8, 4, 4, len(gy), len(gx)).transpose(3, 4, 1, 2, 0).reshape(len(gy), len(gx), 128)


@pytest.mark.shared_data
def test_descriptors_agree_with_kornia_dense_sift(seed):
    rng = np.random.default_rng(seed)
    image = _tum(rng)
    desc, valid = jax.jit(dsift.dense_rootsift)(jnp.asarray(image))
    desc, valid = np.asarray(desc), np.asarray(valid)
    assert desc.shape == (len(dsift.grid_centres(480)), len(dsift.grid_centres(640)), 128)
    # kornia does not pre-smooth: give it the image we describe after our Gaussian.
    smoothed = np.asarray(dsift._smooth(jnp.asarray(image), np.sqrt((8 / 6) ** 2 - 0.25)))
    ref = _kornia_grid(smoothed)
    cos = np.sum(desc * ref, -1) / (np.linalg.norm(desc, axis=-1) * np.linalg.norm(ref, axis=-1) + 1e-12)
    assert valid.mean() > 0.95
    # Measured: median 0.95-0.98 (TUM frames); the window width and half-pixel offset differ.
    assert np.median(cos[valid]) > 0.92, np.median(cos[valid])
    assert np.percentile(cos[valid], 10) > 0.8
    # Unit L2 norm, non-negative, RootSIFT: squares sum to one in L1.
    np.testing.assert_allclose(np.linalg.norm(desc[valid], axis=-1), 1.0, atol=1e-3)
    assert desc.min() >= 0
    # A descriptor of another place disagrees with kornia far more: the test can fail.
    assert np.median(np.sum(desc[:, :-4] * ref[:, 4:], -1)[valid[:, :-4]]) < np.median(cos[valid]) - 0.1


def _numpy_descriptor(image: np.ndarray, cy: int, cx: int, bin_size: int = 8) -> np.ndarray:
    """float64 reference of one descriptor, written per pixel from the definition in dsift.py."""
    from scipy.ndimage import gaussian_filter

    sm = gaussian_filter(image.astype(np.float64), np.sqrt((bin_size / 6) ** 2 - 0.25), mode="nearest", truncate=4.0)
    p = np.pad(sm, 1, mode="edge")
    gy, gx = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1]), 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    hist = np.zeros((4, 4, 8))
    for y in range(cy - 5 * bin_size // 2, cy + 5 * bin_size // 2 + 1):
        for x in range(cx - 5 * bin_size // 2, cx + 5 * bin_size // 2 + 1):
            if not (0 <= y < image.shape[0] and 0 <= x < image.shape[1]):
                continue     # outside the image: contributes nothing
            mag = np.hypot(gx[y, x], gy[y, x])
            a = (np.arctan2(gy[y, x], gx[y, x]) % (2 * np.pi)) / (2 * np.pi) * 8
            for i in range(4):
                wy = max(0.0, 1 - abs(y - (cy + (i - 1.5) * bin_size)) / bin_size)
                for j in range(4):
                    wx = max(0.0, 1 - abs(x - (cx + (j - 1.5) * bin_size)) / bin_size)
                    for o in range(8):
                        d = min(abs(a - o), 8 - abs(a - o))
                        hist[i, j, o] += wy * wx * max(0.0, 1 - d) * mag
    d = hist.reshape(-1)
    d = np.minimum(d / np.linalg.norm(d), 0.2)
    d = d / np.linalg.norm(d)
    return np.sqrt(d / d.sum())


@pytest.mark.slow
@pytest.mark.shared_data
def test_descriptors_match_a_float64_per_pixel_reference(seed):
    rng = np.random.default_rng(seed)
    image = _tum(rng, (200, 150))
    desc, _ = dsift.dense_rootsift(jnp.asarray(image))
    ys, xs = np.asarray(dsift.grid_centres(150)), np.asarray(dsift.grid_centres(200))
    for _ in range(6):
        i, j = int(rng.integers(len(ys))), int(rng.integers(len(xs)))
        ref = _numpy_descriptor(image, int(ys[i]), int(xs[j]))
        np.testing.assert_allclose(np.asarray(desc[i, j]), ref, atol=2e-3)


def test_flat_image_has_no_valid_descriptor():
    desc, valid = dsift.dense_rootsift(jnp.full((64, 64), 0.3))
    assert not np.asarray(valid).any() and np.all(np.asarray(desc) == 0)
    with pytest.raises(ValueError, match="multiple"):
        dsift.dense_rootsift(jnp.zeros((64, 64)), bin_size=8, step=3)
    with pytest.raises(ValueError, match="too small"):
        dsift.dense_rootsift(jnp.zeros((20, 64)))


_verification_error = jax.jit(dsift.verification_error, static_argnames=("bin_size", "step", "scale", "reduction",
                                                                         "trim"))


def _error(q, s, v, k, **kw):
    return float(_verification_error(jnp.asarray(q), jnp.asarray(s), jnp.asarray(v), jnp.asarray(k), **kw))


def test_error_of_identical_images_is_zero_and_grows_with_shift(tiny_dataset, seed):
    rng = np.random.default_rng(seed)
    rendered = sorted((tiny_dataset / "db" / "rgb").glob("*.png"))
    shifts = [0, 1, 2, 4, 8, 16]
    errors = []
    for path in rng.choice(rendered, 4, replace=False):
        image = _grey(path)
        keep = np.ones_like(image, bool)
        row = []
        for s in shifts:
            synth = np.roll(image, s, axis=1)
            valid = np.ones_like(keep)
            valid[:, :s] = False
            row.append(_error(image, synth, valid, keep))
        errors.append(row)
    errors = np.mean(errors, axis=0)
    assert errors[0] == 0.0
    assert np.all(np.diff(errors) > 0), errors


@pytest.mark.shared_data
def test_unkept_query_pixels_do_not_matter(seed):
    rng = np.random.default_rng(seed)
    query = _tum(rng, (336, 189))
    synth = np.clip(query + 0.05 * rng.normal(size=query.shape), 0, 1).astype(np.float32)
    valid = np.ones_like(query, bool)
    keep = np.ones_like(query, bool)
    keep[40:120, 60:200] = False        # a "person"
    a = _error(query, synth, valid, keep, scale=1.0)
    changed = query.copy()
    changed[~keep] = rng.random(np.count_nonzero(~keep))
    b = _error(changed, synth, valid, keep, scale=1.0)
    assert a == pytest.approx(b, abs=1e-6)
    # ... but they do when kept.
    assert _error(changed, synth, valid, np.ones_like(keep), scale=1.0) != pytest.approx(a, abs=1e-3)
    # Same at the default scale 1/3.
    assert _error(query, synth, valid, keep) == pytest.approx(_error(changed, synth, valid, keep), abs=1e-6)


@pytest.mark.slow
@pytest.mark.shared_data
def test_no_valid_grid_point_gives_inf_without_nan(seed):
    rng = np.random.default_rng(seed)
    query = _tum(rng, (160, 120))
    synth = rng.random(query.shape).astype(np.float32)
    none = np.zeros_like(query, bool)
    every = np.ones_like(query, bool)
    assert _error(query, synth, none, every, scale=1.0) == np.inf
    assert _error(query, synth, every, none, scale=1.0) == np.inf
    for reduction in ("median", "trimmed_mean"):
        g = jax.grad(lambda s: dsift.verification_error(jnp.asarray(query), s, jnp.asarray(none), jnp.asarray(every),
                                                        scale=1.0, reduction=reduction))(jnp.asarray(synth))
        assert np.all(np.isfinite(np.asarray(g)))
    with pytest.raises(ValueError, match="reduction"):
        _error(query, synth, every, every, reduction="mean")


@pytest.mark.shared_data
def test_batched_error_equals_single_calls(seed):
    rng = np.random.default_rng(seed)
    query = _tum(rng, (224, 126))
    synths = np.stack([np.roll(query, i, axis=0) for i in range(5)])
    valids = rng.random(synths.shape) > 0.05
    keep = rng.random(query.shape) > 0.1
    batched = jax.jit(lambda *a: dsift.batched_verification_error(*a, scale=1.0))(
        jnp.asarray(query), jnp.asarray(keep), jnp.asarray(synths), jnp.asarray(valids))
    single = [_error(query, s, v, keep, scale=1.0) for s, v in zip(synths, valids)]
    np.testing.assert_allclose(np.asarray(batched), single, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.shared_data
def test_gradient_is_finite_and_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    query = _tum(rng, (96, 72)).astype(np.float64)
    synth = np.clip(np.roll(query, 2, axis=1) + 0.02 * rng.normal(size=query.shape), 0, 1)
    valid = np.ones(query.shape, bool)
    valid[:, :2] = False
    keep = np.ones(query.shape, bool)
    with jax.enable_x64(True):
        q, v, k = jnp.asarray(query), jnp.asarray(valid), jnp.asarray(keep)
        for reduction in ("median", "trimmed_mean"):
            f = jax.jit(lambda s, r=reduction: dsift.verification_error(q, s, v, k, scale=1.0, reduction=r))
            g = np.asarray(jax.grad(f)(jnp.asarray(synth)))
            assert g.dtype == np.float64 and np.all(np.isfinite(g)) and np.abs(g).max() > 0
        f = jax.jit(lambda s: dsift.verification_error(q, s, v, k, scale=1.0, reduction="trimmed_mean"))
        g = np.asarray(jax.grad(f)(jnp.asarray(synth)))
        f0 = float(f(jnp.asarray(synth)))
        for _ in range(3):
            direction = rng.normal(size=synth.shape)
            direction /= np.linalg.norm(direction)
            h = 1e-6
            fp, fm = float(f(jnp.asarray(synth + h * direction))), float(f(jnp.asarray(synth - h * direction)))
            # the trimmed mean is piecewise smooth: a step can cross a kink (the trimmed set changes) on one
            # side (seed 1686256301 did at h = 1e-5); the difference on the side without it must agree
            differences = ((fp - fm) / (2 * h), (fp - f0) / h, (f0 - fm) / h)
            assert any(np.sum(g * direction) == pytest.approx(d, rel=1e-3, abs=1e-7) for d in differences), \
                (np.sum(g * direction), differences)


def test_median_without_sort_matches_numpy_and_has_a_subgradient(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 2, 7, 1000, 14001):
        d = (rng.random(n) * 1.4).astype(np.float32)
        if n > 10:
            d[: n // 3] = np.round(d[: n // 3] * 4) / 4            # ties
        m = rng.random(n) < 0.6
        m[0] = True
        got = float(dsift._reduce(jnp.asarray(d), jnp.asarray(m), "median", 0.25))
        assert got == pytest.approx(float(np.median(d[m])), abs=1e-6), n
    assert np.isinf(float(dsift._reduce(jnp.asarray(d), jnp.zeros(len(d), bool), "median", 0.25)))
    x = jnp.asarray([0.1, 0.5, 0.3, 0.9, 0.7])
    g = jax.grad(lambda v: dsift._reduce(v, jnp.ones(5, bool), "median", 0.25))(x)
    assert np.array_equal(np.asarray(g), [0, 1, 0, 0, 0])
