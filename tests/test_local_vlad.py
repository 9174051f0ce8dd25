"""The VLAD retrieval cue (features.local_vlad, retrieval_training.train_vlad / load_vlad,
stages.retrieve with a local similarity): VLADs against a float64 loop reference, assignment
ties, k-means on known clusters, edge cases (no descriptors, too few, bad shapes), and the
map's VLAD end to end (trained with the head, used by learned retrieval, weight 0, bad files)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from dinloc_jax.features.local_vlad import VladCodebook, VladConfig, VladError, assign, learn_codebook


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _reference_vlad(desc, centres, power):
    """One VLAD in float64 Python loops: nearest word by dot product (first on ties), residual
    sums, intra-normalisation, signed power, L2."""
    k, d = centres.shape
    v = np.zeros((k, d))
    for x in np.asarray(desc, np.float64):
        dots = [float(np.dot(x, c)) for c in np.asarray(centres, np.float64)]
        j = dots.index(max(dots))
        v[j] += x - centres[j]
    for j in range(k):
        n = np.linalg.norm(v[j])
        if n > 1e-12:
            v[j] /= n
    v = np.sign(v) * np.abs(v) ** power
    n = np.linalg.norm(v)
    return (v / n if n > 1e-12 else v).ravel()


def test_vlad_against_loop_reference(seed):
    rng = np.random.default_rng(seed)
    centres = _unit(rng.normal(size=(6, 8))).astype(np.float32)
    book = VladCodebook(centres, power=0.5)
    desc = _unit(rng.normal(size=(40, 8))).astype(np.float32)
    np.testing.assert_allclose(book.describe(desc), _reference_vlad(desc, centres, 0.5), atol=1e-6)
    image = rng.integers(0, 3, size=40)
    many = book.describe_many(desc, image, 4)               # image 3 has no descriptor: zeros
    for i in range(3):
        np.testing.assert_allclose(many[i], _reference_vlad(desc[image == i], centres, 0.5), atol=1e-6)
    assert many.shape == (4, 48) and not many[3].any()
    assert np.allclose(np.linalg.norm(many[:3], axis=1), 1.0, atol=1e-6)


def test_assign_is_the_float64_argmax_ties_to_the_lower_word(seed):
    from dinloc_jax.features.local_vlad import AMBIGUOUS_GAP

    rng = np.random.default_rng(seed)
    c = _unit(rng.normal(size=(9, 16))).astype(np.float32)
    x = _unit(rng.normal(size=(300, 16))).astype(np.float32)
    exact = np.array([max(range(9), key=lambda j: (sum(float(a) * float(b) for a, b in zip(row, c[j])), -j))
                      for row in x])                              # float64 loop, first index on ties
    np.testing.assert_array_equal(assign(x, c), exact)
    near = _unit(c[3] + 0.3 * AMBIGUOUS_GAP * rng.normal(size=16)).astype(np.float32)
    close = np.stack([c[3], near, c[5]])                        # words 0 and 1 within the gap: decided exactly
    pts = _unit(c[3][None] + 1e-4 * rng.normal(size=(50, 16))).astype(np.float32)
    ref = np.argmax((pts.astype(np.float64)[:, None, :] * close.astype(np.float64)[None]).sum(-1), axis=1)
    np.testing.assert_array_equal(assign(pts, close), ref)
    assert assign(np.zeros((0, 16), np.float32), c).shape == (0,)
    twin = np.stack([c[0], c[0], c[1]])                    # words 0 and 1 equal: their points go to 0
    assert set(assign(c[[0, 0, 1]], twin).tolist()) == {0, 2}


def test_no_descriptors_gives_a_zero_vlad():
    book = VladCodebook(_unit(np.eye(4, dtype=np.float32)))
    v = book.describe(np.zeros((0, 4), np.float32))
    assert v.shape == (16,) and not v.any()


def test_kmeans_recovers_separated_clusters_and_is_deterministic(seed):
    rng = np.random.default_rng(seed)
    truth = np.eye(16)[:5]          # 5 orthogonal unit directions (greedy k-means++ misses one ~1e-5 of seeds)
    x = _unit(np.repeat(truth, 200, 0) + 0.02 * rng.normal(size=(1000, 16))).astype(np.float32)
    cfg = VladConfig(words=5, iterations=15, sample=800, seed=seed % 1000)
    book = learn_codebook(x, cfg)
    match = book.centres @ truth.T                          # each centre near exactly one direction
    assert np.all(match.max(1) > 0.99) and len(set(match.argmax(1).tolist())) == 5
    np.testing.assert_array_equal(learn_codebook(x, cfg).centres, book.centres)


def test_bad_codebook_input_is_named():
    with pytest.raises(VladError, match="fewer than 8 words"):
        learn_codebook(np.tile(np.eye(4, dtype=np.float32), (10, 1)), VladConfig(words=8))
    with pytest.raises(VladError, match="finite"):
        learn_codebook(np.full((20, 4), np.nan, np.float32), VladConfig(words=2))
    with pytest.raises(VladError, match=r"\(k, D\)"):
        VladCodebook(np.zeros(4, np.float32))
    with pytest.raises(VladError, match="do not fit"):
        VladCodebook(np.eye(4, dtype=np.float32)).describe(np.zeros((3, 5), np.float32))


def test_retrieve_ranks_by_the_sum_ties_by_index(seed):
    from dinloc_jax.localization import stages

    rng = np.random.default_rng(seed)
    db = _unit(rng.normal(size=(12, 8))).astype(np.float32)
    q = _unit(rng.normal(size=8)).astype(np.float32)
    local = rng.normal(size=12)
    out = stages.retrieve(lambda rgb, keep: q, None, None, db, 4, local)
    total = db.astype(np.float64) @ q.astype(np.float64) + local
    np.testing.assert_array_equal(out.indices, np.argsort(-total, kind="stable")[:4])
    np.testing.assert_allclose(out.similarity, total[out.indices], rtol=1e-6)
    flat = stages.retrieve(lambda rgb, keep: q, None, None, np.tile(db[:1], (5, 1)), 3, np.zeros(5))
    assert flat.indices.tolist() == [0, 1, 2]              # equal sums: by index
    plain = stages.retrieve(lambda rgb, keep: q, None, None, db, 4)
    np.testing.assert_array_equal(plain.indices, np.argsort(-(db.astype(np.float64) @ q), kind="stable")[:4])


def test_map_vlad_end_to_end(tiny_map, tiny_dataset, tmp_path):
    """build-map learns the VLAD beside the head; learned retrieval adds its similarity (weight
    0: the head alone); a map copied without its feature cache re-extracts; bad files are named."""
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset
    from dinloc_jax.cli import main
    from dinloc_jax.localization.mapping import MapError, load_map
    from dinloc_jax.localization.retrieval_training import VLAD_FILE, database_descriptors, load_vlad

    assert (tiny_map / VLAD_FILE).exists()
    m = load_map(tiny_map)
    book, database = load_vlad(m)
    assert database.shape == (len(m.db_names), book.dim)
    desc, image = database_descriptors(m)
    np.testing.assert_allclose(database, book.describe_many(desc, image, len(m.db_names)), atol=1e-3)  # float16

    ds = load_dataset(tiny_dataset)
    name = ds["query_static"].names[0]
    rgb = ds.read_rgb("query_static", name)
    loc = Localizer(tiny_map, LocalizeConfig(retrieval="learned"))
    assert loc.vlad is not None
    feat = loc.extractor.extract(rgb)
    local = loc.local_similarity(feat, None)
    expected = database.astype(np.float64) @ book.describe(feat.descriptors).astype(np.float64)
    np.testing.assert_allclose(local, expected, atol=1e-9)
    keep = np.zeros(rgb.shape[:2], bool)
    keep[:, : rgb.shape[1] // 2] = True                     # the left half: its keypoints only
    left = feat.keypoints[:, 0] < rgb.shape[1] // 2 - 0.5
    np.testing.assert_allclose(loc.local_similarity(feat, keep),
                               database.astype(np.float64) @ book.describe(feat.descriptors[left]), atol=1e-9)
    res = loc.localize(rgb)
    assert res.localized and len(res.retrieved) == 10
    head_only = Localizer(tiny_map, LocalizeConfig(retrieval="learned", retrieval_vlad_weight=0.0))
    assert head_only.vlad is None and head_only.local_similarity(feat, None) is None
    assert Localizer(tiny_map, LocalizeConfig(retrieval="global")).vlad is None
    with pytest.raises(ValueError, match="retrieval_vlad_weight"):
        LocalizeConfig(retrieval_vlad_weight=-1.0)

    bare = tmp_path / "bare_map"
    shutil.copytree(tiny_map, bare, ignore=shutil.ignore_patterns("cache"))
    (bare / VLAD_FILE).unlink()
    assert load_vlad(load_map(bare)) is None                # an older map: the head alone, said once
    with pytest.warns(UserWarning, match="retrieving by the head alone.*dinloc train-retrieval"):
        older = Localizer(bare, LocalizeConfig(retrieval="learned"))
    assert older.vlad is None and older.retrieval_head is not None
    assert main(["train-retrieval", str(bare), "--vlad-words", "16"]) == 0   # features re-extracted
    assert load_vlad(load_map(bare))[0].centres.shape[0] == 16
    assert main(["train-retrieval", str(bare), "--vlad-words", "0"]) == 0
    assert not (bare / VLAD_FILE).exists()
    (bare / VLAD_FILE).write_bytes(b"not an npz")
    with pytest.raises(MapError, match="cannot be read"):
        Localizer(bare, LocalizeConfig(retrieval="learned"))
    np.savez(bare / VLAD_FILE, centres=book.centres, power=0.5, database=database[:3])
    with pytest.raises(MapError, match="do not fit"):
        load_vlad(load_map(bare))
