"""The dataset loop of Algorithm 1: every query of a split through `Localizer.localize`, the
per-query records and resume, in this process or on Ray workers.

Results: `name qw qx qy qz tx ty tz` lines (world-to-camera), written atomically at the end;
each finished query is appended to `<results>.jsonl` as a `records.QueryRecord` (with a
failure code and message when it could not be localized), which a re-run reads to resume
where it stopped. The configuration is saved next to the results.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import asdict, fields
from pathlib import Path

import jax
import numpy as np

from dinloc_jax import distributed
from dinloc_jax.data.dataset import Dataset, load
from dinloc_jax.features.local import FeatureCache, Features
from dinloc_jax.geometry.pose import Pose, write_pose_file
from dinloc_jax.localization import stages
from dinloc_jax.localization.config import LocalizeConfig, LocalizeError
from dinloc_jax.localization.localizer import Localization, Localizer
from dinloc_jax.localization.mapping import cache_dir, load_map
from dinloc_jax.localization.records import QueryRecord, scan_records
from dinloc_jax.localization.retrieval_oracle import RetrievalOracle
from dinloc_jax.localization.variants import Variant
from dinloc_jax.locks import run_lock
from dinloc_jax.plugins import get_variant
from dinloc_jax.scoring.ranker import ranker_checksum
from dinloc_jax.scoring.scorer import Scorer


class DatasetQueries:
    """The queries of one split of a dataset, for a `Localizer`: their photos, their masks (from
    the configured segmenter, which may read the dataset: `oracle`) and their features (cached
    beside the map, `mapping.cache_dir`). Checks that the dataset fits the map."""

    def __init__(self, loc: Localizer, dataset: Dataset, split: str):
        self.loc, self.ds, self.split = loc, dataset, split
        intr, mine = loc.map.info["intrinsics"], asdict(dataset.intrinsics)
        if any(abs(float(intr[k]) - float(mine[k])) > 1e-6 for k in intr):
            raise LocalizeError(f"{dataset.root / 'intrinsics.json'}: {mine} differs from the map's {intr}")
        mseg, qseg = loc.map.config.segmenter, loc.segmenter.name
        if loc.variant.uses_masks and qseg != mseg:
            raise LocalizeError(f"{loc.map.root}: the map's database masks come from segmenter {mseg!r}, the "
                                f"queries ask for {qseg!r}; rebuild the map with --segmenter {qseg}")
        self.cache = FeatureCache(cache_dir(loc.map.root, dataset.root), loc.map.config.features,
                                  writable=loc.write_caches)
        self.oracle = RetrievalOracle(dataset, split, loc.db_names) if loc.config.retrieval == "oracle" else None

    def features(self, name: str, rgb: np.ndarray) -> Features:
        """The query's local features, from the cache or extracted (and stored)."""
        key = f"{self.split}/{name}"
        feat = self.cache.get(key)
        if feat is None:
            feat = self.loc.extractor.extract(rgb)
            self.loc.store(self.cache, key, feat)
        return feat

    def inputs(self, name: str, gamma: int | None = None) -> tuple[np.ndarray, stages.QueryMasks | None, Features]:
        """(rgb, masks or None when the variant uses none, features) of query `name`; raises
        `stages.StageFailure` (unreadable image, wrong size, no masks)."""
        rgb = stages.read_query(self.ds, self.split, name, self.loc.size)
        qm = None
        if self.loc.variant.uses_masks:
            qm = stages.segment_query(self.loc.segmenter, self.ds, self.split, name, rgb,
                                      self.loc.config.gamma if gamma is None else gamma)
        return rgb, qm, self.features(name, rgb)

    def key(self, index: int) -> jax.Array:
        """The RANSAC key of the query at `index` of the split (the same on any worker)."""
        return jax.random.fold_in(jax.random.PRNGKey(self.loc.config.seed), index)

    def localize(self, index: int, name: str, keep_renders: bool = False) -> Localization:
        """Query `name` (at `index` of the split) through `Localizer.localize`; failures as codes."""
        t0 = time.perf_counter()
        try:
            rgb, qm, feat = self.inputs(name)
        except stages.StageFailure as e:
            return Localization(failure=e.code, reason=e.message)
        seconds = time.perf_counter() - t0          # reading, segmenting, cached features
        retrieved = self.oracle.retrieve(name, self.loc.config.retrieval_k) if self.oracle else None
        out = self.loc.localize(rgb, masks=qm, key=self.key(index), features=feat, keep_renders=keep_renders,
                                retrieved=retrieved)
        out.timings["segmentation"] = out.timings.get("segmentation", 0.0) + seconds
        return out

    def record(self, index: int, name: str) -> QueryRecord:
        """`localize` as a jsonl record; an unexpected error becomes a failure record (one bad
        query must not end the run)."""
        try:
            return self.localize(index, name).to_record(name)
        except Exception as e:
            return QueryRecord(name, failure="error", reason=f"error: {type(e).__name__}: {e}")


def _queries_on_worker(map_, dataset_root: str, split: str, config: LocalizeConfig, scorer: Scorer | None):
    ds = load(dataset_root, splits=(split,), check_files=False)
    return DatasetQueries(Localizer(map_, config, scorer=scorer, write_caches=False), ds, split)


def _localize_on_worker(queries: DatasetQueries, item: tuple[int, str]):
    queries.loc.fresh = {}
    return queries.record(*item), queries.loc.fresh


def _records(map_, ds, split: str, config: LocalizeConfig, todo: list[tuple[int, str]], progress: bool,
             workers: int, ray_address: str | None, scorer: Scorer | None):
    """Yields the record of each (index, name) in `todo`: in this process, or from Ray actors
    that each hold the map (one object-store copy) and its compiled kernels; the features they
    extract are written to the caches here."""
    from tqdm import tqdm

    desc = f"localize {split} ({config.variant})"
    if not distributed.wanted(workers, ray_address):
        queries = DatasetQueries(Localizer(map_, config, scorer=scorer), ds, split)
        for k, name in tqdm(todo, desc=desc, unit="query", disable=not progress):
            yield queries.record(k, name)
        return
    backend = map_.config.features
    caches = {c.path: c for c in (FeatureCache(cache_dir(map_.root, ds.root), backend),
                                  FeatureCache(cache_dir(map_.root, Path(map_.info["dataset"])), backend))}
    with distributed.ray_session(workers, ray_address):
        if scorer is not None:
            distributed.ship_code_by_value(scorer.fn, scorer.gate.fn if scorer.gate is not None else None)
        for _, (rec, fresh) in distributed.run_pool(_queries_on_worker, (map_, str(ds.root), split, config, scorer),
                                                    _localize_on_worker, todo, workers=workers,
                                                    address=ray_address, desc=desc, unit="query",
                                                    progress=progress):
            for (path, key), feat in fresh.items():
                caches[path].put_many({key: feat})
            yield rec


def _same_settings(old: dict, new: dict) -> bool:
    """Whether an earlier run's settings file `old` is `new`'s: a setting the earlier version did not
    have counts as equal when `new` has it at the value the earlier run behaved as: its default, or
    for the VLAD and colour weights of learned retrieval, 0 (learned retrieval had neither before its weight)."""
    defaults = {"config": {f.name: f.default for f in fields(LocalizeConfig)},
                "variant": {f.name: f.default for f in fields(Variant)}}
    if isinstance(new.get("config"), dict) and new["config"].get("retrieval") in ("learned", "auto"):
        defaults["config"]["retrieval_vlad_weight"] = 0.0
        defaults["config"]["retrieval_colour_weight"] = 0.0
    if not isinstance(old, dict) or set(old) != set(new):
        return False
    for key, value in new.items():
        if key in defaults and isinstance(old[key], dict) and isinstance(value, dict):
            missing = set(value) - set(old[key])
            if any(value[k] != defaults[key].get(k, object()) for k in missing) or \
                    {**old[key], **{k: value[k] for k in missing}} != value:
                return False
        elif old[key] != value:
            return False
    return True


def _resume(log: Path, cfg_path: Path, meta: dict) -> dict[str, QueryRecord]:
    """The records of an earlier run with the same settings (else none, and its jsonl removed,
    with a warning saying why); the jsonl is rewritten with only its valid records (a line cut by
    a kill or damaged is dropped, and its query runs again). Writes the settings beside the results."""
    done: dict[str, QueryRecord] = {}
    same = False
    if log.exists():
        try:
            same = _same_settings(json.loads(cfg_path.read_text()), meta)
            why = f"were made with other settings (by {cfg_path})"
        except (OSError, ValueError) as e:
            why = f"have no readable settings file {cfg_path} ({type(e).__name__})"
        if not same:
            warnings.warn(f"{log}: the earlier records {why}: starting over", stacklevel=3)
    if same:
        done, bad = scan_records(log)
        if bad:
            warnings.warn(f"{log}: {len(bad)} line(s) are not valid records (first: line {bad[0][0]}, {bad[0][1]}): "
                          f"their queries run again", stacklevel=3)
        tmp_log = log.with_name(log.name + ".tmp")
        tmp_log.write_text("".join(rec.to_json() + "\n" for rec in done.values()))
        tmp_log.replace(log)
    else:
        log.unlink(missing_ok=True)
    tmp_cfg = cfg_path.with_name(cfg_path.name + ".tmp")
    tmp_cfg.write_text(json.dumps(meta, indent=1))
    tmp_cfg.replace(cfg_path)
    return done


def localize(map_root: str | Path, dataset_root: str | Path, split: str, out: str | Path,
             config: LocalizeConfig = LocalizeConfig(), *, progress: bool = True, limit: int | None = None,
             workers: int = 1, ray_address: str | None = None, scorer: Scorer | None = None) -> dict:
    """Localizes every image of `split` in `dataset_root` against the map; writes `out`
    (results), `out`.jsonl (per-query records, resumable) and `out`.config.json. Returns a
    summary with counts and the per-stage time totals. With `workers` > 1 (or a Ray cluster
    `ray_address`) queries are sharded across Ray actors; the results file and the records (but
    their timings and their order in the jsonl) are the same as with one worker (each query's
    RANSAC key comes from its index, not its worker). `scorer`: a `Scorer` object used instead of
    the configured one (it travels to Ray workers by pickling)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ds = load(dataset_root, splits=(split,), check_files=False)
    map_ = load_map(map_root)
    names = ds[split].names[:limit] if limit else ds[split].names
    log = out.with_name(out.name + ".jsonl")
    cfg_path = out.with_name(out.name + ".config.json")
    meta = {"config": asdict(config), "variant": asdict(get_variant(config.variant)),
            "map": str(Path(map_root).resolve()), "dataset": str(ds.root.resolve()), "split": split}
    if scorer is not None:
        meta["scorer_object"] = scorer.name
    ranker = config.ranker or get_variant(config.variant).ranker
    for key, ckpt in (("ranker_sha1", ranker), ("prune_sha1", config.prune)):
        if ckpt:                        # the checkpoint's content, not only its name (a shipped one can change)
            meta[key] = ranker_checksum(ckpt)
    with run_lock(out, "dinloc localize"):
        done = _resume(log, cfg_path, meta)
        todo = [(k, n) for k, n in enumerate(names) if n not in done]
        if todo:
            with open(log, "a") as f:
                for rec in _records(map_, ds, split, config, todo, progress, workers, ray_address, scorer):
                    f.write(rec.to_json() + "\n")
                    f.flush()
                    os.fsync(f.fileno())
                    done[rec.name] = rec
        write_pose_file(out, [(n, Pose(np.asarray(done[n].R), np.asarray(done[n].t))) for n in names
                              if done[n].localized])
    totals: dict[str, float] = {}
    for n in names:
        for k, v in done[n].timings.items():
            totals[k] = totals.get(k, 0.0) + v
    failed = {n: done[n].reason for n in names if not done[n].localized}
    codes = {n: done[n].failure for n in names if not done[n].localized}
    return {"queries": len(names), "localized": len(names) - len(failed), "failed": failed, "failure_codes": codes,
            "stage_seconds": totals}
