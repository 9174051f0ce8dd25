"""The offline map on disk: its settings (`MapConfig`), the loaded arrays (`Map`), `load_map` and
its errors. Map folder: `map.json` (config, source dataset, intrinsics, counts), `map.npz`
(arrays), `mesh.npz` (vertices, faces, colours), `mesh.ply` (for viewers), `cache/` (HDF5
features). `mapping.build_map` writes it."""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT_VERSION = 2   # 2: database masks (per-keypoint instance ids, mask sizes and categories)


class MapError(ValueError):
    """A map folder is missing, incomplete or does not fit the dataset; the message names it."""


@dataclass(frozen=True)
class MapConfig:
    features: str = "xfeat+mnn"
    max_keypoints: int = 2048
    pairs_per_image: int = 5            # retrieval top-k among database images for pair matching
    epipolar_threshold_px: float = 4.0  # Sampson distance for verified database matches
    voxel_size: float = 0.05            # m, TSDF
    tsdf_stride: int = 2                # integrate every `tsdf_stride`-th pixel of each image
    retrieval_width: int = 320          # px, global descriptor input width
    segmenter: str = "oracle"           # instance segmenter of the database images (segmentation.SEGMENTERS)
    gamma: int = 400                    # px, unknown database masks smaller than this become static


@dataclass
class Map:
    """Arrays of the map; P database keypoints in total, T tracks.
    db_names (N,), R (N, 3, 3), t (N, 3), global_desc (N, D); kp_offsets (N + 1,) into
    keypoints (P, 2) px, kp_xyz (P, 3) world m (NaN without depth), kp_track (P,) int32 (-1 =
    none), kp_track_length (P,) int32 (images that see the track; 1 without a track);
    track_xyz (T, 3) (NaN for a track without depth); mesh_vertices (V, 3), mesh_faces (F, 3), mesh_colors (V, 3) uint8.
    Database masks (Algorithm 1, lines 7-8, made once at map time): kp_instance (P,) uint8, the
    compact instance id under each keypoint (0 = background or outside the image);
    mask_pixels (N, M) int32 pixel count of each instance; mask_category_raw (N, M) int8 the
    segmenter's category (masks.STATIC / DYNAMIC / UNKNOWN) and mask_category (N, M) int8 the
    same after the small-mask reassignment with the map's gamma."""
    root: Path
    info: dict
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __getattr__(self, name):
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def config(self) -> MapConfig:
        return MapConfig(**self.info["config"])

    def image_slice(self, i: int) -> slice:
        return slice(int(self.kp_offsets[i]), int(self.kp_offsets[i + 1]))

    def keypoint_points(self, i: int) -> np.ndarray:
        """(P_i, 3) world points (m) of database image i's keypoints: their own depth's, else
        their track's, NaN where neither is known."""
        sl = self.image_slice(i)
        xyz, track = self.kp_xyz[sl], self.kp_track[sl]
        fallback = np.where(track[:, None] >= 0, self.track_xyz[np.maximum(track, 0)], np.nan)
        return np.where(np.isfinite(xyz), xyz, fallback)

    def has_point(self, i: int) -> np.ndarray:
        """(P_i,) bool: database image i's keypoints with a 3D point (`keypoint_points` finite)."""
        return np.isfinite(self.keypoint_points(i)).all(1)

    def keypoint_dynamic(self, i: int) -> np.ndarray:
        """(P_i,) bool: database image i's keypoints on a mask of the dynamic category."""
        from dinloc_jax.masks.criteria import DYNAMIC

        return self.mask_category[i][self.kp_instance[self.image_slice(i)].astype(np.int64)] == DYNAMIC


def cache_dir(map_root: Path, dataset_root: Path) -> Path:
    """Feature caches of one dataset, inside the map folder."""
    resolved = str(Path(dataset_root).resolve())
    return Path(map_root) / "cache" / f"{Path(resolved).name}-{hashlib.sha1(resolved.encode()).hexdigest()[:8]}"


def read_map_info(root: str | Path) -> dict:
    """A map folder's map.json (config, source dataset, intrinsics, counts), checked for this
    version's format; the arrays are not read."""
    root = Path(root)
    meta = root / "map.json"
    if not meta.exists():
        raise MapError(f"{root}: not a map folder (no map.json); build one with `dinloc build-map`")
    try:
        info = json.loads(meta.read_text(errors="replace"))
        if not isinstance(info, dict):
            raise ValueError(f"expected an object, found {type(info).__name__}")
    except ValueError as e:                         # JSONDecodeError is one
        raise MapError(f"{meta}: not a map description ({e}); rebuild the map with `dinloc build-map`") from None
    if info.get("format") != FORMAT_VERSION:
        raise MapError(f"{meta}: map format {info.get('format')} (this version reads {FORMAT_VERSION}); rebuild it")
    return info


def load_map(root: str | Path) -> Map:
    """Reads a map folder written by `build_map`."""
    root = Path(root)
    info = read_map_info(root)
    arrays = {}
    for name in ("map.npz", "mesh.npz"):
        try:
            with np.load(root / name) as f:
                prefix = "mesh_" if name == "mesh.npz" else ""
                arrays.update({prefix + k: f[k] for k in f.files})
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
            rebuild = f"dinloc build-map {info.get('dataset', 'DATASET')} --out {root} --force"
            raise MapError(f"{root / name}: cannot be read ({type(e).__name__}: {e}); the map is damaged: "
                           f"rebuild it with `{rebuild}`") from None
    problem = _check_arrays(arrays)
    if problem:
        rebuild = f"dinloc build-map {info.get('dataset', 'DATASET')} --out {root} --force"
        file = root / ("mesh.npz" if problem.startswith("mesh_") else "map.npz")
        raise MapError(f"{file}: {problem.removeprefix('mesh_')}; the map is damaged: rebuild it with `{rebuild}`")
    return Map(root, info, arrays)


# name -> (dtype, shape in the sizes N images, D descriptor, P keypoints, T tracks, M mask slots,
# V vertices, F faces; an int is a fixed size), finite (False: NaN allowed: points without depth)
_SCHEMA = {
    "db_names": ("U", ("N",), False), "R": ("float64", ("N", 3, 3), True), "t": ("float64", ("N", 3), True),
    "global_desc": ("float32", ("N", "D"), True), "kp_offsets": ("int64", ("N+1",), True),
    "keypoints": ("float32", ("P", 2), True), "kp_xyz": ("float32", ("P", 3), False),
    "kp_track": ("int32", ("P",), True), "kp_track_length": ("int32", ("P",), True),
    "track_xyz": ("float32", ("T", 3), False), "kp_instance": ("uint8", ("P",), True),
    "mask_pixels": ("int32", ("N", "M"), True), "mask_category_raw": ("int8", ("N", "M"), True),
    "mask_category": ("int8", ("N", "M"), True), "mesh_vertices": ("float32", ("V", 3), True),
    "mesh_faces": ("int32", ("F", 3), True), "mesh_colors": ("uint8", ("V", 3), True),
}


def _check_arrays(arrays: dict[str, np.ndarray]) -> str | None:
    """What is wrong with a map's arrays (missing, dtype, shape, non-finite values, offsets or
    indices out of range), or None."""
    sizes: dict[str, int] = {}
    for name, (dtype, shape, finite) in _SCHEMA.items():
        a = arrays.get(name)
        if a is None:
            return f"{name} is missing"
        if (a.dtype.kind != "U") if dtype == "U" else (a.dtype != np.dtype(dtype)):
            return f"{name} is {a.dtype}, expected {dtype}"
        if a.ndim != len(shape):
            return f"{name} has shape {a.shape}, expected {len(shape)} dimensions"
        for dim, want in zip(a.shape, shape):
            if isinstance(want, int):
                expect = want
            else:                                   # a named size: the first array that has it sets it
                plus = int(want.endswith("+1"))
                expect = sizes.setdefault(want.removesuffix("+1"), dim - plus) + plus
            if dim != expect:
                return f"{name} has shape {a.shape}, which does not fit the other arrays"
        if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
            return f"{name} holds NaN or inf values"
    off, faces = arrays["kp_offsets"], arrays["mesh_faces"]
    if off[0] != 0 or off[-1] != sizes["P"] or np.any(np.diff(off) < 0):
        return "kp_offsets do not index the keypoints"
    if faces.size and (faces.min() < 0 or faces.max() >= sizes["V"]):
        return "mesh_faces index vertices that do not exist"
    track = arrays["kp_track"]
    if track.size and (track.min() < -1 or track.max() >= sizes["T"]):
        return "kp_track indexes tracks that do not exist"
    return None
