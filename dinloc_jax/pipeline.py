"""Online localization, paper Algorithm 1, for the variants InLoc and D-InLoc.

Per query: masks (segmenter, small-mask reassignment gamma), keypoints, top-k retrieval; per
retrieved database image: matches without keypoints on dynamic masks, 2D-3D correspondences
through the map, the beta criterion for unknown masks in both images (delta), match filtering;
absolute poses of all k retrieved images in one vmap'ed RANSAC PnP call; the top-l candidates
by inlier count rendered from the map mesh (Mitsuba) and scored in one vmap'ed call (dense
RootSIFT, dynamic pixels excluded for D-InLoc); the best-scoring candidate is the answer.

Results: `name qw qx qy qz tx ty tz` lines (world-to-camera), written atomically at the end;
each finished query is appended to `<results>.jsonl` (with failures and their reason), which
a re-run reads to resume where it stopped. The configuration is saved next to the results.
"""

from __future__ import annotations

import json
import os
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dinloc_jax.masks import DYNAMIC


@dataclass(frozen=True)
class Variant:
    """Switches of Algorithm 1. `scorer` names the candidate scoring stage (scoring.SCORERS)."""
    name: str
    masks_in_matching: bool
    masks_in_verification: bool
    masks_in_retrieval: bool = False
    scorer: str = "dsift"


VARIANTS = {
    "inloc": Variant("inloc", masks_in_matching=False, masks_in_verification=False),
    # D-InLoc as this library runs it: the paper's masks in matching and verification, and also in
    # retrieval (dynamic pixels left out of the global descriptor), where the generated data shows
    # the largest loss (people in front of the camera push the right database images out of the top k).
    "d-inloc": Variant("d-inloc", masks_in_matching=True, masks_in_verification=True, masks_in_retrieval=True),
    # Exactly the paper's Algorithm 1 (retrieval without masks), for the ablation.
    "d-inloc-alg1": Variant("d-inloc-alg1", masks_in_matching=True, masks_in_verification=True),
    # "inloc++" and "d-inloc++" (learned scorer) come with the scorer issue: same switches, scorer="learned".
}


@dataclass(frozen=True)
class LocalizeConfig:
    variant: str = "inloc"
    retrieval_k: int = 10            # database images per query (k)
    candidates: int = 10             # poses verified by rendering (l)
    gamma: int = 400                 # px, masks smaller than this become static (paper: 'gamma')
    delta: float = 3e-5              # beta threshold for unknown masks (ratio form, see masks.py)
    min_track_length: int = 3
    pnp_threshold_px: float = 8.0
    pnp_hypotheses: int = 256
    max_correspondences: int = 2048  # padded size of each PnP problem
    verification_scale: float = 1 / 3
    segmenter: str = "oracle"
    seed: int = 0

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {', '.join(VARIANTS)}")


NUM_INSTANCES = 64   # instance slots per image in the mask kernels (static size; extra instances -> background)


class LocalizeError(ValueError):
    """The query dataset does not fit the map (message names the file)."""


# ---------------------------------------------------------------------------------------------
# The shell around the kernels: one Localizer per (map, query dataset, config).

class Localizer:
    def __init__(self, map_, dataset, config: LocalizeConfig, progress: bool = True):
        from dinloc_jax.dataset import load
        from dinloc_jax.features import Extractor, FeatureCache
        from dinloc_jax.mapping import cache_dir
        from dinloc_jax.retrieval import GlobalDescriptor
        from dinloc_jax.segmentation import make_segmenter
        from render.mesh_renderer import ColoredMeshRenderer

        self.map, self.ds, self.config, self.progress = map_, dataset, config, progress
        self.variant = VARIANTS[config.variant]
        mcfg = map_.config
        intr = map_.info["intrinsics"]
        mine = asdict(dataset.intrinsics)
        if any(abs(float(intr[k]) - float(mine[k])) > 1e-6 for k in intr):
            raise LocalizeError(f"{dataset.root / 'intrinsics.json'}: {mine} differs from the map's {intr}")
        self.K = dataset.intrinsics.K
        self.W, self.H = dataset.intrinsics.width, dataset.intrinsics.height
        self.extractor = Extractor(mcfg.features, mcfg.max_keypoints)
        self.query_cache = FeatureCache(cache_dir(map_.root, dataset.root), mcfg.features)
        self.db_cache = FeatureCache(cache_dir(map_.root, Path(map_.info["dataset"])), mcfg.features)
        self.map_ds = load(map_.info["dataset"], splits=("db",), check_files=False)
        self.describer = GlobalDescriptor(mcfg.retrieval_width)
        self.segmenter = make_segmenter(config.segmenter)
        self.renderer = ColoredMeshRenderer(map_.mesh_vertices, map_.mesh_faces, map_.mesh_colors)
        self.db_names = [str(n) for n in map_.db_names]
        self._db_features = {}
        self._db_masks: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._kernels = _Kernels(config, self.K)

    # -- helpers ---------------------------------------------------------------------------
    def _db_features_of(self, i: int):
        name = self.db_names[i]
        if name not in self._db_features:
            feat = self.db_cache.get(f"db/{name}")
            if feat is None:
                feat = self.extractor.extract(self.map_ds.read_rgb("db", name))
                self.db_cache.put_many({f"db/{name}": feat})
            self._db_features[name] = feat
        return self._db_features[name]

    def _db_masks_of(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Compact instances (H, W) uint8 and categories (M,) of database image i, segmented from
        its RGB and kept in a bounded LRU (nearby queries retrieve the same images). A database
        image without masks counts as all static."""
        from dinloc_jax.dataset import DatasetError

        if i in self._db_masks:
            self._db_masks.move_to_end(i)
            return self._db_masks[i]
        name = self.db_names[i]
        try:
            inst, cat = self._masks(self.map_ds, "db", name, self.map_ds.read_rgb("db", name), self.map_ds.classes)
        except (DatasetError, LocalizeError):
            inst, cat = np.zeros((self.H, self.W), np.int32), np.zeros(NUM_INSTANCES, np.int32)
        self._db_masks[i] = (inst.astype(np.uint8), cat)
        if len(self._db_masks) > 256:
            self._db_masks.popitem(last=False)
        return self._db_masks[i]

    def _masks(self, ds, split, name, rgb, class_table):
        from dinloc_jax.segmentation import compact_categories

        inst, table = self.segmenter(ds, split, name, rgb)
        if inst.shape != rgb.shape[:2]:
            raise LocalizeError(f"{split}/{name}: instance mask size {inst.shape} differs from the image")
        return compact_categories(inst, table, class_table, NUM_INSTANCES)

    # -- one query ---------------------------------------------------------------------------
    def localize_query(self, split: str, name: str, index: int) -> dict:
        """Localizes one query; returns a record with the pose (or None and a reason) and timings."""
        import jax
        import jax.numpy as jnp

        from dinloc_jax.dataset import DatasetError
        from dinloc_jax.retrieval import top_k

        cfg, var, ker = self.config, self.variant, self._kernels
        rec = {"name": name, "R": None, "t": None, "reason": None, "timings": {}}
        tm = rec["timings"]

        def tick(stage, t0):
            tm[stage] = tm.get(stage, 0.0) + time.perf_counter() - t0
            return time.perf_counter()

        t0 = time.perf_counter()
        try:
            rgb = self.ds.read_rgb(split, name)
        except DatasetError as e:
            rec["reason"] = f"unreadable query image: {e}"
            return rec
        if rgb.shape[:2] != (self.H, self.W):
            rec["reason"] = f"query image size {rgb.shape[1::-1]} differs from intrinsics {(self.W, self.H)}"
            return rec
        use_masks = var.masks_in_matching or var.masks_in_verification or var.masks_in_retrieval
        if use_masks:
            try:
                q_inst, q_cat = self._masks(self.ds, split, name, rgb, self.ds.classes)
            except (DatasetError, LocalizeError) as e:
                rec["reason"] = f"no masks: {e}"
                return rec
            q_cat = np.asarray(ker.small(jnp.asarray(q_inst), jnp.asarray(q_cat), cfg.gamma))
            dynamic_px = q_cat[q_inst] == DYNAMIC                       # (H, W) after small-mask reassignment
        t0 = tick("segmentation", t0)

        feat = self.query_cache.get(f"{split}/{name}")
        if feat is None:
            feat = self.extractor.extract(rgb)
            self.query_cache.put_many({f"{split}/{name}": feat})
        q_kp = feat.keypoints
        if var.masks_in_matching and len(q_kp):
            # Padded to a static size, so the kernel compiles once whatever the keypoint count.
            n_kp = len(q_kp)
            size = max(self.map.config.max_keypoints, n_kp)
            kp_pad = np.zeros((size, 2), np.float32)
            kp_pad[:n_kp] = q_kp
            keep_kp = np.asarray(ker.keep(jnp.asarray(q_inst), jnp.asarray(q_cat), jnp.asarray(kp_pad),
                                          jnp.asarray(np.arange(size) < n_kp)))[:n_kp]
            feat = type(feat)(q_kp[keep_kp], feat.descriptors[keep_kp], feat.scores[keep_kp])
            q_kp = feat.keypoints
        t0 = tick("features", t0)
        if len(q_kp) < 4:
            rec["reason"] = "fewer than 4 query keypoints" + (" off dynamic masks" if var.masks_in_matching else "")
            return rec

        g = self.describer(rgb, ~dynamic_px if var.masks_in_retrieval else None)
        retrieved = top_k(g[None], self.map.global_desc, cfg.retrieval_k)[0]
        rec["retrieved"] = [self.db_names[i] for i in retrieved]
        t0 = tick("retrieval", t0)

        N = cfg.max_correspondences
        per_image = []
        for i in retrieved:
            dbf = self._db_features_of(int(i))
            m = self.extractor.match(feat, dbf, (self.W, self.H))
            sl = self.map.image_slice(int(i))
            xyz = self.map.kp_xyz[sl][m[:, 1]]
            track = self.map.kp_track[sl][m[:, 1]]
            fallback = np.where(track[:, None] >= 0, self.map.track_xyz[np.maximum(track, 0)], np.nan)
            xyz = np.where(np.isfinite(xyz), xyz, fallback)
            uv_q, uv_db = q_kp[m[:, 0]], dbf.keypoints[m[:, 1]]
            ok = np.all(np.isfinite(xyz), 1)
            if var.masks_in_matching and len(m):
                length = self.map.kp_track_length[sl][m[:, 1]]
                db_inst, db_cat = self._db_masks_of(int(i))
                ok &= ker.filter_pair(q_inst, q_cat, db_inst, db_cat, uv_q, uv_db, length, N)
            keep = np.nonzero(ok)[0][:N]
            per_image.append((uv_q[keep], xyz[keep]))
        num_matches = [len(uv) for uv, _ in per_image]
        # Pad to a power-of-two bucket (>= 256) so a run compiles the PnP kernel a few times only.
        n_pad = min(N, max(256, 1 << (max(num_matches) - 1).bit_length()))
        uv_all = np.zeros((len(retrieved), n_pad, 2), np.float32)
        X_all = np.zeros((len(retrieved), n_pad, 3), np.float32)
        valid_all = np.zeros((len(retrieved), n_pad), bool)
        for r, (uv, xyz) in enumerate(per_image):
            uv_all[r, :len(uv)], X_all[r, :len(uv)], valid_all[r, :len(uv)] = uv, xyz, True
        rec["matches"] = num_matches
        self.last_correspondences = (uv_all, X_all, valid_all)   # for benchmarks and debugging
        t0 = tick("matching", t0)

        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), index), len(retrieved))
        res = ker.pnp(keys, jnp.asarray(uv_all), jnp.asarray(X_all), jnp.asarray(valid_all))
        R, t = np.asarray(res.R, np.float64), np.asarray(res.t, np.float64)
        inl, succ = np.asarray(res.num_inliers), np.asarray(res.success)
        rec["inliers"] = [int(v) if s else 0 for v, s in zip(inl, succ)]
        t0 = tick("pnp", t0)
        if not succ.any():
            rec["reason"] = f"no PnP consensus (matches per retrieved image: {num_matches})"
            return rec

        order = [int(j) for j in np.argsort(-np.where(succ, inl, -1), kind="stable") if succ[j]][:cfg.candidates]
        s = cfg.verification_scale
        w_s, h_s = max(32, int(round(self.W * s))), max(32, int(round(self.H * s)))
        K_s = np.diag([w_s / self.W, h_s / self.H, 1.0]) @ self.K
        K_s[0, 2] = (self.K[0, 2] + 0.5) * w_s / self.W - 0.5
        K_s[1, 2] = (self.K[1, 2] + 0.5) * h_s / self.H - 0.5
        synth_rgb, _, synth_valid = self.renderer.render_views(K_s, [(R[j], t[j]) for j in order], w_s, h_s)
        t0 = tick("render", t0)

        import cv2

        q_grey = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (w_s, h_s), interpolation=cv2.INTER_AREA)
        keep_px = np.ones((h_s, w_s), bool)
        if var.masks_in_verification:
            keep_px = cv2.resize(dynamic_px.astype(np.float32), (w_s, h_s), interpolation=cv2.INTER_AREA) == 0
        greys = np.stack([cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) for c in synth_rgb]).astype(np.float32) / 255.0
        pad = cfg.candidates - len(order)
        greys = np.concatenate([greys, np.zeros((pad, h_s, w_s), np.float32)])
        valids = np.concatenate([synth_valid, np.zeros((pad, h_s, w_s), bool)])
        errors = np.asarray(ker.score(jnp.asarray(q_grey.astype(np.float32) / 255.0), jnp.asarray(keep_px),
                                      jnp.asarray(greys), jnp.asarray(valids)))[:len(order)]
        t0 = tick("verification", t0)
        rec["candidates"] = [{"db": self.db_names[int(retrieved[j])], "inliers": int(inl[j]),
                              "error": float(e) if np.isfinite(e) else None,
                              "R": R[j].tolist(), "t": t[j].tolist()} for j, e in zip(order, errors)]
        best = order[int(np.argmin(errors))] if np.isfinite(errors).any() else order[0]
        rec["R"], rec["t"] = R[best].tolist(), t[best].tolist()
        rec["num_inliers"] = int(inl[best])
        return rec


class _Kernels:
    """The jit-compiled kernels one localization run calls, with static shapes."""

    def __init__(self, cfg: LocalizeConfig, K: np.ndarray):
        import jax
        import jax.numpy as jnp

        from dinloc_jax import masks, pnp
        from dinloc_jax.scoring import make_scorer

        Kj = jnp.asarray(K, jnp.float32)
        self.small = jax.jit(masks.reassign_small_masks)
        self.keep = jax.jit(masks.keep_matches)
        self.pnp = jax.jit(jax.vmap(lambda k, uv, X, v: pnp.ransac_pnp(
            k, uv, X, v, Kj, threshold_px=cfg.pnp_threshold_px, num_hypotheses=cfg.pnp_hypotheses)))
        M = NUM_INSTANCES

        @jax.jit
        def filter_pair(q_inst, q_cat, db_inst, db_cat, uv_q, uv_db, valid, length):
            matched = valid
            beta_q = masks.moving_object_criterion(q_inst, uv_q, valid, length, matched, num_instances=M,
                                                   min_track_length=cfg.min_track_length)
            beta_db = masks.moving_object_criterion(db_inst, uv_db, valid, length, matched, num_instances=M,
                                                    min_track_length=cfg.min_track_length)
            cq = masks.reassign_unknown_masks(q_cat, beta_q, cfg.delta)
            cdb = masks.reassign_unknown_masks(db_cat, beta_db, cfg.delta)
            return masks.keep_matches(q_inst, cq, uv_q, valid) & masks.keep_matches(db_inst, cdb, uv_db, valid)

        self._filter = filter_pair
        self.score = jax.jit(make_scorer(cfg))

    def filter_pair(self, q_inst, q_cat, db_inst, db_cat, uv_q, uv_db, length, N):
        """Match filter by masks (the beta criterion on both images), padded to N."""
        import jax.numpy as jnp

        n = len(uv_q)
        pad = lambda a, v=0: np.concatenate([a, np.full((N - n, *a.shape[1:]), v, a.dtype)])[:N]  # noqa: E731
        valid = np.arange(N) < n
        out = self._filter(jnp.asarray(q_inst), jnp.asarray(q_cat), jnp.asarray(db_inst), jnp.asarray(db_cat),
                           jnp.asarray(pad(uv_q.astype(np.float32))), jnp.asarray(pad(uv_db.astype(np.float32))),
                           jnp.asarray(valid), jnp.asarray(pad(length.astype(np.int32))))
        full = np.zeros(n, bool)
        full[:min(n, N)] = np.asarray(out)[:min(n, N)]
        return full


# ---------------------------------------------------------------------------------------------

def _quaternion_line(name: str, R, t) -> str:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R)).as_quat()
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    t = np.asarray(t)
    return f"{name} {w:.9f} {x:.9f} {y:.9f} {z:.9f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f}"


def localize(map_root: str | Path, dataset_root: str | Path, split: str, out: str | Path,
             config: LocalizeConfig = LocalizeConfig(), *, progress: bool = True, limit: int | None = None) -> dict:
    """Localizes every image of `split` in `dataset_root` against the map; writes `out`
    (results), `out`.jsonl (per-query records, resumable) and `out`.config.json. Returns a
    summary with counts and the per-stage time totals."""
    from tqdm import tqdm

    from dinloc_jax.dataset import load
    from dinloc_jax.mapping import load_map

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ds = load(dataset_root, splits=(split,), check_files=False)
    map_ = load_map(map_root)
    names = ds[split].names[:limit] if limit else ds[split].names
    log = out.with_name(out.name + ".jsonl")
    cfg_path = out.with_name(out.name + ".config.json")
    meta = {"config": asdict(config), "variant": asdict(VARIANTS[config.variant]),
            "map": str(Path(map_root).resolve()), "dataset": str(ds.root.resolve()), "split": split}
    done = {}
    if log.exists() and cfg_path.exists() and json.loads(cfg_path.read_text()) == meta:
        for line in log.read_text().splitlines():
            try:
                r = json.loads(line)
                done[r["name"]] = r
            except (json.JSONDecodeError, KeyError):
                continue           # a line cut by an interruption
    else:
        log.unlink(missing_ok=True)
    tmp_cfg = cfg_path.with_suffix(".tmp")
    tmp_cfg.write_text(json.dumps(meta, indent=1))
    tmp_cfg.replace(cfg_path)
    todo = [(k, n) for k, n in enumerate(names) if n not in done]
    if todo:
        loc = Localizer(map_, ds, config, progress)
        with open(log, "a") as f:
            for k, name in tqdm(todo, desc=f"localize {split} ({config.variant})", unit="query",
                                disable=not progress):
                try:
                    rec = loc.localize_query(split, name, k)
                except Exception as e:          # one bad query must not end the run
                    rec = {"name": name, "R": None, "t": None, "reason": f"error: {type(e).__name__}: {e}",
                           "timings": {}}
                f.write(json.dumps(rec) + "\n")
                f.flush()
                os.fsync(f.fileno())
                done[name] = rec
    lines = [_quaternion_line(n, done[n]["R"], done[n]["t"]) for n in names if done[n]["R"] is not None]
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text("\n".join(lines) + ("\n" if lines else ""))
    tmp.replace(out)
    stages: dict[str, float] = {}
    for n in names:
        for k, v in done[n]["timings"].items():
            stages[k] = stages.get(k, 0.0) + v
    failed = {n: done[n]["reason"] for n in names if done[n]["R"] is None}
    return {"queries": len(names), "localized": len(names) - len(failed), "failed": failed, "stage_seconds": stages}

