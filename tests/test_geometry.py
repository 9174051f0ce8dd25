"""camera and epipolar kernels against float64 NumPy and OpenCV references."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from dinloc_jax.geometry import camera, epipolar


def _random_pose(rng):
    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    return R, rng.normal(size=3)


def _K(rng):
    f = rng.uniform(300, 1100)
    return np.array([[f, 0, rng.uniform(200, 700)], [0, f * rng.uniform(0.95, 1.05), rng.uniform(150, 400)], [0, 0, 1]])


def test_project_matches_opencv_and_backproject_inverts(seed):
    rng = np.random.default_rng(seed)
    K, (R, t) = _K(rng), _random_pose(rng)
    xc = np.column_stack([rng.uniform(-2, 2, (500, 2)), rng.uniform(0.5, 10, 500)])
    X = (R.T @ (xc - t).T).T
    uv, z = camera.project(jnp.asarray(K, jnp.float32), jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32),
                           jnp.asarray(X, jnp.float32))
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, None)
    np.testing.assert_allclose(np.asarray(uv), ref[:, 0], atol=2e-2)
    np.testing.assert_allclose(np.asarray(z), xc[:, 2], rtol=1e-5)
    back = camera.backproject(jnp.asarray(K, jnp.float32), uv, z)
    np.testing.assert_allclose(np.asarray(back), xc, rtol=1e-4, atol=1e-4)


def test_camera_center_and_pose_error(seed):
    rng = np.random.default_rng(seed)
    R, t = _random_pose(rng)
    C = np.asarray(camera.camera_center(jnp.asarray(R), jnp.asarray(t)))
    np.testing.assert_allclose(C, -R.T @ t, atol=1e-5)
    for deg in (0.0, 0.05, 3.0, 90.0, 179.0):
        axis = rng.normal(size=3)
        dR = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
        dpos, drot = camera.pose_error(jnp.asarray(dR @ R, jnp.float32), jnp.asarray(t, jnp.float32),
                                       jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32))
        C2 = -(dR @ R).T @ t
        assert abs(float(drot) - deg) < 2e-3 + 1e-4 * deg, (deg, float(drot))
        assert abs(float(dpos) - np.linalg.norm(C2 - C)) < 1e-4


def _skew(c):
    return np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])


def _essential_np(R1, t1, R2, t2):
    return R2 @ _skew(-R2.T @ t2 + R1.T @ t1) @ R1.T


def _fundamental_np(K1, R1, t1, K2, R2, t2):
    F = np.linalg.inv(K2).T @ _essential_np(R1, t1, R2, t2) @ np.linalg.inv(K1)
    return F / np.linalg.norm(F)


def test_fundamental_matches_float64_and_exact_correspondences(seed):
    rng = np.random.default_rng(seed)
    for _ in range(20):
        K1, K2 = _K(rng), _K(rng)
        (R1, t1), (R2, t2) = _random_pose(rng), _random_pose(rng)
        F = np.asarray(epipolar.fundamental_from_poses(*(jnp.asarray(a, jnp.float32)
                                                         for a in (K1, R1, t1, K2, R2, t2))))
        ref = _fundamental_np(K1, R1, t1, K2, R2, t2)
        sign = np.sign(np.sum(F * ref))
        # float32 conditioning of F = K2^-T E K1^-1 (unit norm): |error| <~ eps |K2^-T| |E| |K1^-1| / |F|
        # (measured: at most 1.04e-7 x that over 6 000 cases; the worst cases cancel ~1 000-fold)
        E = _essential_np(R1, t1, R2, t2)
        K1i, K2i = np.linalg.inv(K1), np.linalg.inv(K2)
        cond = np.linalg.norm(np.abs(K2i.T) @ np.abs(E) @ np.abs(K1i)) / np.linalg.norm(K2i.T @ E @ K1i)
        np.testing.assert_allclose(sign * F, ref, atol=1e-6 * cond)
        # exact correspondences of points in front of both cameras
        X = -R1.T @ t1 + (R1.T @ np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(2, 8, 200)]).T).T
        x1 = (K1 @ (R1 @ X.T + t1[:, None])).T
        x2 = (K2 @ (R2 @ X.T + t2[:, None])).T
        uv1, uv2 = x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:]
        err = np.asarray(epipolar.sampson_error(jnp.asarray(ref, jnp.float32), jnp.asarray(uv1, jnp.float32),
                                                jnp.asarray(uv2, jnp.float32)))
        front = np.abs(x2[:, 2]) > 0.1      # the epipolar constraint is projective: sign irrelevant
        assert np.median(err[front]) < 1e-2


def test_sampson_error_matches_float64_formula_and_verify_thresholds(seed):
    rng = np.random.default_rng(seed)
    K1, K2 = _K(rng), _K(rng)
    (R1, t1), (R2, t2) = _random_pose(rng), _random_pose(rng)
    F = _fundamental_np(K1, R1, t1, K2, R2, t2)
    uv1, uv2 = rng.uniform(0, 640, (300, 2)), rng.uniform(0, 480, (300, 2))
    x1, x2 = np.column_stack([uv1, np.ones(300)]), np.column_stack([uv2, np.ones(300)])
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    ref = np.abs(np.sum(x2 * Fx1, 1)) / np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
    got = np.asarray(epipolar.sampson_error(jnp.asarray(F, jnp.float32), jnp.asarray(uv1, jnp.float32),
                                            jnp.asarray(uv2, jnp.float32)))
    np.testing.assert_allclose(got, ref, rtol=1e-3, atol=1e-3)
    valid = rng.random(300) < 0.8
    uv2n = uv2.copy()
    uv2n[5] = np.nan
    args = [jnp.asarray(a, jnp.float32) for a in (K1, R1, t1, K2, R2, t2)]
    ok = np.asarray(epipolar.verify_matches(*args, jnp.asarray(uv1, jnp.float32), jnp.asarray(uv2n, jnp.float32),
                                            jnp.asarray(valid), 4.0))
    expect = valid & (ref < 4.0)
    expect[5] = False
    assert (ok == expect).mean() > 0.995 and not ok[5]


def test_verify_matches_vmaps(seed):
    rng = np.random.default_rng(seed)
    B = 8
    K = np.stack([_K(rng) for _ in range(B)])
    poses = [(_random_pose(rng), _random_pose(rng)) for _ in range(B)]
    R1, t1 = np.stack([p[0][0] for p in poses]), np.stack([p[0][1] for p in poses])
    R2, t2 = np.stack([p[1][0] for p in poses]), np.stack([p[1][1] for p in poses])
    uv1, uv2 = rng.uniform(0, 640, (B, 50, 2)), rng.uniform(0, 480, (B, 50, 2))
    valid = np.ones((B, 50), bool)
    f = jax.vmap(epipolar.verify_matches, in_axes=(0,) * 9 + (None,))
    args = [jnp.asarray(a, jnp.float32) for a in (K, R1, t1, K, R2, t2, uv1, uv2)]
    batched = np.asarray(f(*args, jnp.asarray(valid), 50.0))
    single = np.stack([np.asarray(epipolar.verify_matches(*(a[i] for a in args), jnp.asarray(valid[i]), 50.0))
                       for i in range(B)])
    assert (batched == single).all()
