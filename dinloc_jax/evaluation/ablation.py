"""Batched ablations of the online stage: a grid of settings evaluated on inputs computed once.

Per query, what no grid setting changes is computed once and cached on disk (`prepare_query`):
the query's masks before the small-mask reassignment, its keypoints, the retrieved images and
the raw 2D-3D matches (`stages.match_2d3d`). The grid then runs the rest of Algorithm 1:

- small-mask reassignment (gamma), beta criterion and match filtering (delta,
  min_track_length): one `vmap` over all filter settings (`stages.select_correspondences`);
- RANSAC PnP: the distinct PnP problems of all settings (a (setting, retrieved image) pair
  whose kept matches equal another's is the same problem with the same key) solved once by the
  pipeline's own kernels, the minimal samples once per problem and the ranking and local
  optimisation once per RANSAC threshold (`pnp_threshold_px`);
- shortlist by inliers (`candidates`), rendering and scoring of the distinct candidate poses,
  selection, and the selected pose re-fitted on all k images' matches (`refit`, the default).

The candidate extensions and the learned selection (UNBATCHED_FIELDS: `--pool`, `--correct`,
`--refine`, `--fuse`, a ranker, ...) are not run here; a base config that turns one on is refused.

Every setting's answer is the one the pipeline gives with that `LocalizeConfig` (same kernels,
same shapes, same keys; tested against `localize` and against `run_query_loop`, the plain loop
over settings calling the stages). Grid fields are `LocalizeConfig` field names (GRID_FIELDS).
"""


import itertools
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.ablation_inputs import (  # noqa: F401
    CACHE_VERSION,
    GRID_FIELDS,
    QueryInputs,
    SettingResult,
    cached_inputs,
    load_inputs,
    prepare_query,
    save_inputs,
)
from dinloc_jax.evaluation.ablation_report import (  # noqa: F401
    METRIC_COLUMNS,
    _ground_truth,
    _metrics_row,
    _write_csv,
    format_rows,
    plot_heatmaps,
)
from dinloc_jax.localization import stages
from dinloc_jax.localization.candidate_extensions import refitted_selection
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.localizer import Localizer
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.localization.pipeline import DatasetQueries
from dinloc_jax.localization.stage_types import Correspondences
from dinloc_jax.locks import run_lock, write_text_atomic
from dinloc_jax.masks import criteria as masks
from dinloc_jax.plugins import get_variant
from dinloc_jax.threads import single_threaded_blas

DEFAULT_GRID = {"gamma": (100, 400, 1600, 6400), "delta": (1e-9, 1e-6, 3e-5, 1e-3),
                "pnp_threshold_px": (4.0, 8.0, 12.0)}


# LocalizeConfig fields of stages the ablation does not run: a base config must leave them at their defaults
UNBATCHED_FIELDS = ("pool", "covisible", "correct", "prune", "ranker", "roll_search", "refine", "fuse")


class AblationError(ValueError):
    """Bad grid or inputs (the message names the argument or file)."""


# ----------------------------------------------------------------------------------------- grid
def parse_grid(items: list[str] | None) -> dict[str, tuple]:
    """['gamma=100,400', 'pnp_threshold_px=4,8'] -> {field: values}; None or [] -> DEFAULT_GRID."""
    if not items:
        return dict(DEFAULT_GRID)
    defaults = asdict(LocalizeConfig())
    grid: dict[str, tuple] = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or not values:
            raise AblationError(f"--grid {item!r}: expected FIELD=V1,V2,... with FIELD one of {', '.join(GRID_FIELDS)}")
        if name not in GRID_FIELDS:
            raise AblationError(f"--grid {item!r}: unknown field {name!r}; choose from {', '.join(GRID_FIELDS)}")
        kind = float if name == "selection_tolerance" else type(defaults[name])
        try:
            vals = tuple(kind(float(v)) if kind is int else kind(v) for v in values.split(","))
        except ValueError:
            raise AblationError(f"--grid {item!r}: values must be {kind.__name__}s") from None
        if kind is int and any(v < (1 if name in ("candidates", "pnp_hypotheses") else 0) for v in vals):
            raise AblationError(f"--grid {item!r}: values out of range")
        grid[name] = tuple(dict.fromkeys(vals))
    return grid


def grid_settings(grid: dict[str, tuple], base: LocalizeConfig) -> list[LocalizeConfig]:
    """Every combination of the grid's values on top of `base` (row-major in GRID_FIELDS order)."""
    fields = [f for f in GRID_FIELDS if f in grid]
    return [replace(base, **dict(zip(fields, combo))) for combo in itertools.product(*(grid[f] for f in fields))]


# --------------------------------------------------------------------------------- the batch
def _filter_grid(q_inst, q_cat, q_sizes, raw, gammas, deltas, lengths, n_pad, use_masks):
    """`stages.select_correspondences` vmapped over filter settings (F,): gamma (small-mask
    reassignment of the query), delta and min_track_length."""
    def one(gamma, delta, length):
        cat = masks.reassign_small_by_size(q_sizes, q_cat, gamma) if use_masks else q_cat
        return stages.select_correspondences(q_inst, cat, *raw, delta, length, n_pad=n_pad, use_masks=use_masks)

    return jax.vmap(one)(gammas, deltas, lengths)


_filter_grid_kernel = jax.jit(_filter_grid, static_argnames=("n_pad", "use_masks"))


def _query_masks(q: QueryInputs, gamma: int) -> stages.QueryMasks:
    cat = np.asarray(stages._reassign_small(jnp.asarray(q.instances), jnp.asarray(q.category), gamma))
    return stages.QueryMasks(q.instances, cat, q.dynamic)


def run_query_grid(loc, q: QueryInputs, rgb: np.ndarray, index: int, settings: list[LocalizeConfig]
                   ) -> list[SettingResult]:
    """Every setting's pose for one query, batched as the module docstring says."""
    if q.failure:
        return [SettingResult(None, None, q.failure, 0) for _ in settings]
    var, K = loc.variant, loc.K
    use_masks = var.masks_in_matching
    raw = q.raw
    k = raw.uv.shape[0]
    n_pad = stages.correspondence_padding(raw, settings[0].max_correspondences)
    # 1. filter settings, one vmap (without masks in matching they all filter alike)
    def filter_key(s):
        return (s.gamma, s.delta, s.min_track_length) if use_masks else (0, 0.0, 0)

    fkeys = list(dict.fromkeys(filter_key(s) for s in settings))
    fidx = {f: i for i, f in enumerate(fkeys)}
    if use_masks:
        q_inst, q_cat = jnp.asarray(q.instances, jnp.int32), jnp.asarray(q.category, jnp.int32)
        q_sizes = masks.mask_sizes(q_inst, q_cat.shape[0])
    else:
        q_inst, q_cat, q_sizes = jnp.zeros((1, 1), jnp.int32), jnp.zeros(1, jnp.int32), jnp.zeros(1, jnp.int32)
    g = jnp.asarray([f[0] for f in fkeys], jnp.int32)
    d = jnp.asarray([f[1] for f in fkeys], jnp.float32)
    L = jnp.asarray([f[2] for f in fkeys], jnp.int32)
    uv, X, valid, num, keep = map(np.asarray, _filter_grid_kernel(q_inst, q_cat, q_sizes, tuple(map(jnp.asarray, raw)),
                                                                  g, d, L, n_pad=n_pad, use_masks=use_masks))
    # 2. distinct PnP problems: (filter setting, image) pairs with the same kept matches
    problem_of = np.zeros((len(fkeys), k), np.int64)
    distinct: dict[tuple[int, bytes], int] = {}
    first: list[tuple[int, int]] = []
    for f in range(len(fkeys)):
        for r in range(k):
            key = (r, np.packbits(keep[f, r]).tobytes())
            if key not in distinct:
                distinct[key] = len(first)
                first.append((f, r))
            problem_of[f, r] = distinct[key]
    P = len(first)
    Kj = jnp.asarray(np.asarray(K, np.float32))
    # 3. PnP: per hypothesis count the samples once, per threshold the finish, in chunks of k
    #    problems (the pipeline's batch shape, so the compiled kernels are the pipeline's).
    base_key = jax.random.fold_in(jax.random.PRNGKey(settings[0].seed), index)
    image_keys = np.asarray(jax.random.split(base_key, k))
    thresholds = list(dict.fromkeys(s.pnp_threshold_px for s in settings))
    results: dict[tuple[int, float], stages.PoseCandidates] = {}
    for hyps in dict.fromkeys(s.pnp_hypotheses for s in settings):
        parts: dict[float, list] = {thr: [] for thr in thresholds}
        for c0 in range(0, P, k):
            n = min(P, c0 + k) - c0
            idx = list(range(c0, c0 + n)) + [c0 + n - 1] * (k - n)      # padded to the pipeline's k
            fs, rs = (np.array(v) for v in zip(*(first[p] for p in idx)))
            cuv, cX, cv = jnp.asarray(uv[fs, rs]), jnp.asarray(X[fs, rs]), jnp.asarray(valid[fs, rs])
            hyp = stages.pnp_hypotheses_kernel(jnp.asarray(image_keys[rs]), cuv, cX, cv, Kj, num_hypotheses=int(hyps))
            for thr in thresholds:
                res = stages.pnp_finish_kernel(hyp, cuv, cX, cv, Kj, jnp.float32(thr))
                parts[thr].append(jax.tree_util.tree_map(lambda v: np.asarray(v)[:n], res))
        for thr, chunks in parts.items():
            succ = np.concatenate([c.success for c in chunks])
            results[(hyps, thr)] = stages.PoseCandidates(
                np.concatenate([c.R for c in chunks]).astype(np.float64),
                np.concatenate([c.t for c in chunks]).astype(np.float64),
                np.where(succ, np.concatenate([c.num_inliers for c in chunks]), 0).astype(np.int64), succ)
    # 4. shortlist per setting; render and score the distinct candidate poses
    per_setting = []
    wanted: dict[bytes, int] = {}
    wanted_poses: list[tuple[np.ndarray, np.ndarray]] = []
    for s in settings:
        prob = problem_of[fidx[filter_key(s)]]
        poses = stages.PoseCandidates(*(v[prob] for v in results[(s.pnp_hypotheses, s.pnp_threshold_px)]))
        if not poses.success.any():
            per_setting.append(None)
            continue
        order = stages.shortlist(poses, s.candidates)
        slots = []
        for j in order:
            b = poses.R[j].tobytes() + poses.t[j].tobytes()
            if b not in wanted:
                wanted[b] = len(wanted_poses)
                wanted_poses.append((poses.R[j], poses.t[j]))
            slots.append(wanted[b])
        per_setting.append((poses, order, np.array(slots, np.int64)))
    errors = _score_poses(loc, rgb, q.dynamic if var.masks_in_verification else None, wanted_poses,
                          max(s.candidates for s in settings))
    out = []
    for s, entry in zip(settings, per_setting):
        if entry is None:
            out.append(SettingResult(None, None, "no_consensus", 0))
            continue
        poses, order, slots = entry
        best = stages.select_pose(poses, order, errors[slots], s.tolerance_for(loc.scorer),
                                  s.min_inliers_for(loc.map.info))
        f = fidx[filter_key(s)]
        best = _refitted(best, s, Correspondences(uv[f], X[f], valid[f], num[f]), K)
        out.append(SettingResult(best.R, best.t, "", best.num_inliers))
    return out


def _refitted(best: stages.Selection, s: LocalizeConfig, corr: Correspondences, K: np.ndarray) -> stages.Selection:
    """`best` re-fitted on all k images' matches where `s.refit` is on (as the pipeline does)."""
    if not s.refit:
        return best
    return refitted_selection(best, corr, K, s.pnp_threshold_px, s.refit_rounds, s.refit_steps)


def _score_poses(loc, rgb, dynamic, poses: list, batch: int) -> np.ndarray:
    """Verification errors (len(poses),) of candidate poses, rendered and scored `batch` at a time."""
    cfg = loc.config
    errs = []
    for c0 in range(0, len(poses), batch):
        chunk = poses[c0:c0 + batch]
        cand = stages.PoseCandidates(np.stack([p[0] for p in chunk]), np.stack([p[1] for p in chunk]),
                                     np.zeros(len(chunk), np.int64), np.ones(len(chunk), bool))
        renders, gate_renders = stages.render_for_scorer(loc.renderer, loc.scorer, cand, np.arange(len(chunk)), loc.K,
                                                         loc.size, cfg.verification_scale, batch)
        errs.append(stages.score_candidates(loc.scorer, rgb, dynamic, renders, gate_renders))
    return np.concatenate(errs) if errs else np.zeros(0)


def run_query_loop(loc, q: QueryInputs, rgb: np.ndarray, index: int, settings: list[LocalizeConfig]
                   ) -> list[SettingResult]:
    """The plain loop: for each setting, the pipeline's stages on the cached inputs (the
    reference `run_query_grid` is tested against, and the baseline of bench_ablation)."""
    if q.failure:
        return [SettingResult(None, None, q.failure, 0) for _ in settings]
    var = loc.variant
    out = []
    for s in settings:
        qm = _query_masks(q, s.gamma) if var.uses_masks else None
        corr = stages.correspondences_from_matches(q.raw, qm if var.masks_in_matching else None,
                                                   max_correspondences=s.max_correspondences,
                                                   min_track_length=s.min_track_length, delta=s.delta)
        key = jax.random.fold_in(jax.random.PRNGKey(s.seed), index)
        try:
            poses = stages.estimate_poses(key, corr, loc.K, threshold_px=s.pnp_threshold_px,
                                          num_hypotheses=s.pnp_hypotheses, adaptive=s.pnp_adaptive,
                                          confidence=s.pnp_confidence)
        except stages.StageFailure as e:
            out.append(SettingResult(None, None, e.code, 0))
            continue
        order = stages.shortlist(poses, s.candidates)
        renders, gate_renders = stages.render_for_scorer(loc.renderer, loc.scorer, poses, order, loc.K, loc.size,
                                                         s.verification_scale, s.candidates)
        errors = stages.score_candidates(loc.scorer, rgb, q.dynamic if var.masks_in_verification else None, renders,
                                         gate_renders)
        best = stages.select_pose(poses, order, errors, s.tolerance_for(loc.scorer),
                                  s.min_inliers_for(loc.map.info))
        best = _refitted(best, s, corr, loc.K)
        out.append(SettingResult(best.R, best.t, "", best.num_inliers))
    return out


# ---------------------------------------------------------------------------------- the run
@dataclass
class AblationOutput:
    settings: list[LocalizeConfig]
    rows: list[dict]
    names: list[str]
    results: list[list[SettingResult]]        # [query][setting]
    seconds: dict[str, float]


def run_ablation(map_root: str | Path, dataset_root: str | Path, split: str, out: str | Path,
                 grid: dict[str, tuple] | None = None, base: LocalizeConfig = LocalizeConfig(variant="d-inloc"), *,
                 limit: int | None = None, progress: bool = True, seed: int = 0, mode: str = "batched"
                 ) -> AblationOutput:
    """Evaluates every setting of `grid` (GRID_FIELDS -> values; None: DEFAULT_GRID) on the
    queries of `split`; writes `out/ablation.csv` (one row a setting: the LocalizeConfig fields
    of GRID_FIELDS, then METRIC_COLUMNS, then 95 % intervals and counts), `out/ablation.md` and
    heatmaps of each pair of gridded fields (`out/heatmap_A_B.png`, the others at the base
    config's value). mode 'loop' runs `run_query_loop` instead (same numbers, slower). Holds the
    run lock of `out` (a second ablation on it stops at once)."""
    if mode not in ("batched", "loop"):
        raise AblationError(f"mode {mode!r}: choose 'batched' or 'loop'")
    grid = dict(DEFAULT_GRID) if grid is None else grid
    if base.pnp_adaptive and mode == "batched":
        raise AblationError("the batched ablation runs the fixed-sample PnP (pnp_adaptive=False)")
    defaults = LocalizeConfig()
    unbatched = [f for f in UNBATCHED_FIELDS if getattr(base, f) != getattr(defaults, f)]
    if unbatched:
        raise AblationError(f"base config sets {', '.join(unbatched)}: the ablation does not run "
                            f"{'these stages' if len(unbatched) > 1 else 'this stage'} (leave at the default)")
    if get_variant(base.variant).ranker:
        raise AblationError(f"variant {base.variant!r} selects with a ranker, which the ablation does not run "
                            "(ablate its variant without the ranker, e.g. inloc for inloc++)")
    settings = grid_settings(grid, base)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out, "dinloc ablation"):
        return _run_ablation(map_root, dataset_root, split, out, grid, base, settings, limit, progress, seed, mode)


def _run_ablation(map_root, dataset_root, split: str, out: Path, grid: dict, base: LocalizeConfig, settings: list,
                  limit: int | None, progress: bool, seed: int, mode: str) -> AblationOutput:
    import time

    from tqdm import tqdm

    ds = load(dataset_root, splits=(split,), check_files=False)
    names = ds[split].names[:limit] if limit else ds[split].names
    queries = DatasetQueries(Localizer(load_map(map_root), base), ds, split)
    loc = queries.loc
    seconds = {}
    t0 = time.perf_counter()
    inputs = cached_inputs(queries, names, out / "cache" / split, progress)
    seconds["inputs"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    runner = run_query_grid if mode == "batched" else run_query_loop
    index_of = {n: i for i, n in enumerate(ds[split].names)}
    results = []
    for q in tqdm(inputs, desc=f"ablation {len(settings)} settings ({mode})", unit="query", disable=not progress):
        rgb = None if q.failure else ds.read_rgb(split, q.name)
        with single_threaded_blas():
            results.append(runner(loc, q, rgb, index_of[q.name], settings))
    seconds["grid"] = time.perf_counter() - t0
    R_gt, t_gt = _ground_truth(ds, split, names)
    rows = [_metrics_row(s, [results[i][j] for i in range(len(names))], R_gt, t_gt, seed)
            for j, s in enumerate(settings)]
    _write_csv(out / "ablation.csv", rows)
    write_text_atomic(out / "ablation.md", format_rows(rows, [f for f in GRID_FIELDS if f in grid]) + "\n")
    plot_heatmaps(rows, grid, base, out)
    write_text_atomic(out / "timings.json", json.dumps(seconds, indent=1))
    return AblationOutput(settings, rows, names, results, seconds)


