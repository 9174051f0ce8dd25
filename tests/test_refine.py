"""Featuremetric refinement: an analytic scene (a textured wall seen by two cameras, rendered by
ray-plane intersection in NumPy), gradients against finite differences, rejected steps, the
all-invalid reference; and on `tiny`, a perturbed query pose refined against the map."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.localization.refine import RefineConfig, refine_pose

K = np.array([[260.0, 0, 159.5], [0, 260.0, 89.5], [0, 0, 1]])
W, H = 320, 180
WALL_Z = 3.0


def _texture(x, y, phases):
    """A smooth random pattern on the wall (world x, y in m) in [0, 1]."""
    v = 0.5 + sum(0.12 * np.sin(f * x + p) * np.cos(g * y + q) for f, g, p, q in phases)
    return np.clip(v, 0, 1)


def _render(R, t, phases, Kc=K, size=(W, H)):
    """Grey image and z-depth of the wall z = WALL_Z seen by world-to-camera (R, t) through Kc."""
    v, u = np.mgrid[0:size[1], 0:size[0]].astype(np.float64)
    rays_cam = np.stack([(u - Kc[0, 2]) / Kc[0, 0], (v - Kc[1, 2]) / Kc[1, 1], np.ones_like(u)], -1)
    C = -R.T @ t
    d = rays_cam @ R                                    # world directions (R^T d_cam)
    s = (WALL_Z - C[2]) / d[..., 2]
    X = C + s[..., None] * d
    depth = s                                            # z_cam = s for rays with unit z in the camera
    return _texture(X[..., 0], X[..., 1], phases).astype(np.float32), depth.astype(np.float32)


def _pose(C, rotvec):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return R, -R @ C


def _scene(rng):
    phases = [(rng.uniform(2, 9), rng.uniform(2, 9), rng.uniform(0, 6), rng.uniform(0, 6)) for _ in range(6)]
    R_ref, t_ref = _pose(np.array([0.0, 0.0, 0.0]), np.zeros(3))
    R_q, t_q = _pose(np.array([0.15, -0.05, 0.1]), np.radians([1.0, -2.0, 0.5]))
    ref_grey, ref_depth = _render(R_ref, t_ref, phases)
    q_grey, _ = _render(R_q, t_q, phases)
    return phases, (R_ref, t_ref, ref_grey, ref_depth), (R_q, t_q, q_grey)


def _run(R0, t0, q_grey, ref, keep=None, cfg=RefineConfig(), K_ref=K):
    R_ref, t_ref, ref_grey, ref_depth = ref
    keep = np.ones(q_grey.shape, bool) if keep is None else keep
    f = jax.jit(lambda *a: refine_pose(*a, cfg=cfg))
    return f(jnp.asarray(R0, jnp.float32), jnp.asarray(t0, jnp.float32), jnp.asarray(K, jnp.float32), q_grey, keep,
             ref_grey, ref_depth, jnp.asarray(K_ref, jnp.float32), jnp.asarray(R_ref, jnp.float32),
             jnp.asarray(t_ref, jnp.float32))


def _errors(R, t, R_gt, t_gt):
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    dc = np.linalg.norm(-R.T @ t + R_gt.T @ t_gt)
    da = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)))
    return dc, da


def test_refines_a_perturbed_pose_on_an_analytic_wall(seed):
    rng = np.random.default_rng(seed)
    _, ref, (R_q, t_q, q_grey) = _scene(rng)
    C_q = -R_q.T @ t_q
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    R0 = Rotation.from_rotvec(np.radians(2.0) * ax).as_matrix() @ R_q
    t0 = -R0 @ (C_q + 0.10 * d)
    out = _run(R0, t0, q_grey, ref)
    before, after = _errors(R0, t0, R_q, t_q), _errors(out.R, out.t, R_q, t_q)
    assert bool(out.success) and int(out.steps) > 0
    assert float(out.cost_after) < float(out.cost_before)
    assert after[0] < 0.5 * before[0] and after[1] < 0.5 * before[1], (before, after)


def test_a_half_resolution_reference_refines_as_well_as_a_full_one(seed):
    """The pipeline renders its references at half the query's size: the reference's features must
    be taken at the query level's pixel size (same smoothing, gradients in the same units), or
    the cost's minimum moves away from the truth."""
    from dinloc_jax.geometry.camera import scale_intrinsics

    rng = np.random.default_rng(seed)
    phases, (R_ref, t_ref, ref_grey, ref_depth), (R_q, t_q, q_grey) = _scene(rng)
    K_half = scale_intrinsics(K, (W, H), (W // 2, H // 2))
    half_grey, half_depth = _render(R_ref, t_ref, phases, K_half, (W // 2, H // 2))
    C_q = -R_q.T @ t_q
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    R0, t0 = R_q, -R_q @ (C_q + 0.05 * d)
    full = _errors(*_run(R0, t0, q_grey, (R_ref, t_ref, ref_grey, ref_depth))[:2], R_q, t_q)
    out = _run(R0, t0, q_grey, (R_ref, t_ref, half_grey, half_depth), K_ref=K_half)
    half = _errors(out.R, out.t, R_q, t_q)
    assert bool(out.success)
    # As well as the full reference (the bug: 3.6-5.5 cm where the full one reached < 2 cm). Measured
    # over 150 seeds: about 1 in 75 scenes leaves even the full reference at 2-5 cm from this start
    # (a pose ambiguous on these sinusoids), so the absolute bound applies where the full one converged.
    assert half[0] < 2 * full[0] + 0.005, (full, half)
    if full[0] < 0.02:
        assert half[0] < 0.03, (full, half)


def test_a_step_that_raises_the_cost_is_rejected(seed):
    """Started at the truth: no step may be accepted that raises the cost, so the cost does not
    grow and the pose stays near the truth. (The sampled cost's minimum is not exactly at the truth:
    bilinear sampling of the coarse feature levels moves it, on a plane 3 m away along the nearly
    ambiguous translation-parallel-to-the-wall + rotation direction: measured 0.3-14 mm and up to
    0.26 deg over 16 seeds; the bound below leaves twice that.)"""
    rng = np.random.default_rng(seed)
    _, ref, (R_q, t_q, q_grey) = _scene(rng)
    out = _run(R_q, t_q, q_grey, ref)
    assert float(out.cost_after) <= float(out.cost_before) + 1e-7
    pos, rot = _errors(out.R, out.t, R_q, t_q)
    assert pos < 0.03 and rot < 0.5, (pos, rot)


def test_all_invalid_reference_returns_the_input_pose_flagged(seed):
    rng = np.random.default_rng(seed)
    _, (R_ref, t_ref, ref_grey, ref_depth), (R_q, t_q, q_grey) = _scene(rng)
    out = _run(R_q, t_q, q_grey, (R_ref, t_ref, ref_grey, np.zeros_like(ref_depth)))
    assert not bool(out.success)
    assert np.allclose(np.asarray(out.R), R_q, atol=1e-6) and np.allclose(np.asarray(out.t), t_q, atol=1e-6)
    assert not np.isnan(float(out.cost_after))          # nothing to compare: no NaN leaks out
    keep = np.zeros(q_grey.shape, bool)                 # every query pixel dynamic: nothing to compare
    out = _run(R_q, t_q, q_grey, (R_ref, t_ref, ref_grey, ref_depth), keep=keep)
    assert not bool(out.success) and np.allclose(np.asarray(out.t), t_q, atol=1e-6)


@pytest.mark.slow
def test_residual_gradient_matches_finite_differences(seed):
    """d cost / d delta at a perturbed pose, by jax.grad and by central differences (float64). The
    set of compared points is held at the one of the evaluation pose (jax.grad does not see a
    point entering or leaving the image; a central difference across such a step would)."""
    from dinloc_jax.geometry.camera import scale_intrinsics
    from dinloc_jax.localization import refine as rf

    jax.config.update("jax_enable_x64", True)
    try:
        rng = np.random.default_rng(seed)
        _, (R_ref, t_ref, ref_grey, ref_depth), (R_q, t_q, q_grey) = _scene(rng)
        cfg = RefineConfig()
        X, uv_ref, valid = rf.lift(jnp.asarray(ref_depth, jnp.float64), jnp.asarray(K), jnp.asarray(R_ref),
                                   jnp.asarray(t_ref), cfg.grid)
        fq, kq = rf.feature_map(jnp.asarray(q_grey, jnp.float64), jnp.ones(q_grey.shape, bool), 0.5, cfg.sigma)
        fr, _ = rf.feature_map(jnp.asarray(ref_grey, jnp.float64), jnp.ones(ref_grey.shape, bool), 0.5, cfg.sigma)
        K_l = scale_intrinsics(jnp.asarray(K), (W, H), (fq.shape[1], fq.shape[0]))
        f_ref, inside = rf._bilinear(fr, (uv_ref + 0.5) * 0.5 - 0.5)
        w_point = (valid & inside).astype(jnp.float64)

        def terms(delta):
            R, t = rf._retract(jnp.asarray(R_q), jnp.asarray(t_q), delta)
            uv, front = rf._project(R, t, K_l, X)
            f, ins = rf._bilinear(fq, uv)
            r = f - f_ref
            return jnp.log1p(jnp.sum(r * r, 1)), front & ins & (w_point > 0)

        d0 = jnp.asarray(rng.normal(size=6) * np.array([0.01, 0.01, 0.01, 0.03, 0.03, 0.03]))
        compared = terms(d0)[1]

        def cost(delta):
            return jnp.sum(jnp.where(compared, terms(delta)[0], 0.0))

        assert bool(compared.any())
        g = np.asarray(jax.grad(cost)(d0))
        assert np.all(np.isfinite(g))
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            fd = (float(cost(d0 + e)) - float(cost(d0 - e))) / 2e-6
            assert fd == pytest.approx(g[i], rel=2e-3, abs=1e-3 * np.abs(g).max()), i
    finally:
        jax.config.update("jax_enable_x64", False)


def _anchors(rng, R, t, n=60):
    """n world points on the wall in front of (R, t) and their exact projections (px)."""
    uv = np.stack([rng.uniform(20, W - 20, n), rng.uniform(20, H - 20, n)], 1)
    d = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(n)], 1) @ R
    C = -R.T @ t
    X = C + ((WALL_Z - C[2]) / d[:, 2])[:, None] * d
    return uv, X


def _run_anchored(R0, t0, q_grey, ref, uv, X, valid, cfg=RefineConfig()):
    R_ref, t_ref, ref_grey, ref_depth = ref
    f32 = lambda a: jnp.asarray(a, jnp.float32)          # noqa: E731
    f = jax.jit(lambda *a: refine_pose(*a[:10], cfg, *a[10:]))
    return f(f32(R0), f32(t0), f32(K), f32(q_grey), jnp.ones(q_grey.shape, bool), f32(ref_grey), f32(ref_depth),
             f32(K), f32(R_ref), f32(t_ref), f32(uv), f32(X), jnp.asarray(valid))


@pytest.mark.slow
def test_anchors_alone_recover_the_pose(seed):
    """A blank reference (constant grey: no featuremetric signal) and 2D-3D anchors at their exact
    projections: the anchors' reprojection cost alone brings a 10 cm / 2 deg start to the truth."""
    print("seed", seed)
    rng = np.random.default_rng(seed)
    _, (R_ref, t_ref, ref_grey, ref_depth), (R_q, t_q, q_grey) = _scene(rng)
    uv, X = _anchors(rng, R_q, t_q)
    d, ax = rng.normal(size=3), rng.normal(size=3)
    R0 = Rotation.from_rotvec(np.radians(2.0) * ax / np.linalg.norm(ax)).as_matrix() @ R_q
    t0 = -R0 @ (-R_q.T @ t_q + 0.10 * d / np.linalg.norm(d))
    blank = (R_ref, t_ref, np.full_like(ref_grey, 0.5), ref_depth)
    out = _run_anchored(R0, t0, np.full_like(q_grey, 0.5), blank, uv, X, np.ones(len(uv), bool))
    pos, rot = _errors(out.R, out.t, R_q, t_q)
    assert bool(out.success) and pos < 0.005 and rot < 0.1, (pos, rot)


def test_anchors_marked_invalid_change_nothing(seed):
    rng = np.random.default_rng(seed)
    _, ref, (R_q, t_q, q_grey) = _scene(rng)
    uv, X = _anchors(rng, R_q, t_q)
    R0, t0 = R_q, t_q + np.array([0.05, -0.03, 0.02])
    plain = _run(R0, t0, q_grey, ref)
    off = _run_anchored(R0, t0, q_grey, ref, uv + 40.0, X, np.zeros(len(uv), bool))
    assert np.allclose(np.asarray(plain.t), np.asarray(off.t), atol=1e-5)
    assert float(plain.cost_after) == pytest.approx(float(off.cost_after), rel=1e-5)


@pytest.mark.slow
def test_dense_rootsift_features_refine_too(seed):
    """Dense RootSIFT features on analytic walls: from 5 cm, ten scenes, at least 3 end within 2.5 cm
    (a smooth sinusoidal wall is not what RootSIFT is made for: a start that fails locks on at ~11 cm;
    32 of 40 scenes converged over seeds 11, 22, 33 and 2380832694 (4 of 10: it failed the old bound, 5),
    so the count of 10 is ~Binomial(10, 0.75-0.8): at least 5 failed ~1 seed in 50-150, at least 3
    fails ~1 in 2500-13000; a broken feature path converges on none)."""
    rng = np.random.default_rng(seed)
    print("seed", seed)
    ends = []
    for _ in range(10):
        _, ref, (R_q, t_q, q_grey) = _scene(rng)
        d = rng.normal(size=3)
        R0, t0 = R_q, -R_q @ (-R_q.T @ t_q + 0.05 * d / np.linalg.norm(d))
        out = _run(R0, t0, q_grey, ref, cfg=RefineConfig(features="dsift"))
        assert bool(out.success)
        ends.append(_errors(out.R, out.t, R_q, t_q)[0])
    assert np.sum(np.array(ends) < 0.025) >= 3, np.round(ends, 3)
    with pytest.raises(ValueError, match="features"):
        _run(R0, t0, q_grey, ref, cfg=RefineConfig(features="sift"))
