"""Training the map's retrieval head (`features.retrieval_head`) on the map's own images:
`dinloc train-retrieval MAP`, and the last step of `dinloc build-map`.

The supervision is the ground truth the map already has: each database image's depth, lifted at
its pose, says which other database images see the same surface (`database_overlaps`). The head
is written to `MAP/retrieval.npz` (mean, projection) with `MAP/retrieval.json` (its settings,
pair counts, seconds); `load_retrieval_head` reads it back. Beside it, the VLAD codebook of the
map's local features (`features.local_vlad`) and the database images' VLADs go to
`MAP/retrieval_vlad.npz` (`load_vlad`), and the database images' colour layouts
(`features.colour_layout`) to `MAP/retrieval_colour.npz` (`load_colour`): learned retrieval ranks
by the weighted sum of the three similarities.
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
from dinloc_jax.features.colour_layout import ColourConfig, ColourError, colour_histograms
from dinloc_jax.features.local import FeatureCache
from dinloc_jax.features.local_vlad import VladCodebook, VladConfig, VladError, learn_codebook
from dinloc_jax.features.retrieval_head import RetrievalHead, RetrievalHeadError, WhiteningConfig, learn_whitening
from dinloc_jax.geometry.overlap import sample_points, view_overlap
from dinloc_jax.localization.map_store import Map, MapError, cache_dir, load_map

HEAD_FILE, HEAD_INFO, VLAD_FILE = "retrieval.npz", "retrieval.json", "retrieval_vlad.npz"
COLOUR_FILE = "retrieval_colour.npz"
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


def train_retrieval(map_root: str | Path, config: WhiteningConfig = WhiteningConfig(), progress: bool = True,
                    vlad: VladConfig | None = VladConfig(), colour: ColourConfig | None = ColourConfig()) -> dict:
    """Learns the retrieval head of the map at `map_root` from its database images and, unless
    `vlad` is None, the VLAD codebook of its local features (`train_vlad`), unless `colour` is None
    the database colour layouts (`describe_colour`); writes each (atomically) beside the map and
    returns the info written to retrieval.json."""
    root = Path(map_root)
    map_ = load_map(root)
    ds = load(map_.info["dataset"], splits=("db",), check_files=False)
    # The head learns from the real database images only: rendered views (`dinloc densify`) would
    # multiply the (N, N) overlaps and only repeat the real images' content.
    names = [str(n) for n in map_.db_names]
    real = np.array([n not in ds["db"].virtual for n in names])
    t0 = time.perf_counter()
    overlaps = database_overlaps(ds, [n for n, r in zip(names, real) if r], map_.R[real], map_.t[real], progress)
    t1 = time.perf_counter()
    try:
        head, counts = learn_whitening(map_.global_desc[real], overlaps, config)
    except RetrievalHeadError as e:
        (root / HEAD_FILE).unlink(missing_ok=True)
        _write_json(root / HEAD_INFO, {"error": str(e), "config": asdict(config), "images": len(names)})
        raise MapError(f"{root}: {e}") from None
    info = {"method": "learned whitening (Radenovic et al. 2018)", "config": asdict(config), **counts,
            "images": len(names), "overlap_seconds": round(t1 - t0, 2),
            "train_seconds": round(time.perf_counter() - t1, 2)}
    (root / VLAD_FILE).unlink(missing_ok=True)        # a codebook of an older head must not outlive it
    (root / COLOUR_FILE).unlink(missing_ok=True)
    if vlad is not None:
        info["vlad"] = train_vlad(map_, vlad, progress)
    if colour is not None:
        info["colour"] = describe_colour(map_, colour, progress)
    tmp = root / (HEAD_FILE + ".tmp.npz")
    np.savez(tmp, mean=head.mean, projection=head.projection)
    os.replace(tmp, root / HEAD_FILE)
    _write_json(root / HEAD_INFO, info)
    return info


def retrieval_training_seconds(map_root: str | Path) -> float | None:
    """Seconds the map's retrieval head and VLAD codebook took to learn (overlaps, whitening, VLAD;
    from retrieval.json), or None when the map has no head."""
    try:
        info = json.loads((Path(map_root) / HEAD_INFO).read_text())
    except (OSError, ValueError):
        return None
    return round(info.get("overlap_seconds", 0.0) + info.get("train_seconds", 0.0)
                 + info.get("vlad", {}).get("seconds", 0.0) + info.get("colour", {}).get("seconds", 0.0), 1)


def database_descriptors(map_: Map, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """desc (n, D) float32 and image (n,) int64: the local descriptors of the map's database
    images off dynamic masks, from the map's feature cache (extracted and cached again where an
    entry is missing, e.g. a map copied without its cache). A `MapError` when they do not fit the
    map's keypoints."""
    from tqdm import tqdm

    from dinloc_jax.features.local import Extractor

    cache = FeatureCache(cache_dir(map_.root, Path(map_.info["dataset"])), map_.config.features)
    ds, extractor = None, None
    descs, images = [], []
    for i, name in enumerate(tqdm(map_.db_names, desc="VLAD descriptors", unit="img", disable=not progress)):
        feat = cache.get(f"db/{name}")
        if feat is None:
            ds = ds or load(map_.info["dataset"], splits=("db",), check_files=False)
            extractor = extractor or Extractor(map_.config.features, map_.config.max_keypoints)
            feat = extractor.extract(ds.read_rgb("db", str(name)))
            cache.put_many({f"db/{name}": feat})
        sl = map_.image_slice(i)
        if len(feat) != sl.stop - sl.start:
            raise MapError(f"{cache.path}: the features of database image {name} ({len(feat)}) do not fit the "
                           f"map's {sl.stop - sl.start} keypoints; rebuild it with `dinloc build-map --force`")
        keep = ~map_.keypoint_dynamic(i)
        descs.append(feat.descriptors[keep])
        images.append(np.full(int(keep.sum()), i, np.int64))
    return np.concatenate(descs).astype(np.float32), np.concatenate(images)


def train_vlad(map_: Map, config: VladConfig = VladConfig(), progress: bool = False) -> dict:
    """Learns the VLAD codebook on the database descriptors (`database_descriptors`), describes
    every database image with it and writes `MAP/retrieval_vlad.npz` (centres, power, database
    VLADs as float16); returns {"words", "dim", "descriptors", "seconds"}. A `MapError` when the
    map has too few descriptors."""
    t0 = time.perf_counter()
    desc, image = database_descriptors(map_, progress)
    try:
        book = learn_codebook(desc, config)
    except VladError as e:
        raise MapError(f"{map_.root}: {e}") from None
    database = book.describe_many(desc, image, len(map_.db_names))
    tmp = Path(map_.root) / (VLAD_FILE + ".tmp.npz")
    np.savez(tmp, centres=book.centres, power=np.float64(book.power), database=database.astype(np.float16))
    os.replace(tmp, Path(map_.root) / VLAD_FILE)
    return {"words": config.words, "dim": book.dim, "descriptors": int(len(desc)), "config": asdict(config),
            "seconds": round(time.perf_counter() - t0, 2)}


def load_vlad(map_: Map) -> tuple[VladCodebook, np.ndarray] | None:
    """The map's VLAD codebook and database VLADs (N, k D) float32 (`train_vlad`), or None when the
    map has none (built before VLAD retrieval: `dinloc train-retrieval MAP` adds it). A `MapError`
    when the file cannot be read or does not fit the map."""
    def read(f):
        book = VladCodebook(np.asarray(f["centres"], np.float32), float(f["power"]))
        return book, np.asarray(f["database"], np.float32), book.dim

    return _read_database_file(map_, VLAD_FILE, read, "VLADs", VladError)


def describe_colour(map_: Map, config: ColourConfig = ColourConfig(), progress: bool = False) -> dict:
    """The colour layout (`features.colour_layout`) of every database image of the map, written
    to `MAP/retrieval_colour.npz` (bins, grid, database (N, dim) float16); returns {"bins", "grid",
    "dim", "seconds"}."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    ds = load(map_.info["dataset"], splits=("db",), check_files=False)
    database = colour_histograms((ds.read_rgb("db", str(n)) for n in tqdm(map_.db_names, desc="colour layouts",
                                                                         unit="img", disable=not progress)), config)
    tmp = Path(map_.root) / (COLOUR_FILE + ".tmp.npz")
    np.savez(tmp, bins=np.int64(config.bins), grid=np.int64(config.grid), database=database.astype(np.float16))
    os.replace(tmp, Path(map_.root) / COLOUR_FILE)
    return {"bins": config.bins, "grid": config.grid, "dim": config.dim,
            "seconds": round(time.perf_counter() - t0, 2)}


def load_colour(map_: Map) -> tuple[ColourConfig, np.ndarray] | None:
    """The map's colour settings and database layouts (N, dim) float32 (`describe_colour`), or None
    when the map has none (built before the colour cue: `dinloc train-retrieval MAP` adds it). A
    `MapError` when the file cannot be read or does not fit the map."""
    def read(f):
        config = ColourConfig(int(f["bins"]), int(f["grid"]))
        return config, np.asarray(f["database"], np.float32), config.dim

    return _read_database_file(map_, COLOUR_FILE, read, "colour layouts", ColourError)


def _read_database_file(map_: Map, name: str, read, what: str, error: type[Exception]) -> tuple | None:
    """(settings, database (N, dim) float32) from `read(npz)` -> (settings, database, dim) of
    `MAP/name`, or None when the map has no such file; a `MapError` naming the file and saying how
    to remake it when it cannot be read (`error`: the settings' own) or does not fit the map."""
    path = Path(map_.root) / name
    if not path.exists():
        return None
    try:
        with np.load(path) as f:
            settings, database, dim = read(f)
    except (OSError, ValueError, KeyError, EOFError, error) as e:
        raise MapError(f"{path}: cannot be read ({e}); run `dinloc train-retrieval {map_.root}` again") from None
    if database.shape != (len(map_.db_names), dim):
        raise MapError(f"{path}: {what} {database.shape} do not fit the map's {len(map_.db_names)} images of "
                       f"{dim}-D; run `dinloc train-retrieval {map_.root}` again")
    return settings, database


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


def vlad_if_any(map_: Map) -> tuple[VladCodebook, np.ndarray] | None:
    """`load_vlad` for learned retrieval, with a warning when the map has a head but no VLAD (trained
    before the VLAD cue): retrieval then uses the head alone, as it did then."""
    found = load_vlad(map_)
    if found is None:
        warnings.warn(f"{map_.root}: the map's retrieval head has no VLAD of the local features beside it "
                      f"(trained before the VLAD cue): retrieving by the head alone; `dinloc train-retrieval "
                      f"{map_.root}` adds it", stacklevel=2)
    return found


def colour_if_any(map_: Map) -> tuple[ColourConfig, np.ndarray] | None:
    """`load_colour` for learned retrieval, with a warning when the map has none (trained before the
    colour cue): retrieval then goes without it, as it did then."""
    found = load_colour(map_)
    if found is None:
        warnings.warn(f"{map_.root}: the map's retrieval head has no colour layouts beside it (trained before "
                      f"the colour cue): retrieving without them; `dinloc train-retrieval {map_.root}` adds them",
                      stacklevel=2)
    return found
