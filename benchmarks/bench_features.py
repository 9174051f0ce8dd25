"""Accuracy and time of each local-feature backend in the whole pipeline: for every backend,
build the map of a dataset and localize its query splits with InLoc, in one run on this CPU.
This is the measurement behind the demo's default (`xfeat+mnn`).

    python benchmarks/bench_features.py [--data DIR] [--backends xfeat+mnn sift+mnn ...] [--limit N]

Without --data it generates `tiny` (seed 0) in a temporary folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from dinloc_jax import LocalizeConfig, localize
from dinloc_jax.evaluation.evaluate import evaluate
from dinloc_jax.features.local import BACKENDS
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.mapping import MapConfig, build_map

enable_compilation_cache()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--backends", nargs="+", default=list(BACKENDS))
    ap.add_argument("--splits", nargs="+", default=["query_static", "query_dynamic"])
    ap.add_argument("--limit", type=int, default=None, help="only the first N queries of each split")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_features_"))
    data = args.data
    if data is None:
        from render.generate import generate

        data = work / "tiny"
        generate("tiny", 0, data, progress=True)
    table = Table(title=f"InLoc on {data.name} per feature backend (map built and queries localized in this run)")
    for col in ("backend", "split", "0.25 m, 10 deg", "1 m, 10 deg", "map features s/img", "map pair matching s/pair",
                "query features + matching s/query", "query total s/query"):
        table.add_column(col, justify="right")
    for backend in args.backends:
        m = build_map(data, work / f"map_{backend}", MapConfig(features=backend), progress=True)
        t = m.info["timings"]
        for split in args.splits:
            out = work / f"{backend}_{split}.txt"
            t0 = time.perf_counter()
            s = localize(m.root, data, split, out, LocalizeConfig(variant="inloc"), progress=True, limit=args.limit)
            wall = (time.perf_counter() - t0) / s["queries"]
            r = evaluate([out], data, split, work / f"eval_{backend}_{split}", labels=[backend])["rows"][backend]
            st = s["stage_seconds"]
            table.add_row(backend, split, f"{r['0.25m_10deg']['recall']:.1f}", f"{r['1m_10deg']['recall']:.1f}",
                          f"{t['features'] / m.info['num_images']:.3f}",
                          f"{t['pair_matching'] / max(1, m.info['num_pairs']):.3f}",
                          f"{(st.get('features', 0) + st.get('matching', 0)) / s['queries']:.3f}", f"{wall:.2f}")
    Console(width=200).print(table)
    print("(with --limit, accuracy is over the first N queries; the evaluation counts the others as not localized)"
          if args.limit else "")


if __name__ == "__main__":
    main()
