"""Roll search (`localization.roll_search`): the turn of a camera about its optical axis as an
image homography against a float64 projection of random points, the warp moving a pixel where the
homography says, the turns tried, and the Localizer finding a turned photo's pose on `tiny`."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.localization.roll_search import (
    roll_angles,
    roll_homography,
    roll_image,
    roll_rotation,
    unroll_pose,
)


def _project(K, R, t, X):
    x = X @ R.T + t
    return (x[:, :2] / x[:, 2:]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def test_a_turned_camera_sees_the_homography_of_the_photo(seed):
    rng = np.random.default_rng(seed)
    K = np.array([[rng.uniform(400, 700), 0, rng.uniform(300, 340)], [0, rng.uniform(400, 700), rng.uniform(220, 260)],
                  [0, 0, 1.0]])
    R, t = Rotation.random(random_state=rng).as_matrix(), rng.uniform(-1, 1, 3)
    X = (R.T @ (np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(2, 6, 50)] - t).T).T      # in front of the camera
    degrees = rng.uniform(-170, 170)
    Rz = roll_rotation(degrees)
    u = _project(K, R, t, X)
    u_turned = _project(K, Rz @ R, Rz @ t, X)
    h = np.c_[u, np.ones(len(u))] @ roll_homography(K, degrees).T
    assert np.allclose(h[:, :2] / h[:, 2:], u_turned, atol=1e-8)
    R_back, t_back = unroll_pose(Rz @ R, Rz @ t, degrees)
    assert np.allclose(R_back, R, atol=1e-12) and np.allclose(t_back, t, atol=1e-12)
    assert np.isclose(np.degrees(np.arctan2(Rz[1, 0], Rz[0, 0])), degrees)


def test_the_warp_moves_a_pixel_where_the_homography_says(seed):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    image = np.zeros((480, 640), np.uint8)
    u = rng.uniform([250, 180], [390, 300])
    image[int(u[1]) - 1:int(u[1]) + 2, int(u[0]) - 1:int(u[0]) + 2] = 255
    degrees = rng.uniform(-60, 60)
    turned = roll_image(image, K, degrees, nearest=True)
    centre = np.array([int(u[0]), int(u[1]), 1.0]) @ roll_homography(K, degrees).T
    found = np.argwhere(turned == 255).mean(0)[::-1]
    assert np.linalg.norm(found - centre[:2] / centre[2]) < 1.0, (found, centre)
    assert roll_image(image, K, 0.0) is image
    assert (roll_image(image, K, 90.0)[:60] == 0).all()          # the photo does not reach there: zero


def test_the_turns_tried():
    assert roll_angles(0.0, 1) == [0.0]
    assert roll_angles(30.0, 2) == [0.0, 30.0, -30.0, 60.0, -60.0]
    for bad in ((-5.0, 1), (30.0, 0), (90.0, 2), (float("nan"), 1)):
        with pytest.raises(ValueError, match="roll_search"):
            roll_angles(*bad)


@pytest.mark.slow
def test_the_localizer_finds_a_turned_photo(tiny_map, tiny_dataset):
    """A `tiny` query turned by 35 deg: with roll search it is localized under the turn that undoes
    it, within (0.25 m, 10 deg) of the photo's truth, its best attempt with at least the upright
    attempt's inliers."""
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset, load_map
    from dinloc_jax.geometry.pose import Pose

    map_, ds = load_map(tiny_map), load_dataset(tiny_dataset)
    split, i = "query_static", 0
    name = ds[split].names[i]
    rgb = ds.read_rgb(split, name)
    plain = Localizer(map_, LocalizeConfig(variant="inloc"))
    K = plain.K
    turned = roll_image(rgb, K, 35.0)
    truth = Pose(*[np.asarray(a) for a in (roll_rotation(35.0) @ ds[split].R[i], roll_rotation(35.0) @ ds[split].t[i])])

    def error(pose):
        cos = (np.trace(np.asarray(pose.R).T @ truth.R) - 1) / 2
        return np.linalg.norm(pose.center - truth.center), np.degrees(np.arccos(np.clip(cos, -1, 1)))

    out = Localizer(map_, LocalizeConfig(variant="inloc", roll_search=35.0)).localize(turned)
    assert out.localized and out.roll_deg == -35.0, (out.roll_deg, out.reason)
    pos, rot = error(out.pose)
    assert pos < 0.25 and rot < 10, (pos, rot)
    base = plain.localize(turned)                  # the upright attempt alone: never more inliers
    assert max(out.inliers) >= max(base.inliers, default=0)
    upright = Localizer(map_, LocalizeConfig(variant="inloc", roll_search=35.0)).localize(rgb)
    assert upright.localized and max(upright.inliers) >= max(plain.localize(rgb).inliers)
