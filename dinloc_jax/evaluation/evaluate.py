"""Evaluation: pose errors against the dataset's ground truth, the InLoc accuracy table
(% of queries within (0.25 m, 10 deg), (0.5 m, 10 deg), (1 m, 10 deg)), median errors,
cumulative curves over distance for several result files in one plot, and the same restricted
to queries whose dynamic occupancy exceeds 30 % (the paper's figure). A query missing from a
results file (failed) counts as not localized, with infinite error.

Every percentage comes with a 95 % percentile-bootstrap interval over queries (seeded;
`dinloc_jax.evaluation.statistics`), two methods on the same queries with a paired comparison. With the
per-query records beside a results file (`<results>.jsonl`), evaluation also gives the
oracle-among-candidates ceiling (the rate if verification always picked the best verified
candidate; a query whose reported pose is within counts too, as a pose re-fitted by `--refit` can
be where no candidate was) and, for each miss, where it was lost: `failed` (no pose: the record's
failure code), `retrieval` (no retrieved database image within 2 m and 45 deg of the truth and no verified
candidate within the threshold), `pose` (a retrieved image near the truth, but no verified
candidate within the threshold) or `selection` (a verified candidate within the threshold, not
chosen). The selection ceiling: `picked_best`, how often the chosen candidate is the best of the
l verified ones by true error (rot_deg + 10 pos_m, the learned scorer's target), over the queries
with candidates. Beside the causes, what each miss looks like (`miss_kinds`: few matches,
shifted, elsewhere, near miss, no pose).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.miss_kinds import format_kinds, kinds_by_cause
from dinloc_jax.evaluation.statistics import PairedComparison, bootstrap_ci, paired_comparison
from dinloc_jax.geometry.pose import PoseFileError, read_pose_file
from dinloc_jax.localization.records import read_records

THRESHOLDS = ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0))
MISS_CAUSES = ("failed", "retrieval", "pose", "selection")
NEAR_M, NEAR_DEG = 2.0, 45.0          # a retrieved image "near the truth" (the retrieval recall's rule)


def threshold_key(d: float, a: float) -> str:
    return f"{d:g}m_{a:g}deg"


def hits_at(pos: np.ndarray, rot: np.ndarray, d: float, a: float) -> np.ndarray:
    """(Q,) bool: within d metres and a degrees."""
    return (pos <= d) & (rot <= a)


class EvaluateError(ValueError):
    """A results file is malformed (the message names the file and line)."""


def read_results(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """`name qw qx qy qz tx ty tz` lines -> {name: (R (3, 3), t (3,))}."""

    path = Path(path)
    if not path.exists():
        raise EvaluateError(f"results file {path} does not exist")
    try:
        return {n: (p.R, p.t) for n, p in read_pose_file(path).items()}
    except PoseFileError as e:
        raise EvaluateError(str(e)) from None


def pose_errors(results: dict, names: list[str], R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (deg) errors per ground-truth query; inf where missing."""
    pos = np.full(len(names), np.inf)
    rot = np.full(len(names), np.inf)
    for i, n in enumerate(names):
        if n in results:
            R, t = results[n]
            pos[i] = np.linalg.norm(-R.T @ t + R_gt[i].T @ t_gt[i])
            rot[i] = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt[i]) - 1) / 2, -1, 1)))
    return pos, rot


def summarize(pos: np.ndarray, rot: np.ndarray, seed: int = 0) -> dict:
    """Per threshold {"recall": % , "ci95": [lo, hi]}, median errors, query counts."""
    row = {}
    for d, a in THRESHOLDS:
        hits = hits_at(pos, rot, d, a)
        row[threshold_key(d, a)] = {"recall": float(100 * hits.mean()) if len(pos) else 0.0,
                                    "ci95": list(bootstrap_ci(hits, seed=seed))}
    row["median_position_m"] = float(np.median(pos)) if len(pos) else float("nan")
    row["median_rotation_deg"] = float(np.median(rot)) if len(rot) else float("nan")
    row["queries"] = int(len(pos))
    row["localized"] = int(np.sum(np.isfinite(pos)))
    return row


def _cell(v: dict) -> str:
    return f"{v['recall']:.1f} [{v['ci95'][0]:.1f}, {v['ci95'][1]:.1f}]"


def format_table(rows: dict[str, dict]) -> str:
    """Markdown table, one row per method: each rate with its 95 % bootstrap interval."""
    cols = [f"{d:g} m, {a:g} deg [95 % CI]" for d, a in THRESHOLDS]
    head = "| method | queries | " + " | ".join(cols) + " | median pos. (m) | median rot. (deg) |"
    lines = [head, "|" + "---|" * (len(cols) + 4)]
    for name, r in rows.items():
        vals = [_cell(r[threshold_key(d, a)]) for d, a in THRESHOLDS]
        lines.append(f"| {name} | {r['queries']} | " + " | ".join(vals) +
                     f" | {r['median_position_m']:.3f} | {r['median_rotation_deg']:.2f} |")
    return "\n".join(lines)


def miss_analysis(records: dict, names: list[str], pos: np.ndarray, rot: np.ndarray, R_gt: np.ndarray,
                  t_gt: np.ndarray, db_poses: dict[str, tuple[np.ndarray, np.ndarray]], seed: int = 0) -> dict:
    """From the per-query records {name: QueryRecord} and the chosen poses' errors pos, rot (Q,):
    per threshold the oracle-among-candidates ceiling {"recall", "ci95"} and the misses counted by
    cause (MISS_CAUSES, see the module docstring), and "picked_best" {"rate", "ci95", "queries"}.
    db_poses: {db name: (R, t)}."""
    q = len(names)
    picked: list[bool] = []
    failed = np.zeros(q, bool)
    near = np.zeros(q, bool)
    candidate_errors: list[tuple[np.ndarray, np.ndarray]] = []
    for i, n in enumerate(names):
        r = records.get(n)
        failed[i] = r is None or not r.localized
        cands = r.candidates if r is not None else []
        candidate_errors.append(pose_errors({j: (np.asarray(c.R), np.asarray(c.t)) for j, c in enumerate(cands)},
                                            list(range(len(cands))), np.repeat(R_gt[i][None], len(cands), 0),
                                            np.repeat(t_gt[i][None], len(cands), 0)))
        if cands and r.selected is not None and r.localized:
            cp, cr = candidate_errors[-1]
            combined = cr + 10.0 * cp
            picked.append(bool(combined[r.selected] <= combined.min() + 1e-9))
        C_q, axis_q = -R_gt[i].T @ t_gt[i], R_gt[i][2]
        for db in (r.retrieved if r is not None else []):
            if db in db_poses:
                R_d, t_d = db_poses[db]
                angle = np.degrees(np.arccos(np.clip(R_d[2] @ axis_q, -1.0, 1.0)))
                if np.linalg.norm(-R_d.T @ t_d - C_q) < NEAR_M and angle < NEAR_DEG:
                    near[i] = True
                    break
    out = {}
    for d, a in THRESHOLDS:
        miss = ~hits_at(pos, rot, d, a)
        # a candidate within, or the reported pose itself (a re-fitted pose, `--refit`, can be within
        # where no candidate was): the ceiling is never below the rate
        good = np.array([bool(np.any(hits_at(cp, cr, d, a))) for cp, cr in candidate_errors], bool) | ~miss
        cause = [None if not m else "failed" if f else "selection" if g else "pose" if n else "retrieval"
                 for m, f, g, n in zip(miss, failed, good, near)]
        out[threshold_key(d, a)] = {
            "ceiling": {"recall": float(100 * good.mean()) if q else 0.0, "ci95": list(bootstrap_ci(good, seed=seed))},
            "misses": {c: cause.count(c) for c in MISS_CAUSES},
            "kinds": kinds_by_cause(records, names, pos, rot, cause, NEAR_M, NEAR_DEG, a)}
    picked_arr = np.array(picked, bool)
    out["picked_best"] = {"rate": float(100 * picked_arr.mean()) if len(picked_arr) else 0.0,
                          "ci95": list(bootstrap_ci(picked_arr, seed=seed)) if len(picked_arr) else [0.0, 0.0],
                          "queries": int(len(picked_arr))}
    return out


def format_analysis(analysis: dict[str, dict]) -> str:
    """Markdown table: per method and threshold the ceiling and the misses by cause."""
    head = ("| method | threshold | ceiling [95 % CI] | " + " | ".join(f"lost: {c}" for c in MISS_CAUSES)
            + " | picked the best candidate [95 % CI] |")
    lines = [head, "|" + "---|" * (4 + len(MISS_CAUSES))]
    for name, per in analysis.items():
        pb = per.get("picked_best")
        best = f"{_cell({'recall': pb['rate'], 'ci95': pb['ci95']})} of {pb['queries']}" if pb else "-"
        for d, a in THRESHOLDS:
            v = per[threshold_key(d, a)]
            lines.append(f"| {name} | {d:g} m, {a:g} deg | {_cell(v['ceiling'])} | "
                         + " | ".join(str(v["misses"][c]) for c in MISS_CAUSES) + f" | {best} |")
    return "\n".join(lines)


def evaluate(results: list[str | Path], dataset_root: str | Path, split: str, out: str | Path,
             labels: list[str] | None = None, occupancy_threshold: float = 0.30, seed: int = 0,
             comparisons: list[tuple[str, str]] = ()) -> dict:
    """Evaluates result files against `split` of the dataset; writes `out`/table.md,
    `out`/metrics.json ({label: {threshold: {"recall", "ci95", and with records "ceiling",
    "misses"}, medians, counts}}), `out`/curves.png and, for each (A, B) label pair in
    `comparisons`, the paired comparison of B against A in `out`/comparisons.json. Returns
    {"rows": {label: summary, and `label (occupancy > 30%)`}, "analysis": {label: miss analysis},
    "comparisons": {"B vs A": {threshold: PairedComparison}}, "text": the markdown of table.md}."""

    out = Path(out)
    labels = labels or [Path(r).name.removesuffix(".txt") for r in results]
    if len(labels) != len(results):
        raise EvaluateError(f"{len(labels)} labels for {len(results)} results files")
    for a, b in comparisons:
        for lab in (a, b):
            if lab not in labels:
                raise EvaluateError(f"--compare {a} {b}: {lab!r} is not one of the labels {labels}")
    out.mkdir(parents=True, exist_ok=True)
    ds = load(dataset_root, check_files=False)
    if split not in ds.splits:
        raise EvaluateError(f"dataset {dataset_root} has no split {split!r}")
    sp = ds[split]
    db_poses = {n: (ds["db"].R[i], ds["db"].t[i]) for i, n in enumerate(ds["db"].names)} if "db" in ds.splits else {}
    occ = np.array([sp.occupancy.get(n, np.nan) for n in sp.names])
    busy = occ > occupancy_threshold
    rows, curves, analysis = {}, {}, {}
    for label, path in zip(labels, results):
        poses = read_results(path)
        absent = len(set(sp.names) - set(poses))
        if absent:
            warnings.warn(f"{path}: no pose for {absent} of the {len(sp.names)} queries of {split} (each counts as a "
                          f"failure)", stacklevel=2)
        pos, rot = pose_errors(poses, sp.names, sp.R, sp.t)
        rows[label] = summarize(pos, rot, seed)
        curves[label] = (pos, rot)
        jsonl = Path(str(path) + ".jsonl")
        if jsonl.exists():
            records = read_records(jsonl, strict=True)
            analysis[label] = miss_analysis(records, sp.names, pos, rot, sp.R, sp.t, db_poses, seed)
            for key, v in analysis[label].items():
                if key in rows[label]:
                    rows[label][key].update(v)
            rows[label]["picked_best"] = analysis[label]["picked_best"]
        if busy.any():
            rows[f"{label} (occupancy > {100 * occupancy_threshold:.0f}%)"] = summarize(pos[busy], rot[busy], seed)
    paired = {}
    for a, b in comparisons:
        paired[f"{b} vs {a}"] = {
            threshold_key(d, ang): paired_comparison(hits_at(*curves[a], d, ang), hits_at(*curves[b], d, ang),
                                                     seed=seed) for d, ang in THRESHOLDS}
    panels = [("all queries", np.ones(len(sp.names), bool))] + ([(f"occupancy > {100 * occupancy_threshold:.0f}%",
                                                                   busy)] if busy.any() else [])
    plot_curves(out / "curves.png", curves, [(f"{split}: {title} ({int(sel.sum())})", sel) for title, sel in panels])
    text = format_table(rows) + "\n"
    if analysis:
        text += ("\nOracle-among-candidates ceiling and where the misses were lost:\n\n"
                 + format_analysis(analysis) + "\n")
        (d, a), first = THRESHOLDS[0], threshold_key(*THRESHOLDS[0])
        text += (f"\nWhat the misses at ({d:g} m, {a:g} deg) look like (`evaluation.miss_kinds`):\n\n"
                 + format_kinds({m: v[first]["kinds"] for m, v in analysis.items()}, MISS_CAUSES,
                                f"{d:g} m, {a:g} deg") + "\n")
    if paired:
        text += "\nPaired comparisons (difference in percentage points, paired bootstrap 95 % CI):\n\n" \
            + format_comparisons(paired) + "\n"
    (out / "table.md").write_text(text)
    (out / "metrics.json").write_text(json.dumps(rows, indent=1))
    if paired:
        (out / "comparisons.json").write_text(comparisons_json(paired))
    return {"rows": rows, "analysis": analysis, "comparisons": paired, "text": text}


def plot_curves(path: Path, curves: dict[str, tuple[np.ndarray, np.ndarray]], panels: list[tuple[str, np.ndarray]]
                ) -> None:
    """Cumulative share of queries within a distance (rotation <= 10 deg) per method, one panel per
    (title, query selection (Q,) bool); written to `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    d = np.linspace(0, 2.0, 201)
    for ax, (title, sel) in zip(axes[0], panels):
        for label, (pos, rot) in curves.items():
            ok = np.where(rot[sel] <= 10.0, pos[sel], np.inf)
            ax.plot(d, [100 * np.mean(ok <= x) for x in d], label=label)
        ax.set_xlabel("distance threshold (m), rotation <= 10 deg")
        ax.set_ylabel("correctly localized queries (%)")
        ax.set_title(title)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def comparisons_json(paired: dict[str, dict[str, PairedComparison]]) -> str:
    """comparisons.json: {"B vs A": {threshold: {difference_pp, ci95, won, lost, queries, significant}}}."""
    return json.dumps({k: {th: {"difference_pp": c.difference, "ci95": list(c.ci95), "won": c.won, "lost": c.lost,
                                "queries": c.queries, "significant": c.significant} for th, c in v.items()}
                       for k, v in paired.items()}, indent=1)


def format_comparisons(paired: dict[str, dict]) -> str:
    head = "| comparison | " + " | ".join(f"{d:g} m, {a:g} deg" for d, a in THRESHOLDS) + " |"
    lines = [head, "|" + "---|" * (1 + len(THRESHOLDS))]
    for name, per in paired.items():
        lines.append(f"| {name} | " + " | ".join(per[threshold_key(d, a)].describe() for d, a in THRESHOLDS) + " |")
    return "\n".join(lines)
