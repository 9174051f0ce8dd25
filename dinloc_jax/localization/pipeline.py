"""Online localization, paper Algorithm 1, end to end: the stages of `stages` called in the
paper's order for every query of a split, the per-query records and resume.

Results: `name qw qx qy qz tx ty tz` lines (world-to-camera), written atomically at the end;
each finished query is appended to `<results>.jsonl` as a `records.QueryRecord` (with a
failure code and message when it could not be localized), which a re-run reads to resume
where it stopped. The configuration is saved next to the results.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import numpy as np

from dinloc_jax.geometry.pose import Pose, write_pose_file
from dinloc_jax.localization import stages
from dinloc_jax.localization.records import Candidate, QueryRecord, read_records
from dinloc_jax.localization.variants import VARIANTS, get_variant
from dinloc_jax.threads import single_threaded_blas


@dataclass(frozen=True)
class LocalizeConfig:
    variant: str = "inloc"
    retrieval_k: int = 10            # database images per query (k)
    candidates: int = 10             # poses verified by rendering (l)
    gamma: int = 400                 # px, query masks smaller than this become static (paper: 'gamma')
    delta: float = 3e-5              # beta threshold for unknown masks (ratio form, see masks.py)
    min_track_length: int = 3
    pnp_threshold_px: float = 8.0
    pnp_hypotheses: int = 256        # RANSAC samples per problem (the maximum on the adaptive path)
    pnp_adaptive: bool = False       # adaptive rounds (pnp.ransac_pnp); the k problems of a query differ a lot
    pnp_confidence: float = 0.999
    max_correspondences: int = 2048  # padded size of each PnP problem
    verification_scale: float = 1 / 3
    selection_tolerance: float | None = None  # errors this close to the lowest tie -> most inliers (None: scorer's)
    segmenter: str = "oracle"
    scorer_checkpoint: str | None = None   # the learned scorers' checkpoint (None: the one shipped)
    refine: bool = False             # featuremetric refinement of the best candidates (dinloc_jax.localization.refine)
    refine_top: int = 1              # candidates refined, in selection order (1: the selected one)
    refine_keep_inliers: float = 0.95  # a refined pose must keep this share of its PnP pose's inliers
    refine_score_tolerance: float = 0.01  # a refined pose may score this much worse (the scorer's noise at cm scale)
    refine_anchors: bool = True      # the PnP inliers' reprojection cost joins the refinement's (refine.refine_pose)
    refine_features: str = "intensity"  # the refinement's dense features: "intensity" or "dsift" (refine.RefineConfig)
    verification_texture: int = 0    # database images projected onto the verification renders (0: mesh colours)
    refine_texture: int = 3          # database images projected onto the refinement's renders (0: mesh colours)
    seed: int = 0

    def __post_init__(self):
        get_variant(self.variant)

    def tolerance_for(self, scorer) -> float:
        """The selection tolerance in force with `scorer` (a `scoring.Scorer`): `selection_tolerance`,
        or the scorer's resolution when it is None."""
        return scorer.resolution if self.selection_tolerance is None else float(self.selection_tolerance)


class LocalizeError(ValueError):
    """The query dataset does not fit the map (message names the file)."""


class Localizer:
    """The shell around the stages for one (map, query dataset, config): models, caches, renderer."""

    def __init__(self, map_, dataset, config: LocalizeConfig, progress: bool = True, write_caches: bool = True):
        """`write_caches` False (a Ray worker): features missing from the caches are extracted but
        kept in `fresh` {cache key: Features} for the driver to store, never written here."""
        self.write_caches = write_caches
        self.fresh: dict = {}
        # Lazy: torch (features, retrieval) and Mitsuba (rendering) take seconds to import.
        from dinloc_jax.data.dataset import load
        from dinloc_jax.features.local import Extractor, FeatureCache
        from dinloc_jax.features.retrieval import GlobalDescriptor
        from dinloc_jax.localization.mapping import cache_dir
        from dinloc_jax.masks.segmenters import make_segmenter
        from dinloc_jax.rendering.mesh import ColoredMeshRenderer
        from dinloc_jax.scoring.scorer import make_scorer

        self.map, self.ds, self.config, self.progress = map_, dataset, config, progress
        self.variant = VARIANTS[config.variant]
        mcfg = map_.config
        intr = map_.info["intrinsics"]
        mine = asdict(dataset.intrinsics)
        if any(abs(float(intr[k]) - float(mine[k])) > 1e-6 for k in intr):
            raise LocalizeError(f"{dataset.root / 'intrinsics.json'}: {mine} differs from the map's {intr}")
        if self.variant.uses_masks and config.segmenter != mcfg.segmenter:
            raise LocalizeError(f"{map_.root}: the map's database masks come from segmenter {mcfg.segmenter!r}, "
                                f"the queries ask for {config.segmenter!r}; rebuild the map with --segmenter "
                                f"{config.segmenter}")
        self.K = dataset.intrinsics.K
        self.size = (dataset.intrinsics.width, dataset.intrinsics.height)
        self.extractor = Extractor(mcfg.features, mcfg.max_keypoints)
        self.query_cache = FeatureCache(cache_dir(map_.root, dataset.root), mcfg.features, writable=write_caches)
        self.db_cache = FeatureCache(cache_dir(map_.root, Path(map_.info["dataset"])), mcfg.features,
                                     writable=write_caches)
        self.map_ds = load(map_.info["dataset"], splits=("db",), check_files=False)
        self.describer = GlobalDescriptor(mcfg.retrieval_width)
        self.segmenter = make_segmenter(config.segmenter)
        self.renderer = ColoredMeshRenderer(map_.mesh_vertices, map_.mesh_faces, map_.mesh_colors)
        self.scorer = make_scorer(self.variant.scorer, config.scorer_checkpoint)
        self.selection_tolerance = config.tolerance_for(self.scorer)
        self.db_names = [str(n) for n in map_.db_names]
        self._db_features: dict[int, object] = {}
        self.db_images = stages.DatabaseImages(self.map_ds, self.db_names, map_.R, map_.t)

    def db_features(self, i: int):
        """Features of database image i (from the map's cache; extracted if missing), kept in memory."""
        if i not in self._db_features:
            name = self.db_names[i]
            feat = self.db_cache.get(f"db/{name}")
            if feat is None:
                feat = self.extractor.extract(self.map_ds.read_rgb("db", name))
                self._store(self.db_cache, f"db/{name}", feat)
            self._db_features[i] = feat
        return self._db_features[i]

    def _views(self, n: int):
        """A `texture_views` function giving the n database images nearest a pose (None for n = 0)."""
        return None if n <= 0 else self.db_images.nearest(n)

    def query_features(self, split: str, name: str, rgb: np.ndarray):
        feat = self.query_cache.get(f"{split}/{name}")
        if feat is None:
            feat = self.extractor.extract(rgb)
            self._store(self.query_cache, f"{split}/{name}", feat)
        return feat

    def _store(self, cache, key: str, feat) -> None:
        if self.write_caches:
            cache.put_many({key: feat})
        else:
            self.fresh[(cache.path, key)] = feat

    def localize_query(self, split: str, name: str, index: int) -> QueryRecord:
        """Localizes one query (Algorithm 1, lines 13-37); a failure is returned as a record
        with its code and message, never raised."""
        rec = QueryRecord(name)
        try:
            with single_threaded_blas():
                self._run(split, name, index, rec)
        except stages.StageFailure as e:
            rec.failure, rec.reason = e.code, e.message
        return rec

    def _run(self, split: str, name: str, index: int, rec: QueryRecord) -> None:
        cfg, var = self.config, self.variant
        clock = [time.perf_counter()]

        def tick(stage):
            now = time.perf_counter()
            rec.timings[stage] = rec.timings.get(stage, 0.0) + now - clock[0]
            clock[0] = now

        rgb = stages.read_query(self.ds, split, name, self.size)
        masks = None
        if var.uses_masks:
            masks = stages.segment_query(self.segmenter, self.ds, split, name, rgb, cfg.gamma)
        tick("segmentation")
        feat = stages.query_keypoints(self.query_features(split, name, rgb),
                                      masks if var.masks_in_matching else None, self.map.config.max_keypoints)
        tick("features")
        retrieved = stages.retrieve(self.describer, rgb, ~masks.dynamic if var.masks_in_retrieval else None,
                                    self.map.global_desc, cfg.retrieval_k)
        rec.retrieved = [self.db_names[i] for i in retrieved.indices]
        tick("retrieval")
        corr = stages.correspondences_2d3d(
            self.extractor, feat, retrieved, [self.db_features(int(i)) for i in retrieved.indices], self.map,
            masks if var.masks_in_matching else None, image_size=self.size,
            max_correspondences=cfg.max_correspondences, min_track_length=cfg.min_track_length, delta=cfg.delta)
        rec.matches = corr.num_matches.tolist()
        self.last_correspondences = corr      # for benchmarks and debugging
        tick("matching")
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), index)
        poses = stages.estimate_poses(key, corr, self.K, threshold_px=cfg.pnp_threshold_px,
                                      num_hypotheses=cfg.pnp_hypotheses, adaptive=cfg.pnp_adaptive,
                                      confidence=cfg.pnp_confidence)
        rec.inliers = poses.num_inliers.tolist()
        tick("pnp")
        order = stages.shortlist(poses, cfg.candidates)
        renders, gate_renders = stages.render_for_scorer(
            self.renderer, self.scorer, poses, order, self.K, self.size, cfg.verification_scale, cfg.candidates,
            self._views(cfg.verification_texture))
        tick("render")
        errors = stages.score_candidates(self.scorer, rgb, masks.dynamic if var.masks_in_verification else None,
                                         renders, gate_renders)
        best = stages.select_pose(poses, order, errors, self.selection_tolerance)
        tick("verification")
        rec.candidates = [Candidate(self.db_names[int(retrieved.indices[j])], int(poses.num_inliers[j]),
                                    float(e) if np.isfinite(e) else None, poses.R[j].tolist(), poses.t[j].tolist())
                          for j, e in zip(order, errors)]
        if cfg.refine:
            best = self._refine(rgb, masks.dynamic if var.masks_in_verification else None, corr, poses, order,
                                errors, rec)
            tick("refinement")
        rec.R, rec.t = best.R.tolist(), best.t.tolist()
        rec.num_inliers, rec.selected = best.num_inliers, best.index

    def _refine(self, rgb, dynamic, corr, poses, order, errors, rec: QueryRecord) -> stages.Selection:
        """Refines the `refine_top` best-scored candidates, re-scores them with the variant's scorer
        and keeps a refined pose only where its verification error is lower and it keeps at least
        `refine_keep_inliers` of its PnP pose's inliers (the 2D-3D matches anchor it: a render-based
        cost alone lets a pose drift along the mesh's blur); then selects again. The trace goes to
        `rec.refinement`."""
        from dinloc_jax.localization.refine import RefineConfig

        cfg = self.config
        ranking = stages.selection_ranking(errors, poses.num_inliers[order], self.selection_tolerance)
        top = [int(i) for i in ranking[:cfg.refine_top]]
        if not top:
            return stages.select_pose(poses, order, errors, self.selection_tolerance)
        js = order[top]
        pnp_inliers = np.stack([stages.inlier_mask(corr, j, poses.R[j], poses.t[j], self.K, cfg.pnp_threshold_px)
                                for j in js])
        anchors = (corr.uv[js], np.nan_to_num(corr.X[js]), pnp_inliers) if cfg.refine_anchors else None
        ref = stages.refine_candidates(self.renderer, rgb, dynamic, poses.R[js], poses.t[js], self.K, self.size,
                                       RefineConfig(features=cfg.refine_features), anchors=anchors,
                                       texture_views=self._views(cfg.refine_texture))
        refined = stages.PoseCandidates(ref.R, ref.t, poses.num_inliers[js], ref.success)
        renders, gate_renders = stages.render_for_scorer(
            self.renderer, self.scorer, refined, np.arange(len(js)), self.K, self.size, cfg.verification_scale,
            cfg.candidates, self._views(cfg.verification_texture))
        new_errors = stages.score_candidates(self.scorer, rgb, dynamic, renders, gate_renders)
        R, t, errs = poses.R.copy(), poses.t.copy(), np.array(errors, np.float64)
        for n, (i, j) in enumerate(zip(top, js)):
            inl_before = int(pnp_inliers[n].sum())
            inl_after = stages.count_inliers(corr, j, ref.R[n], ref.t[n], self.K, cfg.pnp_threshold_px)
            accepted = bool(ref.success[n] and np.isfinite(new_errors[n])
                            and new_errors[n] < errors[i] + cfg.refine_score_tolerance
                            and inl_after >= cfg.refine_keep_inliers * inl_before)
            rec.refinement.append({"candidate": i, "accepted": accepted, "steps": int(ref.steps[n]),
                                   "rounds": int(ref.rounds[n]), "cost_before": _num(ref.cost_before[n]),
                                   "cost_after": _num(ref.cost_after[n]), "error_before": _num(errors[i]),
                                   "error_after": _num(new_errors[n]), "inliers_before": inl_before,
                                   "inliers_after": inl_after, "R": ref.R[n].tolist(), "t": ref.t[n].tolist()})
            if accepted:
                R[j], t[j], errs[i] = ref.R[n], ref.t[n], min(errors[i], new_errors[n])
        return stages.select_pose(stages.PoseCandidates(R, t, poses.num_inliers, poses.success), order, errs,
                                  self.selection_tolerance)


def _num(x) -> float | None:
    """A float for the jsonl (None for NaN / inf)."""
    return float(x) if np.isfinite(x) else None


def _localizer_on_worker(map_, dataset_root: str, split: str, config: LocalizeConfig):
    from dinloc_jax.data.dataset import load

    ds = load(dataset_root, splits=(split,), check_files=False)
    return Localizer(map_, ds, config, progress=False, write_caches=False), split


def _localize_or_record_error(loc: Localizer, split: str, k: int, name: str) -> QueryRecord:
    try:
        return loc.localize_query(split, name, k)
    except Exception as e:          # one bad query must not end the run
        return QueryRecord(name, failure="error", reason=f"error: {type(e).__name__}: {e}")


def _localize_on_worker(state, item: tuple[int, str]):
    loc, split = state
    loc.fresh = {}
    return _localize_or_record_error(loc, split, *item), loc.fresh


def _records(map_, ds, split: str, config: LocalizeConfig, todo: list[tuple[int, str]], progress: bool,
             workers: int, ray_address: str | None):
    """Yields the record of each (index, name) in `todo`: in this process, or from Ray actors
    that each hold the map (one object-store copy) and its compiled kernels; the features they
    extract are written to the caches here."""
    from tqdm import tqdm

    from dinloc_jax import distributed

    desc = f"localize {split} ({config.variant})"
    if not distributed.wanted(workers, ray_address):
        loc = Localizer(map_, ds, config, progress)
        for k, name in tqdm(todo, desc=desc, unit="query", disable=not progress):
            yield _localize_or_record_error(loc, split, k, name)
        return
    from dinloc_jax.features.local import FeatureCache
    from dinloc_jax.localization.mapping import cache_dir

    backend = map_.config.features
    caches = {c.path: c for c in (FeatureCache(cache_dir(map_.root, ds.root), backend),
                                  FeatureCache(cache_dir(map_.root, Path(map_.info["dataset"])), backend))}
    with distributed.ray_session(workers, ray_address):
        for _, (rec, fresh) in distributed.run_pool(_localizer_on_worker, (map_, str(ds.root), split, config),
                                                    _localize_on_worker, todo, workers=workers,
                                                    address=ray_address, desc=desc, unit="query",
                                                    progress=progress):
            for (path, key), feat in fresh.items():
                caches[path].put_many({key: feat})
            yield rec


def localize(map_root: str | Path, dataset_root: str | Path, split: str, out: str | Path,
             config: LocalizeConfig = LocalizeConfig(), *, progress: bool = True, limit: int | None = None,
             workers: int = 1, ray_address: str | None = None) -> dict:
    """Localizes every image of `split` in `dataset_root` against the map; writes `out`
    (results), `out`.jsonl (per-query records, resumable) and `out`.config.json. Returns a
    summary with counts and the per-stage time totals. With `workers` > 1 (or a Ray cluster
    `ray_address`) queries are sharded across Ray actors; the results file and the records (but
    their timings and their order in the jsonl) are the same as with one worker (each query's
    RANSAC key comes from its index, not its worker)."""

    from dinloc_jax.data.dataset import load
    from dinloc_jax.localization.mapping import load_map

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ds = load(dataset_root, splits=(split,), check_files=False)
    map_ = load_map(map_root)
    names = ds[split].names[:limit] if limit else ds[split].names
    log = out.with_name(out.name + ".jsonl")
    cfg_path = out.with_name(out.name + ".config.json")
    meta = {"config": asdict(config), "variant": asdict(VARIANTS[config.variant]),
            "map": str(Path(map_root).resolve()), "dataset": str(ds.root.resolve()), "split": split}
    done: dict[str, QueryRecord] = {}
    if log.exists() and cfg_path.exists() and json.loads(cfg_path.read_text()) == meta:
        done = read_records(log)
    else:
        log.unlink(missing_ok=True)
    tmp_cfg = cfg_path.with_suffix(".tmp")
    tmp_cfg.write_text(json.dumps(meta, indent=1))
    tmp_cfg.replace(cfg_path)
    todo = [(k, n) for k, n in enumerate(names) if n not in done]
    if todo:
        with open(log, "a") as f:
            for rec in _records(map_, ds, split, config, todo, progress, workers, ray_address):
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
