"""The library's conventions in one place (NumPy side): the pose type and the `name qw qx qy qz tx
ty tz` pose lines (intrinsics of resized images: `camera.scale_intrinsics`).

A pose is world-to-camera, x_cam = R @ X + t, camera centre C = -R^T t (paper Eq. 1); OpenCV
camera axes (x right, y down, z forward); pixel (u, v) = (column, row), the centre of the
top-left pixel at (0, 0); metres. The JAX kernels on the same conventions are in `camera`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class PoseFileError(ValueError):
    """A pose line or pose file is malformed; the message names the file and line."""


@dataclass(frozen=True)
class Pose:
    """World-to-camera pose: R (3, 3) float64 rotation, t (3,) float64 m."""
    R: np.ndarray
    t: np.ndarray

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre C = -R^T t, m."""
        return -np.asarray(self.R).T @ np.asarray(self.t)

    @property
    def quaternion(self) -> np.ndarray:
        """(4,) unit quaternion (qw, qx, qy, qz) of R with qw >= 0."""
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(np.asarray(self.R, np.float64)).as_quat()
        q = np.array([w, x, y, z])
        return -q if q[0] < 0 else q

    @classmethod
    def from_quaternion(cls, q, t) -> Pose:
        """From (qw, qx, qy, qz) (normalised here) and t (3,)."""
        from scipy.spatial.transform import Rotation

        q = np.asarray(q, np.float64)
        q = q / np.linalg.norm(q)
        return cls(Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), np.asarray(t, np.float64))


def format_pose_line(name: str, R, t) -> str:
    """`name qw qx qy qz tx ty tz` (world-to-camera, qw >= 0, 9 decimals)."""
    vals = list(Pose(np.asarray(R, float), np.asarray(t, float)).quaternion) + list(np.asarray(t, float))
    return name + " " + " ".join(f"{v:.9f}" for v in vals)


def parse_pose_line(line: str, where: str = "pose line") -> tuple[str, Pose]:
    """Inverse of `format_pose_line`; raises PoseFileError naming `where` (e.g. 'file:line')."""
    parts = line.split()
    if len(parts) != 8:
        raise PoseFileError(f"{where}: expected 'name qw qx qy qz tx ty tz', got {len(parts)} fields")
    try:
        vals = np.array([float(v) for v in parts[1:]])
    except ValueError:
        raise PoseFileError(f"{where}: non-numeric pose values") from None
    if not np.all(np.isfinite(vals)) or abs(np.linalg.norm(vals[:4]) - 1) > 1e-3:
        raise PoseFileError(f"{where}: pose must be finite with a unit quaternion")
    return parts[0], Pose.from_quaternion(vals[:4], vals[4:])


def read_pose_file(path: str | Path) -> dict[str, Pose]:
    """{name: Pose} of a pose file (blank lines and `#` comments skipped), in file order.
    Raises PoseFileError naming the file (and line) when it is missing, malformed or has
    duplicate names."""
    path = Path(path)
    if not path.exists():
        raise PoseFileError(f"missing file {path}")
    out: dict[str, Pose] = {}
    text = path.read_text(errors="replace")
    if text and not text.endswith("\n"):
        raise PoseFileError(f"{path}: the last line has no newline: the file was cut short (if that line is "
                            f"complete, end it with a newline)")
    for k, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        name, pose = parse_pose_line(line, f"{path}:{k}")
        if name in out:
            raise PoseFileError(f"{path}:{k}: duplicate image name {name!r}")
        out[name] = pose
    return out


def write_pose_file(path: str | Path, poses: dict[str, Pose] | list[tuple[str, Pose]]) -> None:
    """Writes `name qw qx qy qz tx ty tz` lines atomically (temp file + rename)."""
    path = Path(path)
    items = poses.items() if isinstance(poses, dict) else poses
    lines = [format_pose_line(n, p.R, p.t) for n, p in items]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + ("\n" if lines else ""))
    tmp.replace(path)
