"""The Microsoft 7-Scenes converter (the dataset format of README, 'Dataset format'):

`convert_7scenes(src, out, ...)`: the Microsoft 7-Scenes layout (`frame-XXXXXX.color.png|jpg`,
  `frame-XXXXXX.depth.png` in mm with 0 or 65535 = none, `frame-XXXXXX.pose.txt` 4x4
  camera-to-world). Its depth is not registered to the colour image: the depth camera has f = 585
  (or what `camera-intrinsics.txt`, tsdf-fusion's layout, says), the colour camera f = 525 (the
  value hloc, DSAC* and the pseudo-ground-truth study use), both centred at (320, 240), and they
  sit 2.6 cm apart. `registration="focal"` (default) re-projects each depth image into the colour
  camera with the two focal lengths, `"kinect"` also with the Kinect's depth-to-colour extrinsics,
  `"kinect-poses"` as "kinect" and with every pose moved to the colour camera (`colour_camera_pose`),
  `"none"` keeps the depth as recorded with f = 585 for both (this library's behaviour before 0.6).
  The default was chosen on a tuning split (docs/results/real-data.md). Except with "kinect-poses"
  the pose files stay the benchmark's poses, as it is evaluated. The benchmark's poses are the depth
  camera's (KinectFusion tracks it): with the colour image's depth registered by the extrinsics but
  the depth camera's pose, each map image's points are off by the extrinsics turned by that image's
  pose, an error that grows with the query's motion from the map image (about 1 cm and 0.3 deg at
  30 deg); "kinect-poses" removes it and measures the colour camera's pose (its rotation error is
  the depth camera's, its centre error within 0.1 cm of it for rotation errors under 2 deg).

Splits, the writer and errors as `dinloc_jax.data.convert` (`ConvertError` naming the file).
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from dinloc_jax.data.convert import Camera, ConvertError, Frame, _read_image, _window, _write, assign_splits
from dinloc_jax.data.depth_registration import KINECT_DEPTH_TO_COLOUR, reproject_depth

SEVENSCENES_K = (585.0, 585.0, 320.0, 240.0)      # the depth camera
SEVENSCENES_COLOUR_F = 525.0                      # the colour camera's focal length (px)
SEVENSCENES_REGISTRATIONS = ("focal", "kinect", "kinect-poses", "none")
SEVENSCENES_DEFAULT_BLOCK = 10     # frames


_FRAME = re.compile(r"^(frame-(\d+))\.pose\.txt$")


def sevenscenes_frames(src: Path) -> list[Frame]:
    """Frames of a 7-Scenes sequence folder, ordered by frame number."""
    if not src.is_dir():
        raise ConvertError(f"source folder {src} does not exist")
    found = sorted((int(m.group(2)), m.group(1)) for p in src.iterdir() if (m := _FRAME.match(p.name)))
    if not found:
        raise ConvertError(f"{src}: no frame-XXXXXX.pose.txt files (not a 7-Scenes sequence folder)")
    posed = {name for _, name in found}
    unposed = sorted(p for p in src.glob("frame-*.color.*") if p.name.split(".")[0] not in posed)
    if unposed:
        raise ConvertError(f"{unposed[0]}: no {unposed[0].name.split('.')[0]}.pose.txt beside it "
                           f"({len(unposed)} frame(s) without a pose); restore it or remove the frame")
    frames = []
    for number, name in found:
        pose_path = src / f"{name}.pose.txt"
        try:
            M = np.array([[float(x) for x in line.split()] for line in pose_path.read_text(errors="replace").splitlines()
                          if line.strip()])
        except ValueError:
            raise ConvertError(f"{pose_path}: not a 4x4 matrix of numbers") from None
        if M.shape != (4, 4):
            raise ConvertError(f"{pose_path}: expected a 4x4 camera-to-world matrix, found shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ConvertError(f"{pose_path}: non-finite entries (NaN or inf)")
        R = M[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise ConvertError(f"{pose_path}: the 3x3 block is not a rotation")
        U, _, Vt = np.linalg.svd(R)          # re-orthonormalise (7-Scenes poses carry ~1e-4 drift)
        R = U @ Vt
        colour = next((src / f"{name}.color.{ext}" for ext in ("png", "jpg") if (src / f"{name}.color.{ext}").exists()),
                      src / f"{name}.color.png")
        frames.append(Frame(name, colour, src / f"{name}.depth.png", R, M[:3, 3], float(number)))
    return frames


def colour_camera_pose(R_cw: np.ndarray, C: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The colour camera's camera-to-world (R_cw (3, 3), C (3,) m) from the depth camera's, where
    x_colour = R x_depth + t: x_world = R_cw R^T x_colour + C - R_cw R^T t."""
    Rc = R_cw @ R.T
    return Rc, C - Rc @ t


def _with_reference_poses(frames: list[Frame], path: Path, sequence: str | None) -> tuple[list[Frame], float]:
    """`frames` with the poses of `path` (`read_reference_poses`), and the file's colour focal length (px;
    the median over these frames, NaN when the file gives none). ConvertError naming the first frame
    the file lacks."""
    from dinloc_jax.data.pose_files import read_reference_poses

    table = read_reference_poses(path, sequence)
    missing = [f.name for f in frames if f.name not in table]
    if missing:
        raise ConvertError(f"--poses {path}: no pose for {missing[0]} ({len(missing)} of {len(frames)} frames"
                           + (f" in sequence {sequence!r}" if sequence else "") + ")")
    focal = np.array([table[f.name].f for f in frames])
    moved = [replace(f, R_cw=table[f.name].R_cw, C=table[f.name].C) for f in frames]
    return moved, float(np.median(focal)) if np.all(np.isfinite(focal)) else float("nan")


def sevenscenes_camera(src: Path) -> Camera:
    """The depth camera of a 7-Scenes folder: `camera-intrinsics.txt` if there is one, else SEVENSCENES_K."""
    path = src / "camera-intrinsics.txt"
    fx, fy, cx, cy = SEVENSCENES_K
    if path.exists():
        try:
            K = np.array([[float(x) for x in line.split()] for line in path.read_text(errors="replace").splitlines() if line.strip()])
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        except (ValueError, IndexError):
            raise ConvertError(f"{path}: expected a 3x3 matrix") from None
    return Camera(640, 480, fx, fy, cx, cy)


def _estimate_colour_focal(frames: list[Frame], depth_cam: Camera) -> float:
    """The colour focal length (px) that the database frames' SIFT matches and poses agree with best."""
    import cv2

    from dinloc_jax.data.self_calibration import colour_focal_from_frames

    grays = [_read_image(f.rgb, cv2.IMREAD_GRAYSCALE, np.uint8) for f in frames]
    try:
        f, _, _ = colour_focal_from_frames(grays, [(f.R_cw, f.C) for f in frames], depth_cam.cx, depth_cam.cy)
    except ValueError as e:
        raise ConvertError(f"--colour-focal auto: {e} (give the focal length in pixels)") from None
    return round(f, 1)


def convert_7scenes(src: str | Path, out: str | Path, *, split_every: int | None = None,
                    query_blocks: int | None = None, queries: str | Path | None = None, frames: int | None = None,
                    start: int = 0,
                    registration: str = "focal", colour_focal: float | str | None = None,
                    poses: str | Path | None = None, poses_sequence: str | None = None,
                    force: bool = False, progress: bool = True) -> dict:
    """7-Scenes sequence folder -> dataset folder (module docstring); `start`, `frames`: N frames from
    the `start`-th (0-based, default all);
    `registration`: one of SEVENSCENES_REGISTRATIONS; `colour_focal`: the colour camera's focal
    length in pixels (registration "kinect" / "focal"), or "auto": estimated from the database
    frames' matches and poses (`self_calibration.colour_focal_from_frames`; the queries' poses are
    never read for it); None: the pose file's f where it gives one, else SEVENSCENES_COLOUR_F;
    `poses`: reference poses of the colour camera replacing the pose files' (`pose_files.read_reference_poses`,
    e.g. the SfM pseudo ground truth, lines of folder `poses_sequence`), registration "focal" or
    "kinect". Returns the summary."""
    src, out = Path(src), Path(out)
    if registration not in SEVENSCENES_REGISTRATIONS:
        raise ConvertError(f"--registration {registration!r}: choose one of {', '.join(SEVENSCENES_REGISTRATIONS)}")
    if poses is not None and registration == "kinect-poses":
        raise ConvertError("--poses: the file's poses are the colour camera's already; use --registration kinect "
                           "(depth moved into the colour camera by the extrinsics) or focal")
    if colour_focal is not None and colour_focal != "auto" and not (isinstance(colour_focal, (int, float)) and np.isfinite(colour_focal)
                                       and colour_focal > 0):
        raise ConvertError(f"--colour-focal {colour_focal}: must be a positive number of pixels or 'auto'")
    frames = _window(sevenscenes_frames(src), start, frames)
    if poses is not None:
        frames, file_focal = _with_reference_poses(frames, Path(poses), poses_sequence)
        colour_focal = file_focal if colour_focal is None and np.isfinite(file_focal) else colour_focal
    colour_focal = SEVENSCENES_COLOUR_F if colour_focal is None else colour_focal
    if split_every is None and query_blocks is None and queries is None:
        query_blocks = SEVENSCENES_DEFAULT_BLOCK
    splits = assign_splits(frames, split_every=split_every, query_blocks=query_blocks,
                           queries=Path(queries) if queries else None)
    depth_cam = sevenscenes_camera(src)
    cam, register = depth_cam, None
    if registration != "none":
        R, t = KINECT_DEPTH_TO_COLOUR if registration.startswith("kinect") else (np.eye(3), np.zeros(3))
        if registration == "kinect-poses":
            moved = [colour_camera_pose(f.R_cw, f.C, R, t) for f in frames]
            frames = [replace(f, R_cw=Rc, C=Cc) for f, (Rc, Cc) in zip(frames, moved)]
        if colour_focal == "auto":
            colour_focal = _estimate_colour_focal([f for f, s in zip(frames, splits) if s == "db"], depth_cam)
        cam = Camera(depth_cam.width, depth_cam.height, colour_focal, colour_focal, depth_cam.cx, depth_cam.cy)

        def register(depth, f):
            return reproject_depth(depth, depth_cam.K, cam.K, R, t)
    rule = {"split_every": split_every, "query_blocks_frames": query_blocks,
            "queries": str(queries) if queries else None, "registration": registration,
            "colour_focal": cam.fx, "poses": str(Path(poses).resolve()) if poses is not None else None,
            "poses_sequence": poses_sequence}
    return _write(frames, splits, cam, out, lambda raw: np.where(raw == 65535, 0, raw).astype(np.uint16),
                  {"format": "7scenes", "path": str(src.resolve()), **rule}, force, progress, register=register)
