"""Cumulative error curves per variant (the paper's Fig. 6): localize a split with each variant
(resuming finished queries), then the share of queries within each distance (rotation <= 10
deg) for all queries and for those above 30 % dynamic occupancy, the accuracy table with 95 %
intervals and the paired comparison of each variant with the first.

    python experiments/curves.py MAP DATASET --split query_dynamic --out DIR
        [--variants inloc d-inloc-alg1 d-inloc] [--limit N] [--seed 0]

Writes DIR/results/<variant>.txt(.jsonl), DIR/curves.png, DIR/table.md, DIR/metrics.json,
DIR/comparisons.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dinloc_jax import LocalizeConfig, localize
from dinloc_jax.evaluation.evaluate import evaluate
from dinloc_jax.jax_setup import enable_compilation_cache


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("map", type=Path)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--split", default="query_dynamic")
    ap.add_argument("--variants", nargs="+", default=["inloc", "d-inloc-alg1", "d-inloc"])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--limit", type=int, default=None, help="first N queries only")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    enable_compilation_cache()
    files = []
    for variant in args.variants:
        path = args.out / "results" / f"{variant}.txt"
        localize(args.map, args.dataset, args.split, path, LocalizeConfig(variant=variant, seed=args.seed),
                 limit=args.limit)
        files.append(path)
    comparisons = [(args.variants[0], v) for v in args.variants[1:]]
    ev = evaluate(files, args.dataset, args.split, args.out, labels=args.variants, seed=args.seed,
                  comparisons=comparisons)
    print(ev["text"])
    print(f"wrote {args.out / 'curves.png'} and {args.out / 'table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
