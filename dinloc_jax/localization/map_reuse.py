"""The map of a densified dataset (`dinloc densify`) from its source map: the real images' part
(pairs, tracks, points, masks, mesh) is the source map's, unchanged, and only the virtual views
are added (features, points from their rendered depth, masks; no tracks).

`build_map` on a densified dataset pair-matches and fuses the real images only, so everything it
would compute for them is already in the map the views were rendered from; `reusable_source`
says whether that map fits (same settings, same real images, same keypoints), and
`extend_source` appends the virtual views. A test checks the result equals a full rebuild's, array
for array.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from dinloc_jax.localization.map_store import Map, MapConfig, MapError, load_map

MASK_ARRAYS = ("kp_instance", "mask_pixels", "mask_category_raw", "mask_category")


def reusable_source(dataset_root: Path, config: MapConfig, real_names: list[str]) -> tuple[Map | None, str]:
    """The source map named by `dataset_root/densify.json` when its real part can be reused: built
    with `config`, from exactly `real_names` (in order). Otherwise None and why not (one line)."""
    info = Path(dataset_root) / "densify.json"
    if not info.exists():
        return None, "not a densified dataset"
    try:
        source = load_map(json.loads(info.read_text())["map"])
    except (ValueError, KeyError, TypeError, MapError) as e:
        return None, f"its source map cannot be read ({e})"
    if source.config != config:
        return None, f"{source.root} was built with other settings"
    if [str(n) for n in source.db_names] != list(real_names):
        return None, f"{source.root} holds other database images"
    return source, ""


def extend_source(source: Map, real: np.ndarray, keypoints: list[np.ndarray], gdesc: np.ndarray,
                  kp_xyz_new: list[np.ndarray], masks_new: dict, names: list[str], R: np.ndarray,
                  t: np.ndarray) -> tuple[dict, dict]:
    """The map arrays (as `build_map` writes them) of all N images, real ones first (real (N,) bool,
    True for the first `real.sum()`): the source map's for the real images, the virtual views'
    keypoints (one (n_i, 2) array an image, all N), their world points kp_xyz_new (one (n_i, 3) a
    virtual view) and masks (`segment_database` of the virtual views) appended; gdesc (N, D) and
    names, R, t of all N. Returns (arrays, the counts of the source map's info to keep)."""
    n_real = int(real.sum())
    if not real[:n_real].all() or real[n_real:].any():
        raise MapError("a densified database lists its real images first")
    counts = np.array([len(k) for k in keypoints])
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    kp = np.concatenate(keypoints).astype(np.float32)
    if not np.array_equal(offsets[:n_real + 1], source.kp_offsets) or not np.array_equal(
            kp[:offsets[n_real]], source.keypoints):
        raise MapError(f"{source.root}: its keypoints differ from the feature cache's; rebuild without reuse")
    n_new = int(offsets[-1] - offsets[n_real])
    arrays = dict(db_names=np.array(names), R=np.asarray(R, np.float64), t=np.asarray(t, np.float64),
                  global_desc=gdesc, kp_offsets=offsets, keypoints=kp,
                  kp_xyz=np.concatenate([source.kp_xyz, *kp_xyz_new]).astype(np.float32),
                  kp_track=np.concatenate([source.kp_track, np.full(n_new, -1, np.int32)]),
                  kp_track_length=np.concatenate([source.kp_track_length, np.ones(n_new, np.int32)]),
                  track_xyz=source.track_xyz)
    for k in MASK_ARRAYS:
        arrays[k] = np.concatenate([source.arrays[k], masks_new[k]])
    keep = {k: source.info[k] for k in ("num_pairs", "num_verified_matches", "num_tracks", "tracks_length_ge3",
                                        "mesh_faces", "volume_dims")}
    return arrays, keep


def copy_mesh(source: Map, dst: Path) -> None:
    """The source map's mesh files into the map folder being written."""
    for f in ("mesh.npz", "mesh.ply"):
        if (source.root / f).exists():
            shutil.copyfile(source.root / f, dst / f)
