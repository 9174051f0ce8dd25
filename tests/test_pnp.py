"""P3P and RANSAC PnP against the ground truth, PoseLib and OpenCV, plus edge cases."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import poselib
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.geometry.p3p import p3p
from dinloc_jax.geometry.ransac import ransac_pnp

K_SMALL = np.array([[517.0, 0, 335.5], [0, 517.0, 188.5], [0, 0, 1]])


def _p3p_problems(rng, n):
    R = Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()
    C = rng.uniform(-5, 5, (n, 3))
    t = -np.einsum("nij,nj->ni", R, C)
    z = rng.uniform(1, 10, (n, 3, 1))
    xc = np.concatenate([rng.uniform(-1, 1, (n, 3, 2)) * z, z], 2)
    X = np.einsum("nji,nkj->nki", R, xc - t[:, None, :])
    return R, t, C, xc, X


def _constraint_condition(xc):
    """Condition number of the Jacobian of the three distance constraints at the true depths;
    large near the 'danger cylinder', where P3P is ill-posed whatever the solver."""
    lam = np.linalg.norm(xc, axis=2)
    y = xc / lam[..., None]
    J = np.zeros((len(xc), 3, 3))
    for r, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        d = lam[:, i, None] * y[:, i] - lam[:, j, None] * y[:, j]
        J[:, r, i] = 2 * np.sum(d * y[:, i], 1)
        J[:, r, j] = -2 * np.sum(d * y[:, j], 1)
    return np.linalg.cond(J)


def test_p3p_recovers_true_pose_in_float32(seed):
    rng = np.random.default_rng(seed)
    n = 10_000
    R, t, C, xc, X = _p3p_problems(rng, n)
    bear = xc / np.linalg.norm(xc, axis=2, keepdims=True)
    Rs, ts, ok = map(np.asarray, jax.jit(jax.vmap(p3p))(jnp.asarray(bear, jnp.float32), jnp.asarray(X, jnp.float32)))
    assert np.isfinite(Rs).all() and np.isfinite(ts).all()
    Cs = -np.einsum("nkji,nkj->nki", Rs, ts)
    rot = np.linalg.norm(Rs - R[:, None], axis=(2, 3)) / np.sqrt(2)       # ~ angle in rad
    pos = np.linalg.norm(Cs - C[:, None], axis=2) / np.linalg.norm(xc, axis=2).mean(1)[:, None]
    err = np.where(ok, np.maximum(rot, pos), np.inf).min(1)
    nondegenerate = _constraint_condition(xc) < 1e3
    assert nondegenerate.mean() > 0.98
    rate = (err[nondegenerate] < 1e-3).mean()
    assert rate >= 0.999, rate
    assert (err < 1e-3).mean() > 0.99       # all configurations, degenerate ones included


@pytest.mark.slow
def test_eigh_sym3_matches_numpy_float64(seed):
    from dinloc_jax.geometry.p3p import eigh_sym3

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(500, 3, 3))
    A = A + A.transpose(0, 2, 1)
    A[0] = np.diag([3.0, -1.0, 0.5])                  # already diagonal
    A[1] = np.diag([2.0, 2.0, -1.0])                  # a repeated eigenvalue
    A[2] = 0.0                                        # all zero
    A[3] = np.outer([1.0, 2.0, 2.0], [1.0, 2.0, 2.0])   # rank one
    w, V = jax.vmap(eigh_sym3)(jnp.asarray(A, jnp.float32))
    w, V = np.asarray(w, np.float64), np.asarray(V, np.float64)
    w_ref = np.linalg.eigh(A)[0]
    scale = np.abs(w_ref).max(1, keepdims=True) + 1e-12
    assert np.all(np.abs(w - w_ref) <= 2e-5 * scale + 1e-6)
    assert np.allclose(np.einsum("nji,njk->nik", V, V), np.eye(3), atol=1e-5)          # orthonormal frames
    # Extreme eigenvectors (well separated from the middle one): A v = w v.
    gap = np.minimum(w_ref[:, 1] - w_ref[:, 0], w_ref[:, 2] - w_ref[:, 1]) / scale[:, 0]
    sep = gap > 1e-2
    for col in (0, 2):
        r = np.einsum("nij,nj->ni", A, V[:, :, col]) - w_ref[:, col:col + 1] * V[:, :, col]
        assert np.abs(r[sep]).max() < 1e-3 * scale.max()


@pytest.mark.slow
def test_p3p_degenerate_inputs_are_flagged():
    X = np.array([[0, 0, 5.0], [1, 0, 5.0], [2, 0, 5.0]])          # collinear
    y = X / np.linalg.norm(X, axis=1, keepdims=True)
    R, t, ok = p3p(jnp.asarray(y, jnp.float32), jnp.asarray(X, jnp.float32))
    assert not np.asarray(ok).any() and np.isfinite(np.asarray(R)).all()
    X2 = np.array([[0, 0, 5.0], [0, 0, 5.0], [1, 1, 5.0]])          # repeated point
    R, t, ok = p3p(jnp.asarray(X2 / np.linalg.norm(X2, axis=1, keepdims=True), jnp.float32),
                   jnp.asarray(X2, jnp.float32))
    assert not np.asarray(ok).any() and np.isfinite(np.asarray(t)).all()


def make_problem(rng, N=1000, outliers=0.5, noise=0.5, K=K_SMALL, size=(672, 378)):
    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    C = rng.uniform(-3, 3, 3)
    t = -R @ C
    uv = np.column_stack([rng.uniform(0, size[0], N), rng.uniform(0, size[1], N)])
    z = rng.uniform(1, 10, N)
    xc = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z])
    X = (R.T @ (xc - t).T).T
    obs = uv + rng.normal(0, noise, uv.shape)
    out = rng.random(N) < outliers
    obs[out] = np.column_stack([rng.uniform(0, size[0], out.sum()), rng.uniform(0, size[1], out.sum())])
    return obs, X, R, t, C


_ransac_jit = jax.jit(ransac_pnp)


def _ours(key, obs, X, valid=None):
    valid = np.ones(len(obs), bool) if valid is None else valid
    return _ransac_jit(key, jnp.asarray(obs, jnp.float32), jnp.asarray(X, jnp.float32), jnp.asarray(valid),
                       jnp.asarray(K_SMALL, jnp.float32))


def test_ransac_matches_poselib_and_opencv(seed):
    rng = np.random.default_rng(seed)
    cam = {"model": "PINHOLE", "width": 672, "height": 378, "params": [517.0, 517.0, 335.5, 188.5]}
    ours, pl, cv = [], [], []
    for i in range(24):
        obs, X, R, t, C = make_problem(rng)
        r = _ours(jax.random.PRNGKey(i), obs, X)
        Ce = -np.asarray(r.R).T @ np.asarray(r.t)
        ours.append(np.linalg.norm(Ce - C) if bool(r.success) else np.inf)
        pose, info = poselib.estimate_absolute_pose(obs, X, cam, {"max_reproj_error": 8.0}, {})
        pl.append(np.linalg.norm(pose.center() - C))
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, obs, K_SMALL, None, reprojectionError=8.0, iterationsCount=1000,
                                                 flags=cv2.SOLVEPNP_P3P)
        Rc = cv2.Rodrigues(rvec)[0]
        cv.append(np.linalg.norm(-Rc.T @ tvec.ravel() - C) if ok else np.inf)
    ours, pl, cv = map(np.asarray, (ours, pl, cv))
    succ = lambda e: (e < 0.05).mean()
    assert succ(ours) >= succ(pl)
    assert np.median(ours) <= 1.1 * np.median(pl) + 1e-4, (np.median(ours), np.median(pl))
    assert np.median(ours) <= 1.1 * np.median(cv) + 1e-4


def test_ransac_inliers_and_determinism(seed):
    rng = np.random.default_rng(seed)
    obs, X, R, t, C = make_problem(rng, outliers=0.3)
    a = _ours(jax.random.PRNGKey(3), obs, X)
    b = _ours(jax.random.PRNGKey(3), obs, X)
    assert np.array_equal(np.asarray(a.R), np.asarray(b.R))
    assert np.array_equal(np.asarray(a.inliers), np.asarray(b.inliers))
    assert bool(a.success) and abs(int(a.num_inliers) - 700) < 60
    assert int(a.num_inliers) == int(np.asarray(a.inliers).sum())


@pytest.mark.slow
def test_ransac_vmap_equals_single_calls(seed):
    rng = np.random.default_rng(seed)
    probs = [make_problem(rng, N=300) for _ in range(64)]
    obs = jnp.asarray(np.stack([p[0] for p in probs]), jnp.float32)
    X = jnp.asarray(np.stack([p[1] for p in probs]), jnp.float32)
    valid = jnp.ones(obs.shape[:2], bool)
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    Kb = jnp.broadcast_to(jnp.asarray(K_SMALL, jnp.float32), (64, 3, 3))
    batched = jax.jit(jax.vmap(ransac_pnp))(keys, obs, X, valid, Kb)
    single = jax.jit(ransac_pnp)
    for i in range(64):
        r = single(keys[i], obs[i], X[i], valid[i], Kb[i])
        np.testing.assert_allclose(np.asarray(batched.R[i]), np.asarray(r.R), atol=1e-4)
        assert int(batched.num_inliers[i]) == int(r.num_inliers)


@pytest.mark.slow
def test_pipeline_kernels_equal_one_jit_of_the_fixed_path(seed):
    """`stages.pnp_hypotheses_kernel` (sampling per padding N, P3P compiled once for all N) then
    `pnp_finish_kernel` give bit for bit what one jit of the vmapped fixed path gives, for padded
    batches with invalid rows, an all-invalid problem and a padding below three points."""
    from dinloc_jax.localization import stages

    rng = np.random.default_rng(seed)
    K = jnp.asarray(K_SMALL, jnp.float32)
    one_jit = jax.jit(jax.vmap(lambda k, a, b, c: ransac_pnp(k, a, b, c, K, num_hypotheses=64, adaptive=False)))
    for n in (2, 300):
        probs = [make_problem(rng, N=n) for _ in range(3)]
        obs = jnp.asarray(np.stack([p[0] for p in probs]), jnp.float32)
        X = jnp.asarray(np.stack([p[1] for p in probs]), jnp.float32)
        valid = rng.random((3, n)) > 0.3
        valid[2] = False
        valid = jnp.asarray(valid)
        keys = jax.random.split(jax.random.PRNGKey(int(rng.integers(1 << 31))), 3)
        hyp = stages.pnp_hypotheses_kernel(keys, obs, X, valid, K, num_hypotheses=64)
        split = stages.pnp_finish_kernel(hyp, obs, X, valid, K, jnp.float32(8.0))
        whole = one_jit(keys, obs, X, valid)
        for name, a, b in zip(split._fields, split, whole):
            assert np.array_equal(np.asarray(a), np.asarray(b)), (n, name)
        assert not bool(split.success[2])
        if n > 3:
            assert bool(np.asarray(split.success[:2]).all()), n


@pytest.mark.parametrize("case", ["too_few", "all_outliers", "collinear", "behind", "nan"])
def test_ransac_edge_cases(case, seed):
    rng = np.random.default_rng(seed)
    obs, X, R, t, C = make_problem(rng, N=200, outliers=0.0)
    valid = np.ones(200, bool)
    if case == "too_few":
        valid[:] = False
        valid[:3] = True
    elif case == "all_outliers":
        # 60 random correspondences: with 200, a chance pose explains >= 6 of them within 8 px for
        # ~0.5 % of seeds (a true consensus, not a failure of the edge case); with 60, 0 of 2000 runs.
        X = rng.uniform(-5, 5, X.shape)
        valid[60:] = False
    elif case == "collinear":
        X = np.column_stack([np.linspace(0, 5, 200), np.zeros(200), np.zeros(200)])
    elif case == "behind":
        X[::2] = C + (C - X[::2])                          # half mirrored through the camera centre
    elif case == "nan":
        obs[::2] = np.nan
        X[1::4] = np.inf
    r = _ours(jax.random.PRNGKey(0), obs, X, valid)
    for a in (r.R, r.t):
        assert np.isfinite(np.asarray(a)).all()
    if case == "behind":
        assert bool(r.success) and not np.asarray(r.inliers)[::2].any()
        assert np.linalg.norm(-np.asarray(r.R).T @ np.asarray(r.t) - C) < 0.05
    elif case == "nan":
        assert bool(r.success)
        assert not np.asarray(r.inliers)[::2].any() and not np.asarray(r.inliers)[1::4].any()
        assert np.linalg.norm(-np.asarray(r.R).T @ np.asarray(r.t) - C) < 0.05
    else:
        assert not bool(r.success) and int(r.num_inliers) == 0 and not np.asarray(r.inliers).any()


def _rounds_needed(inlier_ratio, confidence=0.999, round_size=64, max_samples=512):
    """Samples the adaptive path draws for an inlier ratio: whole rounds until 1 - (1 - w^3)^n >= confidence."""
    n = np.log(1 - confidence) / np.log1p(-inlier_ratio ** 3)
    return int(min(max_samples, round_size * np.ceil(n / round_size)))


@pytest.mark.slow
def test_adaptive_ransac_stops_early_and_matches_the_fixed_path(seed):
    """At 50 % inliers the 0.999 bound needs ~52 samples (1-2 rounds of 64 of the adaptive path);
    at ~25 % it needs 5-7 rounds (~440 samples at exactly 25 %). The drawn share of inliers varies
    (+-1.6 / 1.4 points), so the bound is checked from the inliers found, which the loop's own
    ratio (before local optimisation) is within 10 % of. Both paths find the true pose."""
    rng = np.random.default_rng(seed)
    K = jnp.asarray(K_SMALL, jnp.float32)
    for outliers in (0.5, 0.75):
        obs, X, R, t, C = make_problem(rng, outliers=outliers)
        args = (jax.random.PRNGKey(1), jnp.asarray(obs, jnp.float32), jnp.asarray(X, jnp.float32),
                jnp.ones(len(obs), bool), K)
        for adaptive in (True, False):
            r = jax.jit(lambda *a, ad=adaptive: ransac_pnp(*a, num_hypotheses=512, adaptive=ad))(*args)
            assert bool(r.success), (outliers, adaptive)
            assert np.linalg.norm(-np.asarray(r.R).T @ np.asarray(r.t) - C) < 0.05, (outliers, adaptive)
            w = int(r.num_inliers) / len(obs)
            print(f"outliers {outliers}, adaptive {adaptive}: inlier ratio {w:.3f}, {int(r.num_samples)} samples")
            if not adaptive:
                assert int(r.num_samples) == 512
                continue
            assert _rounds_needed(1.1 * w) <= int(r.num_samples) <= _rounds_needed(0.9 * w), (w, r.num_samples)
            if outliers == 0.5:
                assert int(r.num_samples) <= 128      # 1 round at >= 48 % inliers, 2 below
            else:
                assert int(r.num_samples) > 64


def test_adaptive_ransac_edge_cases(seed):
    rng = np.random.default_rng(seed)
    obs, X, R, t, C = make_problem(rng, N=200, outliers=0.0)
    K = jnp.asarray(K_SMALL, jnp.float32)
    run = jax.jit(lambda k, a, b, v: ransac_pnp(k, a, b, v, K, adaptive=True))
    valid = np.zeros(200, bool)
    valid[:3] = True
    r = run(jax.random.PRNGKey(0), jnp.asarray(obs, jnp.float32), jnp.asarray(X, jnp.float32), jnp.asarray(valid))
    assert not bool(r.success) and np.isfinite(np.asarray(r.R)).all()
    r = run(jax.random.PRNGKey(0), jnp.asarray(obs, jnp.float32), jnp.asarray(rng.uniform(-5, 5, X.shape), jnp.float32),
            jnp.asarray(np.arange(200) < 60))      # 60 random correspondences (see test_ransac_edge_cases)
    assert not bool(r.success) and int(r.num_inliers) == 0
