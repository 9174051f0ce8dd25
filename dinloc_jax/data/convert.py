"""Converters from real RGB-D datasets to the library's dataset format (README, 'Dataset format').

- `convert_tum(src, out, ...)`: a TUM RGB-D folder (`rgb/`, `depth/`, `associations.txt`,
  `groundtruth.txt`); ground truth interpolated at each rgb frame's timestamp where samples on both
  sides lie within `max_time_diff` s, else the nearest sample (within `max_time_diff` s); depth
  16-bit with factor 5000 -> millimetres; images and depth undistorted once here (fr1 / fr2 have
  radial-tangential distortion) onto the pinhole intrinsics written to `intrinsics.json` (depth by
  nearest-neighbour remapping, so no value is invented at an edge).
- `convert_7scenes` (Microsoft 7-Scenes): `dinloc_jax.data.sevenscenes`, on the writer here.

Both write the splits `db` and `query` (`split_every` N: every N-th frame, counting from the
first, is a query; `query_blocks`: alternate blocks (seconds for TUM, frames for 7-Scenes), even
blocks `db`, odd blocks `query`, the default with 2 s / 10 frames; `queries`: the listed
frames), poses world-to-camera, no instance masks (real data has no ground-truth masks: build
the map with `--segmenter none`, or a real segmenter), an empty `classes.json` and a
`summary.json` saying how the split was made.
Bad input raises `ConvertError` naming the file.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import Intrinsics
from dinloc_jax.data.depth_registration import pose_interpolator, register_depth_in_time
from dinloc_jax.geometry.pose import Pose, write_pose_file
from dinloc_jax.locks import run_lock

# TUM RGB-D colour cameras: fx, fy, cx, cy and the radial-tangential distortion d0..d4
# (k1, k2, p1, p2, k3), from the benchmark's documentation.
TUM_CAMERAS = {
    "fr1": (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": (535.4, 539.2, 320.1, 247.6, (0.0, 0.0, 0.0, 0.0, 0.0)),
}
TUM_DEPTH_FACTOR = 5000.0          # raw units per metre
TUM_DEFAULT_BLOCK_S = 2.0          # default split: alternate 2-second blocks (queries seconds away from the map)


class ConvertError(ValueError):
    """The source folder cannot be converted (the message names the file)."""


@dataclass(frozen=True)
class Camera(Intrinsics):
    """The source camera: the pinhole intrinsics written to `intrinsics.json` and the lens
    distortion (k1, k2, p1, p2, k3) removed at conversion."""
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)


def tum_camera(name_or_numbers: str | list[float], width: int = 640, height: int = 480) -> Camera:
    """`fr1` | `fr2` | `fr3`, or [fx, fy, cx, cy] with up to five distortion coefficients."""
    if isinstance(name_or_numbers, str):
        if name_or_numbers not in TUM_CAMERAS:
            raise ConvertError(f"--camera {name_or_numbers!r}: choose one of {', '.join(TUM_CAMERAS)} or give numbers")
        fx, fy, cx, cy, d = TUM_CAMERAS[name_or_numbers]
        return Camera(width, height, fx, fy, cx, cy, d)
    v = [float(x) for x in name_or_numbers]
    if not 4 <= len(v) <= 9:
        raise ConvertError("--intrinsics: fx fy cx cy [d0 .. d4]")
    return Camera(width, height, *v[:4], tuple(v[4:] + [0.0] * (9 - len(v))))


# ------------------------------------------------------------------------------------ readers
def _read_image(path: Path, flags: int, dtype) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise ConvertError(f"missing image {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)      # no silent conversion of a 16-bit colour image
    if img is None:
        raise ConvertError(f"{path}: not a readable image (corrupt or not an image)")
    if img.dtype != dtype:
        raise ConvertError(f"{path}: expected {np.dtype(dtype).name} pixels, found {img.dtype}")
    if flags == cv2.IMREAD_COLOR and img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif flags == cv2.IMREAD_COLOR and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def _numeric_lines(path: Path, columns: int, what: str) -> list[list[str]]:
    if not path.is_file():
        raise ConvertError(f"missing file {path} ({what})")
    rows = []
    for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < columns:
            raise ConvertError(f"{path}:{i}: expected {columns} columns ({what}), found {len(parts)}")
        rows.append(parts)
    if not rows:
        raise ConvertError(f"{path}: no entries ({what})")
    return rows


def _quat_to_R(qx, qy, qz, qw) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-6:
        raise ValueError("zero quaternion")
    w, x, y, z = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@dataclass
class Frame:
    """One source frame: name, rgb and depth paths, camera-to-world R_cw (3, 3), C (3,), a time
    (s) or frame number used by `query_blocks`."""
    name: str
    rgb: Path
    depth: Path
    R_cw: np.ndarray
    C: np.ndarray
    clock: float
    depth_pose: tuple[np.ndarray, np.ndarray] | None = None   # (R_cw, C) when the depth was taken



def tum_frames(src: Path, max_time_diff: float = 0.02) -> list[Frame]:
    """Frames of a TUM folder, each with the ground-truth pose at its rgb timestamp: interpolated
    (`pose_interpolator`) where samples on both sides lie within `max_time_diff` s (the recordings'
    100 Hz ground truth), else the nearest sample (a subsampled ground truth, as the shared frames')."""
    assoc = _numeric_lines(src / "associations.txt", 4, "rgb_timestamp rgb_file depth_timestamp depth_file")
    gt = _numeric_lines(src / "groundtruth.txt", 8, "timestamp tx ty tz qx qy qz qw")
    try:
        gt_t = np.array([float(r[0]) for r in gt])
        gt_v = np.array([[float(x) for x in r[1:8]] for r in gt])
    except ValueError:
        raise ConvertError(f"{src / 'groundtruth.txt'}: non-numeric entries") from None
    if not (np.isfinite(gt_t).all() and np.isfinite(gt_v).all()):
        raise ConvertError(f"{src / 'groundtruth.txt'}: non-finite entries (NaN or inf)")
    order = np.argsort(gt_t)
    gt_t, gt_v = gt_t[order], gt_v[order]
    frames = []
    interpolate = pose_interpolator(gt_t, gt_v)
    for i, (ts, rgb, ts_depth, depth) in enumerate(r[:4] for r in assoc):
        try:
            t = float(ts)
            if not np.isfinite(t) or not np.isfinite(float(ts_depth)):
                raise ValueError
        except ValueError:
            raise ConvertError(f"{src / 'associations.txt'}: line {i + 1}: timestamps {ts!r} / {ts_depth!r} are not "
                               f"finite numbers") from None
        j = int(np.clip(np.searchsorted(gt_t, t), 1, len(gt_t) - 1)) if len(gt_t) > 1 else 0
        if len(gt_t) > 1 and abs(gt_t[j - 1] - t) < abs(gt_t[j] - t):
            j -= 1
        if abs(gt_t[j] - t) > max_time_diff:
            raise ConvertError(f"{src / 'groundtruth.txt'}: no pose within {max_time_diff} s of rgb frame {ts} "
                               f"(nearest {gt_t[j]:.4f}, {abs(gt_t[j] - t):.3f} s away)")
        tx, ty, tz, qx, qy, qz, qw = gt_v[j]
        try:
            R = _quat_to_R(qx, qy, qz, qw)
        except ValueError:
            raise ConvertError(f"{src / 'groundtruth.txt'}: zero quaternion at {gt_t[j]}") from None
        C = np.array([tx, ty, tz])
        b = int(np.searchsorted(gt_t, t))                  # the samples bracketing t, both within max_time_diff
        if 0 < b < len(gt_t) and gt_t[b] - t <= max_time_diff and t - gt_t[b - 1] <= max_time_diff:
            R, C = interpolate(t)                          # dense ground truth: the pose at the rgb time itself
        try:
            depth_pose = interpolate(float(ts_depth))
        except ValueError:
            raise ConvertError(f"{src / 'associations.txt'}: line {i + 1}: depth timestamp {ts_depth!r} is not a "
                               f"number") from None
        frames.append(Frame(ts, src / rgb, src / depth, R, C, t, depth_pose))
    return frames


def _window(frames: list[Frame], start: int, count: int | None) -> list[Frame]:
    """`count` frames (all when None) from the `start`-th: one part of a recording (a tuning part
    and a test part that share no frame)."""
    if start < 0 or start >= len(frames):
        raise ConvertError(f"--start {start}: the source has {len(frames)} frames (0 .. {len(frames) - 1})")
    if count is not None and count < 1:
        raise ConvertError(f"--frames {count}: must be >= 1")
    return frames[start:None if count is None else start + count]


# -------------------------------------------------------------------------------------- splits
def assign_splits(frames: list[Frame], *, split_every: int | None = None, query_blocks: float | None = None,
                  queries: Path | None = None) -> list[str]:
    """'db' or 'query' per frame by exactly one of the rules (module docstring)."""
    given = [x is not None for x in (split_every, query_blocks, queries)]
    if sum(given) != 1:
        raise ConvertError("give exactly one of --split-every, --query-blocks, --queries")
    if split_every is not None:
        if split_every < 2:
            raise ConvertError(f"--split-every {split_every}: must be >= 2")
        return ["query" if i % split_every == 0 else "db" for i in range(len(frames))]
    if query_blocks is not None:
        if query_blocks <= 0:
            raise ConvertError(f"--query-blocks {query_blocks}: must be positive")
        t0 = min(f.clock for f in frames)
        return ["query" if int((f.clock - t0) // query_blocks) % 2 else "db" for f in frames]
    listed = {line.split()[0] for line in _lines(queries) if line.strip() and not line.startswith("#")}
    names = {f.name for f in frames}
    unknown = sorted(listed - names)
    if unknown:
        raise ConvertError(f"{queries}: {len(unknown)} listed frames are not in the source (first: {unknown[0]})")
    return ["query" if f.name in listed else "db" for f in frames]


def _lines(path: Path) -> list[str]:
    if not Path(path).is_file():
        raise ConvertError(f"missing file {path} (--queries)")
    return Path(path).read_text(errors="replace").splitlines()


# ------------------------------------------------------------------------------------- writing
def undistort_maps(cam: Camera):
    """cv2 remap tables taking the distorted image to the pinhole one with the same K (None when
    there is no distortion)."""
    import cv2

    if not any(cam.distortion):
        return None
    return cv2.initUndistortRectifyMap(cam.K, np.array(cam.distortion), None, cam.K, (cam.width, cam.height),
                                       cv2.CV_32FC1)


def _write(frames: list[Frame], splits: list[str], cam: Camera, out: Path, depth_to_mm, source: dict,
           force: bool, progress: bool, register=None) -> dict:
    """Writes the dataset into `out`.partial and renames it to `out` when complete (a killed
    conversion leaves no folder that looks finished; the next run starts the partial one over),
    holding `out`'s run lock."""
    if out.exists() and any(out.iterdir()) and not force:
        raise ConvertError(f"output folder {out} is not empty (use --force to replace it)")
    if "db" not in splits or "query" not in splits:
        raise ConvertError(f"the split rule leaves {'no query' if 'query' not in splits else 'no database'} frames "
                           f"of {len(frames)}")
    partial = out.with_name(out.name + ".partial")
    with run_lock(out, "dinloc convert"):
        shutil.rmtree(partial, ignore_errors=True)
        try:
            summary = _write_frames(frames, splits, cam, partial, depth_to_mm, source, progress, register)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        if out.exists():
            shutil.rmtree(out)
        partial.rename(out)
    return summary


def _write_frames(frames: list[Frame], splits: list[str], cam: Camera, out: Path, depth_to_mm, source: dict,
                  progress: bool, register) -> dict:
    """`register(depth_mm, frame)`: the depth registered to the colour image (or None: as recorded)."""
    import cv2
    from tqdm import tqdm

    maps = undistort_maps(cam)
    for s in ("db", "query"):
        (out / s / "rgb").mkdir(parents=True, exist_ok=True)
        (out / s / "depth").mkdir(parents=True, exist_ok=True)
    poses = {"db": [], "query": []}
    holes = []
    for f, s in tqdm(list(zip(frames, splits)), desc="convert", unit="frame", disable=not progress):
        bgr = _read_image(f.rgb, cv2.IMREAD_COLOR, np.uint8)
        raw = _read_image(f.depth, cv2.IMREAD_UNCHANGED, np.uint16)
        for path, img in ((f.rgb, bgr), (f.depth, raw)):
            if img.shape[:2] != (cam.height, cam.width):
                raise ConvertError(f"{path}: size {img.shape[1::-1]} differs from the camera's "
                                   f"{(cam.width, cam.height)}")
        depth = depth_to_mm(raw)
        if maps is not None:
            bgr = cv2.remap(bgr, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            depth = cv2.remap(depth, *maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        if register is not None:
            depth = register(depth, f)
        holes.append(float(np.mean(depth == 0)))
        cv2.imwrite(str(out / s / "rgb" / f"{f.name}.png"), bgr)
        cv2.imwrite(str(out / s / "depth" / f"{f.name}.png"), depth)
        R = f.R_cw.T
        poses[s].append((f.name, Pose(R, -R @ f.C)))
    for s in ("db", "query"):
        write_pose_file(out / s / "poses.txt", poses[s])
    (out / "intrinsics.json").write_text(json.dumps({"width": cam.width, "height": cam.height, "fx": cam.fx,
                                                     "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}, indent=1))
    (out / "classes.json").write_text("{}\n")
    summary = {"source": source, "db": splits.count("db"), "query": splits.count("query"),
               "distortion_removed": list(cam.distortion) if maps is not None else None,
               "depth_hole_fraction_mean": float(np.mean(holes))}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def convert_tum(src: str | Path, out: str | Path, *, camera: str | list[float] = "fr1", split_every: int | None = None,
                query_blocks: float | None = None, queries: str | Path | None = None, max_time_diff: float = 0.02,
                frames: int | None = None, start: int = 0, register_depth_time: bool = True, force: bool = False,
                progress: bool = True) -> dict:
    """TUM RGB-D folder -> dataset folder (module docstring); `start`, `frames`: N frames from the
    `start`-th (0-based, in time order; default all);
    `register_depth_time`: move each depth image to its colour frame's time
    (`register_depth_in_time`, poses interpolated from the ground truth). Returns the summary."""
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise ConvertError(f"source folder {src} does not exist")
    frames = _window(tum_frames(src, max_time_diff), start, frames)
    if split_every is None and query_blocks is None and queries is None:
        query_blocks = TUM_DEFAULT_BLOCK_S
    splits = assign_splits(frames, split_every=split_every, query_blocks=query_blocks,
                           queries=Path(queries) if queries else None)
    cam = tum_camera(camera)
    rule = {"split_every": split_every, "query_blocks_s": query_blocks, "queries": str(queries) if queries else None,
            "register_depth_time": register_depth_time}
    return _write(frames, splits, cam, out, lambda raw: np.round(raw.astype(np.float64) * (1000.0 / TUM_DEPTH_FACTOR))
                  .astype(np.uint16), {"format": "tum", "path": str(src.resolve()), "camera": camera, **rule},
                  force, progress, register=_in_time(cam) if register_depth_time else None)


def _in_time(cam: Camera):
    def register(depth, f):
        return depth if f.depth_pose is None else register_depth_in_time(depth, cam.K, f.depth_pose, (f.R_cw, f.C))
    return register
