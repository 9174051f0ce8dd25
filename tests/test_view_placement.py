"""Virtual camera placement (`geometry.view_placement`) against analytic layouts and random world frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.geometry.view_placement import (
    VirtualCameraError,
    grid_positions,
    placement_problem,
    station_share,
    tilt_degrees,
    up_direction,
    virtual_cameras,
)


def _station(centre: np.ndarray, world: np.ndarray, pitches=(-30.0, 0.0, 30.0), yaws=range(0, 360, 30)):
    """World-to-camera (R, t) of a sweep at `centre` (world coordinates; `world` maps the z-up frame
    to the world): OpenCV axes, level camera looks along +x of the z-up frame at yaw 0."""
    base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])   # z-up world -> camera at yaw 0
    out = []
    for p in pitches:
        for y in yaws:
            turn = Rotation.from_euler("ZY", [y, -p], degrees=True).as_matrix()   # yaw about up, then pitch
            R = base @ turn.T @ world.T
            out.append((R, -R @ centre))
    return out


def _database(centres: np.ndarray, world: np.ndarray):
    poses = [p for c in centres for p in _station(world @ c, world)]
    return np.stack([R for R, _ in poses]), np.stack([t for _, t in poses])


def test_up_direction_and_tilt_in_a_random_world_frame(seed):
    rng = np.random.default_rng(seed)
    world = Rotation.random(random_state=rng).as_matrix()
    R, t = _database(np.c_[rng.uniform(0, 5, (4, 2)), np.full(4, 1.5)], world)
    np.testing.assert_allclose(up_direction(R), world[:, 2], atol=1e-12)
    tilts = tilt_degrees(R, world[:, 2])
    np.testing.assert_allclose(np.sort(np.unique(np.round(tilts, 9))), [-30.0, 0.0, 30.0], atol=1e-9)


def test_grid_keeps_points_between_stations_at_their_height():
    centres = np.array([[0.0, 0.0, 1.5], [4.0, 0.0, 1.6]])
    up = np.array([0.0, 0.0, 1.0])
    g = grid_positions(centres, up, spacing=1.0, max_from_db=2.0)
    flat = g[:, :2]
    d = np.linalg.norm(flat[:, None] - centres[None, :, :2], axis=2).min(1)
    assert len(g) > 0 and np.all(d >= 0.5) and np.all(d <= 2.0 + 1e-12)
    # every point lies on the segment's line (the bounding box is the segment) at its nearest station's height
    np.testing.assert_allclose(flat[:, 1], 0.0, atol=1e-12)
    nearest = np.argmin(np.linalg.norm(flat[:, None] - centres[None, :, :2], axis=2), 1)
    np.testing.assert_allclose(g[:, 2], centres[nearest, 2])
    np.testing.assert_allclose(np.sort(flat[:, 0]), [1.0, 2.0, 3.0], atol=1e-9)


def test_virtual_cameras_copy_the_level_rotations_of_the_nearest_station(seed):
    rng = np.random.default_rng(seed)
    world = Rotation.random(random_state=rng).as_matrix()
    centres = np.array([[0.0, 0.0, 1.5], [3.0, 0.0, 1.5], [0.0, 3.0, 1.5], [3.0, 3.0, 1.5]])
    R_db, t_db = _database(centres, world)
    R, t, point = virtual_cameras(R_db, t_db, spacing=0.75, max_from_db=2.0, max_tilt_deg=15.0)
    assert len(R) > 0 and len(R) == 12 * len(np.unique(point))
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(tilt_degrees(R, world[:, 2]), 0.0, atol=1e-9)
    C = -np.einsum("nji,nj->ni", R, t)
    flat = C @ world                                        # back in the z-up frame
    np.testing.assert_allclose(flat[:, 2], 1.5, atol=1e-9)
    d = np.linalg.norm(flat[:, None, :2] - centres[None, :, :2], axis=2)
    assert np.all(d.min(1) >= 0.375 - 1e-9)
    for p in np.unique(point):                              # one camera per yaw, all at one centre
        at = point == p
        assert np.allclose(C[at], C[at][0]) and len(np.unique(np.round(R[at][:, 2], 6), axis=0)) == 12


@pytest.mark.parametrize("step, kept", [(60.0, 6), (90.0, 4), (45.0, 6), (30.0, 12), (120.0, 3)])
def test_yaw_step_thins_headings_evenly(seed, step, kept):
    rng = np.random.default_rng(seed)
    world = Rotation.random(random_state=rng).as_matrix()
    centres = np.array([[0.0, 0.0, 1.5], [3.0, 0.0, 1.5]])
    R_db, t_db = _database(centres, world)
    R, _, point = virtual_cameras(R_db, t_db, spacing=0.75, max_tilt_deg=15.0, yaw_step_deg=step)
    assert len(R) == kept * len(np.unique(point)) > 0
    for p in np.unique(point):
        axes = R[point == p][:, 2, :] @ world                  # optical axes in the z-up frame
        yaw = np.sort(np.mod(np.degrees(np.arctan2(axes[:, 1], axes[:, 0])), 360.0))
        gaps = np.diff(np.r_[yaw, yaw[0] + 360.0])
        assert gaps.min() >= step - 0.5 - 1e-9                 # no two headings nearer than the step
        assert gaps.max() <= max(step, 30.0) + 30.0 + 1e-9     # and no side left uncovered


def test_virtual_cameras_edge_cases():
    with pytest.raises(VirtualCameraError, match="no up direction"):
        virtual_cameras(Rotation.random(200, random_state=1).as_matrix(), np.zeros((200, 3)))
    with pytest.raises(VirtualCameraError, match="spacing"):
        grid_positions(np.zeros((2, 3)), np.array([0.0, 0, 1]), 0.0, 1.0)
    with pytest.raises(VirtualCameraError, match=r"\(N, 3, 3\)"):
        virtual_cameras(np.zeros((2, 3, 3)), np.zeros((3, 3)))
    R_db, t_db = _database(np.array([[0.0, 0.0, 1.5]]), np.eye(3))    # one station: nothing in between
    R, t, point = virtual_cameras(R_db, t_db, spacing=0.8)
    assert R.shape == (0, 3, 3) and t.shape == (0, 3) and point.shape == (0,)
    R, t, point = virtual_cameras(R_db, t_db, spacing=0.8, max_tilt_deg=-1.0)   # no rotation qualifies
    assert len(R) == 0


def test_station_share_tells_stations_from_a_hand_held_path(seed):
    rng = np.random.default_rng(seed)
    world = Rotation.random(random_state=rng).as_matrix()
    R_db, t_db = _database(np.c_[rng.uniform(0, 6, (5, 2)), np.full(5, 1.5)], world)
    assert station_share(R_db, t_db) == 1.0 and placement_problem(R_db, t_db) is None
    # a hand-held path: 3 cm a frame, slowly turning, level-ish: places shared, no sweep of headings
    n = 200
    centres = np.c_[np.cumsum(np.full(n, 0.03)), np.zeros(n), np.full(n, 1.5)] @ world.T
    R = np.stack([Rotation.from_euler("ZY", [0.5 * i, 5.0], degrees=True).as_matrix() for i in range(n)])
    base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    R = np.einsum("ij,njk,kl->nil", base, R.transpose(0, 2, 1), world.T)
    t = -np.einsum("nij,nj->ni", R, centres)
    assert station_share(R, t) == 0.0
    assert "station" in placement_problem(R, t)
    # the same path standing still (every frame at one place, turning less than 90 deg): no station either
    assert station_share(R[:100], -np.einsum("nij,j->ni", R[:100], centres[0])) == 0.0
    assert station_share(np.zeros((0, 3, 3)), np.zeros((0, 3))) == 0.0
    assert "up direction" in placement_problem(Rotation.random(100, random_state=seed).as_matrix(), np.zeros((100, 3)))
