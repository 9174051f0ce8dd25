"""Global descriptors (EfficientNet-Lite0 + GeM, shipped weights) on real TUM frames; the
dynamic-pixel mask; top-k and recall@k against brute force and hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from dinloc_jax.features.retrieval import GlobalDescriptor, recall_at_k, top_k

from tum import read_rgb, tum_frames


@pytest.fixture(scope="module")
def describer():
    return GlobalDescriptor(320)


@pytest.mark.shared_data
def test_nearby_frames_are_retrieved_first(describer):
    frames = tum_frames()[::3][:24]
    g = np.stack([describer(read_rgb(f[0])) for f in frames])
    assert g.shape == (len(frames), 1280) and np.allclose(np.linalg.norm(g, axis=1), 1, atol=1e-5)
    near = top_k(g, g, 1, exclude_self=True)[:, 0]
    # Frames 15 apart in time (~0.5 s) overlap; the nearest in descriptor space is a time neighbour.
    assert np.mean(np.abs(near - np.arange(len(frames))) <= 2) > 0.7


@pytest.mark.shared_data
def test_mask_leaves_out_the_masked_pixels_exactly(describer, seed):
    rng = np.random.default_rng(seed)
    rgb = read_rgb(tum_frames()[int(rng.integers(0, 100))][0])
    keep = np.ones(rgb.shape[:2], bool)
    assert np.array_equal(describer(rgb, keep), describer(rgb))
    x0, y0 = int(rng.integers(0, 300)), int(rng.integers(0, 200))
    keep[y0:y0 + 200, x0:x0 + 250] = False
    other = rgb.copy()
    other[~keep] = rng.integers(0, 256, (int((~keep).sum()), 3))
    a, b = describer(rgb, keep), describer(other, keep)
    assert np.allclose(a, b, atol=1e-6)                    # what is left out does not count
    assert np.linalg.norm(describer(other) - describer(rgb)) > 10 * np.linalg.norm(a - b)
    assert np.array_equal(describer(rgb, np.zeros_like(keep)), describer(rgb))   # nothing left: plain
    with pytest.raises(ValueError, match="keep mask shape"):
        describer(rgb, keep[:10])


def test_top_k_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    q, d = rng.normal(size=(7, 16)), rng.normal(size=(30, 16))
    got = top_k(q, d, 5)
    ref = np.stack([sorted(range(30), key=lambda j: -float(q[i] @ d[j]))[:5] for i in range(7)])
    assert np.array_equal(got, ref)
    assert top_k(q, d[:3], 10).shape == (7, 3)                   # k larger than the database
    assert np.all(top_k(d, d, 4, exclude_self=True) != np.arange(30)[:, None])


def test_recall_at_k_hand_made():
    R0 = np.eye(3)
    Ry = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float)   # optical axis turned by 90 deg
    db_c = np.array([[0, 0, 0], [5, 0, 0], [0.5, 0, 0]], float)
    db_R = np.stack([Ry, R0, R0])
    q_c, q_R = np.zeros((2, 3)), np.stack([R0, R0])
    assert recall_at_k(np.array([[0], [2]]), q_c, q_R, db_c, db_R) == 0.5     # 1st: wrong direction
    assert recall_at_k(np.array([[0, 1], [1, 0]]), q_c, q_R, db_c, db_R) == 0.0
    assert recall_at_k(np.array([[0, 1, 2]] * 2), q_c, q_R, db_c, db_R) == 1.0
