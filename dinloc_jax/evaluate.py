"""Evaluation: pose errors against the dataset's ground truth, the InLoc accuracy table
(% of queries within (0.25 m, 10 deg), (0.5 m, 10 deg), (1 m, 10 deg)), median errors,
cumulative curves over distance for several result files in one plot, and the same restricted
to queries whose dynamic occupancy exceeds 30 % (the paper's figure). A query missing from a
results file (failed) counts as not localized, with infinite error.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

THRESHOLDS = ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0))


class EvaluateError(ValueError):
    """A results file is malformed (the message names the file and line)."""


def read_results(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """`name qw qx qy qz tx ty tz` lines -> {name: (R (3, 3), t (3,))}."""
    from dinloc_jax.geometry import PoseFileError, read_pose_file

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


def summarize(pos: np.ndarray, rot: np.ndarray) -> dict:
    row = {f"{d:g}m_{a:g}deg": float(100 * np.mean((pos <= d) & (rot <= a))) if len(pos) else 0.0
           for d, a in THRESHOLDS}
    row["median_position_m"] = float(np.median(pos)) if len(pos) else float("nan")
    row["median_rotation_deg"] = float(np.median(rot)) if len(rot) else float("nan")
    row["queries"] = int(len(pos))
    row["localized"] = int(np.sum(np.isfinite(pos)))
    return row


def format_table(rows: dict[str, dict]) -> str:
    """Markdown table, one row per method."""
    cols = [f"{d:g} m, {a:g} deg" for d, a in THRESHOLDS]
    head = "| method | queries | " + " | ".join(cols) + " | median pos. (m) | median rot. (deg) |"
    lines = [head, "|" + "---|" * (len(cols) + 4)]
    for name, r in rows.items():
        vals = [f"{r[f'{d:g}m_{a:g}deg']:.1f}" for d, a in THRESHOLDS]
        lines.append(f"| {name} | {r['queries']} | " + " | ".join(vals) +
                     f" | {r['median_position_m']:.3f} | {r['median_rotation_deg']:.2f} |")
    return "\n".join(lines)


def evaluate(results: list[str | Path], dataset_root: str | Path, split: str, out: str | Path,
             labels: list[str] | None = None, occupancy_threshold: float = 0.30) -> dict:
    """Evaluates result files against `split` of the dataset; writes `out`/table.md,
    `out`/metrics.json and `out`/curves.png. Returns {label: summary} (and `label (occ>30%)`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dinloc_jax.dataset import load

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = load(dataset_root, splits=(split,), check_files=False)
    sp = ds[split]
    labels = labels or [Path(r).name.removesuffix(".txt") for r in results]
    occ = np.array([sp.occupancy.get(n, np.nan) for n in sp.names])
    busy = occ > occupancy_threshold
    rows, curves = {}, {}
    for label, path in zip(labels, results):
        pos, rot = pose_errors(read_results(path), sp.names, sp.R, sp.t)
        rows[label] = summarize(pos, rot)
        curves[label] = (pos, rot)
        if busy.any():
            rows[f"{label} (occupancy > {100 * occupancy_threshold:.0f}%)"] = summarize(pos[busy], rot[busy])
    panels = [("all queries", np.ones(len(sp.names), bool))] + ([(f"occupancy > {100 * occupancy_threshold:.0f}%",
                                                                   busy)] if busy.any() else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    d = np.linspace(0, 2.0, 201)
    for ax, (title, sel) in zip(axes[0], panels):
        for label, (pos, rot) in curves.items():
            ok = np.where(rot[sel] <= 10.0, pos[sel], np.inf)
            ax.plot(d, [100 * np.mean(ok <= x) for x in d], label=label)
        ax.set_xlabel("distance threshold (m), rotation <= 10 deg")
        ax.set_ylabel("correctly localized queries (%)")
        ax.set_title(f"{split}: {title} ({int(sel.sum())})")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)
    (out / "table.md").write_text(format_table(rows) + "\n")
    (out / "metrics.json").write_text(json.dumps(rows, indent=1))
    return rows
