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
    virtual: frozenset[str] = frozenset()   # names of rendered views (`dinloc densify`, `virtual.txt`)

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
        if ids.shape[::-1] != (self.intrinsics.width, self.intrinsics.height):
            raise DatasetError(f"{root / (name + '.png')}: size {ids.shape[1]} x {ids.shape[0]}, the dataset's "
                               f"intrinsics say {self.intrinsics.width} x {self.intrinsics.height}")
        table = _read_instance_table(root / f"{name}.json")
        unknown = set(instance_ids(ids).tolist()) - set(table) - {0}
        if unknown:
            raise DatasetError(f"{root / (name + '.png')}: instance ids {sorted(unknown)} missing from its .json")
        return ids, table


def instance_ids(instances: np.ndarray) -> np.ndarray:
    """The distinct values of an integer instance image (H, W), ascending, in its dtype: exactly
    `np.unique(instances)`, by a bincount where the ids are non-negative and below 2^20 (~4x
    faster than np.unique's sort on a 672 x 378 image), by np.unique otherwise."""
    a = np.asarray(instances)
    if a.size and np.issubdtype(a.dtype, np.integer) and a.dtype.itemsize <= 4:
        if int(a.min()) >= 0 and int(a.max()) < 1 << 20:
            return np.flatnonzero(np.bincount(a.ravel().astype(np.intp, copy=False))).astype(a.dtype)
    return np.unique(a)


def _read_instance_table(path: Path) -> dict[int, str]:
    """{instance id: class name} of an instance mask's .json (`{"<id>": "<class>"}`)."""
    table = _read_json(path)
    if not isinstance(table, dict) or not all(isinstance(v, str) and k.isdigit() for k, v in table.items()):
        raise DatasetError(f"{path}: expected {{\"<id>\": \"<class>\"}} (ids as decimal strings)")
    return {int(k): v for k, v in table.items()}


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(errors="replace"))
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


# what each image folder holds: (PNG bit depth, PNG colour type: 0 grey, 2 RGB)
_PNG_KINDS = {"rgb": (8, 2), "depth": (16, 0), "instances": (16, 0)}
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def check_png(path: Path, bits: int, colour: int, size: tuple[int, int]) -> None:
    """Checks a PNG without decoding it (its header and its last chunk: two small reads): exists,
    is a PNG of `size` (W, H), `bits` per channel and colour type `colour`, and is not cut short."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
            f.seek(0, 2)
            n = f.tell()
            f.seek(max(n - 12, 0))
            tail = f.read(12)
    except OSError as e:
        raise DatasetError(f"{path}: cannot be read ({e.strerror})") from None
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise DatasetError(f"{path}: not a PNG image")
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if (head[24], head[25]) != (bits, colour):
        kind = {(8, 2): "8-bit RGB", (16, 0): "16-bit grey"}.get((bits, colour), f"{bits}-bit type {colour}")
        raise DatasetError(f"{path}: expected a {kind} PNG, found {head[24]}-bit colour type {head[25]}")
    if (w, h) != tuple(size):
        raise DatasetError(f"{path}: size {w} x {h}, the dataset's intrinsics say {size[0]} x {size[1]}")
    if tail != _PNG_END:
        raise DatasetError(f"{path}: cut short (no end chunk): the file is damaged")


def _read_occupancy(path: Path) -> dict[str, float]:
    """{name: dynamic share in [0, 1]} of an occupancy.txt (`name value` lines); {} when absent."""
    occ: dict[str, float] = {}
    if not path.exists():
        return occ
    for k, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        try:
            value = float(parts[1]) if len(parts) == 2 else None
        except ValueError:
            value = None
        if value is None or not 0.0 <= value <= 1.0:
            raise DatasetError(f"{path}:{k}: expected `name share` with a share in [0, 1], found {line.strip()[:60]!r}")
        occ[parts[0]] = value
    return occ


def _read_virtual(split_root: Path, names: list[str]) -> frozenset[str]:
    """The names in `split_root/virtual.txt` (views rendered by `dinloc densify`), empty without one."""
    path = split_root / "virtual.txt"
    if not path.exists():
        return frozenset()
    listed = [n.strip() for n in path.read_text(errors="replace").splitlines() if n.strip()]
    unknown = sorted(set(listed) - set(names))
    if unknown:
        raise DatasetError(f"{path}: {len(unknown)} name(s) not in {split_root / 'poses.txt'}, e.g. {unknown[0]!r}")
    return frozenset(listed)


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
    fields = ("width", "height", "fx", "fy", "cx", "cy")
    if not isinstance(intr_raw, dict) or not all(
            isinstance(intr_raw.get(k), (int, float)) and not isinstance(intr_raw[k], bool) and
            np.isfinite(intr_raw[k]) for k in fields) or any(intr_raw[k] != int(intr_raw[k]) for k in fields[:2]):
        raise DatasetError(f"{root / 'intrinsics.json'}: needs finite numbers width, height (integers), fx, fy, "
                           f"cx, cy")
    intr = Intrinsics(int(intr_raw["width"]), int(intr_raw["height"]), float(intr_raw["fx"]),
                      float(intr_raw["fy"]), float(intr_raw["cx"]), float(intr_raw["cy"]))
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
                for n in names:
                    check_png(d / sub / f"{n}.png", *_PNG_KINDS[sub], (intr.width, intr.height))
                    if sub == "instances":
                        _read_instance_table(d / sub / f"{n}.json")
        found[s] = Split(s, d, names, R, t, _read_occupancy(d / "occupancy.txt"), _read_virtual(d, names))
    if not found:
        raise DatasetError(f"{root}: no split folders ({', '.join(SPLITS)})")
    return Dataset(root, intr, classes, found)
