"""Reference poses from a text file in COLMAP's image convention, one line an image:

    rgb_file qw qx qy qz tx ty tz [f]

`q`, `t`: the world-to-camera rotation (unit quaternion, scalar first) and translation (m),
p_cam = R(q) p_world + t; `f`: the colour camera's focal length (px), optional. This is the format
of the SfM pseudo ground truth of 7-Scenes and 12-Scenes (Brachmann et al., "On the Limits of
Pseudo Ground Truth in Visual Camera Re-localisation", ICCV 2021, `pgt/sfm/7scenes/*.txt`), which
hloc's 7-Scenes pipeline also reads. `read_reference_poses(path, sequence)` -> {frame name: ReferencePose}.
"""

from pathlib import Path
from typing import NamedTuple

import numpy as np

from dinloc_jax.data.convert import ConvertError
from dinloc_jax.geometry.pose import Pose


class ReferencePose(NamedTuple):
    """Camera-to-world rotation R_cw (3, 3), centre C (3,) m, focal length f (px; NaN when absent)."""
    R_cw: np.ndarray
    C: np.ndarray
    f: float


def _frame_name(rgb_file: str) -> str:
    """`seq-01/frame-000150.color.png` -> `frame-000150`."""
    return Path(rgb_file).name.split(".")[0]


def read_reference_poses(path: str | Path, sequence: str | None = None) -> dict[str, ReferencePose]:
    """{frame name (`frame-000150`): ReferencePose} from the lines of `path` whose image lies in
    folder `sequence` (e.g. `seq-01`; None: every line, and a frame name met twice is an error
    naming both lines). ConvertError naming the file and line for a line that is not 7 or 8 finite
    numbers after the name, or a zero quaternion."""
    path = Path(path)
    if not path.is_file():
        raise ConvertError(f"--poses {path}: no such file")
    out: dict[str, ReferencePose] = {}
    where: dict[str, int] = {}
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        folder = Path(parts[0]).parent.name
        if sequence is not None and folder != sequence:
            continue
        try:
            values = np.array([float(v) for v in parts[1:]])
        except ValueError:
            values = np.array([np.nan])
        if len(values) not in (7, 8) or not np.all(np.isfinite(values)) or np.linalg.norm(values[:4]) < 1e-9:
            raise ConvertError(f"{path}, line {number}: expected 'rgb_file qw qx qy qz tx ty tz [f]' with finite "
                               f"numbers and a non-zero quaternion, found {line.strip()[:80]!r}")
        name = _frame_name(parts[0])
        if name in out:
            raise ConvertError(f"{path}: {name} on lines {where[name]} and {number} (images of several "
                               f"sequences: give the sequence folder, e.g. --poses-sequence {folder or 'seq-01'})")
        pose = Pose.from_quaternion(values[:4], values[4:7])
        out[name] = ReferencePose(pose.R.T, pose.center, float(values[7]) if len(values) == 8 else np.nan)
        where[name] = number
    if not out:
        raise ConvertError(f"{path}: no pose lines" + (f" for sequence {sequence!r}" if sequence else ""))
    return out
