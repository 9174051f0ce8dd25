"""TUM RGB-D and 7-Scenes conversion on the shared real frames: poses, depth units, undistortion,
split rules, and bad input naming the file."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from dinloc_jax.data.convert import ConvertError, convert_tum, tum_camera, undistort_maps
from dinloc_jax.data.dataset import load
from dinloc_jax.data.sevenscenes import convert_7scenes

from conftest import SHARED

pytestmark = pytest.mark.shared_data

TUM = SHARED / "data" / "tum_fr1_desk"
SEVEN = SHARED / "data" / "sevenscenes_redkitchen_sample"


@pytest.fixture(scope="module")
def tum(tmp_path_factory):
    out = tmp_path_factory.mktemp("tum") / "fr1"
    # depth kept at its own time here, so that it can be compared pixel for pixel (re-timing: below)
    summary = convert_tum(TUM, out, camera="fr1", split_every=4, frames=12, register_depth_time=False,
                          progress=False)
    return out, summary


def test_tum_layout_poses_and_depth(tum):
    out, summary = tum
    ds = load(out)                                        # the library's reader accepts it (no instance masks)
    assert summary["db"] == 9 and summary["query"] == 3 and len(ds["query"]) == 3
    first = TUM.joinpath("associations.txt").read_text().split("\n")[1].split()
    assert ds["query"].names[0] == first[0]               # every 4th frame from the first
    # camera-to-world ground truth -> world-to-camera: the centre is the file's translation
    gt = [line.split() for line in TUM.joinpath("groundtruth.txt").read_text().splitlines() if line[0] != "#"]
    t_gt = min(gt, key=lambda r: abs(float(r[0]) - float(first[0])))
    assert np.allclose(ds["query"].centers[0], [float(x) for x in t_gt[1:4]], atol=1e-6)
    R = ds["query"].R[0]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
    # depth: 5000 units a metre -> millimetres, holes stay 0 (on the undistorted grid)
    raw = cv2.imread(str(TUM / first[3]), cv2.IMREAD_UNCHANGED)
    mm = cv2.imread(str(out / "query" / "depth" / f"{first[0]}.png"), cv2.IMREAD_UNCHANGED)
    cam = tum_camera("fr1")
    mx, my = undistort_maps(cam)
    ref = cv2.remap(np.round(raw / 5.0).astype(np.uint16), mx, my, cv2.INTER_NEAREST)
    assert np.array_equal(mm, ref)
    assert (mm == 0).mean() > 0.01 and np.median(mm[mm > 0]) > 300      # real holes, metres of depth
    assert summary["distortion_removed"] == list(cam.distortion)


def test_undistortion_reprojects_a_known_point(seed):
    """A 3D point projected through the fr1 lens model (cv2.projectPoints) lands, after our
    undistortion of an image with a dot there, where the pinhole model puts it."""
    rng = np.random.default_rng(seed)
    cam = tum_camera("fr1")
    z = rng.uniform(1.5, 3.0)          # towards a corner, where the lens moves points by pixels
    X = np.array([[rng.choice([-1, 1]) * rng.uniform(0.25, 0.45) * z, rng.choice([-1, 1]) * rng.uniform(0.2, 0.32) * z,
                   z]])
    distorted, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
    u, v = distorted[0, 0]
    img = np.zeros((cam.height, cam.width), np.float32)
    yy, xx = np.mgrid[0:cam.height, 0:cam.width]
    img += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5 ** 2))       # a blob at the distorted pixel
    und = cv2.remap(img, *undistort_maps(cam), cv2.INTER_LINEAR)
    w = und / und.sum()
    found = np.array([(w * xx).sum(), (w * yy).sum()])
    pinhole = (cam.K @ X[0])[:2] / X[0, 2]
    assert np.linalg.norm(found - pinhole) < 0.3, (found, pinhole)
    assert np.linalg.norm(np.array([u, v]) - pinhole) > 2.0            # the lens did move it


def test_tum_query_blocks_and_list(tmp_path):
    s = convert_tum(TUM, tmp_path / "b", query_blocks=1.0, frames=20, progress=False)
    ds = load(tmp_path / "b")
    t0 = min(float(n) for n in ds["db"].names + ds["query"].names)
    assert all(int((float(n) - t0) // 1.0) % 2 == 1 for n in ds["query"].names)
    assert all(int((float(n) - t0) // 1.0) % 2 == 0 for n in ds["db"].names)
    assert s["db"] + s["query"] == 20
    names = ds["db"].names[:2]
    (tmp_path / "q.txt").write_text("\n".join(f"{n} rgb/{n}.png" for n in names) + "\n")
    convert_tum(TUM, tmp_path / "l", queries=tmp_path / "q.txt", frames=20, progress=False)
    assert load(tmp_path / "l")["query"].names == names


def test_sevenscenes(tmp_path):
    s = convert_7scenes(SEVEN, tmp_path / "7s", query_blocks=10, registration="none", progress=False)
    ds = load(tmp_path / "7s")
    assert s["query"] == 20 and s["db"] == 30
    assert ds["query"].names[0] == "frame-000160"           # frames 160-169 are the second block
    M = np.loadtxt(SEVEN / "frame-000160.pose.txt")
    assert np.allclose(ds["query"].centers[0], M[:3, 3], atol=1e-6)
    assert np.allclose(ds["query"].R[0].T, M[:3, :3], atol=1e-3)
    raw = cv2.imread(str(SEVEN / "frame-000160.depth.png"), cv2.IMREAD_UNCHANGED)
    mm = cv2.imread(str(tmp_path / "7s" / "query" / "depth" / "frame-000160.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(mm, np.where(raw == 65535, 0, raw))
    intr = ds.intrinsics
    assert (intr.fx, intr.cx, intr.cy) == (585.0, 320.0, 240.0)


@pytest.mark.parametrize("registration", ["focal", "kinect", "kinect-poses"])
def test_sevenscenes_depth_registered_to_the_colour_camera(tmp_path, seed, registration):
    """The colour camera has f 525, and each measured depth pixel lands where the two focal lengths
    (and for "kinect" the Kinect's depth-to-colour transform) put it (float64 check on random
    pixels), its value the depth in the colour camera."""
    from dinloc_jax.data.depth_registration import KINECT_DEPTH_TO_COLOUR

    convert_7scenes(SEVEN, tmp_path / "7s", query_blocks=10, frames=20, registration=registration, progress=False)
    ds = load(tmp_path / "7s")
    assert (ds.intrinsics.fx, ds.intrinsics.fy, ds.intrinsics.cx) == (525.0, 525.0, 320.0)
    raw = cv2.imread(str(SEVEN / "frame-000160.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
    reg = cv2.imread(str(tmp_path / "7s" / "query" / "depth" / "frame-000160.png"), cv2.IMREAD_UNCHANGED)
    R, t = KINECT_DEPTH_TO_COLOUR if registration.startswith("kinect") else (np.eye(3), np.zeros(3))
    rng = np.random.default_rng(seed)
    v, u = np.nonzero((raw > 0) & (raw < 65535))
    pick = rng.choice(len(u), 200, replace=False)
    z = raw[v[pick], u[pick]] / 1000.0
    x = np.stack([(u[pick] - 320.0) / 585.0 * z, (v[pick] - 240.0) / 585.0 * z, z], 1) @ R.T + t
    pu, pv = 525.0 * x[:, 0] / x[:, 2] + 320.0, 525.0 * x[:, 1] / x[:, 2] + 240.0
    inside = (pu >= 0) & (pu < 639) & (pv >= 0) & (pv < 479)
    found = 0
    for px, py, zz in zip(pu[inside], pv[inside], x[inside, 2]):
        window = reg[int(py):int(py) + 2, int(px):int(px) + 2].astype(np.float64)
        # the nearest surface wins each pixel: the value is this point's depth or a nearer one
        assert window.min() <= np.round(zz * 1000) + 1, (px, py, zz, window)
        # ... and for most points its own surface: several source pixels land on one target pixel (f 585 -> 525)
        # and the nearest of them wins, a few mm nearer on a slanted surface
        found += np.any(np.abs(window - zz * 1000) <= max(1.0, 0.02 * zz * 1000))
    assert found >= 0.9 * inside.sum(), (found, inside.sum())


def test_sevenscenes_poses_moved_to_the_colour_camera(tmp_path, seed):
    """With "kinect-poses" every pose is the colour camera's: a random point given in the depth
    camera's frame lands, through the dataset's world-to-camera pose, where the extrinsics put it in
    the colour camera (float64 reference from the pose files); without it the poses are the files'."""
    from dinloc_jax.data.depth_registration import KINECT_DEPTH_TO_COLOUR

    R, t = KINECT_DEPTH_TO_COLOUR
    convert_7scenes(SEVEN, tmp_path / "kp", query_blocks=10, frames=20, registration="kinect-poses", progress=False)
    convert_7scenes(SEVEN, tmp_path / "k", query_blocks=10, frames=20, registration="kinect", progress=False)
    moved, kept = load(tmp_path / "kp"), load(tmp_path / "k")
    rng = np.random.default_rng(seed)
    print("seed", seed)
    for split in ("db", "query"):
        for i, name in enumerate(moved[split].names):
            M = np.loadtxt(SEVEN / f"{name}.pose.txt")               # depth camera -> world
            U, _, Vt = np.linalg.svd(M[:3, :3])                      # as read: re-orthonormalised
            x_d = rng.uniform([-1, -1, 0.5], [1, 1, 4])
            x_w = U @ Vt @ x_d + M[:3, 3]
            x_c = moved[split].R[i] @ x_w + moved[split].t[i]       # the dataset's world -> camera
            np.testing.assert_allclose(x_c, R @ x_d + t, atol=1e-5)
            np.testing.assert_allclose(kept[split].R[i] @ x_w + kept[split].t[i], x_d, atol=1e-5)


def _copy(src, dst, n=None):
    shutil.copytree(src, dst)
    return dst


def test_bad_input_names_the_file(tmp_path):
    with pytest.raises(ConvertError, match="does not exist"):
        convert_tum(tmp_path / "nope", tmp_path / "o")
    bad = _copy(TUM, tmp_path / "tum")
    (bad / "associations.txt").unlink()
    with pytest.raises(ConvertError, match="associations.txt"):
        convert_tum(bad, tmp_path / "o")
    bad = _copy(TUM, tmp_path / "tum2")
    lines = (bad / "groundtruth.txt").read_text().splitlines()
    (bad / "groundtruth.txt").write_text("\n".join(lines[:1] + lines[3:]) + "\n")   # frames 1-2 lose their pose
    with pytest.raises(ConvertError, match="groundtruth.txt: no pose within"):
        convert_tum(bad, tmp_path / "o")
    bad = _copy(TUM, tmp_path / "tum3")
    first = (bad / "associations.txt").read_text().split("\n")[1].split()
    (bad / first[1]).write_bytes(b"not a png")
    with pytest.raises(ConvertError, match=first[1].split("/")[-1] + ": not a readable image"):
        convert_tum(bad, tmp_path / "o", frames=3, split_every=2)
    seven = _copy(SEVEN, tmp_path / "7s")
    (seven / "frame-000155.pose.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ConvertError, match="frame-000155.pose.txt: expected a 4x4"):
        convert_7scenes(seven, tmp_path / "o7")
    (seven / "frame-000155.pose.txt").write_text("a b c d\n" * 4)
    with pytest.raises(ConvertError, match="frame-000155.pose.txt: not a 4x4 matrix"):
        convert_7scenes(seven, tmp_path / "o7")
    seven2 = _copy(SEVEN, tmp_path / "7s2")
    (seven2 / "frame-000151.depth.png").unlink()
    with pytest.raises(ConvertError, match="missing image .*frame-000151.depth.png"):
        convert_7scenes(seven2, tmp_path / "o8")
    with pytest.raises(ConvertError, match="exactly one"):
        convert_7scenes(SEVEN, tmp_path / "o9", split_every=2, query_blocks=5)
    out = tmp_path / "full"
    convert_7scenes(SEVEN, out, frames=12, progress=False)
    with pytest.raises(ConvertError, match="not empty"):
        convert_7scenes(SEVEN, out, frames=12, progress=False)
    with pytest.raises(ConvertError, match="--registration 'icp'"):
        convert_7scenes(SEVEN, tmp_path / "o10", registration="icp")
    with pytest.raises(ConvertError, match="--colour-focal"):
        convert_7scenes(SEVEN, tmp_path / "o10", colour_focal=float("nan"))
    with pytest.raises(ConvertError, match="--start 50: the source has 50 frames"):
        convert_7scenes(SEVEN, tmp_path / "o10", start=50)
    part = convert_7scenes(SEVEN, tmp_path / "o11", start=40, query_blocks=5, progress=False)
    assert part["db"] + part["query"] == 10 and load(tmp_path / "o11")["db"].names[0] == "frame-000190"


def test_cli_convert(tmp_path, capsys):
    from dinloc_jax.cli import main

    assert main(["convert", "7scenes", str(SEVEN), "--out", str(tmp_path / "c"), "--frames", "20"]) == 0
    assert "database" in capsys.readouterr().out
    assert main(["convert", "tum", str(tmp_path / "missing"), "--out", str(tmp_path / "d")]) == 2
    assert "missing" in capsys.readouterr().err


def test_reprojected_depth_of_a_plane_and_a_box(seed):
    """A box at z1 in front of a plane at z2 seen by a camera with focal f_d, re-projected into one
    with focal f_c moved by (tx, 0, tz): the box's edge lands at f_c (u_d - c) / f_d + f_c tx / z1 + c
    (analytic), its depth is z1 + tz, the nearer surface wins where they overlap, holes stay holes."""
    from dinloc_jax.data.depth_registration import reproject_depth

    rng = np.random.default_rng(seed)
    f_d, f_c, tx, tz = 585.0, rng.uniform(500, 560), rng.uniform(-0.04, 0.04), rng.uniform(-0.01, 0.01)
    z1, z2 = rng.uniform(0.8, 1.2), rng.uniform(2.0, 3.0)
    K_d = np.array([[f_d, 0, 320.0], [0, f_d, 240.0], [0, 0, 1]])
    K_c = np.array([[f_c, 0, 320.0], [0, f_c, 240.0], [0, 0, 1]])
    depth = np.full((480, 640), int(z2 * 1000), np.uint16)
    depth[200:280, 300:400] = int(z1 * 1000)
    depth[:, :20] = 0
    out = reproject_depth(depth, K_d, K_c, np.eye(3), np.array([tx, 0.0, tz]))
    row = out[240].astype(np.float64)
    box = np.nonzero(np.abs(row - round(z1 * 1000 + tz * 1000)) <= 1)[0]
    left = f_c * ((300 - 320.0) / f_d * z1 + tx) / (z1 + tz) + 320.0
    right = f_c * ((399 - 320.0) / f_d * z1 + tx) / (z1 + tz) + 320.0
    assert abs(box.min() - left) <= 1.5 and abs(box.max() - right) <= 1.5, (box.min(), left, box.max(), right)
    assert (row[int(left) + 2:int(right) - 1] < z2 * 1000 - 100).all()        # the box hides the plane
    hole = f_c * ((19 - 320.0) / f_d * z2 + tx) / (z2 + tz) + 320.0
    assert (out[240, :max(int(hole) - 2, 0)] == 0).all()                       # the hole is no measurement
    same = reproject_depth(depth, K_d, K_d, np.eye(3), np.zeros(3))
    off_edges = np.ones(depth.shape, bool)
    off_edges[:, :22] = off_edges[199:282, 299:402] = False     # the 2 x 2 splat widens a near edge by a pixel
    assert np.array_equal(same[off_edges], depth[off_edges])


def test_depth_moved_to_the_colour_time(seed):
    """A fronto-parallel plane at 2 m: an unchanged pose leaves the depth as it is; a sideways move of
    the camera by dx shifts it by fx dx / z pixels, depth unchanged."""
    from dinloc_jax.data.depth_registration import register_depth_in_time

    rng = np.random.default_rng(seed)
    cam = tum_camera("fr3")
    depth = np.full((cam.height, cam.width), 2000, np.uint16)
    depth[:, :40] = 0                                          # a hole stays a hole
    R = np.eye(3)
    same = register_depth_in_time(depth, cam.K, (R, np.zeros(3)), (R, np.zeros(3)))
    assert np.array_equal(same[:, 41:], depth[:, 41:]) and (same[:, :40] == 0).all()
    dx = rng.uniform(0.02, 0.05)
    moved = register_depth_in_time(depth, cam.K, (R, np.zeros(3)), (R, np.array([dx, 0.0, 0.0])))
    shift = cam.fx * dx / 2.0                                  # px to the left in the new camera
    cols = np.nonzero(moved[240] > 0)[0]
    assert abs(cols.min() - (40 - shift)) <= 1.5, (cols.min(), 40 - shift)
    assert set(np.unique(moved[moved > 0])) == {2000}


def test_dense_ground_truth_is_interpolated_at_the_rgb_time(tmp_path, seed):
    """With samples on both sides of each rgb frame within max_time_diff (a 100 Hz ground truth),
    the pose is the trajectory's at the rgb timestamp (a constant-rate turn about a fixed axis and a
    straight move, which slerp and linear interpolation follow exactly), not the nearest sample's,
    up to 5 ms (0.3 deg here) away; a subsampled ground truth (one sample a frame, 0.16 s apart,
    as the shared one) keeps the nearest sample."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    src = _copy(TUM, tmp_path / "tum")
    times = np.array([float(line.split()[0]) for line in (src / "associations.txt").read_text().splitlines()
                      if line.strip() and not line.startswith("#")])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    omega, v = np.radians(60.0), rng.uniform(-0.5, 0.5, 3)           # rad/s, m/s
    R0, C0, t0 = Rotation.random(random_state=rng), rng.uniform(-2.0, 2.0, 3), times[0]

    def pose(t):
        return Rotation.from_rotvec(omega * (t - t0) * axis) * R0, C0 + v * (t - t0)

    def write(samples):
        lines = [f"{t:.6f} " + " ".join(f"{x:.12f}" for x in [*C, *R.as_quat()]) for t in samples
                 for R, C in [pose(t)]]
        (src / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")

    write(np.arange(times.min() - 0.05, times.max() + 0.05, 0.01) + rng.uniform(0.0, 0.01))
    convert_tum(src, tmp_path / "o", frames=8, split_every=2, register_depth_time=False, progress=False)
    ds = load(tmp_path / "o")
    for split in ("db", "query"):
        for name, R_wc, C in zip(ds[split].names, ds[split].R, ds[split].centers):
            R, C_true = pose(float(name))
            # 1e-6: timestamps near 1.3e9 s carry ~2e-7 s in float64; the nearest sample would be ~5e-3 off
            assert np.allclose(R_wc.T, R.as_matrix(), atol=1e-6) and np.allclose(C, C_true, atol=1e-6), name
    offsets = rng.uniform(-0.005, 0.005, len(times))                   # one sample a frame, off by <= 5 ms
    assert np.diff(times).min() > 0.05
    write(times + offsets)
    convert_tum(src, tmp_path / "s", frames=8, split_every=2, register_depth_time=False, progress=False)
    ds = load(tmp_path / "s")
    for split in ("db", "query"):
        for name, R_wc in zip(ds[split].names, ds[split].R):
            k = int(np.argmin(np.abs(times - float(name))))
            assert np.allclose(R_wc.T, pose(times[k] + offsets[k])[0].as_matrix(), atol=1e-6), name
