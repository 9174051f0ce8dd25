"""The conventions module: pose type and pose lines (against SciPy and a float64 rotation), the
intrinsics of resized images (against the pixel grid they describe)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.geometry.pose import (
    Pose,
    PoseFileError,
    format_pose_line,
    parse_pose_line,
    read_pose_file,
    write_pose_file,
)


def test_pose_line_round_trip_and_sign(seed, tmp_path):
    rng = np.random.default_rng(seed)
    poses = {}
    for i in range(50):
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        t = rng.uniform(-10, 10, 3)
        line = format_pose_line(f"q{i}", R, t)
        name, p = parse_pose_line(line)
        assert name == f"q{i}" and float(line.split()[1]) >= 0
        np.testing.assert_allclose(p.R, R, atol=1e-8)
        np.testing.assert_allclose(p.t, t, atol=1e-8)
        np.testing.assert_allclose(p.center, -R.T @ t, atol=1e-7)
        poses[name] = Pose(R, t)
    write_pose_file(tmp_path / "p.txt", poses)
    back = read_pose_file(tmp_path / "p.txt")
    assert list(back) == list(poses)
    assert (tmp_path / "p.txt").read_text().splitlines()[3] == format_pose_line("q3", poses["q3"].R, poses["q3"].t)


@pytest.mark.parametrize("text, message", [
    ("a 1 0 0 0 1 2\n", "got 7 fields"),
    ("a 1 0 0 0 1 2 x\n", "non-numeric"),
    ("a 2 0 0 0 1 2 3\n", "unit quaternion"),
    ("a 1 0 0 0 1 2 nan\n", "finite"),
    ("a 1 0 0 0 1 2 3\na 1 0 0 0 1 2 3\n", "duplicate"),
])
def test_malformed_pose_files_name_file_and_line(tmp_path, text, message):
    p = tmp_path / "poses.txt"
    p.write_text(text)
    with pytest.raises(PoseFileError, match=message) as e:
        read_pose_file(p)
    assert str(p) in str(e.value)
    with pytest.raises(PoseFileError, match="missing"):
        read_pose_file(tmp_path / "nope.txt")


@pytest.mark.parametrize("old, new", [((672, 378), (224, 126)), ((320, 180), (107, 60)), ((640, 480), (1280, 960))])
def test_scale_intrinsics_maps_pixel_centres(old, new):
    """A point at the centre of old pixel (0, 0)'s area corner (-0.5, -0.5) and at the far corner
    (W - 0.5, H - 0.5) must land on the new image's corners: the half-pixel rule."""
    K = np.array([[500.0, 0, (old[0] - 1) / 2 + 3.0], [0, 510.0, (old[1] - 1) / 2 - 2.0], [0, 0, 1]])
    Ks = scale_intrinsics(K, old, new)
    ray = np.linalg.inv(K) @ np.array([[-0.5, old[0] - 0.5], [-0.5, old[1] - 0.5], [1, 1]])
    corners = (Ks @ ray)[:2].T
    np.testing.assert_allclose(corners, [[-0.5, -0.5], [new[0] - 0.5, new[1] - 0.5]], atol=1e-9)
    np.testing.assert_allclose(scale_intrinsics(Ks, new, old), K, atol=1e-9)
    # the JAX path (traced, float32) gives the same matrix
    import jax
    import jax.numpy as jnp

    Kj = jax.jit(lambda k: scale_intrinsics(k, old, new))(jnp.asarray(K, jnp.float32))
    assert Kj.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(Kj), Ks, rtol=1e-6, atol=1e-4)
