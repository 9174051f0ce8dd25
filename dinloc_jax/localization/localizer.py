"""The `Localizer`: Algorithm 1's online part (lines 13-37) for one photo against one map, and the
typed `Localization` it returns. Every caller of the pipeline (the dataset loop `localize`, the
batched ablation, the real-data experiments, the benchmarks) goes through `Localizer.localize`
or its two halves, `Localizer.front` (segmentation, keypoints, retrieval, raw matches) and
`Localizer.back` (mask filter, PnP, shortlist, rendering, scoring, selection, refinement).

    loc = Localizer(load_map("out/small_map"), LocalizeConfig(variant="d-inloc"))
    result = loc.localize(rgb)            # (H, W, 3) uint8 at the map's intrinsics
    result.pose.R, result.pose.t          # world-to-camera
"""


import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.features.colour_layout import colour_histogram
from dinloc_jax.features.local import Extractor, FeatureCache, Features
from dinloc_jax.features.retrieval import GlobalDescriptor
from dinloc_jax.features.similarity_ranking import SimilarityPart, exact_weighted_similarity, max_row_norm
from dinloc_jax.geometry.pose import Pose
from dinloc_jax.localization import stages
from dinloc_jax.localization.candidate_extensions import final_selection, with_corrected, with_pooled_and_covisible
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.mapping import Map, cache_dir, load_map
from dinloc_jax.localization.records import Candidate, QueryRecord
from dinloc_jax.localization.refinement_step import refine_selected
from dinloc_jax.localization.retrieval_rerank import rerank_by_matches
from dinloc_jax.localization.retrieval_training import colour_if_any, head_if_any, load_retrieval_head, vlad_if_any
from dinloc_jax.localization.roll_search import front_by_roll, unroll_localization
from dinloc_jax.localization.shortlist_pruning import load_pruner, pruned_shortlist
from dinloc_jax.localization.verification_cues import candidate_cues
from dinloc_jax.masks.segmenters import Segmenter, make_segmenter
from dinloc_jax.plugins import get_variant, make_scorer
from dinloc_jax.rendering.mesh import ColoredMeshRenderer
from dinloc_jax.scoring.ranker import TrainedRanker
from dinloc_jax.scoring.scorer import Scorer
from dinloc_jax.threads import single_threaded_blas


@dataclass(frozen=True)
class CandidatePose:
    """One verified candidate: its pose, the database image it came from, its PnP inliers, its
    verification error (lower = better; +inf when nothing could be compared) and its rank in the
    selection (0 = selected)."""
    pose: Pose
    db: str
    inliers: int
    error: float
    rank: int
    cues: dict | None = None


@dataclass
class Localization:
    """What `Localizer.localize` found for one photo. `pose` is None when it failed: `failure` is
    then a code of `stages.FAILURE_CODES` and `reason` says why. `retrieved` (k) database names,
    best first, with their `similarity`; `matches` / `inliers` (k) per retrieved image;
    `correspondences` the 2D-3D matches PnP saw; `candidates` the verified shortlist in
    shortlist order; `selected` an index into it; `timings` seconds per stage; `renders` the
    candidates' renders when asked for (`keep_renders`)."""
    pose: Pose | None = None
    failure: str | None = None
    reason: str | None = None
    retrieved: list[str] = field(default_factory=list)
    similarity: np.ndarray | None = None
    matches: list[int] = field(default_factory=list)
    inliers: list[int] = field(default_factory=list)
    correspondences: stages.Correspondences | None = None
    candidates: list[CandidatePose] = field(default_factory=list)
    selected: int | None = None
    num_inliers: int | None = None
    refinement: list[dict] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    renders: stages.Renders | None = None
    roll_deg: float = 0.0            # the turn the photo was localized under (`roll_search`); the 2D data
    #                                  (correspondences, renders) are the turned image's, the poses the photo's

    @property
    def localized(self) -> bool:
        return self.pose is not None

    def candidate_table(self) -> str:
        """The candidates as a Markdown table, in selection order."""
        rows = ["| rank | db image | inliers | error | selected |", "|---|---|---|---|---|"]
        for i, c in sorted(enumerate(self.candidates), key=lambda ic: ic[1].rank):
            rows.append(f"| {c.rank} | {c.db} | {c.inliers} | {c.error:.4f} | {'yes' if i == self.selected else ''} |")
        return "\n".join(rows)

    def to_record(self, name: str) -> QueryRecord:
        """The per-query jsonl record (`records.QueryRecord`) of this result."""
        rec = QueryRecord(name, failure=self.failure, reason=self.reason, timings=dict(self.timings),
                          retrieved=list(self.retrieved), matches=list(self.matches), inliers=list(self.inliers),
                          candidates=[Candidate(c.db, c.inliers, c.error if np.isfinite(c.error) else None,
                                                np.asarray(c.pose.R).tolist(), np.asarray(c.pose.t).tolist(),
                                                c.cues) for c in self.candidates],
                          refinement=list(self.refinement), num_inliers=self.num_inliers, selected=self.selected)
        if self.pose is not None:
            rec.R, rec.t = np.asarray(self.pose.R).tolist(), np.asarray(self.pose.t).tolist()
        return rec


class QueryFront(NamedTuple):
    """The setting-independent half of a query (`Localizer.front`): rgb (H, W, 3) uint8; masks
    (`stages.QueryMasks` or None when the variant uses none); features the query keypoints
    (dynamic ones dropped when the variant masks matching); retrieved; raw the matches with the
    retrieved images before any mask filter."""
    rgb: np.ndarray
    masks: stages.QueryMasks | None
    features: Features
    retrieved: stages.Retrieved
    raw: stages.RawMatches


class _Clock:
    """Adds the seconds since the last tick to `timings[stage]`."""

    def __init__(self, timings: dict[str, float]):
        self.timings, self.last = timings, time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now


class Localizer:
    """Localizes photos against one map with one `LocalizeConfig`: holds the models (features,
    retrieval, segmenter, scorer), the map's renderer and the database features.

    map_: a `Map` or a map folder; scorer: a `Scorer` object (default: the one registered under
    `config.scorer_name`); segmenter: a segmenter object (default: `config.segmenter`'s);
    write_caches False (a Ray worker): database features missing from the map's cache are
    extracted but kept in `fresh` {(cache path, key): Features}, for the driver to store."""

    def __init__(self, map_: Map | str | Path, config: LocalizeConfig = LocalizeConfig(), *,
                 scorer: Scorer | None = None, segmenter: Segmenter | None = None, write_caches: bool = True):

        self.map = map_ if isinstance(map_, Map) else load_map(map_)
        self.config, self.write_caches, self.fresh = config, write_caches, {}
        self.variant = get_variant(config.variant)
        mcfg, intr = self.map.config, self.map.info["intrinsics"]
        self.size = (int(intr["width"]), int(intr["height"]))
        self.map_ds = load(self.map.info["dataset"], splits=("db",), check_files=False)
        self.K = self.map_ds.intrinsics.K
        self.extractor = Extractor(mcfg.features, mcfg.max_keypoints)
        self.db_cache = FeatureCache(cache_dir(self.map.root, Path(self.map.info["dataset"])), mcfg.features,
                                     writable=write_caches)
        self.describer = GlobalDescriptor(mcfg.retrieval_width)
        self.retrieval_head = (load_retrieval_head(self.map) if config.retrieval == "learned"
                               else head_if_any(self.map) if config.retrieval == "auto" else None)
        self.database_desc = (self.map.global_desc if self.retrieval_head is None
                              else self.retrieval_head.apply(self.map.global_desc))
        self.vlad = (vlad_if_any(self.map) if self.retrieval_head is not None and config.retrieval_vlad_weight > 0
                     else None)       # (codebook, database VLADs (N, k D)) or None
        self.database_norm = max_row_norm(self.database_desc)
        self.vlad_norm = max_row_norm(self.vlad[1]) if self.vlad is not None else None
        colour = colour_if_any(self.map) if self.retrieval_head is not None and config.retrieval_colour_weight else None
        self.colour = None if colour is None else (*colour, max_row_norm(colour[1]))   # (config, layouts, norm)
        self.segmenter = segmenter if segmenter is not None else make_segmenter(config.segmenter)
        self.renderer = ColoredMeshRenderer(self.map.mesh_vertices, self.map.mesh_faces, self.map.mesh_colors)
        self.scorer = scorer if scorer is not None else make_scorer(config.scorer_name, config.scorer_checkpoint)
        if not isinstance(self.scorer, Scorer):
            raise TypeError(f"scorer: expected a dinloc_jax.Scorer, got {type(self.scorer).__name__}")
        self.selection_tolerance = config.tolerance_for(self.scorer)
        self.selection_min_inliers = config.min_inliers_for(self.map.info)
        ranker = config.ranker or self.variant.ranker
        self.ranker = TrainedRanker.load(ranker) if ranker else None
        self.pruner = load_pruner(config.prune) if config.prune else None
        self.db_names = [str(n) for n in self.map.db_names]
        self._db_features: dict[int, Features] = {}
        self.db_images = stages.DatabaseImages(self.map_ds, self.db_names, self.map.R, self.map.t)

    # ------------------------------------------------------------------------------ inputs
    def db_features(self, i: int) -> Features:
        """Features of database image i (from the map's cache; extracted if missing), kept in memory."""
        if i not in self._db_features:
            name = self.db_names[i]
            feat = self.db_cache.get(f"db/{name}")
            if feat is None:
                feat = self.extractor.extract(self.map_ds.read_rgb("db", name))
                self.store(self.db_cache, f"db/{name}", feat)
            self._db_features[i] = feat
        return self._db_features[i]

    def describe(self, rgb: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        """The photo's retrieval descriptor, comparable with `database_desc`: the global one, through
        the map's learned head with `retrieval="learned"`; `keep` (H, W) bool: pixels to describe."""
        g = self.describer(rgb, keep)
        return g if self.retrieval_head is None else self.retrieval_head.apply(g)

    def local_part(self, features: Features, keep: np.ndarray | None) -> SimilarityPart | None:
        """The VLAD term of learned retrieval: the query's VLAD (its keypoints on `keep` (H, W) bool
        pixels, all when None), the database VLADs and `config.retrieval_vlad_weight`; None when
        retrieval uses no VLAD (global retrieval, a map without one, weight 0)."""
        if self.vlad is None:
            return None
        book, database = self.vlad
        desc = features.descriptors
        if keep is not None and len(features):
            h, w = keep.shape
            uv = np.round(features.keypoints).astype(np.int64)
            desc = desc[keep[uv[:, 1].clip(0, h - 1), uv[:, 0].clip(0, w - 1)]]
        return SimilarityPart(book.describe(desc), database, self.config.retrieval_vlad_weight, self.vlad_norm)

    def colour_part(self, rgb: np.ndarray, keep: np.ndarray | None) -> SimilarityPart | None:
        """The colour term of learned retrieval: the photo's colour layout (`features.colour_layout`)
        on `keep` (H, W) bool pixels, the database's and `config.retrieval_colour_weight`; None when
        retrieval uses no colour (global retrieval, a map without layouts, weight 0)."""
        if self.colour is None:
            return None
        config, database, norm = self.colour
        return SimilarityPart(colour_histogram(rgb, keep, config), database, self.config.retrieval_colour_weight, norm)

    def local_similarity(self, features: Features, keep: np.ndarray | None) -> np.ndarray | None:
        """(N,) float64: `config.retrieval_vlad_weight` x the cosine similarity of the query's VLAD
        (`local_part`) with each database image's; None when retrieval uses no VLAD."""
        part = self.local_part(features, keep)
        return None if part is None else exact_weighted_similarity([part])

    def store(self, cache: FeatureCache, key: str, feat: Features) -> None:
        """Writes `feat` to `cache`, or keeps it in `fresh` when this Localizer may not write."""
        if self.write_caches:
            cache.put_many({key: feat})
        else:
            self.fresh[(cache.path, key)] = feat

    def query_masks(self, rgb: np.ndarray, masks, gamma: int) -> stages.QueryMasks:
        """`masks` as `stages.QueryMasks`: given as such, or as (instances (H, W) int, {id: class}),
        or None (the segmenter on `rgb`). Fails with `no_masks`."""
        if isinstance(masks, stages.QueryMasks):
            return masks
        if masks is None:
            return stages.segment_query(self.segmenter, None, "query", "image", rgb, gamma,
                                        classes=self.map_ds.classes)
        inst, table = masks
        given = _GivenMasks(np.asarray(inst), dict(table))
        return stages.segment_query(given, None, "query", "image", rgb, gamma, classes=self.map_ds.classes)

    def _check_image(self, rgb) -> np.ndarray:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise stages.StageFailure("unreadable_image", f"query image: expected (H, W, 3) uint8, got "
                                                          f"{rgb.shape} {rgb.dtype}")
        if rgb.shape[1::-1] != self.size:
            raise stages.StageFailure("wrong_size", f"query image size {rgb.shape[1::-1]} differs from the "
                                                    f"map's intrinsics {self.size}")
        return rgb

    # ------------------------------------------------------------------------------ the two halves
    def front(self, rgb: np.ndarray, *, masks=None, features: Features | None = None, gamma: int | None = None,
              timings: dict | None = None, retrieved: stages.Retrieved | None = None) -> QueryFront:
        """Lines 13-20: masks (when the variant uses them; reassigned with `gamma`, default the
        config's), query keypoints, retrieval (or the given `retrieved` database images, e.g. the
        oracle's), raw matches with the retrieved images. Raises `stages.StageFailure`."""
        cfg, var = self.config, self.variant
        tick = _Clock(timings if timings is not None else {})
        rgb = self._check_image(rgb)
        qm = self.query_masks(rgb, masks, cfg.gamma if gamma is None else gamma) if var.uses_masks else None
        tick("segmentation")
        feat = stages.query_keypoints(features if features is not None else self.extractor.extract(rgb),
                                      qm if var.masks_in_matching else None, self.map.config.max_keypoints)
        tick("features")
        if retrieved is None and cfg.retrieval == "oracle":
            raise stages.StageFailure("no_ground_truth", "retrieval 'oracle' needs the query's true pose and depth: "
                                                         "run it through the dataset loop (`localize`)")
        matches = None
        if retrieved is None:
            keep = ~qm.dynamic if var.masks_in_retrieval else None
            retrieved = stages.retrieve(self.describe, rgb, keep, self.database_desc,
                                        max(cfg.retrieval_k, cfg.retrieval_rerank),
                                        local=self.local_part(feat, keep), colour=self.colour_part(rgb, keep),
                                        database_norm=self.database_norm)
            if cfg.retrieval_rerank > cfg.retrieval_k:
                retrieved, matches, _ = rerank_by_matches(
                    self.extractor, feat, retrieved, [self.db_features(int(i)) for i in retrieved.indices],
                    [self.map.has_point(int(i)) for i in retrieved.indices], cfg.retrieval_k, self.size,
                    keypoints=cfg.retrieval_rerank_keypoints or None)
        tick("retrieval")
        raw = stages.match_2d3d(self.extractor, feat, retrieved, [self.db_features(int(i)) for i in retrieved.indices],
                                self.map, image_size=self.size, max_correspondences=cfg.max_correspondences,
                                matches=matches)
        tick("matching")
        return QueryFront(rgb, qm, feat, retrieved, raw)

    def solve(self, front: QueryFront, key: jax.Array, timings: dict | None = None
              ) -> tuple[stages.Correspondences, stages.PoseCandidates]:
        """Lines 21-22 on `front`: the mask filter and 2D-3D correspondences, one PnP problem a
        retrieved image. Raises `stages.StageFailure`."""
        cfg, var = self.config, self.variant
        tick = _Clock(timings if timings is not None else {})
        corr = stages.correspondences_from_matches(
            front.raw, front.masks if var.masks_in_matching else None, max_correspondences=cfg.max_correspondences,
            min_track_length=cfg.min_track_length, delta=cfg.delta)
        tick("matching")
        poses = stages.estimate_poses(key, corr, self.K, threshold_px=cfg.pnp_threshold_px,
                                      num_hypotheses=cfg.pnp_hypotheses, adaptive=cfg.pnp_adaptive,
                                      confidence=cfg.pnp_confidence)
        tick("pnp")
        return corr, poses

    def back(self, front: QueryFront, out: Localization, key: jax.Array, keep_renders: bool = False,
             solved: tuple[stages.Correspondences, stages.PoseCandidates] | None = None) -> None:
        """Lines 21-37 on `front`, filling `out` (`solved`: `solve(front, key)` when already run).
        Raises `stages.StageFailure`."""
        cfg, var = self.config, self.variant
        corr, poses = self.solve(front, key, out.timings) if solved is None else solved
        tick = _Clock(out.timings)
        out.correspondences, out.matches = corr, corr.num_matches.tolist()
        out.inliers = poses.num_inliers.tolist()
        names = [self.db_names[int(i)] for i in front.retrieved.indices]
        corr, poses, names = with_pooled_and_covisible(self, key, front.retrieved, corr, poses, names)
        tick("pnp")
        if cfg.correct:
            corr, poses, names = with_corrected(self, key, front, corr, poses, names)
            tick("correction")
        dynamic = front.masks.dynamic if var.masks_in_verification else None
        if self.pruner is not None:
            order = pruned_shortlist(self.pruner, corr, poses, front.retrieved.similarity, self.K, self.size,
                                     cfg.pnp_threshold_px, dynamic, cfg.candidates)
        else:
            order = stages.shortlist(poses, cfg.candidates)
        renders, gate_renders = stages.render_for_scorer(
            self.renderer, self.scorer, poses, order, self.K, self.size, cfg.verification_scale, cfg.candidates,
            self.texture_views(cfg.verification_texture))
        tick("render")
        errors = stages.score_candidates(self.scorer, front.rgb, dynamic, renders, gate_renders)
        render_valid = getattr(renders, "valid", None)
        cue_args = (corr, poses, order, errors, front.retrieved.similarity, self.K, self.size, cfg.pnp_threshold_px,
                    dynamic, render_valid)
        if self.ranker is not None and len(order):
            ranking = self.ranker.rank(candidate_cues(*cue_args, []))   # the cues before refinement
        else:
            ranking = stages.selection_ranking(errors, poses.num_inliers[order], self.selection_tolerance,
                                               self.selection_min_inliers)
        best = stages.select_ranked(poses, order, ranking)
        tick("verification")
        unscored = np.setdiff1d(np.arange(len(order)), ranking)       # ranked last, in shortlist order
        rank = np.empty(len(order), np.int64)
        rank[np.concatenate([ranking, unscored]).astype(np.int64)] = np.arange(len(order))
        out.candidates = [CandidatePose(Pose(poses.R[j], poses.t[j]), names[int(j)],
                                        int(poses.num_inliers[j]), float(e), int(r))
                          for j, e, r in zip(order, errors, rank)]
        if cfg.refine:
            best = refine_selected(self, front.rgb, dynamic, corr, poses, order, errors, ranking, out.refinement)
            tick("refinement")
        best = final_selection(self, best, poses, order, errors, out.correspondences, tick,   # --fuse, --refit
                               out.refinement)
        cues = candidate_cues(*cue_args, out.refinement)
        out.candidates = [replace(c, cues=q) for c, q in zip(out.candidates, cues)]
        out.pose, out.num_inliers, out.selected = Pose(best.R, best.t), best.num_inliers, best.index
        out.renders = renders if keep_renders else None

    def texture_views(self, n: int):
        """A `texture_views` function giving the n database images nearest a pose (None for n = 0)."""
        return None if n <= 0 else self.db_images.nearest(n)

    # ------------------------------------------------------------------------------ one photo
    def localize(self, rgb: np.ndarray, *, masks=None, key: jax.Array | None = None,
                 features: Features | None = None, keep_renders: bool = False,
                 retrieved: stages.Retrieved | None = None) -> Localization:
        """Localizes one photo (H, W, 3) uint8 taken with the map's intrinsics (Algorithm 1, lines
        13-37). masks: `stages.QueryMasks`, or (instances (H, W) int, {id: class name}), or None
        (the configured segmenter; the `oracle` one needs the dataset, see `localize`); key: the
        RANSAC key (default: from `config.seed`); features: the photo's local features when
        already extracted; retrieved: the database images to match (`Retrieved`) instead of the
        global descriptor's (the retrieval oracle's). A failure comes back as a `Localization`
        with `failure` and `reason`, never raised."""
        out = Localization()
        key = jax.random.PRNGKey(self.config.seed) if key is None else key
        try:
            with single_threaded_blas():
                if self.config.roll_search:
                    front, solved, out.roll_deg = front_by_roll(self, rgb, masks, features, retrieved, key,
                                                                out.timings)
                else:
                    front = self.front(rgb, masks=masks, features=features, timings=out.timings, retrieved=retrieved)
                    solved = None
                out.retrieved = [self.db_names[int(i)] for i in front.retrieved.indices]
                out.similarity = front.retrieved.similarity
                self.back(front, out, key, keep_renders, solved)
        except stages.StageFailure as e:
            out.pose, out.failure, out.reason = None, e.code, e.message
        return unroll_localization(out) if out.roll_deg else out


class _GivenMasks:
    """A segmenter that returns masks given by the caller (`Localizer.localize(masks=...)`)."""
    name = "given"

    def __init__(self, instances: np.ndarray, table: dict[int, str]):
        self.instances, self.table = instances, table

    def __call__(self, dataset, split, name, rgb):
        return self.instances, self.table
