"""Shortlist sizes: k retrieved database images and l verified candidates against accuracy, the
oracle-among-candidates ceiling (the best verified candidate by true error) and time per query.

    python benchmarks/bench_shortlist.py --map out/small_map --data out/small [--variant d-inloc]
        [--splits query_static query_dynamic] [--ks 10 25 50 100] [--ls 10 20] [--out out/shortlist]

Runs `dinloc localize` for every (k, l) (resuming finished runs) and prints one table per split.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from dinloc_jax import LocalizeConfig, localize
from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import pose_errors
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.records import read_records

THRESHOLDS = ((0.25, 10.0), (1.0, 10.0))


def _errors(R, t, R_gt, t_gt) -> tuple[float, float]:
    """(position m, rotation deg) of one pose, by the evaluation's own formula."""
    pos, rot = pose_errors({"q": (np.asarray(R), np.asarray(t))}, ["q"], R_gt[None], t_gt[None])
    return float(pos[0]), float(rot[0])


def summarize(jsonl: Path, split) -> dict:
    """Chosen and oracle (best verified candidate) recall at THRESHOLDS, median seconds a query."""
    recs = read_records(jsonl)
    chosen = {th: 0 for th in THRESHOLDS}
    oracle = {th: 0 for th in THRESHOLDS}
    seconds = []
    for i, name in enumerate(split.names):
        r = recs.get(name)
        if r is None:
            continue
        seconds.append(sum(r.timings.values()))
        cands = [_errors(c.R, c.t, split.R[i], split.t[i]) for c in r.candidates]
        pick = _errors(r.R, r.t, split.R[i], split.t[i]) if r.localized else (np.inf, np.inf)
        for d, a in THRESHOLDS:
            chosen[(d, a)] += pick[0] <= d and pick[1] <= a
            oracle[(d, a)] += any(p <= d and q <= a for p, q in cands)
    n = len(split.names)
    return {"chosen": {th: 100 * v / n for th, v in chosen.items()},
            "oracle": {th: 100 * v / n for th, v in oracle.items()}, "seconds": float(np.median(seconds))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", type=Path, default=Path("out/small_map"))
    ap.add_argument("--data", type=Path, default=Path("out/small"))
    ap.add_argument("--variant", default="d-inloc")
    ap.add_argument("--splits", nargs="+", default=["query_static", "query_dynamic"])
    ap.add_argument("--ks", type=int, nargs="+", default=[10, 25, 50, 100])
    ap.add_argument("--ls", type=int, nargs="+", default=[10, 20])
    ap.add_argument("--out", type=Path, default=Path("out/shortlist"))
    args = ap.parse_args()
    enable_compilation_cache()
    console = Console(width=160)
    for split_name in args.splits:
        split = load(args.data, splits=(split_name,), check_files=False)[split_name]
        table = Table(title=f"{args.variant} on {args.data.name}/{split_name} ({len(split)} queries): chosen / "
                            "oracle among the verified candidates (%), median s a query (includes compilation "
                            "of new shapes)")
        for c in ("k", "l", "0.25 m, 10 deg", "1 m, 10 deg", "s / query"):
            table.add_column(c, justify="right")
        for k in args.ks:
            for l in args.ls:
                if l > k:
                    continue
                out = args.out / f"k{k}_l{l}_{split_name}.txt"
                localize(args.map, args.data, split_name, out,
                         LocalizeConfig(variant=args.variant, retrieval_k=k, candidates=l))
                s = summarize(Path(str(out) + ".jsonl"), split)
                table.add_row(str(k), str(l), *[f"{s['chosen'][th]:.1f} / {s['oracle'][th]:.1f}" for th in THRESHOLDS],
                              f"{s['seconds']:.3f}")
        console.print(table)


if __name__ == "__main__":
    main()
