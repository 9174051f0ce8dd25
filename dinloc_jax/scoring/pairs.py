"""Training pairs of the learned scorer: each training image against renders of its map at the true
pose, at perturbed poses (the authors' schedule) and at the pipeline's own verified candidates
(hard negatives); their frozen encoder features, and the split by place (module `training`)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.features.efficientnet import encode
from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.localization.records import read_records
from dinloc_jax.localization.stages import StageFailure, segment_query
from dinloc_jax.masks.segmenters import NoSegmenter, OracleSegmenter
from dinloc_jax.rendering.mesh import ColoredMeshRenderer
from dinloc_jax.scoring.learned import ScorerConfig, encoder_spec, init_params, prepare, target_error

SCHEDULE = ((0.3, 15.0, 4), (0.3, 30.0, 1), (0.5, 15.0, 3), (0.5, 30.0, 1), (1.0, 15.0, 2), (1.0, 30.0, 1),
            (2.0, 180.0, 2))


PLACE_CELL_M = 3.0


def perturbations(rng: np.random.Generator, schedule=SCHEDULE) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(rotation vector (3,) rad, translation (3,) m)], the identity first, then the schedule."""
    out = [(np.zeros(3), np.zeros(3))]
    for t_max, a_max, n in schedule:
        for _ in range(n):
            axis, direction = rng.normal(size=3), rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            direction /= np.linalg.norm(direction)
            out.append((np.radians(rng.uniform(0, a_max)) * axis, rng.uniform(0, t_max) * direction))
    return out


def place_of(centre: np.ndarray, tag: str = "") -> str:
    """The place of a camera centre (3,) m: its PLACE_CELL_M floor cell (x, y), prefixed by `tag`."""
    cx, cy = np.floor(np.asarray(centre)[:2] / PLACE_CELL_M).astype(int)
    return f"{tag}{cx}_{cy}"


def pose_errors(R_est: np.ndarray, t_est: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error deg) of a world-to-camera estimate against the truth."""
    dpos = np.linalg.norm(-R_est.T @ t_est + R.T @ t)
    cos = np.clip((np.trace(R_est @ R.T) - 1) / 2, -1, 1)
    return float(dpos), float(np.degrees(np.arccos(cos)))


def _hard_negatives(results: list[str | Path]) -> dict[str, list[tuple[np.ndarray, np.ndarray, float, int]]]:
    """{query name: [(R, t, dense RootSIFT error or +inf, PnP inliers)]} of the verified candidates
    in results files."""

    out: dict[str, list] = {}
    for path in results:
        for name, rec in read_records(Path(str(path) + ".jsonl")).items():
            out.setdefault(name, []).extend((np.array(c.R), np.array(c.t), np.inf if c.error is None else c.error,
                                             int(c.inliers)) for c in rec.candidates)
    return out


def make_pairs(dataset_root: str | Path, map_root: str | Path, cfg: ScorerConfig, *,
               splits: tuple[str, ...] = ("db",), hard_negatives: dict[str, list[str | Path]] | None = None,
               max_hard: int = 25, limit: int | None = None, seed: int = 0, progress: bool = True) -> dict:
    """Encoded pairs of one dataset: {"q_feat" (Q, h, w, C) float16 frozen-prefix features of the
    queries, "q_painted" (Q, h, w, C) the same with dynamic pixels painted white, "s_feat"
    (Q, P, h, w, C) of the renders, "valid" (Q, P) bool (P = 15 + max_hard, hard negatives
    padded), "hard" (Q, P) bool, "dsift" (Q, P) the hard negatives' dense RootSIFT errors in their
    results file (+inf when none could be computed, NaN for the other pairs), "inliers" (Q, P) their
    PnP inliers (0 for the other pairs), "pos" / "rot" (Q, P)
    errors (m, deg), "target" (Q, P),
    "place" (Q,) str}. `hard_negatives` {split: [results files]} of `dinloc localize` runs."""
    import cv2
    from scipy.spatial.transform import Rotation
    from tqdm import tqdm


    ds = load(dataset_root, splits=splits, check_files=False)
    m = load_map(map_root)
    renderer = ColoredMeshRenderer(m.mesh_vertices, m.mesh_faces, m.mesh_colors)
    W, H = ds.intrinsics.width, ds.intrinsics.height
    K = scale_intrinsics(ds.intrinsics.K, (W, H), (cfg.width, cfg.height))
    spec, enc = encoder_spec(), init_params(jax.random.PRNGKey(0), cfg)["encoder"]
    k = cfg.frozen_blocks
    prefix = jax.jit(lambda x: encode(spec, enc, jax.vmap(lambda im: prepare(im, None, cfg))(x), upto=k - 1))
    rng = np.random.default_rng(seed)
    tag = f"{Path(dataset_root).name}/"
    P = 1 + sum(n for *_, n in SCHEDULE) + max_hard
    out = {key: [] for key in ("q_feat", "q_painted", "s_feat", "valid", "hard", "dsift", "inliers", "pos", "rot",
                                   "place")}
    gamma = LocalizeConfig().gamma
    for split in splits:
        hard = _hard_negatives((hard_negatives or {}).get(split, []))
        sp = ds[split]
        names = sp.names[:limit] if limit else sp.names
        segmenter = OracleSegmenter() if (sp.root / "instances").is_dir() else NoSegmenter()
        for name in tqdm(names, desc=f"scorer pairs {split}", unit="image", disable=not progress):
            i = sp.index(name)
            R, t = sp.R[i], sp.t[i]
            C = -R.T @ t
            poses, kinds, dsift, inliers = [], [], [], []
            for rv, dt in perturbations(rng):
                R_p = Rotation.from_rotvec(rv).as_matrix() @ R
                poses.append((R_p, -R_p @ (C + dt)))
                kinds.append(False)
            for R_h, t_h, d_h, n_h in hard.get(name, [])[:max_hard]:
                poses.append((R_h, t_h))
                kinds.append(True)
                dsift.append(d_h)
                inliers.append(n_h)
            errs = np.array([pose_errors(R_p, t_p, R, t) for R_p, t_p in poses])
            rgb_full = ds.read_rgb(split, name)
            try:
                dynamic = segment_query(segmenter, ds, split, name, rgb_full, gamma).dynamic
            except StageFailure:
                dynamic = np.zeros(rgb_full.shape[:2], bool)
            q = cv2.resize(rgb_full, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
            painted = np.where(cv2.resize(dynamic.astype(np.uint8), (cfg.width, cfg.height),
                                          interpolation=cv2.INTER_NEAREST)[..., None] > 0, 255, q)
            renders, _, _ = renderer.render_views(K, poses, cfg.width, cfg.height)
            feats = [np.asarray(prefix(jnp.asarray(np.stack(chunk), jnp.float32)), np.float16)
                     for chunk in np.array_split(np.concatenate([[q, painted], renders]), -(-(len(poses) + 2) // 8))]
            feats = np.concatenate(feats)
            n = len(poses)
            s_feat = np.zeros((P,) + feats.shape[1:], np.float16)
            s_feat[:n] = feats[2:]
            pad = np.zeros(P - n)
            out["q_feat"].append(feats[0])
            out["q_painted"].append(feats[1])
            out["s_feat"].append(s_feat)
            out["valid"].append(np.arange(P) < n)
            out["hard"].append(np.concatenate([kinds, pad]).astype(bool))
            out["dsift"].append(np.concatenate([np.full(n - len(dsift), np.nan), dsift, np.full(P - n, np.nan)]))
            out["inliers"].append(np.concatenate([np.zeros(n - len(inliers)), inliers, pad]).astype(np.int32))
            out["pos"].append(np.concatenate([errs[:, 0], pad]))
            out["rot"].append(np.concatenate([errs[:, 1], pad]))
            out["place"].append(place_of(C, tag))
    pairs = {key: np.stack(v) for key, v in out.items()}
    pairs["target"] = np.asarray(target_error(pairs["rot"], pairs["pos"]), np.float32)
    return pairs


def concatenate_pairs(parts: list[dict]) -> dict:
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def split_by_place(places: np.ndarray, held_out: float = 0.2, seed: int = 0,
                   must_hold: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (Q,) train / test masks: whole places held out (at least one each side when
    possible). `must_hold` (Q,) bool: when given, at least one held-out place has such an image
    (the query images with hard negatives, so that the gate is calibrated on them too)."""
    uniq = np.unique(places)
    rng = np.random.default_rng(seed)
    n_test = min(max(1, int(round(held_out * len(uniq)))), max(len(uniq) - 1, 1))
    order = rng.permutation(uniq)
    if must_hold is not None and must_hold.any():
        wanted = set(np.unique(places[must_hold]).tolist())
        first = next(p for p in order if p in wanted)
        order = np.array([first] + [p for p in order if p != first])
    test_places = set(order[:n_test].tolist())
    test = np.array([p in test_places for p in places])
    return ~test, test
