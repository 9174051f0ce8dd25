"""The work items of map building that run in a pool (in this process or on Ray actors):
feature extraction and description of database chunks, pair matching, TSDF fusion of fixed shards
(so the sums, and the map, do not depend on the number of workers)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from dinloc_jax import distributed
from dinloc_jax.data.dataset import load
from dinloc_jax.features.local import Extractor, FeatureCache, match_many
from dinloc_jax.features.retrieval import GlobalDescriptor
from dinloc_jax.geometry.tsdf import Volume, integrate
from dinloc_jax.localization.map_store import (  # noqa: F401
    FORMAT_VERSION,
    Map,
    MapConfig,
    MapError,
    cache_dir,
    load_map,
)
from dinloc_jax.locks import shared_file

TSDF_SHARD_IMAGES = 144      # images fused into one partial volume; fixed, so the sums do not depend on workers


TSDF_BATCH = 36


def _fuse_shard(state: tuple, job: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One TSDF shard: its db images (job = (R (n,3,3), t (n,3), names)) read at the grid's
    stride and fused, in batches of TSDF_BATCH, into an empty volume of the map's grid; state =
    (grid (origin, voxel size, dims, K at the stride, stride), dataset). Returns the shard's
    (tsdf_sum, weight, color_sum). The images are read where the shard is fused, so only the
    shards in flight are in memory (at the paper preset's 1344 x 756 all of them would be 1.8 MB
    an image) and the driver reads none of them."""

    (origin, voxel, dims, K_s, s), ds = state
    R, t, names = job
    vol = Volume(origin, voxel, np.zeros(dims, np.float32), np.zeros(dims, np.float32),
                 np.zeros((*dims, 3), np.float32))
    for b in range(0, len(R), TSDF_BATCH):
        sl = slice(b, b + TSDF_BATCH)
        depths = np.stack([ds.read_depth("db", n)[::s, ::s] for n in names[sl]])
        rgbs = np.stack([ds.read_rgb("db", n)[::s, ::s] for n in names[sl]])
        vol = integrate(vol, K_s, R[sl], t[sl], depths, rgbs)
    return vol.tsdf_sum, vol.weight, vol.color_sum


def _tsdf_worker(grid: tuple, root: str) -> tuple:

    return grid, load(root, splits=("db",), check_files=False)


def _dataset_worker(kind: str, root: str, features: str, max_keypoints: int, retrieval_width: int):

    ds = load(root, splits=("db",), check_files=False)
    describe = Extractor(features, max_keypoints).extract if kind == "features" else GlobalDescriptor(retrieval_width)
    return ds, describe


def _describe_chunk(state, names: list[str]) -> dict:
    ds, describe = state
    return {n: describe(ds.read_rgb("db", n)) for n in names}


def _matcher(features: str, max_keypoints: int, feats: dict, size: tuple[int, int]):

    return Extractor(features, max_keypoints), feats, size


def _match_chunk(state, pairs: list[tuple[str, str]]) -> list:
    extractor, feats, size = state
    return match_pairs(extractor, feats, pairs, size)


def match_pairs(extractor: Extractor, feats: dict, pairs: list[tuple[str, str]], size: tuple[int, int],
                done=None) -> list:
    """Matches (M, 2) int32 of each name pair (a, b), in order; consecutive pairs with the same a run
    as one batch (`match_many`: `batched_mutual_nearest_neighbours` for the mutual-nearest-neighbour
    backends, the same matches as pair by pair). `done(n)`, optional, is told of each batch's n pairs."""
    out = []
    for a, group in itertools.groupby(pairs, key=lambda p: p[0]):
        others = [feats[b] for _, b in group]
        out.extend(match_many(extractor, feats[a], others, size))
        if done is not None:
            done(len(others))
    return out


def _chunks(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _prefill_caches_on_ray(ds, names: list[str], config: MapConfig, cdir: Path, workers: int, address: str | None,
                           progress: bool) -> None:
    """Features and global descriptors of the database images missing from the caches, computed
    by Ray workers (16 images an item) and written by this process."""
    cache = FeatureCache(cdir, config.features)
    jobs = _chunks([n for n in names if cache.get(f"db/{n}") is None], 16)
    args = (str(ds.root), config.features, config.max_keypoints, config.retrieval_width)
    for _, got in distributed.run_pool(_dataset_worker, ("features", *args), _describe_chunk, jobs,
                                       workers=workers, address=address, desc="features db", unit="img",
                                       progress=progress, weights=[len(c) for c in jobs]):
        cache.put_many({f"db/{k}": v for k, v in got.items()})
    gpath = cdir / "global-efficientnet_lite0.h5"
    gpath.parent.mkdir(parents=True, exist_ok=True)
    with shared_file(gpath, "a") as f:
        jobs = _chunks([n for n in names if f"db/{n}" not in f], 16)
    for _, got in distributed.run_pool(_dataset_worker, ("retrieval", *args), _describe_chunk, jobs,
                                       workers=workers, address=address, desc="retrieval db", unit="img",
                                       progress=progress, weights=[len(c) for c in jobs]):
        with shared_file(gpath, "a") as f:
            for k, v in got.items():
                f[f"db/{k}"] = v
