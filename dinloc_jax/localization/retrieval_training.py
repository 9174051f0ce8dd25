"""Training the map's retrieval head (`features.retrieval_head`) on the map's own images:
`dinloc train-retrieval MAP`, and the last step of `dinloc build-map`.

The supervision is the ground truth the map already has: each database image's depth, lifted at
its pose, says which other database images see the same surface (`database_overlaps`). The head
is written to `MAP/retrieval.npz` (mean, projection) with `MAP/retrieval.json` (its settings,
pair counts, seconds); `load_retrieval_head` reads it back.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.features.retrieval_head import RetrievalHead, RetrievalHeadError, WhiteningConfig, learn_whitening
from dinloc_jax.geometry.overlap import sample_points, view_overlap
from dinloc_jax.localization.map_store import Map, MapError, load_map

HEAD_FILE, HEAD_INFO = "retrieval.npz", "retrieval.json"
OVERLAP_STRIDE_PX = 32        # each image's depth sampled every 32 px to lift its view (20 x 15 at 640 x 480)
DEPTH_STRIDE_PX = 4           # the other images' depth kept every 4 px for the visibility test


def database_overlaps(dataset, names: list[str], R: np.ndarray, t: np.ndarray, progress: bool = True) -> np.ndarray:
    """(N, N) float64: row i, the share of image i's view (its depth every `OVERLAP_STRIDE_PX`,
    lifted at its pose R (N, 3, 3), t (N, 3) world-to-camera) that image j sees
    (`geometry.view_overlap`); the diagonal is 1."""
    from tqdm import tqdm

    K = dataset.intrinsics.K
    depth = [dataset.read_depth("db", n) for n in names]
    small = np.stack([d[::DEPTH_STRIDE_PX, ::DEPTH_STRIDE_PX] for d in depth])
    out = np.empty((len(names), len(names)), np.float64)
    for i in tqdm(range(len(names)), desc="view overlaps", unit="img", disable=not progress):
        points = sample_points(K, R[i], t[i], depth[i], stride=OVERLAP_STRIDE_PX)
        out[i] = view_overlap(K, points, R, t, small, DEPTH_STRIDE_PX)
    np.fill_diagonal(out, 1.0)
    return out


def train_retrieval(map_root: str | Path, config: WhiteningConfig = WhiteningConfig(), progress: bool = True) -> dict:
    """Learns the retrieval head of the map at `map_root` from its database images and writes it
    (atomically) beside the map; returns the info written to retrieval.json."""
    root = Path(map_root)
    map_ = load_map(root)
    ds = load(map_.info["dataset"], splits=("db",), check_files=False)
    names = [str(n) for n in map_.db_names]
    t0 = time.perf_counter()
    overlaps = database_overlaps(ds, names, map_.R, map_.t, progress)
    t1 = time.perf_counter()
    try:
        head, counts = learn_whitening(map_.global_desc, overlaps, config)
    except RetrievalHeadError as e:
        (root / HEAD_FILE).unlink(missing_ok=True)
        _write_json(root / HEAD_INFO, {"error": str(e), "config": asdict(config), "images": len(names)})
        raise MapError(f"{root}: {e}") from None
    info = {"method": "learned whitening (Radenovic et al. 2018)", "config": asdict(config), **counts,
            "images": len(names), "overlap_seconds": round(t1 - t0, 2),
            "train_seconds": round(time.perf_counter() - t1, 2)}
    tmp = root / (HEAD_FILE + ".tmp.npz")
    np.savez(tmp, mean=head.mean, projection=head.projection)
    os.replace(tmp, root / HEAD_FILE)
    _write_json(root / HEAD_INFO, info)
    return info


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def load_retrieval_head(map_: Map) -> RetrievalHead:
    """The learned head of `map_` (`MAP/retrieval.npz`); a `MapError` saying how to make it when
    the map has none (built before heads existed) or it does not fit the map's descriptors."""
    path = Path(map_.root) / HEAD_FILE
    info = Path(map_.root) / HEAD_INFO
    if not path.exists() and info.exists():
        try:
            why = json.loads(info.read_text()).get("error")
        except (OSError, ValueError, AttributeError):
            why = None
        if why:
            raise MapError(f"{map_.root}: no learned retrieval head could be learned from this map ({why}): "
                           "pass --retrieval global")
    if not path.exists():
        raise MapError(f"{map_.root}: the map has no learned retrieval head ({HEAD_FILE}; a map built before "
                       f"learned retrieval has none): run `dinloc train-retrieval {map_.root}` (seconds to "
                       "minutes), or pass --retrieval global")
    try:
        with np.load(path) as f:
            head = RetrievalHead(np.asarray(f["mean"], np.float64), np.asarray(f["projection"], np.float64))
    except (OSError, ValueError, KeyError, EOFError, RetrievalHeadError) as e:
        raise MapError(f"{path}: cannot be read ({e}); run `dinloc train-retrieval {map_.root}` again") from None
    if head.mean.shape[0] != map_.global_desc.shape[1]:
        raise MapError(f"{path}: a head for {head.mean.shape[0]}-D descriptors, the map's are "
                       f"{map_.global_desc.shape[1]}-D; run `dinloc train-retrieval {map_.root}` again")
    return head


def head_if_any(map_: Map) -> RetrievalHead | None:
    """`--retrieval auto`: the map's learned head when it has one that loads, else None (retrieval by
    the global descriptor) with a warning saying why and how to learn one."""
    try:
        return load_retrieval_head(map_)
    except MapError as e:
        warnings.warn(f"{e} (--retrieval auto: retrieving by the global descriptor)", stacklevel=2)
        return None
