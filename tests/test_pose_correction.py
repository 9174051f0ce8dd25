"""Pose correction by guided matching (localization.pose_correction): the local-search kernel against
a float64 brute-force reference on random scenes, its edge cases (nothing valid, everything behind
the camera), a coarse pose corrected to the true one on an analytic scene, and the Localizer's
corrected candidates on `tiny`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dinloc_jax import LocalizeConfig, Localizer, load_dataset, load_map
from dinloc_jax.localization.pose_correction import (
    CORRECTED,
    CorrectionSettings,
    correct_poses,
    guided_matches,
    in_view,
    padded_points,
)

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
SIZE = (640, 480)


def _rotation(rng, degrees: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.radians(degrees)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _unit(rng, n: int, d: int) -> np.ndarray:
    v = rng.normal(size=(n, d))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def _scene(rng, n_points: int, n_distractors: int, dim: int = 16, noise_px: float = 0.5):
    """A pose (R, t), map points X (p, 3) with unit descriptors, and query keypoints: the points'
    projections (+ noise, descriptors slightly perturbed) then distractors with random descriptors."""
    R, t = _rotation(rng, 30.0), rng.normal(size=3)
    cam = np.column_stack([rng.uniform(-2, 2, n_points), rng.uniform(-1.5, 1.5, n_points), rng.uniform(2, 8, n_points)])
    X = ((cam - t) @ R).astype(np.float32)
    desc = _unit(rng, n_points, dim)
    uv = cam[:, :2] / cam[:, 2:] * 500 + [320, 240] + rng.normal(0, noise_px, (n_points, 2))
    q_desc = desc + rng.normal(0, 0.05, desc.shape).astype(np.float32)
    q_desc /= np.linalg.norm(q_desc, axis=1, keepdims=True)
    q_uv = np.concatenate([uv, rng.uniform([0, 0], SIZE, (n_distractors, 2))]).astype(np.float32)
    q_desc = np.concatenate([q_desc, _unit(rng, n_distractors, dim)])
    return R, t, X, desc, q_uv, q_desc


def _reference(R, t, X, desc, X_valid, q_uv, q_desc, q_valid, radius, min_sim):
    """Brute force in float64: every point against every keypoint."""
    Xc = X.astype(np.float64) @ R.T + t
    z = Xc[:, 2]
    uv = (Xc @ K.T)[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None]
    seen = X_valid & (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[1])
    d2 = ((uv[:, None] - q_uv[None].astype(np.float64)) ** 2).sum(-1)
    sim = desc.astype(np.float64) @ q_desc.astype(np.float64).T
    ok = seen[:, None] & q_valid[None] & (d2 <= radius ** 2) & (sim >= min_sim)
    score = np.where(ok, sim, -np.inf)
    j, i = score.argmax(1), score.argmax(0)
    rows = np.arange(len(X))
    matched = ok[rows, j] & (i[j] == rows)
    return j, matched


def _kernel(R, t, X, desc, X_valid, q_uv, q_desc, q_valid, radius, min_sim, per_cell=64):
    uv, matched = guided_matches(jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32), jnp.asarray(K, jnp.float32),
                                 jnp.asarray(q_uv), jnp.asarray(q_desc), jnp.asarray(q_valid), jnp.asarray(X),
                                 jnp.asarray(desc), jnp.asarray(X_valid), jnp.float32(min_sim), size=SIZE,
                                 radius_px=radius, per_cell=per_cell)
    return np.asarray(uv), np.asarray(matched)


def test_guided_matches_equal_a_brute_force_reference(seed):
    jax.config.update("jax_default_matmul_precision", "highest")
    rng = np.random.default_rng(seed)
    R, t, X, desc, q_uv, q_desc = _scene(rng, 300, 300)
    # the start pose turned 1 deg about its camera centre and moved ~3 cm (projections move <~ 15 px
    # whatever the draw), some points and keypoints invalid, some map points unrelated
    turn = _rotation(rng, 1.0)
    R0, t0 = turn @ R, turn @ t + rng.normal(0, 0.03, 3)
    X = np.concatenate([X, rng.normal(0, 3, (100, 3)).astype(np.float32)])
    desc = np.concatenate([desc, _unit(rng, 100, desc.shape[1])])
    X_valid, q_valid = rng.random(len(X)) > 0.1, rng.random(len(q_uv)) > 0.1
    for radius, min_sim in ((16.0, 0.7), (40.0, 0.0)):
        j, want = _reference(R0, t0, X, desc, X_valid, q_uv, q_desc, q_valid, radius, min_sim)
        uv, got = _kernel(R0, t0, X, desc, X_valid, q_uv, q_desc, q_valid, radius, min_sim)
        print(f"seed {seed}: radius {radius} matched {got.sum()} of {len(X)}")
        assert want.sum() > 100
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(uv[got], q_uv[j[want]])


def test_guided_matching_edge_cases(seed):
    rng = np.random.default_rng(seed)
    R, t, X, desc, q_uv, q_desc = _scene(rng, 100, 0)
    every, some = np.ones(len(X), bool), np.ones(len(q_uv), bool)
    _, m = _kernel(R, t, X, desc, every, q_uv, q_desc, some, 8.0, 0.7)
    seen = in_view(X, K, SIZE, R, t)
    assert not m[~seen].any() and m[seen].mean() >= 0.95      # the exact pose: nearly all in view
    _, m = _kernel(R, t, X, desc, ~every, q_uv, q_desc, some, 8.0, 0.7)
    assert not m.any()                                       # no valid map point
    _, m = _kernel(R, t, X, desc, every, q_uv, q_desc, ~some, 8.0, 0.7)
    assert not m.any()                                       # no valid keypoint
    flip = np.diag([-1.0, 1.0, -1.0])                        # the camera turned around: all behind it
    _, m = _kernel(flip @ R, flip @ t, X, desc, every, q_uv, q_desc, some, 8.0, 0.7)
    assert not m.any()
    _, m = _kernel(R, t, X, desc, every, q_uv, q_desc, some, 8.0, 1.01)
    assert not m.any()                                       # no unit descriptor pair is that similar
    # negated descriptors: a neighbour's may still pass by chance, as in the float64 reference
    j, want = _reference(R, t, X, -desc, every, q_uv, q_desc, some, 8.0, 0.7)
    uv, m = _kernel(R, t, X, -desc, every, q_uv, q_desc, some, 8.0, 0.7)
    np.testing.assert_array_equal(m, want)
    np.testing.assert_array_equal(uv[m], q_uv[j[want]])
    assert m.sum() <= 0.1 * len(X)
    # a full cell keeps only `per_cell` keypoints, never a wrong match
    i = int(np.flatnonzero(seen)[0])
    crowd = np.repeat(q_uv[i:i + 1], 40, 0)
    uv, m = _kernel(R, t, X[i:i + 1], desc[i:i + 1], every[:1], crowd, np.repeat(q_desc[i:i + 1], 40, 0),
                    np.ones(40, bool), 8.0, 0.7, per_cell=4)
    assert m[0] and np.allclose(uv[0], crowd[0])


def test_a_coarse_pose_is_corrected_to_the_true_one(seed):
    rng = np.random.default_rng(seed)
    R, t, X, desc, q_uv, q_desc = _scene(rng, 800, 600, noise_px=0.3)
    R0, t0 = _rotation(rng, 1.5) @ R, t + rng.normal(0, 0.05, 3)
    keypoints = (q_uv, q_desc, np.ones(len(q_uv), bool))
    corr, poses = correct_poses(jax.random.PRNGKey(seed % 2 ** 31), lambda R_, t_: padded_points(X, desc), keypoints,
                                K, SIZE, np.stack([R0, np.eye(3)]), np.stack([t0, np.array([0, 0, -50.0])]),
                                CorrectionSettings(radius_px=32.0), threshold_px=2.0, num_hypotheses=256)
    err_r = np.degrees(np.arccos(np.clip((np.trace(poses.R[0].T @ R) - 1) / 2, -1, 1)))
    err_t = np.linalg.norm(poses.t[0] - t)
    print(f"seed {seed}: corrected to {err_t * 100:.2f} cm, {err_r:.3f} deg with {poses.num_inliers[0]} inliers")
    seen = int(in_view(X, K, SIZE, R, t).sum())
    assert poses.success[0] and poses.num_inliers[0] >= 0.9 * seen and err_t < 0.01 and err_r < 0.1
    assert corr.valid[0].sum() >= poses.num_inliers[0]
    assert not poses.success[1] and poses.num_inliers[1] == 0      # a pose seeing nothing: no correction


@pytest.fixture(scope="module")
def tiny(tiny_map, tiny_dataset):
    return load_map(tiny_map), load_dataset(tiny_dataset)


def test_the_localizer_adds_corrected_candidates(tiny):
    map_, ds = tiny
    split = "query_static"
    rgb = ds.read_rgb(split, ds[split].names[0])
    plain = Localizer(map_, LocalizeConfig(variant="inloc")).localize(rgb)
    corrected = Localizer(map_, LocalizeConfig(variant="inloc", correct=2)).localize(rgb)
    assert plain.localized and corrected.localized
    assert 0 < len(corrected.candidates) <= LocalizeConfig().candidates
    names = [c.db for c in corrected.candidates]
    assert any(n.startswith(CORRECTED) for n in names), names
    assert "correction" in corrected.timings
    sources = {n.removeprefix(CORRECTED) for n in names if n.startswith(CORRECTED)}
    assert sources <= set(corrected.retrieved)
    rec = corrected.to_record("q")
    assert len(rec.candidates) == len(corrected.candidates)
    with pytest.raises(ValueError, match="correct"):
        LocalizeConfig(correct=-1)


def test_real_data_runs_find_a_corrected_or_pooled_candidates_image():
    """`evaluation.realdata` compares PoseLib on the chosen candidate's image's matches: a corrected
    candidate's is its source, the pooled one's the image with most inliers (a crash before)."""
    from dinloc_jax.evaluation.realdata import _source_row
    from dinloc_jax.localization.pooled_candidates import POOLED
    from dinloc_jax.localization.records import Candidate, QueryRecord

    def rec(db):
        return QueryRecord("q", retrieved=["a", "b", "c"], inliers=[5, 40, 9],
                           candidates=[Candidate(db, 1, 0.1, np.eye(3).tolist(), [0, 0, 0])], selected=0)

    assert _source_row(rec("c")) == 2
    assert _source_row(rec(CORRECTED + "a")) == 0
    assert _source_row(rec(POOLED)) == 1
