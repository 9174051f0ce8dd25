"""The hloc InLoc recipe beside the pipeline (`dinloc_jax.evaluation.hloc_recipe`): pooled matches
of the k retrieved images, pycolmap's LO-RANSAC + refinement, no verification; on the same map,
features, retrieval and queries. Compare with `dinloc evaluate`:

    python experiments/hloc_recipe.py MAP DATASET --split query_static --out OUT/hloc.txt
    dinloc evaluate OUT/hloc.txt OUT/d-inloc.txt --gt DATASET --split query_static \\
        --labels hloc d-inloc --compare hloc d-inloc --out OUT/eval
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dinloc_jax.evaluation.hloc_recipe import run_hloc_recipe


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", required=True)
    p.add_argument("--out", type=Path, required=True, help="results file (beside it: .jsonl, .config.json)")
    p.add_argument("--retrieval", default="global", help="global | learned | oracle (as `dinloc localize`)")
    p.add_argument("--k", type=int, default=10, help="retrieved database images pooled")
    p.add_argument("--threshold-px", type=float, default=8.0, help="LO-RANSAC inlier threshold (px)")
    a = p.parse_args(argv)
    s = run_hloc_recipe(a.map, a.dataset, a.split, a.out, retrieval=a.retrieval, k=a.k, threshold_px=a.threshold_px)
    print(f"{a.out}: {s['localized']} of {s['queries']} localized; {s['median_seconds']:.3f} s a query (median: "
          "retrieval, matching, pose)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
