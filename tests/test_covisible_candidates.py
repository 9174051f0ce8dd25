"""Covisible candidates (localization.covisible_candidates): the clusters against scipy's connected
components, the edge cases (no shared tracks, one cluster, a bad threshold), a look-alike kept
apart from the right images where the all-k pool mixes them, and the Localizer's records."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from dinloc_jax.localization import stages
from dinloc_jax.localization.covisible_candidates import (
    COVISIBLE,
    covisibility_clusters,
    image_tracks,
    with_covisible_candidates,
)
from dinloc_jax.localization.pooled_candidates import with_pooled_candidate
from dinloc_jax.localization.stage_types import Correspondences

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _reference_clusters(tracks: list[np.ndarray], min_shared: int) -> list[list[int]]:
    """Connected components by scipy over the shared-track counts of a dense incidence matrix."""
    n = len(tracks)
    universe = max((t.max() for t in tracks if t.size), default=-1) + 1
    A = np.zeros((n, universe), np.int64)
    for i, t in enumerate(tracks):
        A[i, t] = 1
    shared = A @ A.T
    adj = (shared >= min_shared) & ~np.eye(n, dtype=bool)
    _, labels = connected_components(csr_matrix(adj), directed=False)
    groups: dict[int, list[int]] = {}
    for i, lab in enumerate(labels):
        groups.setdefault(int(lab), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


@pytest.mark.parametrize("min_shared", [1, 3, 12])
def test_clusters_equal_scipys_connected_components(seed, min_shared):
    rng = np.random.default_rng(seed)
    for _ in range(20):
        n = int(rng.integers(1, 12))
        tracks = [np.unique(rng.integers(0, int(rng.integers(5, 400)), size=int(rng.integers(0, 60))))
                  for _ in range(n)]
        assert covisibility_clusters(tracks, min_shared) == _reference_clusters(tracks, min_shared)


def test_image_tracks_drop_untracked_keypoints():
    kp_track = np.array([-1, 4, 4, 2, -1, 7, 7, 1], np.int32)
    got = image_tracks(kp_track, [slice(0, 4), slice(4, 5), slice(5, 8)])
    assert [g.tolist() for g in got] == [[2, 4], [], [1, 7]]


def test_edge_cases_of_the_clustering():
    assert covisibility_clusters([], 1) == []
    none = [np.array([0, 1]), np.array([2, 3]), np.array([], np.int64)]
    assert covisibility_clusters(none, 1) == [[0], [1], [2]]
    chain = [np.array([0, 1]), np.array([1, 2]), np.array([2, 3])]      # 0-1 and 1-2 share one: one cluster
    assert covisibility_clusters(chain, 1) == [[0, 1, 2]]
    assert covisibility_clusters(chain, 2) == [[0], [1], [2]]
    with pytest.raises(ValueError, match="min_shared"):
        covisibility_clusters(chain, 0)


def _project(rng, R, t, m):
    cam = np.column_stack([rng.uniform(-2, 2, m), rng.uniform(-1.5, 1.5, m), rng.uniform(2, 8, m)])
    return (cam[:, :2] / cam[:, 2:] * 500 + [320, 240]).astype(np.float32), ((cam - t) @ R).astype(np.float32)


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_a_look_alike_cluster_stays_apart(seed):
    """Rows 0-3 hold 5 exact matches of the true pose each (too few for one image), rows 4-7 20
    each of a look-alike pose; the all-k pool's pose is the look-alike's, the cluster of rows 0-3
    gives the truth, the look-alike cluster its own pose."""
    rng = np.random.default_rng(seed)
    print("seed", seed)
    R, t = _rotation(rng), rng.normal(size=3)
    R2, t2 = _rotation(rng), rng.normal(size=3) + 3.0
    k, n = 8, 256
    uv, X, valid = np.zeros((k, n, 2), np.float32), np.zeros((k, n, 3), np.float32), np.zeros((k, n), bool)
    for r in range(k):
        good = 5 if r < 4 else 20
        uv[r, :good], X[r, :good] = _project(rng, *((R, t) if r < 4 else (R2, t2)), good)
        uv[r, good:good + 10] = rng.uniform([0, 0], [640, 480], (10, 2))
        X[r, good:good + 10] = rng.uniform(-5, 5, (10, 3))
        valid[r, :good + 10] = True
    corr = Correspondences(uv, X, valid, valid.sum(1).astype(np.int64))
    key = jax.random.PRNGKey(seed % (2 ** 31))
    poses = stages.estimate_poses(key, corr, K, threshold_px=2.0, num_hypotheses=256)
    clusters = [[0, 1, 2, 3], [4, 5, 6, 7]]
    ext, both, rows = with_covisible_candidates(key, corr, poses, K, clusters, threshold_px=2.0, num_hypotheses=1024)
    assert rows == clusters and ext.uv.shape[0] == k + 2 and both.R.shape == (k + 2, 3, 3)
    np.testing.assert_array_equal(ext.uv[:k, :n], corr.uv)
    assert ext.num_matches[k] == valid[:4].sum() and ext.num_matches[k + 1] == valid[4:].sum()
    assert both.success[k] and both.num_inliers[k] >= 19
    np.testing.assert_allclose(both.R[k], R, atol=1e-3)
    np.testing.assert_allclose(both.t[k], t, atol=1e-2)
    np.testing.assert_allclose(both.R[k + 1], R2, atol=1e-3)
    _, pooled = with_pooled_candidate(key, corr, poses, K, threshold_px=2.0, num_hypotheses=1024)
    np.testing.assert_allclose(pooled.R[k], R2, atol=1e-3)       # the all-k pool follows the look-alike


def test_singletons_add_nothing_and_failures_are_rows(seed):
    rng = np.random.default_rng(seed)
    print("seed", seed)
    k, n = 4, 256
    uv = rng.uniform([0, 0], [640, 480], (k, n, 2)).astype(np.float32)
    X = rng.uniform(-5, 5, (k, n, 3)).astype(np.float32)
    valid = np.zeros((k, n), bool)
    valid[:, :40] = True
    corr = Correspondences(uv, X, valid, valid.sum(1).astype(np.int64))
    poses = stages.PoseCandidates(np.tile(np.eye(3), (k, 1, 1)), np.zeros((k, 3)), np.zeros(k, np.int64),
                                  np.zeros(k, bool))
    key = jax.random.PRNGKey(1)
    same, same_poses, rows = with_covisible_candidates(key, corr, poses, K, [[0], [1], [2], [3]],
                                                       threshold_px=0.5, num_hypotheses=64)
    assert rows == [] and same is corr and same_poses is poses
    ext, both, rows = with_covisible_candidates(key, corr, poses, K, [[0, 2], [1, 3]], threshold_px=0.5,
                                                num_hypotheses=64)
    assert rows == [[0, 2], [1, 3]] and ext.uv.shape[0] == k + 2
    assert both.num_inliers[k:].tolist() == [0, 0] or not both.success[k:].all()


@pytest.mark.slow
def test_the_localizer_adds_covisible_candidates(tiny_map, tiny_dataset):
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset, load_map

    map_, ds = load_map(tiny_map), load_dataset(tiny_dataset)
    rgb = ds.read_rgb("query_static", ds["query_static"].names[0])
    out = Localizer(map_, LocalizeConfig(variant="inloc", covisible=1, candidates=20)).localize(rgb)
    assert out.localized
    names = [c.db for c in out.candidates]
    assert any(n.startswith(COVISIBLE) for n in names), names
    for n in names:
        if n.startswith(COVISIBLE):
            assert set(n.removeprefix(COVISIBLE).split("+")) <= set(out.retrieved)
    assert len(out.to_record("q").candidates) == len(out.candidates)
    with pytest.raises(ValueError, match="covisible"):
        LocalizeConfig(covisible=-1)
