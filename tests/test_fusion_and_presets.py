"""Pose fusion (dinloc_jax.localization.pose_fusion): the weighted chordal mean against scipy's
quaternion mean (an independent method that agrees for nearby rotations), agreement radii, edge
cases; the localize presets."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dinloc_jax.localization.pose_fusion import fuse_agreeing, rotation_mean


def _noisy(rng, R0, C0, n, deg, m):
    R = Rotation.from_rotvec(np.radians(deg) * rng.normal(size=(n, 3))).as_matrix() @ R0
    C = C0 + m * rng.normal(size=(n, 3))
    return R, -np.einsum("nij,nj->ni", R, C), C


def test_mean_of_agreeing_candidates(seed):
    rng = np.random.default_rng(seed)
    R0, C0 = Rotation.random(random_state=seed % 2**32).as_matrix(), rng.normal(size=3)
    R, t, C = _noisy(rng, R0, C0, 8, 0.3, 0.005)
    far_R, far_t, _ = _noisy(rng, R0, C0 + np.array([0.5, 0, 0]), 3, 0.3, 0.005)     # another place: left out
    w = rng.uniform(50, 500, 11)
    Rf, tf, n = fuse_agreeing(np.concatenate([R, far_R]), np.concatenate([t, far_t]), w, 0, 0.05, 2.0)
    assert n == 8
    ref_R = Rotation.from_matrix(R).mean(weights=w[:8]).as_matrix()
    angle = np.degrees(np.arccos(np.clip((np.trace(Rf @ ref_R.T) - 1) / 2, -1, 1)))
    assert angle < 1e-3, angle
    assert np.allclose(-Rf.T @ tf, (C * w[:8, None]).sum(0) / w[:8].sum(), atol=1e-9)


def test_alone_or_weightless_returns_the_selected(seed):
    rng = np.random.default_rng(seed)
    R, t, _ = _noisy(rng, np.eye(3), np.zeros(3), 3, 10.0, 1.0)         # nobody within the radii
    Rf, tf, n = fuse_agreeing(R, t, np.ones(3), 1, 0.01, 0.1)
    assert n == 1 and np.array_equal(Rf, R[1]) and np.array_equal(tf, t[1])
    R2, t2, _ = _noisy(rng, np.eye(3), np.zeros(3), 3, 0.01, 0.001)
    Rf, tf, n = fuse_agreeing(R2, t2, np.zeros(3), 0, 0.05, 2.0)        # no weight at all
    assert n == 1 and np.array_equal(tf, t2[0])
    t2[2] = np.nan                                                      # a failed candidate never joins
    _, tf, n = fuse_agreeing(R2, t2, np.ones(3), 0, 0.05, 2.0)
    assert n == 2 and np.isfinite(tf).all()


def test_rotation_mean_is_a_rotation(seed):
    R = Rotation.random(5, random_state=seed % 2**32).as_matrix()
    M = rotation_mean(R, np.ones(5))
    assert np.allclose(M @ M.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(M), 1.0)


def test_presets_fill_defaults_and_flags_win():
    """`--preset real`: its settings where no flag was given, the flag's value where one was (also a
    flag that gives LocalizeConfig's default back); the command line resolves the same way."""
    import pytest

    from dinloc_jax.cli import build_parser, localize_config
    from dinloc_jax.localization.config import PRESETS, LocalizeConfig, apply_preset

    cfg = LocalizeConfig.from_preset("real")
    assert (cfg.refine, cfg.refine_features, cfg.selection_tolerance, cfg.retrieval, cfg.refit) == (
        True, "dsift", 0.01, "global", False)
    given = {"refine_features": "intensity", "selection_tolerance": 0.002, "candidates": 5}
    merged = apply_preset(given, "real")
    assert merged == {"refine": True, "refine_features": "intensity", "selection_tolerance": 0.002, "candidates": 5,
                      "retrieval": "global", "refit": False}
    assert apply_preset({"retrieval": "learned"}, "real")["retrieval"] == "learned"      # a flag wins
    assert apply_preset({"refit": True}, "real")["refit"] is True                         # ... also the default

    def resolved(*flags):
        return localize_config(build_parser().parse_args(["localize", "M", "D", "--split", "q", "--out", "r.txt",
                                                          "--segmenter", "none", *flags]))

    assert resolved() == LocalizeConfig(segmenter="none")
    assert resolved("--preset", "real") == LocalizeConfig.from_preset("real", segmenter="none")
    assert resolved("--preset", "real", "--refit").refit and not resolved("--preset", "real").refit
    assert resolved("--preset", "real", "--no-refine", "--k", "5") == LocalizeConfig.from_preset(
        "real", segmenter="none", refine=False, retrieval_k=5)
    assert set(PRESETS) == {"real"}
    with pytest.raises(ValueError, match="preset 'nope'"):
        apply_preset({}, "nope")
