"""The colour focal length from matches and known relative poses (dinloc_jax.data.self_calibration):
synthetic scenes with a random true focal length, pixel noise and outliers; the shared 7-Scenes frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.data.self_calibration import focal_from_matches, sampson_errors

SEVEN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sevenscenes_redkitchen_sample"


def _pair(rng, f, n=300, noise=0.5, outliers=0.2):
    X = np.c_[rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(1.0, 3.0, n)]      # points in camera a
    R = Rotation.from_rotvec(np.radians(rng.uniform(3, 8)) * _unit(rng)).as_matrix()
    t = 0.15 * _unit(rng)
    Xb = X @ R.T + t

    def project(P):
        return np.c_[f * P[:, 0] / P[:, 2] + 320.0, f * P[:, 1] / P[:, 2] + 240.0]

    pa, pb = project(X) + rng.normal(0, noise, (n, 2)), project(Xb) + rng.normal(0, noise, (n, 2))
    bad = rng.random(n) < outliers
    pb[bad] = rng.uniform([0, 0], [640, 480], (int(bad.sum()), 2))
    return pa, pb, R, t


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def test_true_focal_length_recovered(seed):
    rng = np.random.default_rng(seed)
    f_true = rng.uniform(480, 600)
    pairs = [_pair(rng, f_true) for _ in range(12)]
    f, cost = focal_from_matches(pairs, 320.0, 240.0)
    assert abs(f - f_true) < 2.0, (f, f_true)
    assert cost < 1.0
    pa, pb, R, t = _pair(rng, f_true, noise=0.0, outliers=0.0)
    assert np.median(sampson_errors(pa, pb, R, t, f_true, 320.0, 240.0)) < 1e-6     # exact data: zero error


def test_too_few_matches_is_an_error():
    with pytest.raises(ValueError, match="8 matches"):
        focal_from_matches([(np.zeros((5, 2)), np.zeros((5, 2)), np.eye(3), np.ones(3))], 320.0, 240.0)


@pytest.mark.shared_data
def test_sevenscenes_colour_focal_is_not_the_depth_cameras():
    """On the shared redkitchen frames (the first 25, as the tuning split): well below the depth
    camera's 585, near the 525 quoted for the colour camera."""
    from dinloc_jax.data.sevenscenes import _estimate_colour_focal, sevenscenes_camera, sevenscenes_frames

    f = _estimate_colour_focal(sevenscenes_frames(SEVEN)[:25], sevenscenes_camera(SEVEN))
    print("estimated colour focal length", f)
    assert 500 < f < 560, f
