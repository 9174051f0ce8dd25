"""The offline map (Algorithm 1, map building): database features and global descriptors,
database-pair matching over retrieval, epipolar verification by the known poses (paper Eq. 3),
tracks (connected components of verified matches) with lengths, a 3D point per keypoint and per
track from the depth maps, and a coloured TSDF mesh. Saved to a folder and reloaded exactly.

Map folder: `map.json` (config, source dataset, intrinsics, counts), `map.npz` (arrays),
`mesh.npz` (vertices, faces, colours), `mesh.ply` (for viewers), `cache/` (HDF5 features).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dinloc_jax import distributed
from dinloc_jax.data.dataset import load
from dinloc_jax.features.local import Extractor, FeatureCache, extract_split
from dinloc_jax.features.retrieval import GlobalDescriptor, describe_split, top_k
from dinloc_jax.geometry.epipolar import verify_matches
from dinloc_jax.geometry.tsdf import Volume, empty_volume, extract_mesh
from dinloc_jax.localization.map_masks import maskless_images, segment_database
from dinloc_jax.localization.map_reuse import copy_mesh, extend_source, reusable_source
from dinloc_jax.localization.map_store import (  # noqa: F401
    FORMAT_VERSION,
    Map,
    MapConfig,
    MapError,
    cache_dir,
    load_map,
)
from dinloc_jax.localization.map_tracks import track_medians, union_tracks
from dinloc_jax.localization.map_workers import (
    TSDF_SHARD_IMAGES,
    _chunks,
    _fuse_shard,
    _match_chunk,
    _matcher,
    _prefill_caches_on_ray,
    _tsdf_worker,
    match_pairs,
)
from dinloc_jax.locks import run_lock


def _verify_pairs(K, R, t, pairs, matches, keypoints_of, threshold_px, pad=None):
    """Epipolar verification (paper Eq. 3) of every pair's matches, batched in JAX."""
    import jax
    import jax.numpy as jnp


    pad = pad or max([len(m) for m in matches] + [1])
    pad = int(2 ** np.ceil(np.log2(max(pad, 16))))
    Kj = jnp.asarray(K, jnp.float32)
    fn = jax.jit(jax.vmap(lambda R1, t1, R2, t2, a, b, v: verify_matches(Kj, R1, t1, Kj, R2, t2, a, b, v,
                                                                         threshold_px)))
    out = []
    chunk = 64
    for s in range(0, len(pairs), chunk):
        ps, ms = pairs[s:s + chunk], matches[s:s + chunk]
        n = len(ps)
        a = np.zeros((chunk, pad, 2), np.float32)
        b = np.zeros((chunk, pad, 2), np.float32)
        v = np.zeros((chunk, pad), bool)
        for k, ((i, j), m) in enumerate(zip(ps, ms)):
            a[k, :len(m)] = keypoints_of(i)[m[:, 0]]
            b[k, :len(m)] = keypoints_of(j)[m[:, 1]]
            v[k, :len(m)] = True
        ii = np.array([p[0] for p in ps] + [0] * (chunk - n))
        jj = np.array([p[1] for p in ps] + [0] * (chunk - n))
        ok = np.asarray(fn(jnp.asarray(R[ii], jnp.float32), jnp.asarray(t[ii], jnp.float32),
                           jnp.asarray(R[jj], jnp.float32), jnp.asarray(t[jj], jnp.float32), a, b, v))
        out.extend(ok[k, :len(m)] for k, m in enumerate(ms))
    return out


def _world_points(K: np.ndarray, R: np.ndarray, t: np.ndarray, u: np.ndarray, v: np.ndarray,
                  z: np.ndarray) -> np.ndarray:
    """World points (N, 3) of pixels (u, v) at z-depth z (m) seen by the camera (K, R, t)."""
    x_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return (x_cam - t) @ R            # R^T (x_cam - t)


def _keypoint_xyz(kp: np.ndarray, depth: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World points (N, 3) of keypoints from the nearest depth pixel; NaN without depth."""
    h, w = depth.shape
    px = np.clip(np.rint(kp).astype(int), 0, [w - 1, h - 1])
    z = depth[px[:, 1], px[:, 0]].astype(np.float64)
    X = _world_points(K, R, t, kp[:, 0], kp[:, 1], z)
    X[z <= 0] = np.nan
    return X.astype(np.float32)



def default_segmenter(dataset_root: str | Path) -> str:
    """The database segmenter a dataset calls for: `oracle` (its own ground-truth masks) when its
    db split has instance masks, else `none` (real recordings: `dinloc convert` writes no masks)."""
    return "oracle" if (Path(dataset_root) / "db" / "instances").is_dir() else "none"


def build_map(dataset_root: str | Path, out: str | Path, config: MapConfig = MapConfig(), *,
              progress: bool = True, force: bool = False, workers: int = 1, ray_address: str | None = None,
              reuse: bool = True, train_head: bool = True) -> Map:
    """Builds the map of `dataset_root`'s `db` split into the folder `out` (written atomically:
    a temp folder renamed at the end). Returns the loaded map.

    With `workers` > 1 (or a Ray cluster `ray_address`), features, global descriptors, pair
    matching and TSDF fusion run as Ray tasks; every array of the map is identical to the
    one-process map (the TSDF is always fused in fixed shards of TSDF_SHARD_IMAGES images, summed
    in shard order, whoever fuses them). On a densified dataset (`dinloc densify`) with `reuse`,
    the real images' part is taken from the map the views were rendered from when it fits
    (`map_reuse`: same settings and real images); `train_head=False` skips the retrieval head."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(run_lock(out, "dinloc build-map"))
        if distributed.wanted(workers, ray_address):
            stack.enter_context(distributed.ray_session(workers, ray_address))
        map_ = _build_map(dataset_root, out, config, progress, force, workers, ray_address, reuse)
        if train_head:
            _train_head(out, progress)
        return map_


def _train_head(out: str | Path, progress: bool) -> None:
    """The map's learned retrieval head (`retrieval_training.train_retrieval`), or a warning when
    the map is too small to learn one (localizing with retrieval "learned" then says so)."""
    from dinloc_jax.localization.retrieval_training import train_retrieval

    try:
        train_retrieval(out, progress=progress)
    except MapError as e:
        warnings.warn(f"no learned retrieval head: {e}", stacklevel=3)


def _build_map(dataset_root, out, config: MapConfig, progress: bool, force: bool, workers: int,
               ray_address: str | None, reuse: bool = True) -> Map:
    on_ray = distributed.wanted(workers, ray_address)

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not force:
        if (out / "map.json").exists():
            raise MapError(f"{out} already holds a map; pass force=True (--force) to rebuild it")
        raise MapError(f"{out} exists and is not empty")
    ds = load(dataset_root, splits=("db",))
    db = ds["db"]
    W, H = ds.intrinsics.width, ds.intrinsics.height
    _check_image_sizes(db.root, db.names, (W, H))
    timings = {}
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    # Caches are kept in the final folder's cache/ when rebuilding (a second run skips extraction).
    cdir = cache_dir(tmp, ds.root)
    old_cache = cache_dir(out, ds.root)
    if old_cache.exists():
        shutil.copytree(old_cache, cdir)
    else:
        _seed_cache_from_source_map(ds.root, cdir)
    try:
        t0 = time.perf_counter()
        if on_ray:
            _prefill_caches_on_ray(ds, db.names, config, cdir, workers, ray_address, progress)
        extractor = Extractor(config.features, config.max_keypoints)
        feats = extract_split(extractor, ds, "db", db.names, FeatureCache(cdir, config.features), progress)
        timings["features"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        gdesc = describe_split(GlobalDescriptor(config.retrieval_width), ds, "db", db.names,
                               cdir / "global-efficientnet_lite0.h5", progress)
        timings["retrieval"] = time.perf_counter() - t0

        # Rendered views (`dinloc densify`) are indexed but neither pair-matched nor fused: their
        # depth is the mesh's own, their content the real images'. Their source map has the rest.
        real = np.array([n not in db.virtual for n in db.names])
        source, why = reusable_source(ds.root, config, [n for n, r in zip(db.names, real) if r]) \
            if reuse and not real.all() else (None, "")
        if not real.all() and source is None and progress:
            print(f"the real images' part is rebuilt ({why or 'reuse=False'})")
        if source is not None:
            arrays, info = _extend_source(ds, source, real, feats, gdesc, config, timings, progress)
            copy_mesh(source, tmp)
        else:
            arrays, info = _full_map(ds, real, feats, gdesc, config, timings, on_ray, workers, ray_address,
                                     extractor, tmp, progress)
        info = dict(format=FORMAT_VERSION, dataset=str(ds.root.resolve()), config=asdict(config),
                    intrinsics=asdict(ds.intrinsics), num_images=len(db),
                    num_keypoints=int(len(arrays["keypoints"])), **info, timings=timings,
                    num_virtual=int((~real).sum()))
        np.savez(tmp / "map.npz", **arrays)
        (tmp / "map.json").write_text(json.dumps(info, indent=1))
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return load_map(out)


def _extend_source(ds, source, real: np.ndarray, feats: dict, gdesc: np.ndarray, config: MapConfig,
                   timings: dict, progress: bool) -> tuple[dict, dict]:
    """The map of a densified dataset from its source map (`map_reuse`): only the virtual views'
    masks and points are computed."""
    db, K = ds["db"], ds.intrinsics.K
    new = np.nonzero(~real)[0]
    t0 = time.perf_counter()
    masks = segment_database(ds, [db.names[i] for i in new], lambda n: feats[n].keypoints, config, progress,
                             maskless_images(db, config.segmenter))
    timings["segmentation"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    xyz = [_keypoint_xyz(feats[db.names[i]].keypoints, ds.read_depth("db", db.names[i]), K, db.R[i], db.t[i])
           for i in new]
    arrays, counts = extend_source(source, real, [feats[n].keypoints for n in db.names], gdesc, xyz, masks,
                                   db.names, db.R, db.t)
    timings["points_bounds"] = time.perf_counter() - t0
    return arrays, {**counts, "reused_from": str(source.root)}


def _full_map(ds, real: np.ndarray, feats: dict, gdesc: np.ndarray, config: MapConfig, timings: dict, on_ray: bool,
              workers: int, ray_address: str | None, extractor, tmp: Path, progress: bool) -> tuple[dict, dict]:
    """Masks, pairs, verification, tracks, points and the TSDF mesh (written to `tmp`) of the
    database; returns the map arrays and the counts for map.json."""
    from tqdm import tqdm

    db, K = ds["db"], ds.intrinsics.K
    W, H = ds.intrinsics.width, ds.intrinsics.height
    t0 = time.perf_counter()
    db_masks = segment_database(ds, db.names, lambda n: feats[n].keypoints, config, progress,
                                maskless_images(db, config.segmenter))
    timings["segmentation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    real_idx = np.nonzero(real)[0]
    near = real_idx[top_k(gdesc[real_idx], gdesc[real_idx], config.pairs_per_image, exclude_self=True)]
    pairs = sorted({(min(i, j), max(i, j)) for i, row in zip(real_idx.tolist(), near.tolist()) for j in row})
    if on_ray:
        jobs = _chunks([(db.names[i], db.names[j]) for i, j in pairs], 64)
        matches = [m for chunk in distributed.run_ordered(
            _matcher, (config.features, config.max_keypoints, feats, (W, H)), _match_chunk, jobs,
            workers=workers, address=ray_address, desc="match db pairs", unit="pair", progress=progress,
            weights=[len(j) for j in jobs]) for m in chunk]
    else:
        with tqdm(total=len(pairs), desc="match db pairs", unit="pair", disable=not progress) as bar:
            matches = match_pairs(extractor, feats, [(db.names[i], db.names[j]) for i, j in pairs], (W, H),
                                  bar.update)
    timings["pair_matching"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    counts = np.array([len(feats[n]) for n in db.names])
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    keypoints = np.concatenate([feats[n].keypoints for n in db.names]).astype(np.float32)
    verified = _verify_pairs(K, db.R, db.t, pairs, matches,
                             lambda i: feats[db.names[i]].keypoints, config.epipolar_threshold_px,
                             pad=config.max_keypoints)
    edges = [np.stack([offsets[i] + m[ok, 0], offsets[j] + m[ok, 1]], 1)
             for (i, j), m, ok in zip(pairs, matches, verified)]
    edges = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    image_of = np.repeat(np.arange(len(db)), counts)
    track, length, num_tracks = union_tracks(len(keypoints), image_of, edges)
    timings["verification_tracks"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    s = config.tsdf_stride
    K_s = np.diag([1.0 / s, 1.0 / s, 1.0]) @ K
    kp_xyz = np.zeros((len(keypoints), 3), np.float32)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i, name in enumerate(tqdm(db.names, desc="read depth", unit="img", disable=not progress)):
        depth = ds.read_depth("db", name)        # sizes checked up front (_check_image_sizes)
        kp_xyz[offsets[i]:offsets[i + 1]] = _keypoint_xyz(feats[name].keypoints, depth, K, db.R[i], db.t[i])
        d = depth[::s, ::s]
        v, u = np.nonzero(d > 0)
        if len(u) and real[i]:
            X = _world_points(K_s, db.R[i], db.t[i], u, v, d[v, u])
            lo, hi = np.minimum(lo, X.min(0)), np.maximum(hi, X.max(0))
    track_xyz = track_medians(track, kp_xyz, num_tracks)
    timings["points_bounds"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    margin = 2 * config.voxel_size
    volume = empty_volume(lo - margin, hi + margin, config.voxel_size)
    grid = (volume.origin, volume.voxel_size, tuple(int(d) for d in volume.weight.shape), K_s, s)
    shards = [real_idx[b:b + TSDF_SHARD_IMAGES] for b in range(0, len(real_idx), TSDF_SHARD_IMAGES)]
    jobs = [(db.R[sh], db.t[sh], [db.names[i] for i in sh]) for sh in shards]
    if on_ray:
        results = distributed.run_pool(_tsdf_worker, (grid, str(ds.root)), _fuse_shard, jobs, workers=workers,
                                       address=ray_address, desc="TSDF fusion", unit="img", progress=progress,
                                       weights=[len(j[2]) for j in jobs])
    else:
        results = ((k, _fuse_shard((grid, ds), job)) for k, job in
                   enumerate(tqdm(jobs, desc="TSDF fusion", unit="shard", disable=not progress)))
    pending, nxt = {}, 0
    for k, parts in results:                  # summed in shard order, whatever order they finish in
        pending[k] = parts
        while nxt in pending:
            ts, wt, cs = pending.pop(nxt)
            volume = Volume(volume.origin, volume.voxel_size, volume.tsdf_sum + ts, volume.weight + wt,
                            volume.color_sum + cs)
            nxt += 1
    timings["tsdf_fusion"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    vertices, faces, colors = extract_mesh(volume)
    timings["mesh"] = time.perf_counter() - t0

    arrays = dict(db_names=np.array(db.names), R=db.R.astype(np.float64), t=db.t.astype(np.float64),
                  global_desc=gdesc, kp_offsets=offsets, keypoints=keypoints, kp_xyz=kp_xyz,
                  kp_track=track, kp_track_length=length, track_xyz=track_xyz, **db_masks)
    if len(faces):
        import trimesh

        trimesh.Trimesh(vertices, faces, vertex_colors=colors, process=False).export(tmp / "mesh.ply")
    np.savez(tmp / "mesh.npz", vertices=vertices, faces=faces, colors=colors)
    return arrays, dict(num_pairs=len(pairs), num_verified_matches=int(len(edges)), num_tracks=int(num_tracks),
                        tracks_length_ge3=int(len(np.unique(track[(track >= 0) & (length >= 3)]))),
                        mesh_faces=int(len(faces)), volume_dims=list(volume.weight.shape))


def _seed_cache_from_source_map(dataset_root: Path, cdir: Path) -> None:
    """A densified dataset (`dinloc densify`) links the real images of the dataset its source map was
    built from: that map's feature caches (keyed by image name) hold their features already."""
    info = dataset_root / "densify.json"
    if not info.exists():
        return
    try:
        meta = json.loads(info.read_text())
        source = cache_dir(Path(meta["map"]), Path(meta["source"]))
    except (ValueError, KeyError, TypeError):
        return
    if source.is_dir():
        shutil.copytree(source, cdir, dirs_exist_ok=True)


def _check_image_sizes(split_root: Path, names: list[str], size: tuple[int, int]) -> None:
    """Fails fast (before any extraction) on an RGB or depth image whose (width, height) is not `size`;
    reads only the PNG headers."""
    from PIL import Image

    for sub in ("rgb", "depth"):
        for name in names:
            path = split_root / sub / f"{name}.png"
            try:
                with Image.open(path) as im:
                    found = im.size
            except OSError as e:
                raise MapError(f"{path}: cannot be read ({e})") from None
            if found != size:
                raise MapError(f"{path}: size {found}, expected {size} from intrinsics.json")


