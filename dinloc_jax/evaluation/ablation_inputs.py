"""The setting-independent inputs of the batched ablation, one query each (`Localizer.front`:
masks, retrieval, raw matches), cached as .npz beside the ablation's output."""

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dinloc_jax.localization import stages
from dinloc_jax.threads import single_threaded_blas

GRID_FIELDS = ("gamma", "delta", "min_track_length", "pnp_threshold_px", "candidates", "pnp_hypotheses",
               "selection_tolerance")
CACHE_VERSION = 1


class QueryInputs(NamedTuple):
    """The setting-independent part of one query. failure: '' or a `stages.FAILURE_CODES` code
    (then only `reason` is meaningful); instances (H, W) uint8 and category (M,) int32 before
    the small-mask reassignment, dynamic (H, W) bool (empty arrays for a variant without masks);
    retrieved (k,) int64; raw: `stages.RawMatches`."""
    name: str
    failure: str
    reason: str
    instances: np.ndarray
    category: np.ndarray
    dynamic: np.ndarray
    retrieved: np.ndarray
    raw: stages.RawMatches | None


# ------------------------------------------------------------------------------------- inputs
def prepare_query(queries, name: str) -> QueryInputs:
    """Runs the setting-independent half of one query (`Localizer.front`) for a
    `pipeline.DatasetQueries`; masks are reassigned with gamma 0 (the grid applies its own)."""
    empty = np.zeros((0, 0), np.uint8)
    try:
        rgb, qm, feat = queries.inputs(name, gamma=0)
        front = queries.loc.front(rgb, masks=qm, features=feat, gamma=0)
    except stages.StageFailure as e:
        return QueryInputs(name, e.code, e.message, empty, np.zeros(0, np.int32), empty.astype(bool),
                           np.zeros(0, np.int64), None)
    if qm is None:
        inst, cat, dyn = empty, np.zeros(0, np.int32), empty.astype(bool)
    else:
        inst, cat, dyn = qm.instances, qm.category.astype(np.int32), qm.dynamic
    return QueryInputs(name, "", "", inst, cat, dyn, np.asarray(front.retrieved.indices, np.int64), front.raw)


def save_inputs(path: Path, q: QueryInputs) -> None:
    """Writes one query's inputs as .npz atomically."""
    arrays = {"name": np.array(q.name), "failure": np.array(q.failure), "reason": np.array(q.reason),
              "instances": q.instances, "category": q.category, "dynamic": q.dynamic, "retrieved": q.retrieved}
    if q.raw is not None:
        arrays.update({f"raw_{k}": v for k, v in q.raw._asdict().items()})
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_inputs(path: Path) -> QueryInputs:
    with np.load(path, allow_pickle=False) as z:
        raw = None
        if "raw_uv" in z:
            raw = stages.RawMatches(*(z[f"raw_{k}"] for k in stages.RawMatches._fields))
        return QueryInputs(str(z["name"]), str(z["failure"]), str(z["reason"]), z["instances"], z["category"],
                           z["dynamic"], z["retrieved"], raw)


def cached_inputs(queries, names: list[str], cache: Path, progress: bool = True) -> list[QueryInputs]:
    """Inputs of every query of a `pipeline.DatasetQueries`, from `cache` where present and valid
    (same map, dataset, split and setting-independent config), else computed and written."""
    from tqdm import tqdm

    loc, split = queries.loc, queries.split
    cfg = loc.config
    meta = {"version": CACHE_VERSION, "map": str(Path(loc.map.root).resolve()),
            "dataset": str(queries.ds.root.resolve()), "split": split, "variant": cfg.variant,
            "retrieval_k": cfg.retrieval_k, "max_correspondences": cfg.max_correspondences, "segmenter": cfg.segmenter}
    cache.mkdir(parents=True, exist_ok=True)
    meta_path = cache / "inputs.json"
    if not meta_path.exists() or json.loads(meta_path.read_text()) != meta:
        for f in cache.glob("*.npz"):
            f.unlink()
        meta_path.write_text(json.dumps(meta, indent=1))
    out = []
    for name in tqdm(names, desc="ablation inputs", unit="query", disable=not progress):
        path = cache / f"{name}.npz"
        if path.exists():
            try:
                out.append(load_inputs(path))
                continue
            except (OSError, ValueError, KeyError):
                path.unlink()
        with single_threaded_blas():
            q = prepare_query(queries, name)
        save_inputs(path, q)
        out.append(q)
    return out


class SettingResult(NamedTuple):
    """One setting's answer for one query: R (3, 3), t (3,) or None with the failure code."""
    R: np.ndarray | None
    t: np.ndarray | None
    failure: str
    num_inliers: int
