"""Localization on converted real data (`dinloc convert`): the precise thresholds real RGB-D is
judged at, a peer estimator on the very same matches, the split's difficulty, and a few failure
pictures. Used by `experiments/tum_fr1_desk.py` and `experiments/sevenscenes.py`.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import hits_at, pose_errors
from dinloc_jax.evaluation.real_misses import cause_counts, classify_misses, format_misses
from dinloc_jax.evaluation.statistics import bootstrap_ci
from dinloc_jax.geometry.pose import Pose, write_pose_file
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.localizer import Localizer
from dinloc_jax.localization.mapping import MapConfig, MapError, build_map, load_map
from dinloc_jax.localization.pipeline import DatasetQueries
from dinloc_jax.localization.pose_correction import CORRECTED
from dinloc_jax.localization.stages import reprojection_errors

REAL_THRESHOLDS = ((0.05, 2.0), (0.1, 5.0), (0.25, 10.0))


def summarize_real(pos: np.ndarray, rot: np.ndarray, seed: int = 0) -> dict:
    """Per threshold of REAL_THRESHOLDS the rate (%) with its 95 % interval, median errors."""
    row = {}
    for d, a in REAL_THRESHOLDS:
        h = hits_at(pos, rot, d, a)
        row[f"{d:g}m_{a:g}deg"] = {"recall": float(100 * h.mean()), "ci95": list(bootstrap_ci(h, seed=seed))}
    row["median_position_m"] = float(np.median(pos))
    row["median_rotation_deg"] = float(np.median(rot))
    row["queries"], row["localized"] = int(len(pos)), int(np.isfinite(pos).sum())
    return row


def format_real(rows: dict[str, dict]) -> str:
    head = " | ".join(f"{d:g} m, {a:g} deg [95 % CI]" for d, a in REAL_THRESHOLDS)
    lines = [f"| method | queries | {head} | median pos. (cm) | median rot. (deg) |", "|" + "---|" * 7]
    for name, r in rows.items():
        cells = " | ".join(f"{r[f'{d:g}m_{a:g}deg']['recall']:.1f} [{r[f'{d:g}m_{a:g}deg']['ci95'][0]:.1f}, "
                           f"{r[f'{d:g}m_{a:g}deg']['ci95'][1]:.1f}]" for d, a in REAL_THRESHOLDS)
        lines.append(f"| {name} | {r['queries']} | {cells} | {100 * r['median_position_m']:.2f} | "
                     f"{r['median_rotation_deg']:.2f} |")
    return "\n".join(lines)


def split_difficulty(ds, split: str = "query") -> dict:
    """Distance (m) and viewing-direction angle (deg) from each query camera to its nearest
    database camera (by distance): medians and maxima."""
    q, db = ds[split], ds["db"]
    d = np.linalg.norm(q.centers[:, None] - db.centers[None], axis=2)
    j = d.argmin(1)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", q.R[:, 2], db.R[j, 2]), -1, 1)))
    dist = d[np.arange(len(j)), j]
    return {"median_m": float(np.median(dist)), "max_m": float(dist.max()), "median_deg": float(np.median(ang)),
            "max_deg": float(ang.max())}


def peer_pose(corr, row: int, K: np.ndarray, size: tuple[int, int], threshold_px: float):
    """PoseLib's LO-RANSAC + bundle adjustment on the correspondences of one retrieved image
    (the same matches the pipeline's selected pose came from): (R, t) world-to-camera or None."""
    import poselib

    valid = corr.valid[row]
    if valid.sum() < 4:
        return None
    cam = {"model": "PINHOLE", "width": int(size[0]), "height": int(size[1]),
           "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}
    pose, info = poselib.estimate_absolute_pose(corr.uv[row][valid].astype(np.float64),
                                                corr.X[row][valid].astype(np.float64), cam,
                                                {"max_reproj_error": float(threshold_px)}, {})
    if info.get("num_inliers", 0) < 6:
        return None
    return pose.R, pose.t


def ground_truth_consistency(uv: np.ndarray, X: np.ndarray, K: np.ndarray, est: tuple, gt: tuple,
                             inlier_px: float) -> tuple[float, float, int]:
    """How well the ground-truth pose explains the matches the estimate rests on: the median
    reprojection residual (px) of the estimate's inliers (within `inlier_px` under `est`) under
    `gt` and under `est`, and their count. A ground truth that explains its own map's matches
    worse than the estimate does bounds the precision any estimator can show against it."""

    r_est = reprojection_errors(uv, X, K, *est)
    inl = r_est <= inlier_px
    if not inl.any():
        return float("nan"), float("nan"), 0
    return float(np.median(reprojection_errors(uv[inl], X[inl], K, *gt))), float(np.median(r_est[inl])), \
        int(inl.sum())


def angular_speed(ds, split: str) -> np.ndarray:
    """(Q,) deg/s of each query camera from the ground truth of its neighbours in time (all
    splits' frames, names = timestamps), nan where names are not timestamps."""
    try:
        times = {s: np.array([float(n) for n in ds[s].names]) for s in ("db", split)}
    except ValueError:
        return np.full(len(ds[split].names), np.nan)
    all_t = np.concatenate([times["db"], times[split]])
    all_R = np.concatenate([ds["db"].R, ds[split].R])
    order = np.argsort(all_t)
    all_t, all_R = all_t[order], all_R[order]
    out = []
    for tq, Rq in zip(times[split], ds[split].R):
        i = int(np.searchsorted(all_t, tq))
        nb = [j for j in (i - 1, i + 1) if 0 <= j < len(all_t) and all_t[j] != tq]
        speeds = [np.degrees(np.arccos(np.clip((np.trace(all_R[j] @ Rq.T) - 1) / 2, -1, 1))) / abs(all_t[j] - tq)
                  for j in nb]
        out.append(float(np.mean(speeds)) if speeds else np.nan)
    return np.asarray(out)


def _source_row(rec) -> int:
    """The retrieved image (row of the per-image correspondences) of the chosen candidate: its own,
    a corrected candidate's source (`pose_correction.CORRECTED`), or for the pooled candidate the
    image with most PnP inliers."""
    chosen = rec.candidates[rec.selected].db.removeprefix(CORRECTED)
    return rec.retrieved.index(chosen) if chosen in rec.retrieved else int(np.argmax(rec.inliers))


def real_config(variant: str, *, segmenter: str = "none", refine: bool = False, seed: int = 0,
                settings: dict | None = None) -> LocalizeConfig:
    """The LocalizeConfig `run_real` localizes `variant` with (recorded in its metrics.json)."""
    return LocalizeConfig(variant=variant, seed=seed, segmenter=segmenter, refine=refine, **(settings or {}))


def run_real(map_root: Path, data: Path, out: Path, variants: list[str], *, segmenter: str = "none",
             refine: bool = False, seed: int = 0, split: str = "query", progress: bool = True,
             settings: dict | None = None) -> dict:
    """Localizes `split` with each variant (the map's segmenter for those with masks; `settings`:
    further LocalizeConfig fields, e.g. {"selection_tolerance": 0.0}), plus the
    peer estimator on the selected candidate's matches; writes out/<variant>.txt(.jsonl),
    out/table.md, out/metrics.json (with each variant's LocalizeConfig under "configs"),
    out/failures/*.jpg (the worst queries). Returns the rows."""
    from tqdm import tqdm


    out.mkdir(parents=True, exist_ok=True)
    ds = load(data, splits=("db", split), check_files=False)
    map_ = load_map(map_root)
    sp = ds[split]
    speed = angular_speed(ds, split)
    rows, timings, configs = {}, {}, {}
    for variant in variants:
        cfg = real_config(variant, segmenter=segmenter, refine=refine, seed=seed, settings=settings)
        configs[variant] = asdict(cfg)
        queries = DatasetQueries(Localizer(map_, cfg), ds, split)
        found, peer, recs, consistency = {}, {}, [], {}
        t0 = time.perf_counter()
        for k, name in enumerate(tqdm(sp.names, desc=f"localize {variant}", unit="query", disable=not progress)):
            res = queries.localize(k, name)
            rec = res.to_record(name)
            recs.append(rec)
            if rec.localized:
                found[name] = (np.asarray(rec.R), np.asarray(rec.t))
                row, corr = _source_row(rec), res.correspondences
                v = corr.valid[row]
                consistency[name] = ground_truth_consistency(
                    corr.uv[row][v], corr.X[row][v], ds.intrinsics.K, found[name], (sp.R[k], sp.t[k]),
                    cfg.pnp_threshold_px)
                p = peer_pose(corr, row, ds.intrinsics.K, (ds.intrinsics.width, ds.intrinsics.height),
                              cfg.pnp_threshold_px)
                if p is not None:
                    peer[name] = p
        timings[variant] = (time.perf_counter() - t0) / len(sp.names)
        label = variant + (" + refine" if refine else "")
        write_pose_file(out / f"{variant}.txt", [(n, Pose(*found[n])) for n in sp.names if n in found])
        (out / f"{variant}.txt.jsonl").write_text("".join(r.to_json() + "\n" for r in recs))
        pos, rot = pose_errors(found, sp.names, sp.R, sp.t)
        rows[label] = summarize_real(pos, rot, seed)
        ppos, prot = pose_errors(peer, sp.names, sp.R, sp.t)
        rows[f"PoseLib on {variant}'s matches"] = summarize_real(ppos, prot, seed)
        stage = {}
        for r in recs:
            for s, v in r.timings.items():
                stage[s] = stage.get(s, 0.0) + v / len(recs)
        rows[label]["seconds_per_query"] = timings[variant]
        rows[label]["stage_seconds_per_query"] = stage
        _failure_pictures(queries.loc, ds, split, sp, found, pos, rot, out / "failures" / variant)
        rows[label]["ground_truth_consistency"] = _consistency_summary(sp.names, pos, rot, consistency, speed)
        rows[label]["misses"] = classify_misses({r.name: r for r in recs}, sp.names, sp.R, sp.t,
                                                threshold=REAL_THRESHOLDS[0], angular_speed=speed)
    text = format_real(rows)
    diff = split_difficulty(ds, split)
    text += (f"\n\nNearest map camera to a query: median {diff['median_m']:.3f} m / {diff['median_deg']:.1f} deg "
             f"(max {diff['max_m']:.3f} m / {diff['max_deg']:.1f} deg).\n")
    for variant in variants:
        label = variant + (" + refine" if refine else "")
        text += "\n" + format_consistency(label, rows[label]["ground_truth_consistency"])
        counts = cause_counts(rows[label]["misses"])
        text += (f"\n{label}, misses at ({REAL_THRESHOLDS[0][0]:g} m, {REAL_THRESHOLDS[0][1]:g} deg) by cause: "
                 + ", ".join(f"{k} {v}" for k, v in counts.items()) + "\n\n" + format_misses(rows[label]["misses"])
                 + "\n")
    for variant in variants:
        label = variant + (" + refine" if refine else "")
        st = rows[label]["stage_seconds_per_query"]
        text += (f"\n{label}: {rows[label]['seconds_per_query']:.2f} s per query ("
                 + ", ".join(f"{k} {v:.2f}" for k, v in st.items()) + ")")
    (out / "table.md").write_text(text + "\n")
    (out / "metrics.json").write_text(json.dumps({"rows": rows, "split": diff, "configs": configs}, indent=1))
    return {"rows": rows, "split": diff, "text": text}


def _consistency_summary(names: list[str], pos: np.ndarray, rot: np.ndarray, consistency: dict,
                         speed: np.ndarray) -> dict:
    """Per group of queries (hits / misses at the first REAL_THRESHOLDS): how many, the median
    residual of the estimate's inliers under the ground truth and under the estimate (px), how
    many of the group the ground truth explains worse than the estimate, the median angular speed
    (deg/s)."""
    d, a = REAL_THRESHOLDS[0]
    hit = hits_at(pos, rot, d, a)
    out = {}
    for group, sel in (("hits", hit), ("misses", ~hit)):
        idx = [i for i in np.nonzero(sel)[0] if names[i] in consistency]
        gt = np.array([consistency[names[i]][0] for i in idx])
        est = np.array([consistency[names[i]][1] for i in idx])
        out[group] = {"queries": int(sel.sum()), "gt_residual_px": float(np.nanmedian(gt)) if idx else None,
                      "estimate_residual_px": float(np.nanmedian(est)) if idx else None,
                      "gt_worse": int(np.sum(gt > est)), "angular_speed_deg_s": float(np.nanmedian(speed[sel]))
                      if sel.any() and np.isfinite(speed[sel]).any() else None}
    return out


def format_consistency(label: str, c: dict) -> str:
    d, a = REAL_THRESHOLDS[0]
    parts = []
    for group in ("hits", "misses"):
        g = c[group]
        if g["gt_residual_px"] is None:
            parts.append(f"{g['queries']} {group}")
            continue
        turn = g["angular_speed_deg_s"]
        speed = "" if turn is None else f", camera turning at a median {turn:.0f} deg/s"
        parts.append(f"{g['queries']} {group}: the estimate's inliers lie a median {g['gt_residual_px']:.2f} px from "
                     f"their projection under the ground truth vs {g['estimate_residual_px']:.2f} px under the "
                     f"estimate (ground truth worse for {g['gt_worse']}){speed}")
    return f"{label}, ground truth against its own map at ({d:g} m, {a:g} deg): " + "; ".join(parts)


def _failure_pictures(loc, ds, split, sp, poses: dict, pos, rot, folder: Path, worst: int = 4) -> None:
    """The query and the render at its estimated pose (`poses`: {name: (R, t)}), side by side, for
    the `worst` queries outside (5 cm, 2 deg)."""
    import cv2

    bad = [i for i in np.argsort(-np.nan_to_num(pos, posinf=1e9)) if not (pos[i] <= 0.05 and rot[i] <= 2.0)][:worst]
    if not bad:
        return
    folder.mkdir(parents=True, exist_ok=True)
    for i in bad:
        name = sp.names[i]
        photo = ds.read_rgb(split, name)
        panels = [photo]
        if name in poses:
            rgb, _, _ = loc.renderer.render_views(ds.intrinsics.K, [poses[name]], photo.shape[1], photo.shape[0])
            panels.append(rgb[0])
        img = np.concatenate(panels, 1)
        label = f"{name}: {pos[i]:.3f} m, {rot[i]:.2f} deg" if np.isfinite(pos[i]) else f"{name}: not localized"
        cv2.putText(img, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 0), 2)
        cv2.imwrite(str(folder / f"{name}.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])


def add_experiment_arguments(ap, default_out: str, block_help: str) -> None:
    """The command-line options the real-data experiment scripts share."""
    ap.add_argument("--out", type=Path, default=Path(default_out))
    rule = ap.add_mutually_exclusive_group()
    rule.add_argument("--query-blocks", type=float, default=None, help=block_help)
    rule.add_argument("--split-every", type=int, default=None, help="every N-th frame is a query")
    ap.add_argument("--frames", type=int, default=None, help="N frames only (from --start)")
    ap.add_argument("--start", type=int, default=0, help="skip the first N frames")
    ap.add_argument("--variants", nargs="+", default=["inloc"],
                    help="variants with masks need a real segmenter (--segmenter yolo)")
    ap.add_argument("--segmenter", default="none", help="none | yolo (the optional extra)")
    ap.add_argument("--refine", action="store_true")
    ap.add_argument("--refit", action=argparse.BooleanOptionalAction, default=LocalizeConfig().refit,
                    help="re-fit the selected pose on all k images' matches (the default since session 21; "
                         "the tables of docs/results/real-data.md made before it: --no-refit)")


def run_experiment(args, convert) -> int:
    """convert(data folder, split rule) if needed, build (or reuse) the map, `run_real`, print."""

    enable_compilation_cache()
    data, map_dir = args.out / "data", args.out / "map"
    convert(data, {"split_every": args.split_every, "query_blocks": args.query_blocks})
    config = MapConfig(segmenter=args.segmenter)
    try:
        m = load_map(map_dir)
        if m.config != config or Path(m.info["dataset"]).resolve() != data.resolve():
            raise MapError("settings changed")
    except MapError:
        build_map(data, map_dir, config, force=True)
    res = run_real(map_dir, data, args.out / "results", args.variants, segmenter=args.segmenter, refine=args.refine,
                   settings={"refit": args.refit})
    print(res["text"])
    return 0
