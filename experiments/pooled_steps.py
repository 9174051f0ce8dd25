"""Two steps of `experiments/candidate_steps.py` compared paired, pooled over several of its runs
(seeds) and both query splits: the rates at (5 cm, 2 deg) and (0.25 m, 10 deg), the difference with
its paired bootstrap interval and the queries won / lost, per split-seed and pooled.

    python experiments/pooled_steps.py STEP_A STEP_B OUT=DATASET [OUT=DATASET ...] [--splits ...]
                                                    [--out TABLE.md]

OUT: a `candidate_steps.py --out` folder holding STEP_A and STEP_B's results on both splits;
DATASET: the dataset it ran on (its ground truth). B is compared against A. A query a run did not
localize (or did not reach: `--limit`) counts as a miss.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import hits_at, pose_errors, read_results
from dinloc_jax.evaluation.statistics import paired_comparison

THRESHOLDS = ((0.05, 2.0), (0.25, 10.0))
SPLITS = ("query_static", "query_dynamic")


def split_hits(out: Path, split_data, split: str, step: str) -> list[np.ndarray]:
    """(Q,) bool hits of `step` on `split` (`split_data`: its ground truth, `load(...)[split]`) at
    each of THRESHOLDS."""
    res = out / f"{step}-{split.removeprefix('query_')}.txt"
    if not res.is_file():
        raise SystemExit(f"pooled_steps: {res} does not exist (run candidate_steps.py --steps {step} first)")
    pos, rot = pose_errors(read_results(res), split_data.names, split_data.R, split_data.t)
    return [hits_at(pos, rot, d, a) for d, a in THRESHOLDS]


def _cells(ha: list[np.ndarray], hb: list[np.ndarray]) -> str:
    cells = []
    for a, b in zip(ha, hb):
        c = paired_comparison(a, b)
        cells.append(f"{100 * a.mean():.1f} -> {100 * b.mean():.1f}, {c.difference:+.1f} "
                     f"[{c.ci95[0]:+.1f}, {c.ci95[1]:+.1f}], {c.won} / {c.lost}")
    return " | ".join(cells)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("step_a")
    p.add_argument("step_b")
    p.add_argument("runs", nargs="+", help="OUT=DATASET pairs")
    p.add_argument("--splits", nargs="+", default=list(SPLITS), choices=list(SPLITS))
    p.add_argument("--out", type=Path, help="write the table here too")
    a = p.parse_args(argv)
    lines = [f"| run, split ({a.step_a} -> {a.step_b}) | (5 cm, 2 deg): rates, paired difference, won / lost | "
             "(0.25 m, 10 deg) |", "|---|---|---|"]
    pooled_a: list[list[np.ndarray]] = [[] for _ in THRESHOLDS]
    pooled_b: list[list[np.ndarray]] = [[] for _ in THRESHOLDS]
    for run in a.runs:
        if "=" not in run:
            raise SystemExit(f"pooled_steps: {run!r} is not OUT=DATASET")
        out, dataset = (Path(x) for x in run.split("=", 1))
        ds = load(dataset, splits=tuple(a.splits), check_files=False)
        for split in a.splits:
            ha, hb = split_hits(out, ds[split], split, a.step_a), split_hits(out, ds[split], split, a.step_b)
            for i in range(len(THRESHOLDS)):
                pooled_a[i].append(ha[i])
                pooled_b[i].append(hb[i])
            lines.append(f"| {out.name}, `{split}` | {_cells(ha, hb)} |")
    ha, hb = [np.concatenate(h) for h in pooled_a], [np.concatenate(h) for h in pooled_b]
    lines.append(f"| **pooled ({len(ha[0])})** | {_cells(ha, hb)} |")
    text = "\n".join(lines)
    print(text)
    if a.out is not None:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
