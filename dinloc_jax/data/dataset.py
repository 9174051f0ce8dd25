"""Reader of the library's dataset format (see README, "Dataset format").

`load(DIR)` checks the layout and returns a `Dataset` with intrinsics, class table and, per
split, image names and world-to-camera poses; images are read lazily with `read_rgb`,
`read_depth`, `read_instances`. A malformed dataset raises `DatasetError` naming the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from dinloc_jax.geometry.pose import PoseFileError, read_pose_file

SPLITS = ("db", "query", "query_static", "query_dynamic")   # `query`: converted real data
CATEGORY_NAMES = ("static", "dynamic", "unknown")


class DatasetError(ValueError):
    """The dataset folder does not follow the format; the message names the file."""


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 calibration matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


@dataclass
class Split:
    """names (N,), R (N, 3, 3), t (N, 3): world-to-camera, x_cam = R X + t (metres)."""

    name: str
    root: Path
    names: list[str]
    R: np.ndarray
    t: np.ndarray
    occupancy: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) camera centres C = -R^T t."""
        return -np.einsum("nji,nj->ni", self.R, self.t)


@dataclass
class Dataset:
    root: Path
    intrinsics: Intrinsics
    classes: dict[str, str]
    splits: dict[str, Split]

    def __getitem__(self, split: str) -> Split:
        if split not in self.splits:
            raise DatasetError(f"{self.root}: no split {split!r} (has {', '.join(self.splits)})")
        return self.splits[split]

    def read_rgb(self, split: str, name: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        img = _imread(self[split].root / "rgb" / f"{name}.png", 3)
        return img[..., ::-1].copy()

    def read_depth(self, split: str, name: str) -> np.ndarray:
        """(H, W) float32 z-depth in metres, 0 = no depth."""
        return _imread(self[split].root / "depth" / f"{name}.png", 1, np.uint16).astype(np.float32) / 1000.0

    def read_instances(self, split: str, name: str) -> tuple[np.ndarray, dict[int, str]]:
        """(H, W) int32 instance ids (0 = background) and {id: class name}."""
        root = self[split].root / "instances"
        ids = _imread(root / f"{name}.png", 1, np.uint16).astype(np.int32)
        table = _read_json(root / f"{name}.json")
        try:
            table = {int(k): str(v) for k, v in table.items()}
        except (ValueError, AttributeError):
            raise DatasetError(f"{root / (name + '.json')}: expected {{\"<id>\": \"<class>\"}}") from None
        unknown = set(np.unique(ids).tolist()) - set(table) - {0}
        if unknown:
            raise DatasetError(f"{root / (name + '.png')}: instance ids {sorted(unknown)} missing from its .json")
        return ids, table


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"missing file {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def _imread(path: Path, channels: int, dtype=np.uint8) -> np.ndarray:
    import cv2

    if not path.exists():
        raise DatasetError(f"missing image {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: not a readable image")
    if img.dtype != dtype:
        raise DatasetError(f"{path}: expected {np.dtype(dtype).name} pixels, found {img.dtype}")
    if (img.ndim == 2 and channels != 1) or (img.ndim == 3 and img.shape[2] != channels):
        raise DatasetError(f"{path}: expected {channels} channel(s), found shape {img.shape}")
    return img


def read_poses(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Reads `name qw qx qy qz tx ty tz` lines -> names, R (N, 3, 3), t (N, 3)."""

    try:
        poses = read_pose_file(path)
    except PoseFileError as e:
        raise DatasetError(str(e)) from None
    if not poses:
        raise DatasetError(f"{path}: no poses")
    return list(poses), np.stack([p.R for p in poses.values()]), np.stack([p.t for p in poses.values()])


def load(root: str | Path, splits: tuple[str, ...] | None = None, check_files: bool = True) -> Dataset:
    """Opens a dataset folder; checks intrinsics, classes, pose files and that every listed
    image exists (`check_files`)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist")
    intr_raw = _read_json(root / "intrinsics.json")
    try:
        intr = Intrinsics(int(intr_raw["width"]), int(intr_raw["height"]), float(intr_raw["fx"]),
                          float(intr_raw["fy"]), float(intr_raw["cx"]), float(intr_raw["cy"]))
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"{root / 'intrinsics.json'}: needs numeric width, height, fx, fy, cx, cy") from None
    if intr.width <= 0 or intr.height <= 0 or intr.fx <= 0 or intr.fy <= 0:
        raise DatasetError(f"{root / 'intrinsics.json'}: width, height, fx, fy must be positive")
    classes = _read_json(root / "classes.json")
    if not isinstance(classes, dict) or any(v not in CATEGORY_NAMES for v in classes.values()):
        raise DatasetError(f"{root / 'classes.json'}: expected {{\"<class>\": \"static\"|\"dynamic\"|\"unknown\"}}")
    found = {}
    for s in splits or SPLITS:
        d = root / s
        if not d.is_dir():
            if splits is not None:
                raise DatasetError(f"{root}: split folder {s}/ missing")
            continue
        names, R, t = read_poses(d / "poses.txt")
        if check_files:
            # instance masks are optional (real data has none: segment with a real segmenter)
            for sub in ("rgb", "depth") + (("instances",) if (d / "instances").is_dir() else ()):
                missing = [n for n in names if not (d / sub / f"{n}.png").exists()]
                if missing:
                    raise DatasetError(f"missing image {d / sub / (missing[0] + '.png')} "
                                       f"({len(missing)} of {len(names)} listed in {d / 'poses.txt'})")
        occ = {}
        if (d / "occupancy.txt").exists():
            for line in (d / "occupancy.txt").read_text().split("\n"):
                if line.strip():
                    n, v = line.split()
                    occ[n] = float(v)
        found[s] = Split(s, d, names, R, t, occ)
    if not found:
        raise DatasetError(f"{root}: no split folders ({', '.join(SPLITS)})")
    return Dataset(root, intr, classes, found)
