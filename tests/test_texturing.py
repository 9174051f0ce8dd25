"""Projective texturing against an analytic scene: a floor plane z = 0 with a colour that is a
known smooth function of the world point, seen by a render camera and by database cameras at
random poses (NumPy ray-plane intersection in float64). Edge cases: an occluder in front of the
database view, a render without geometry, no database view."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.localization.stages import nearest_views
from dinloc_jax.rendering.texturing import project_colours

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
W, H = 160, 120


def _colour(X: np.ndarray) -> np.ndarray:
    """(..., 3) in [0, 255]: smooth in world x, y (m)."""
    x, y = X[..., 0], X[..., 1]
    return np.stack([128 + 90 * np.sin(3.0 * x), 128 + 90 * np.cos(2.5 * y), 128 + 60 * np.sin(2.0 * (x + y))], -1)


def _looking_down(C: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at C looking at the floor (optical axis near -z)."""
    tilt = Rotation.from_rotvec(np.radians(rng.uniform(-15, 15, 3)))
    R_cw = tilt.as_matrix() @ np.diag([1.0, -1.0, -1.0])          # camera z -> world -z
    R = R_cw.T
    return R, -R @ C


def _view(R, t):
    """Colour (H, W, 3) and z-depth (H, W) of the floor seen by (R, t) (0 where the ray misses it)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R
    C = -R.T @ t
    s = -C[2] / d[..., 2]
    hit = s > 0
    X = C + np.where(hit, s, 0)[..., None] * d
    return np.where(hit[..., None], _colour(X), 0.0), np.where(hit, s, 0.0), X


def _args(render, db):
    (rgb, depth, R, t), (imgs, deps, R_db, t_db) = render, db
    f = lambda a: jnp.asarray(np.asarray(a), jnp.float32)        # noqa: E731
    return (f(rgb), f(depth), f(K), f(R), f(t), f(imgs), f(deps), f(K), f(R_db), f(t_db))


def _scene(seed):
    rng = np.random.default_rng(seed)
    R, t = _looking_down(np.array([0.0, 0.0, 2.0]) + rng.uniform(-0.2, 0.2, 3), rng)
    _, depth, X = _view(R, t)
    db = [_looking_down(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(1.5, 2.5)]), rng)
          for _ in range(3)]
    views = [_view(R_i, t_i) for R_i, t_i in db]
    return (R, t, depth, X), db, views


@pytest.mark.slow
def test_projected_colours_match_the_analytic_texture(seed):
    print("seed", seed)
    (R, t, depth, X), db, views = _scene(seed)
    grey_render = np.full((H, W, 3), 7.0)                         # the mesh's colour, to be replaced
    out, seen = project_colours(*_args((grey_render, depth, R, t),
                                       (np.stack([v[0] for v in views]), np.stack([v[1] for v in views]),
                                        np.stack([r for r, _ in db]), np.stack([s for _, s in db]))))
    out, seen = np.asarray(out, np.float64), np.asarray(seen)
    # which render pixels some database camera sees (float64 projection; the floor occludes nothing)
    expected = np.zeros(seen.shape, bool)
    for R_i, t_i in db:
        xc = X @ R_i.T + t_i
        z = xc[..., 2]
        uv = xc[..., :2] / np.where(z > 1e-3, z, 1.0)[..., None] * np.diag(K)[:2] + K[:2, 2]
        expected |= (z > 1e-3) & np.all((uv >= 0) & (uv <= np.array([W - 1, H - 1])), -1)
    expected &= depth > 0
    assert seen.mean() > 0.05 and np.mean(seen != expected) < 0.01, (seen.mean(), np.mean(seen != expected))
    err = np.abs(out[seen] - _colour(X)[seen])
    assert np.median(err) < 1.0 and np.percentile(err, 99) < 6.0, (np.median(err), np.percentile(err, 99))
    assert np.all(out[~seen] == 7.0)


def test_an_occluder_in_front_of_the_database_view_is_not_taken(seed):
    """A database depth 0.5 m nearer than the floor over half its image (something stands in
    front): the floor points behind it take no colour from that view."""
    print("seed", seed)
    rng = np.random.default_rng(seed)
    (R, t, depth, X), _, _ = _scene(seed)
    C_db = -R.T @ t + np.append(rng.uniform(-0.2, 0.2, 2), 0.0)     # beside the render camera, same axes
    db = [(R, -R @ C_db)]
    img, dep, _ = _view(*db[0])
    dep = dep.copy()
    dep[:, : W // 2] = np.where(dep[:, : W // 2] > 0, dep[:, : W // 2] - 0.5, 0)
    img = img.copy()
    img[:, : W // 2] = 255.0                                      # the occluder's colour
    args = _args((np.zeros((H, W, 3)), depth, R, t), (img[None], dep[None], db[0][0][None], db[0][1][None]))
    out, seen = (np.asarray(a) for a in project_colours(*args))
    xc = X @ db[0][0].T + db[0][1]
    u = K[0, 0] * xc[..., 0] / xc[..., 2] + K[0, 2]
    v = K[1, 1] * xc[..., 1] / xc[..., 2] + K[1, 2]
    in_view = (u >= 1) & (v >= 1) & (v <= H - 2) & (depth > 0)
    behind = in_view & (u < W // 2 - 2)
    assert behind.sum() > 100 and not seen[behind].any()
    assert seen[in_view & (u > W // 2 + 2) & (u < W - 2)].mean() > 0.99
    assert not np.any(out[seen] >= 254.0)


def test_no_geometry_and_no_views():
    (R, t, depth, X), db, views = _scene(0)
    rgb = np.full((H, W, 3), 3.0)
    args = _args((rgb, np.zeros((H, W)), R, t), (views[0][0][None], views[0][1][None], db[0][0][None],
                                                  db[0][1][None]))
    out, seen = project_colours(*args)
    assert not np.asarray(seen).any() and np.all(np.asarray(out) == 3.0)
    with pytest.raises(ValueError, match="images must be"):
        project_colours(*_args((rgb, depth, R, t), (np.zeros((0, H, W, 3)), np.zeros((0, H, W)), np.zeros((0, 3, 3)),
                                                    np.zeros((0, 3)))))


def test_nearest_views_rank_position_then_direction(seed):
    """Cutouts of two panoramas: the one at the pose's centre first, by angle from its direction."""
    rng = np.random.default_rng(seed)
    print("seed", seed)
    yaws = np.arange(0, 360, 30)
    Rs = np.stack([Rotation.from_euler("y", a, degrees=True).as_matrix() for a in yaws] * 2)
    C = np.concatenate([np.zeros((12, 3)), np.tile([[3.0, 0, 0]], (12, 1))])
    ts = -np.einsum("nij,nj->ni", Rs, C)
    yaw = rng.uniform(0, 360)
    R_q = Rotation.from_euler("y", yaw, degrees=True).as_matrix()
    idx = nearest_views(Rs, ts, R_q, -R_q @ np.array([0.05, 0, 0]), 3)
    assert np.all(idx < 12)
    gap = np.abs((yaws[idx] - yaw + 180) % 360 - 180)
    assert np.all(np.diff(gap) >= 0) and gap[0] <= 15
