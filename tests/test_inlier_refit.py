"""The inlier re-fit (`geometry.inlier_refit.refit_on_inliers`, `dinloc localize --refit`) against a
float64 scipy least-squares reference on the same inliers, and its edge cases: too few inliers, all
outliers, points behind the camera, invalid rows holding NaN, never fewer inliers."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from dinloc_jax.geometry.inlier_refit import REFIT_MIN_INLIERS, refit_on_inliers

K = np.array([[520.0, 0.0, 320.0], [0.0, 515.0, 240.0], [0.0, 0.0, 1.0]])
THRESHOLD_PX = 8.0


def _project(R, t, X):
    xc = X @ R.T + t
    return (xc[:, :2] / xc[:, 2:3]) * np.diag(K)[:2] + K[:2, 2], xc[:, 2]


def _scene(rng, n_in=300, n_out=120, noise_px=0.7):
    """World points seen by a random camera: n_in matches with pixel noise, n_out at least 40 px
    off their point's projection. Returns R, t, X (N, 3), uv (N, 2), inlier (N,) bool."""
    R = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    t = rng.normal(size=3)
    n = n_in + n_out
    pix = rng.uniform([20, 20], [620, 460], size=(n, 2))
    depth = rng.uniform(1.5, 6.0, n)
    xc = np.concatenate([(pix - K[:2, 2]) / np.diag(K)[:2], np.ones((n, 1))], axis=1) * depth[:, None]
    X = (xc - t) @ R                                        # world points: R^T (x_cam - t)
    uv, _ = _project(R, t, X)
    uv = uv + noise_px * rng.normal(size=uv.shape)
    away = rng.normal(size=(n_out, 2))
    uv[n_in:] += (40 + 200 * rng.uniform(size=(n_out, 1))) * away / np.linalg.norm(away, axis=1, keepdims=True)
    return R, t, X, uv, np.arange(n) < n_in


def _perturbed(rng, R, t, deg, metres):
    dR = Rotation.from_rotvec(np.radians(deg) * _unit(rng)).as_matrix()
    C = -R.T @ t + metres * _unit(rng)
    R2 = dR @ R
    return R2, -R2 @ C


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _reference_fit(R0, t0, X, uv):
    """float64 least squares of the pixel reprojection error over the rotation vector and t."""
    def residual(p):
        R = Rotation.from_rotvec(p[:3]).as_matrix() @ R0
        return (_project(R, p[3:], X)[0] - uv).ravel()

    sol = least_squares(residual, np.concatenate([np.zeros(3), t0]), method="lm", xtol=1e-14, ftol=1e-14)
    return Rotation.from_rotvec(sol.x[:3]).as_matrix() @ R0, sol.x[3:]


def _refit(R, t, X, uv, valid, **kw):
    res = refit_on_inliers(jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32), jnp.asarray(K, jnp.float32),
                           jnp.asarray(X, jnp.float32), jnp.asarray(uv, jnp.float32), jnp.asarray(valid),
                           THRESHOLD_PX, **kw)
    return (np.asarray(res.R, np.float64), np.asarray(res.t, np.float64), int(res.inliers_before), int(res.inliers),
            int(res.rounds_kept))


def _angle_deg(Ra, Rb):
    """Degrees between two (nearly orthonormal) rotations; by the axis-angle of Ra Rb^T (arccos of
    the trace loses the small angles of a float32 rotation)."""
    return np.degrees(Rotation.from_matrix(Ra @ Rb.T).magnitude())


def _explained(R, t, X, uv):
    p, z = _project(R, t, X)
    return (z > 0) & (np.linalg.norm(p - uv, axis=1) < THRESHOLD_PX)


def test_refit_reaches_the_float64_least_squares_optimum_of_its_inliers(seed):
    rng = np.random.default_rng(seed)
    R, t, X, uv, inlier = _scene(rng)
    R0, t0 = _perturbed(rng, R, t, 0.3, 0.015)
    Rr, tr, n0, n, kept = _refit(R0, t0, X, uv, np.ones(len(X), bool))
    explained = _explained(Rr, tr, X, uv)
    assert np.array_equal(explained, inlier), "the re-fit's inliers are the scene's inliers"
    assert n == inlier.sum() and n >= n0 and kept >= 1
    Rref, tref = _reference_fit(R0, t0, X[explained], uv[explained])
    start_gap = np.linalg.norm(R0.T @ t0 - Rref.T @ tref)
    assert start_gap > 5e-3                                       # the start is far from the optimum ...
    assert _angle_deg(Rr, Rref) < 5e-3, _angle_deg(Rr, Rref)      # ... the re-fit reaches it
    assert np.linalg.norm(Rr.T @ tr - Rref.T @ tref) < 5e-4


def test_invalid_rows_and_points_behind_the_camera_do_not_count(seed):
    rng = np.random.default_rng(seed)
    R, t, X, uv, _ = _scene(rng, n_in=200, n_out=50)
    R0, t0 = _perturbed(rng, R, t, 0.2, 0.01)
    C = -R.T @ t
    behind = C - (X[:100] - C)               # mirrored through the centre: the same pixels, behind the camera
    X_all = np.concatenate([X, behind, np.full((30, 3), np.nan)])
    uv_all = np.concatenate([uv, uv[:100], np.full((30, 2), np.nan)])
    valid = np.concatenate([np.ones(len(X) + 100, bool), np.zeros(30, bool)])
    with_extra = _refit(R0, t0, X_all, uv_all, valid)
    alone = _refit(R0, t0, X, uv, np.ones(len(X), bool))
    assert with_extra[2:4] == alone[2:4]
    assert np.allclose(with_extra[0], alone[0], atol=1e-6) and np.allclose(with_extra[1], alone[1], atol=1e-6)
    nan_valid = np.concatenate([np.ones(len(X), bool), np.zeros(100, bool), np.ones(30, bool)])
    res = _refit(R0, t0, X_all, uv_all, nan_valid)            # NaN rows marked valid are still left out
    assert np.isfinite(res[0]).all() and np.isfinite(res[1]).all() and res[3] == alone[3]


@pytest.mark.parametrize("n_in", [0, REFIT_MIN_INLIERS - 1])
def test_too_few_inliers_or_all_outliers_leave_the_pose_alone(seed, n_in):
    rng = np.random.default_rng(seed)
    R, t, X, uv, _ = _scene(rng, n_in=n_in, n_out=80)
    R0, t0 = _perturbed(rng, R, t, 0.1, 0.005)
    Rr, tr, n0, n, kept = _refit(R0, t0, X, uv, np.ones(len(X), bool))
    assert n0 == n == _explained(R0, t0, X, uv).sum() <= n_in and kept == 0
    assert np.allclose(Rr, R0, atol=1e-6) and np.allclose(tr, t0, atol=1e-6)


def test_a_round_is_kept_only_when_no_fewer_matches_agree(seed):
    """From starts far enough off that Gauss-Newton may lock onto a few matches, the re-fit never
    ends with fewer inliers than it started with."""
    rng = np.random.default_rng(seed)
    R, t, X, uv, _ = _scene(rng, noise_px=2.5)
    for _ in range(5):
        R0, t0 = _perturbed(rng, R, t, 1.5, 0.08)
        _, _, n0, n, kept = _refit(R0, t0, X, uv, np.ones(len(X), bool), rounds=2, steps=2)
        assert n >= n0 and 0 <= kept <= 2


def test_the_localizer_refits_its_selection_on_all_k_images_matches(tiny_map, tiny_dataset):
    """The default (`refit` on) against `refit=False`: the same candidates and selection, a pose that
    explains no fewer of the k images' pooled matches (off: the selected candidate's own pose); the
    CLI flags set the field; bad settings are refused."""
    from dinloc_jax import LocalizeConfig, Localizer, load_map
    from dinloc_jax.data.dataset import load
    from dinloc_jax.localization.config import LocalizeConfig as Config

    map_, ds = load_map(tiny_map), load(tiny_dataset)
    split = "query_static"
    rgb = ds.read_rgb(split, ds[split].names[0])
    assert LocalizeConfig().refit
    loc = Localizer(map_, LocalizeConfig(variant="inloc", refit=False))
    plain = loc.localize(rgb)
    refit = Localizer(map_, LocalizeConfig(variant="inloc")).localize(rgb)
    assert plain.localized and refit.localized and "refit" in refit.timings and "refit" not in plain.timings
    chosen = plain.candidates[plain.selected].pose
    assert np.array_equal(chosen.R, plain.pose.R) and np.array_equal(chosen.t, plain.pose.t)
    assert refit.selected == plain.selected and refit.num_inliers == plain.num_inliers
    assert [c.inliers for c in refit.candidates] == [c.inliers for c in plain.candidates]
    c = refit.correspondences
    X, uv, valid = c.X.reshape(-1, 3), c.uv.reshape(-1, 2).astype(np.float64), c.valid.reshape(-1)
    Kmap = np.asarray(loc.K, np.float64)

    def explained(pose):
        xc = np.nan_to_num(X.astype(np.float64)) @ np.asarray(pose.R).T + np.asarray(pose.t)
        z = np.where(xc[:, 2] > 1e-9, xc[:, 2], 1.0)
        p = xc[:, :2] / z[:, None] * np.diag(Kmap)[:2] + Kmap[:2, 2]
        return int((valid & (xc[:, 2] > 1e-9) & (np.linalg.norm(p - uv, axis=1) < 8.0)).sum())

    assert explained(refit.pose) >= explained(plain.pose) - 2       # float32 kernel vs float64 count here
    with pytest.raises(ValueError, match="refit_rounds"):
        Config(refit_rounds=0)
    from dinloc_jax.cli import build_parser, localize_config

    for flags, want in (([], True), (["--no-refit"], False), (["--refit", "--refit-rounds", "2"], True)):
        cfg = localize_config(build_parser().parse_args(["localize", "M", "D", "--split", "q", "--out", "r.txt",
                                                         "--segmenter", "none", *flags]))
        assert cfg.refit is want and cfg.refit_rounds == (2 if flags[1:] else 3), flags


def test_a_pose_the_refinement_accepted_is_not_refitted(seed):
    """`final_selection` with `refit` on: a selected candidate whose featuremetric refinement was
    accepted (the refinement trace) keeps its pose bit for bit; one whose refinement was rejected,
    or any with `refit_refined`, is re-fitted (it then explains more of the pooled matches)."""
    from types import SimpleNamespace

    from dinloc_jax.localization.candidate_extensions import final_selection, refined_accepted
    from dinloc_jax.localization.config import LocalizeConfig
    from dinloc_jax.localization.stage_types import Correspondences, Selection

    rng = np.random.default_rng(seed)
    R, t, X, uv, _ = _scene(rng)
    R0, t0 = _perturbed(rng, R, t, 0.3, 0.02)
    corr = Correspondences(uv.reshape(2, -1, 2).astype(np.float32), X.reshape(2, -1, 3).astype(np.float32),
                           np.ones((2, len(X) // 2), bool), np.full(2, len(X) // 2))
    best = Selection(1, R0, t0, 100)
    ticks = []

    def run(trace, **cfg):
        loc = SimpleNamespace(config=LocalizeConfig(variant="inloc", **cfg), K=K.astype(np.float32))
        return final_selection(loc, best, None, np.arange(3), np.zeros(3), corr, ticks.append, trace)

    accepted = [{"candidate": 0, "accepted": False}, {"candidate": 1, "accepted": True}]
    rejected = [{"candidate": 1, "accepted": False}]
    assert refined_accepted(accepted, 1) and not refined_accepted(accepted, 0) and not refined_accepted(rejected, 1)
    kept = run(accepted)
    assert np.array_equal(kept.R, R0) and np.array_equal(kept.t, t0) and ticks == []
    before = _explained(R0, t0, X, uv).sum()
    for trace, cfg in ((rejected, {}), ([], {}), (accepted, {"refit_refined": True})):
        out = run(trace, **cfg)
        assert out.index == 1 and out.num_inliers == 100
        assert not np.array_equal(out.t, t0) and _explained(out.R, out.t, X, uv).sum() >= before, (trace, cfg)
    assert ticks == ["refit"] * 3
    assert np.array_equal(run(accepted, refit=False).t, t0)
    from dinloc_jax.cli import build_parser, localize_config

    for flags, want in (([], False), (["--refit-refined"], True)):
        args = ["localize", "M", "D", "--split", "q", "--out", "r.txt", "--refine", *flags]
        assert localize_config(build_parser().parse_args(args)).refit_refined is want, flags
