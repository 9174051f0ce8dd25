"""Accuracy against dynamic occupancy: the queries of a split binned by the share of their
pixels on dynamic objects (the generator's `occupancy.txt`), each method's rate at a threshold
per bin with its 95 % bootstrap interval, as a table and a plot.

    python experiments/occupancy.py RESULTS.txt [...] --gt DATASET --split query_dynamic --out DIR
        [--labels ...] [--bins 0 0.1 0.2 0.3 0.5 1] [--threshold 0.25 10] [--seed 0]

Writes DIR/occupancy.md, DIR/occupancy.json and DIR/occupancy.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import hits_at, pose_errors, read_results
from dinloc_jax.evaluation.statistics import bootstrap_ci


def occupancy_table(results: list[Path], labels: list[str], dataset: Path, split: str, bins: list[float],
                    threshold: tuple[float, float], seed: int = 0) -> dict:
    """{label: [{"bin": [lo, hi], "queries": n, "recall": %, "ci95": [lo, hi]}, ...]}."""
    sp = load(dataset, splits=(split,), check_files=False)[split]
    occ = np.array([sp.occupancy.get(n, np.nan) for n in sp.names])
    if not np.isfinite(occ).any():
        raise SystemExit(f"error: {sp.root / 'occupancy.txt'} is missing or empty: no occupancy to bin by")
    out = {}
    for label, path in zip(labels, results):
        pos, rot = pose_errors(read_results(path), sp.names, sp.R, sp.t)
        hits = hits_at(pos, rot, *threshold)
        rows = []
        for lo, hi in zip(bins[:-1], bins[1:]):
            sel = (occ >= lo) & ((occ < hi) | ((hi == bins[-1]) & (occ <= hi)))
            h = hits[sel]
            rows.append({"bin": [lo, hi], "queries": int(sel.sum()),
                         "recall": float(100 * h.mean()) if len(h) else float("nan"),
                         "ci95": list(bootstrap_ci(h, seed=seed)) if len(h) else [float("nan")] * 2})
        out[label] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", type=Path)
    ap.add_argument("--gt", type=Path, required=True)
    ap.add_argument("--split", default="query_dynamic")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--labels", nargs="*", default=None)
    ap.add_argument("--bins", nargs="+", type=float, default=[0, 0.1, 0.2, 0.3, 0.5, 1.0])
    ap.add_argument("--threshold", nargs=2, type=float, default=[0.25, 10.0], metavar=("M", "DEG"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    labels = args.labels or [p.name.removesuffix(".txt") for p in args.results]
    if len(labels) != len(args.results) or sorted(args.bins) != args.bins or len(args.bins) < 2:
        print("error: one label per results file, and at least two increasing --bins", file=sys.stderr)
        return 2
    table = occupancy_table(args.results, labels, args.gt, args.split, args.bins, tuple(args.threshold), args.seed)
    d, a = args.threshold
    bins = [f"{100 * lo:.0f}-{100 * hi:.0f} %" for lo, hi in zip(args.bins[:-1], args.bins[1:])]
    counts = [r["queries"] for r in next(iter(table.values()))]
    lines = [f"Share of queries within ({d:g} m, {a:g} deg) by dynamic occupancy [95 % CI]:", "",
             "| method | " + " | ".join(f"{b} ({n})" for b, n in zip(bins, counts)) + " |",
             "|---|" + "---|" * len(bins)]
    for label, rows in table.items():
        cells = [f"{r['recall']:.1f} [{r['ci95'][0]:.1f}, {r['ci95'][1]:.1f}]" if r["queries"] else "–" for r in rows]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "occupancy.md").write_text(text + "\n")
    (args.out / "occupancy.json").write_text(json.dumps(table, indent=1))
    _plot(table, bins, args.out / "occupancy.png", f"within ({d:g} m, {a:g} deg)")
    print(text)
    return 0


def _plot(table: dict, bins: list[str], path: Path, what: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    x = np.arange(len(bins))
    width = 0.8 / max(1, len(table))
    for i, (label, rows) in enumerate(table.items()):
        y = np.array([r["recall"] for r in rows])
        lo = np.array([r["ci95"][0] for r in rows])
        hi = np.array([r["ci95"][1] for r in rows])
        ax.bar(x + i * width - 0.4 + width / 2, y, width, label=label,
               yerr=np.nan_to_num(np.stack([y - lo, hi - y])), capsize=2)
    ax.set_xticks(x, bins)
    ax.set_xlabel("dynamic occupancy of the query")
    ax.set_ylabel(f"% of queries {what}")
    ax.set_ylim(0, 100)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
