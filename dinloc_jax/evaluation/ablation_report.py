"""The batched ablation's outputs: one metrics row a setting (rates with intervals, medians), the
CSV, the Markdown table and the heatmaps of each pair of gridded fields."""

from __future__ import annotations

import csv
import itertools
import os
from pathlib import Path

import numpy as np

from dinloc_jax.evaluation.ablation_inputs import GRID_FIELDS, SettingResult
from dinloc_jax.evaluation.evaluate import THRESHOLDS, pose_errors, summarize, threshold_key
from dinloc_jax.localization.config import LocalizeConfig

METRIC_COLUMNS = ("pct_0.25m_10deg", "pct_0.5m_10deg", "pct_1m_10deg", "median_pos_m", "median_rot_deg")


def _ground_truth(ds, split, names):
    sp = ds[split]
    idx = [sp.index(n) for n in names]
    return sp.R[idx], sp.t[idx]


def _metrics_row(setting: LocalizeConfig, answers: list[SettingResult], R_gt, t_gt, seed: int) -> dict:

    names = list(range(len(answers)))
    found = {i: (a.R, a.t) for i, a in enumerate(answers) if a.R is not None}
    pos, rot = pose_errors(found, names, R_gt, t_gt)
    summary = summarize(pos, rot, seed=seed)
    row = {f: getattr(setting, f) for f in GRID_FIELDS}
    for (d, a), col in zip(THRESHOLDS, METRIC_COLUMNS[:3]):
        row[col] = summary[threshold_key(d, a)]["recall"]
    row["median_pos_m"] = summary["median_position_m"]
    row["median_rot_deg"] = summary["median_rotation_deg"]
    for (d, a), col in zip(THRESHOLDS, METRIC_COLUMNS[:3]):
        lo, hi = summary[threshold_key(d, a)]["ci95"]
        row[f"{col}_ci_lo"], row[f"{col}_ci_hi"] = lo, hi
    row["queries"], row["localized"] = summary["queries"], summary["localized"]
    return row


def _write_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, path)


def format_rows(rows: list[dict], fields: list[str]) -> str:
    """Markdown table of the grid: the gridded fields, then each rate with its interval."""
    head = ("| " + " | ".join(fields) + " | 0.25 m, 10 deg | 0.5 m, 10 deg | 1 m, 10 deg | median pos. (m) "
            "| median rot. (deg) |")
    lines = [head, "|" + "---|" * (len(fields) + 5)]
    for r in rows:
        cells = [f"{r[f]:g}" for f in fields]
        cells += [f"{r[c]:.1f} [{r[c + '_ci_lo']:.1f}, {r[c + '_ci_hi']:.1f}]" for c in METRIC_COLUMNS[:3]]
        cells += [f"{r['median_pos_m']:.3f}", f"{r['median_rot_deg']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_heatmaps(rows: list[dict], grid: dict[str, tuple], base: LocalizeConfig, out: Path,
                  metrics: tuple[str, ...] = ("pct_0.25m_10deg", "pct_1m_10deg")) -> list[Path]:
    """One figure per pair of gridded fields (more than one value each): a heatmap per metric,
    the other fields at the base config's value (or their first grid value)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fields = [f for f in GRID_FIELDS if len(grid.get(f, ())) > 1]
    fixed = {f: (getattr(base, f) if getattr(base, f) in grid[f] else grid[f][0]) for f in grid}
    paths = []
    for a, b in itertools.combinations(fields, 2):
        fig, axes = plt.subplots(1, len(metrics), figsize=(4.6 * len(metrics), 3.8), squeeze=False)
        for ax, metric in zip(axes[0], metrics):
            M = np.full((len(grid[a]), len(grid[b])), np.nan)
            for r in rows:
                if all(r[f] == fixed[f] for f in grid if f not in (a, b)):
                    M[grid[a].index(r[a]), grid[b].index(r[b])] = r[metric]
            im = ax.imshow(M, cmap="viridis", aspect="auto")
            for i, j in itertools.product(range(M.shape[0]), range(M.shape[1])):
                ax.text(j, i, f"{M[i, j]:.1f}", ha="center", va="center", color="w", fontsize=8)
            ax.set_xticks(range(len(grid[b])), [f"{v:g}" for v in grid[b]])
            ax.set_yticks(range(len(grid[a])), [f"{v:g}" for v in grid[a]])
            ax.set_xlabel(b)
            ax.set_ylabel(a)
            ax.set_title(metric.replace("pct_", "% ").replace("_", " "))
            fig.colorbar(im, ax=ax)
        others = ", ".join(f"{f}={fixed[f]:g}" for f in grid if f not in (a, b))
        fig.suptitle(f"{a} x {b}" + (f" ({others})" if others else ""), fontsize=9)
        fig.tight_layout()
        path = out / f"heatmap_{a}_{b}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
