"""Local feature backends with their real shipped weights, on real TUM frames: the matches of
every backend agree with the ground-truth geometry (depth + poses); MNN against a brute-force
reference; the HDF5 cache round-trips and survives a corrupt file."""

from __future__ import annotations

import numpy as np
import pytest

from dinloc_jax.features.local import BACKENDS, Extractor, FeatureCache, Features, mutual_nearest_neighbours

from tum import K_FR1, read_depth, read_rgb, tum_frames


def _transfer_error(kp_a, kp_b, depth_a, Ra, ta, Rb, tb) -> np.ndarray:
    """Pixel distance between kp_b and kp_a moved into image b through a's depth and the GT poses
    (NaN where a has no depth)."""
    px = np.clip(np.round(kp_a).astype(int), 0, [depth_a.shape[1] - 1, depth_a.shape[0] - 1])
    z = depth_a[px[:, 1], px[:, 0]]
    xa = np.stack([(kp_a[:, 0] - K_FR1[0, 2]) / K_FR1[0, 0] * z, (kp_a[:, 1] - K_FR1[1, 2]) / K_FR1[1, 1] * z, z], 1)
    X = (xa - ta) @ Ra
    xb = X @ Rb.T + tb
    uv = xb[:, :2] / xb[:, 2:] * [K_FR1[0, 0], K_FR1[1, 1]] + K_FR1[:2, 2]
    err = np.linalg.norm(uv - kp_b, axis=1)
    return np.where(z > 0, err, np.nan)


@pytest.mark.shared_data
@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_matches_agree_with_ground_truth_geometry(backend, seed):
    frames = tum_frames()
    rng = np.random.default_rng(seed)
    # Fast camera motion blurs the frames and stretches the motion-capture time offset: draw a pair
    # among the slower half of the sequence (by rotation between consecutive frames).
    turn = [np.arccos(np.clip((np.trace(a[2] @ b[2].T) - 1) / 2, -1, 1)) for a, b in zip(frames, frames[1:])]
    i = int(rng.choice(np.nonzero(np.asarray(turn) <= np.median(turn))[0]))
    (ra, da, Ra, ta), (rb, _, Rb, tb) = frames[i], frames[i + 1]
    ex = Extractor(backend, max_keypoints=1024)
    fa, fb = ex.extract(read_rgb(ra)), ex.extract(read_rgb(rb))
    assert 100 < len(fa) <= 1024 and fa.descriptors.shape[0] == len(fa) and fa.keypoints.dtype == np.float32
    m = ex.match(fa, fb, (640, 480))
    assert m.shape[1] == 2 and len(m) > 50, (backend, i, len(m))
    assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)   # one-to-one
    err = _transfer_error(fa.keypoints[m[:, 0]], fb.keypoints[m[:, 1]], read_depth(da), Ra, ta, Rb, tb)
    err = err[np.isfinite(err)]
    # Lens distortion is not corrected, depth is noisy and the motion capture lags: a right match is
    # off by a few pixels (measured over the slow pairs: median 1.6-7.9 px, > 52 % within 8 px);
    # random matches are off by hundreds.
    assert np.mean(err < 8) > 0.5 and np.median(err) < 9, (backend, i, np.median(err), np.mean(err < 8))


def test_no_features_and_blank_images():
    ex = Extractor("xfeat+mnn", 512)
    blank = ex.extract(np.full((96, 128, 3), 128, np.uint8))
    assert blank.keypoints.shape[1] == 2 and len(blank.descriptors) == len(blank)
    empty = Features(np.zeros((0, 2), np.float32), np.zeros((0, 64), np.float32), np.zeros(0, np.float32))
    assert ex.match(empty, blank, (128, 96)).shape == (0, 2)
    with pytest.raises(ValueError, match="unknown features"):
        Extractor("superpoint+nn")


def test_mutual_nearest_neighbours_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(300, 32)).astype(np.float32)
    b = np.concatenate([a[:150] + 0.1 * rng.normal(size=(150, 32)), rng.normal(size=(200, 32))]).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    sim = a.astype(np.float64) @ b.T.astype(np.float64)
    ref = {(i, int(np.argmax(sim[i]))) for i in range(len(a))
           if int(np.argmax(sim[:, np.argmax(sim[i])])) == i and sim[i].max() >= 0.5}
    got = {tuple(p) for p in mutual_nearest_neighbours(a, b, min_similarity=0.5).tolist()}
    assert got == ref and len(ref) > 100
    assert mutual_nearest_neighbours(a[:0], b).shape == (0, 2)


def test_feature_cache_round_trip_and_corrupt_file(tmp_path, seed):
    rng = np.random.default_rng(seed)
    f = Features(rng.random((5, 2), np.float32), rng.random((5, 64), np.float32), rng.random(5, np.float32))
    cache = FeatureCache(tmp_path, "xfeat+mnn")
    assert cache.get("db/x") is None
    cache.put_many({"db/x": f})
    g = FeatureCache(tmp_path, "xfeat+mnn").get("db/x")
    assert all(np.array_equal(u, v) for u, v in zip((f.keypoints, f.descriptors, f.scores),
                                                       (g.keypoints, g.descriptors, g.scores)))
    next(tmp_path.glob("features-*.h5")).write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="corrupt"):
        assert FeatureCache(tmp_path, "xfeat+mnn").get("db/x") is None


@pytest.mark.parametrize("mode", ["similarity", "ratio"])
def test_batched_mnn_equals_one_image_calls(mode, seed):
    from dinloc_jax.features.local import batched_mutual_nearest_neighbours

    rng = np.random.default_rng(seed)
    a = np.abs(rng.normal(size=(400, 32))).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    dbs = []
    for n in (350, 0, 120, 512, 3, 1):         # different sizes, one empty image, one of a single keypoint
        b = np.abs(np.concatenate([a[:n // 2] + 0.05 * rng.normal(size=(n // 2, 32)),
                                   rng.normal(size=(n - n // 2, 32))])).astype(np.float32)
        dbs.append(b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12))
    kw = {"min_similarity": 0.8} if mode == "similarity" else {"max_ratio": 0.8}
    batched = batched_mutual_nearest_neighbours(a, dbs, **kw)
    assert len(batched) == len(dbs)
    for b, got in zip(dbs, batched):
        assert np.array_equal(got, mutual_nearest_neighbours(a, b, **kw)), len(b)
    assert sum(len(m) for m in batched) > 50
    assert [m.shape for m in batched_mutual_nearest_neighbours(a[:0], dbs)] == [(0, 2)] * len(dbs)
    assert batched_mutual_nearest_neighbours(a, []) == []


def test_mnn_repeated_descriptors_match_once(seed):
    """Exact ties (a descriptor repeated in the query, a column with two maximal rows): each
    database keypoint is matched once, to the first of the tied rows, in both functions."""
    from dinloc_jax.features.local import batched_mutual_nearest_neighbours

    rng = np.random.default_rng(seed)
    b = rng.normal(size=(60, 16)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    a = np.concatenate([b[:20], b[:20], rng.normal(size=(5, 16)).astype(np.float32)])   # rows i and i + 20 tie
    a[40:] /= np.linalg.norm(a[40:], axis=1, keepdims=True)
    one = mutual_nearest_neighbours(a, b)
    assert np.array_equal(batched_mutual_nearest_neighbours(a, [b])[0], one)
    assert len(np.unique(one[:, 1])) == len(one)                 # a database keypoint at most once
    assert {(i, i) for i in range(20)} <= {tuple(p) for p in one.tolist()}
    assert not set(range(20, 40)) & set(one[:, 0].tolist())      # the repeats lose the tie


@pytest.mark.shared_data
@pytest.mark.parametrize("backend", ["xfeat+mnn", "sift+mnn"])
def test_map_pair_matching_in_batches_equals_pair_by_pair(backend, seed):
    """`map_workers.match_pairs` (pairs sharing a first image matched as one batch) gives every
    pair the matches `Extractor.match` gives it alone, in the pairs' order; an image without
    features and a lone pair included."""
    from dinloc_jax.localization.map_workers import match_pairs

    rng = np.random.default_rng(seed)
    shared = rng.normal(size=(300, 64)).astype(np.float32)
    feats = {}
    for i, n in enumerate((300, 0, 120, 512, 3, 250)):
        d = np.concatenate([shared[:n // 2] + 0.1 * rng.normal(size=(n // 2, 64)), rng.normal(size=(n - n // 2, 64))])
        d = (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        feats[f"im{i}"] = Features(rng.uniform(0, 600, (n, 2)).astype(np.float32), d, np.ones(n, np.float32))
    extractor = Extractor(backend)
    pairs = [("im0", "im1"), ("im0", "im2"), ("im0", "im3"), ("im1", "im5"), ("im2", "im3"), ("im2", "im4"),
             ("im4", "im5")]
    told = []
    got = match_pairs(extractor, feats, pairs, (640, 480), told.append)
    assert len(got) == len(pairs) and sum(told) == len(pairs)
    for (a, b), m in zip(pairs, got):
        assert np.array_equal(m, extractor.match(feats[a], feats[b], (640, 480))), (a, b)
    assert sum(len(m) for m in got) > 100


def test_sift_honours_max_keypoints():
    ex = Extractor("sift+mnn", max_keypoints=300)
    for rgb_path, *_ in tum_frames()[:3]:
        f = ex.extract(read_rgb(rgb_path))
        assert 250 <= len(f) <= 300 and len(f.descriptors) == len(f.scores) == len(f)
