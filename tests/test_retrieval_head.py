"""The learned retrieval head (features.retrieval_head, localization.retrieval_training): the
closed form against a pair-by-pair float64 reference, its whitening property, that it finds
places a nuisance hides from the raw descriptor, bad input, and the map's head end to end."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from dinloc_jax.features.retrieval_head import (
    RetrievalHead,
    RetrievalHeadError,
    WhiteningConfig,
    learn_whitening,
    matching_pairs,
)


def _places(rng, places: int, views: int, dim: int, nuisance: float):
    """Descriptors (places * views, dim): a place vector plus a strong view nuisance along the
    first 3 axes; overlaps 1 within a place, 0 across."""
    centres = rng.normal(size=(places, dim))
    x = np.repeat(centres, views, 0) + 0.3 * rng.normal(size=(places * views, dim))
    x[:, :3] += nuisance * rng.normal(size=(places * views, 3))
    label = np.repeat(np.arange(places), views)
    ov = (label[:, None] == label[None]).astype(np.float64)
    return x, ov, label


def _reference(x, ov, cfg: WhiteningConfig):
    """The same head pair by pair in float64 loops (no closed-form sums)."""
    n, d = x.shape
    mu = x.mean(0)
    xc = x - mu
    cs, npos, cd_raw, nneg = np.zeros((d, d)), 0, np.zeros((d, d)), 0
    for i in range(n):
        for j in range(i + 1, n):
            s = (ov[i, j] + ov[j, i]) / 2
            diff = np.outer(xc[i] - xc[j], xc[i] - xc[j])
            if s >= cfg.positive_overlap:
                cs += diff
                npos += 1
            if s < cfg.negative_overlap:
                cd_raw += diff
                nneg += 1
    cs /= npos
    cs += cfg.shrinkage * np.trace(cs) / d * np.eye(d)
    w, v = np.linalg.eigh(cs)
    white = v @ np.diag(1 / np.sqrt(w)) @ v.T
    w2, v2 = np.linalg.eigh(white @ (cd_raw / nneg) @ white)
    return mu, white @ v2[:, ::-1][:, :cfg.dim]


def test_closed_form_against_pair_by_pair_reference(seed):
    rng = np.random.default_rng(seed)
    x, ov, _ = _places(rng, 6, 5, 8, nuisance=3.0)
    cfg = WhiteningConfig(positive_overlap=0.5, negative_overlap=0.02, shrinkage=0.3, dim=5)
    head, counts = learn_whitening(x, ov, cfg)
    mu, proj = _reference(x, ov, cfg)
    assert counts["positive_pairs"] == 6 * 10 and counts["negative_pairs"] == 30 * 29 // 2 - 60
    np.testing.assert_allclose(head.mean, mu, atol=1e-12)
    # axes are defined up to sign: compare the similarities they give
    ref = (x - mu) @ proj
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    got = head.apply(x).astype(np.float64)
    np.testing.assert_allclose(got @ got.T, ref @ ref.T, atol=1e-5)


def test_without_shrinkage_matching_differences_are_white(seed):
    rng = np.random.default_rng(seed)
    x, ov, _ = _places(rng, 10, 6, 6, nuisance=2.0)
    head, _ = learn_whitening(x, ov, WhiteningConfig(shrinkage=0.0, dim=6))
    i, j = matching_pairs(ov, 0.5)
    diff = (x[i] - x[j]) @ head.projection
    np.testing.assert_allclose(diff.T @ diff / len(i), np.eye(6), atol=1e-8)


def test_the_head_finds_places_a_nuisance_hides(seed):
    rng = np.random.default_rng(seed)
    x, ov, label = _places(rng, 40, 4, 32, nuisance=6.0)
    head, _ = learn_whitening(x, ov, WhiteningConfig(shrinkage=0.1, dim=16))

    def nearest_right(desc):
        d = desc / np.linalg.norm(desc, axis=1, keepdims=True)
        sim = d @ d.T
        np.fill_diagonal(sim, -np.inf)
        return np.mean(label[sim.argmax(1)] == label)

    raw, learned = nearest_right(x - x.mean(0)), nearest_right(head.apply(x).astype(np.float64))
    print(f"nearest neighbour at the right place: raw {raw:.2f}, learned {learned:.2f}")
    assert learned > 0.95 and learned > raw + 0.2


def test_apply_is_a_float64_product_without_blas(seed):
    rng = np.random.default_rng(seed)
    head = RetrievalHead(rng.normal(size=20), rng.normal(size=(20, 7)))
    q = rng.normal(size=(5, 20)).astype(np.float32)
    ref = (q.astype(np.float64) - head.mean) @ head.projection
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(head.apply(q), ref, atol=1e-6)
    assert head.apply(q[0]).shape == (7,)
    np.testing.assert_array_equal(head.apply(q[0]), head.apply(q)[0])
    with pytest.raises(RetrievalHeadError, match="20-D descriptors, got 3"):
        head.apply(np.zeros((2, 3)))


def test_bad_training_input_is_named():
    x = np.random.default_rng(0).normal(size=(6, 4))
    none = np.eye(6)
    with pytest.raises(RetrievalHeadError, match="only 0 database pairs overlap"):
        learn_whitening(x, none, WhiteningConfig(dim=4))
    everything = np.ones((6, 6))
    with pytest.raises(RetrievalHeadError, match="no overlap"):
        learn_whitening(x, everything, WhiteningConfig(dim=4))
    with pytest.raises(RetrievalHeadError, match="dim 9"):
        learn_whitening(x, everything, WhiteningConfig(dim=9))
    with pytest.raises(RetrievalHeadError, match="do not fit 6 descriptors"):
        learn_whitening(x, np.ones((5, 5)), WhiteningConfig(dim=4))
    with pytest.raises(RetrievalHeadError, match="do not fit"):
        RetrievalHead(np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(RetrievalHeadError, match="do not fit"):
        RetrievalHead(np.zeros(3), np.full((3, 2), np.nan))


def test_database_overlaps_rows_are_view_overlap(tiny_map, tiny_dataset):
    from dinloc_jax.data.dataset import load
    from dinloc_jax.geometry.overlap import sample_points, view_overlap
    from dinloc_jax.localization.mapping import load_map
    from dinloc_jax.localization.retrieval_training import (
        DEPTH_STRIDE_PX,
        OVERLAP_STRIDE_PX,
        database_overlaps,
    )

    m = load_map(tiny_map)
    ds = load(tiny_dataset, splits=("db",))
    names = [str(n) for n in m.db_names[:6]]
    ov = database_overlaps(ds, names, m.R[:6], m.t[:6], progress=False)
    assert ov.shape == (6, 6) and np.all((ov >= 0) & (ov <= 1)) and np.all(np.diag(ov) == 1)
    K = ds.intrinsics.K
    depth = np.stack([ds.read_depth("db", n)[::DEPTH_STRIDE_PX, ::DEPTH_STRIDE_PX] for n in names])
    pts = sample_points(K, m.R[2], m.t[2], ds.read_depth("db", names[2]), stride=OVERLAP_STRIDE_PX)
    row = view_overlap(K, pts, m.R[:6], m.t[:6], depth, DEPTH_STRIDE_PX)
    row[2] = 1.0
    np.testing.assert_array_equal(ov[2], row)


def test_map_head_end_to_end(tiny_map, tiny_dataset, tmp_path):
    """build-map trains the head; localizing with retrieval "learned" uses it; a map without it
    fails with the command that makes it."""
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset
    from dinloc_jax.cli import main
    from dinloc_jax.localization.mapping import MapError, load_map
    from dinloc_jax.localization.retrieval_training import HEAD_FILE, HEAD_INFO, load_retrieval_head

    assert (tiny_map / HEAD_FILE).exists() and (tiny_map / HEAD_INFO).exists()
    head = load_retrieval_head(load_map(tiny_map))
    assert head.dim == WhiteningConfig().dim
    ds = load_dataset(tiny_dataset)
    name = ds["query_static"].names[0]
    loc = Localizer(tiny_map, LocalizeConfig(retrieval="learned"))
    res = loc.localize(ds.read_rgb("query_static", name))
    assert res.localized and len(res.retrieved) == 10
    assert loc.database_desc.shape == (len(loc.db_names), head.dim)

    bare = tmp_path / "bare_map"
    shutil.copytree(tiny_map, bare, ignore=shutil.ignore_patterns("cache"))
    (bare / HEAD_FILE).unlink()
    with pytest.raises(MapError, match=f"dinloc train-retrieval {bare}"):
        Localizer(bare, LocalizeConfig(retrieval="learned"))
    with pytest.warns(UserWarning, match="auto: retrieving by the global descriptor"):
        auto = Localizer(bare, LocalizeConfig(retrieval="auto"))       # no head: global, said once
    assert auto.retrieval_head is None and np.array_equal(auto.database_desc, auto.map.global_desc)
    auto = Localizer(tiny_map, LocalizeConfig(retrieval="auto"))       # a head: used
    assert np.allclose(auto.database_desc, loc.database_desc)
    assert main(["train-retrieval", str(bare), "--dim", "32"]) == 0
    assert load_retrieval_head(load_map(bare)).dim == 32
    from dinloc_jax.localization.retrieval_training import train_retrieval

    with pytest.raises(MapError, match="dim 4000"):
        train_retrieval(bare, WhiteningConfig(dim=4000), progress=False)
    with pytest.raises(MapError, match="could be learned from this map .*dim 4000.*--retrieval global"):
        Localizer(bare, LocalizeConfig(retrieval="learned"))
    assert main(["train-retrieval", str(bare)]) == 0
    (bare / HEAD_FILE).write_bytes(b"not an npz")
    with pytest.raises(MapError, match="cannot be read"):
        load_retrieval_head(load_map(bare))
