"""Batched ablation of Algorithm 1's online settings (`dinloc_jax.evaluation.ablation`): every setting of a
grid evaluated on inputs computed once per query, the filter settings in one vmap, the PnP
samples solved once per distinct problem and finished once per RANSAC threshold.

    python experiments/ablation.py MAP DATASET --split SPLIT --variant VARIANT --out DIR
        [--grid gamma=100,400,1600,6400 delta=1e-9,1e-6,3e-5,1e-3 pnp_threshold_px=4,8,12]
        [--limit N] [--seed 0] [--mode batched|loop] [--no-refit]

Writes DIR/ablation.csv (one row a setting: the LocalizeConfig fields, then pct_0.25m_10deg,
pct_0.5m_10deg, pct_1m_10deg, median_pos_m, median_rot_deg, then 95 % intervals and counts),
DIR/ablation.md, DIR/heatmap_<A>_<B>.png for each pair of gridded fields (the rest at the
library's default) and DIR/cache/ (the per-query inputs; a re-run reuses them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dinloc_jax.evaluation.ablation import GRID_FIELDS, AblationError, format_rows, parse_grid, run_ablation
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.variants import VARIANTS


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", required=True)
    p.add_argument("--variant", default="d-inloc", choices=list(VARIANTS))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--grid", nargs="*", metavar="FIELD=V1,V2",
                   help=f"fields: {', '.join(GRID_FIELDS)} (default: gamma x delta x pnp_threshold_px, 4 x 4 x 3)")
    p.add_argument("--k", type=int, default=LocalizeConfig.retrieval_k, help="retrieved images per query")
    p.add_argument("--limit", type=int, default=None, help="first N queries only")
    p.add_argument("--seed", type=int, default=0, help="RANSAC and bootstrap seed")
    p.add_argument("--mode", default="batched", choices=("batched", "loop"))
    p.add_argument("--refit", action=argparse.BooleanOptionalAction, default=LocalizeConfig.refit,
                   help="re-fit each setting's chosen pose on all k images' matches, as `dinloc localize` does "
                        "(default: on)")
    args = p.parse_args(argv)
    try:
        grid = parse_grid(args.grid)
        base = LocalizeConfig(variant=args.variant, retrieval_k=args.k, seed=args.seed, refit=args.refit)
        enable_compilation_cache()
        res = run_ablation(args.map, args.dataset, args.split, args.out, grid, base, limit=args.limit,
                           seed=args.seed, mode=args.mode)
    except (AblationError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_rows(res.rows, [f for f in GRID_FIELDS if f in grid]))
    print(f"\n{len(res.settings)} settings x {len(res.names)} queries: inputs {res.seconds['inputs']:.1f} s, "
          f"grid {res.seconds['grid']:.1f} s; wrote {args.out / 'ablation.csv'} and heatmaps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
