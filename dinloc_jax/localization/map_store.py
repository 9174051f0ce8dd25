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
    track_xyz (T, 3); mesh_vertices (V, 3), mesh_faces (F, 3), mesh_colors (V, 3) uint8.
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
        info = json.loads(meta.read_text())
    except json.JSONDecodeError as e:
        raise MapError(f"{meta}: not valid JSON ({e})") from None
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
    return Map(root, info, arrays)
