"""Re-ranking of the retrieval shortlist by local matches (`localization.retrieval_rerank`)
against a float64 NumPy reference: mutual nearest neighbours, usable counts, the order."""

from __future__ import annotations

import numpy as np
import pytest

from dinloc_jax.features.local import Extractor, Features
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.retrieval_rerank import order_by_counts, rerank_by_matches, usable_match_counts
from dinloc_jax.localization.stage_types import Retrieved

MIN_SIMILARITY = 0.8      # xfeat+mnn's setting (Extractor.mnn_options)


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _reference_mnn(da: np.ndarray, db: np.ndarray) -> np.ndarray:
    """Float64 mutual nearest neighbours with cosine >= MIN_SIMILARITY, (M, 2) in query order."""
    if len(da) == 0 or len(db) == 0:
        return np.zeros((0, 2), np.int64)
    sim = da.astype(np.float64) @ db.astype(np.float64).T
    fwd, bwd = sim.argmax(1), sim.argmax(0)
    ia = np.arange(len(da))
    ok = (bwd[fwd] == ia) & (sim[ia, fwd] >= MIN_SIMILARITY)
    return np.stack([ia[ok], fwd[ok]], 1)


def _shortlist(rng, sizes, shared_counts, dim=64):
    query = _unit(rng.normal(size=(400, dim)))
    feats, points = [], []
    for n, s in zip(sizes, shared_counts):
        s = min(s, n)
        d = np.concatenate([query[:s] + 0.05 * rng.normal(size=(s, dim)), rng.normal(size=(n - s, dim))])
        perm = rng.permutation(n)
        feats.append(Features(rng.uniform(0, 600, (n, 2)).astype(np.float32), _unit(d[perm]), np.ones(n, np.float32)))
        points.append(rng.random(n) < 0.7)
    q = Features(rng.uniform(0, 600, (400, 2)).astype(np.float32), query, np.ones(400, np.float32))
    return q, feats, points


def test_rerank_keeps_the_images_with_most_usable_matches(seed):
    rng = np.random.default_rng(seed)
    sizes = [300, 250, 0, 500, 120, 300, 64, 410]
    shared = rng.integers(0, 200, len(sizes))
    q, feats, points = _shortlist(rng, sizes, shared)
    shortlist = Retrieved(rng.permutation(40)[:len(sizes)].astype(np.int64),
                          np.sort(rng.random(len(sizes)))[::-1].astype(np.float32))
    k = 4
    kept, matches, counts = rerank_by_matches(Extractor("xfeat+mnn"), q, shortlist, feats, points, k, (640, 480))
    want_counts = [int(p[_reference_mnn(q.descriptors, f.descriptors)[:, 1]].sum()) for f, p in zip(feats, points)]
    assert counts.tolist() == want_counts
    want = sorted(range(len(sizes)), key=lambda i: (-want_counts[i], i))[:k]
    assert kept.indices.tolist() == shortlist.indices[want].tolist()
    assert np.array_equal(kept.similarity, shortlist.similarity[want])
    for pos, m in zip(want, matches):
        assert np.array_equal(m, _reference_mnn(q.descriptors, feats[pos].descriptors))
    assert sum(want_counts) > 100                        # the planted overlaps are found


def test_rerank_on_the_strongest_keypoints(seed):
    """`keypoints=n`: counts over the n highest-scored keypoints of the query and of each image
    (reference: float64 matching of those subsets); no matches handed on (they are partial)."""
    rng = np.random.default_rng(seed)
    q, feats, points = _shortlist(rng, [300, 90, 250, 400, 180], rng.integers(20, 250, 5))
    q = Features(q.keypoints, q.descriptors, rng.random(len(q)).astype(np.float32))
    feats = [Features(f.keypoints, f.descriptors, rng.random(len(f)).astype(np.float32)) for f in feats]
    shortlist = Retrieved(np.arange(5, dtype=np.int64), np.linspace(1, 0.5, 5).astype(np.float32))
    n = 128
    kept, matches, counts = rerank_by_matches(Extractor("xfeat+mnn"), q, shortlist, feats, points, 3, (640, 480),
                                              keypoints=n)
    top = lambda f: np.sort(np.argsort(-f.scores)[:n])                                         # noqa: E731
    qi = top(q)
    want = []
    for f, p in zip(feats, points):
        di = top(f)
        m = _reference_mnn(q.descriptors[qi], f.descriptors[di])
        want.append(int(p[di][m[:, 1]].sum()))
    assert counts.tolist() == want and matches is None
    assert kept.indices.tolist() == sorted(range(5), key=lambda i: (-want[i], i))[:3]
    _, whole, _ = rerank_by_matches(Extractor("xfeat+mnn"), q, shortlist, feats, points, 3, (640, 480),
                                    keypoints=10_000)          # more than any image has: all, matches handed on
    assert whole is not None and len(whole) == 3
    with pytest.raises(ValueError, match="keypoints 0"):
        rerank_by_matches(Extractor("xfeat+mnn"), q, shortlist, feats, points, 3, (640, 480), keypoints=0)


def test_rerank_edge_cases(seed):
    rng = np.random.default_rng(seed)
    q, feats, points = _shortlist(rng, [200, 200, 200], [150, 80, 10])
    ex = Extractor("xfeat+mnn")
    shortlist = Retrieved(np.array([7, 3, 9], np.int64), np.array([0.9, 0.8, 0.7], np.float32))
    # no database keypoint has a 3D point: every count 0, the retrieval order stays
    kept, _, counts = rerank_by_matches(ex, q, shortlist, feats, [np.zeros(200, bool)] * 3, 2, (640, 480))
    assert counts.tolist() == [0, 0, 0] and kept.indices.tolist() == [7, 3]
    # k larger than the shortlist: all of it, re-ordered
    kept, _, _ = rerank_by_matches(ex, q, shortlist, feats[::-1], points[::-1], 10, (640, 480))
    assert sorted(kept.indices.tolist()) == [3, 7, 9] and kept.indices[0] == 9
    # a query without keypoints matches nothing
    empty = Features(np.zeros((0, 2), np.float32), np.zeros((0, 64), np.float32), np.zeros(0, np.float32))
    kept, matches, counts = rerank_by_matches(ex, empty, shortlist, feats, points, 3, (640, 480))
    assert counts.tolist() == [0, 0, 0] and all(len(m) == 0 for m in matches)
    with pytest.raises(ValueError, match="2 feature sets"):
        rerank_by_matches(ex, q, shortlist, feats[:2], points, 2, (640, 480))
    with pytest.raises(ValueError, match="k 0"):
        rerank_by_matches(ex, q, shortlist, feats, points, 0, (640, 480))
    assert usable_match_counts([np.zeros((0, 2), np.int32)], [np.ones(5, bool)]).tolist() == [0]
    assert order_by_counts(np.array([3, 5, 5, 1]), 3).tolist() == [1, 2, 0]
    with pytest.raises(ValueError, match="retrieval_rerank -1"):
        LocalizeConfig(retrieval_rerank=-1)


def test_localizer_reranks_its_shortlist(tiny_dataset, tiny_map):
    """`retrieval_rerank` L > k: the k kept are the L retrieved with most usable matches, and the
    matches reused downstream equal matching them afresh."""
    from dinloc_jax.data.dataset import load as load_dataset
    from dinloc_jax.features.local import match_many
    from dinloc_jax.localization.localizer import Localizer

    ds = load_dataset(tiny_dataset)
    name = ds["query_static"].names[0]
    rgb = ds.read_rgb("query_static", name)
    plain = Localizer(tiny_map, LocalizeConfig(retrieval_k=12))
    loc = Localizer(tiny_map, LocalizeConfig(retrieval_k=4, retrieval_rerank=12))
    shortlist = plain.front(rgb).retrieved
    front = loc.front(rgb)
    feats = [loc.db_features(int(i)) for i in shortlist.indices]
    counts = usable_match_counts(match_many(loc.extractor, front.features, feats, loc.size),
                                 [loc.map.has_point(int(i)) for i in shortlist.indices])
    assert front.retrieved.indices.tolist() == shortlist.indices[order_by_counts(counts, 4)].tolist()
    again = match_many(loc.extractor, front.features, [loc.db_features(int(i)) for i in front.retrieved.indices],
                       loc.size)
    assert front.raw.count.tolist() == [min(len(m), loc.config.max_correspondences) for m in again]
    assert loc.localize(rgb).localized
    coarse = Localizer(tiny_map, LocalizeConfig(retrieval_k=4, retrieval_rerank=12, retrieval_rerank_keypoints=512))
    assert set(coarse.front(rgb).retrieved.indices.tolist()) <= set(shortlist.indices.tolist())
