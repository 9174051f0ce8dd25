"""The batched ablation grid (`ablation.run_query_grid`) against a Python loop over the same grid
calling the same stages (`ablation.run_query_loop`), on the same cached inputs, in one run.

    python benchmarks/bench_ablation.py MAP DATASET [--split query_dynamic] [--variant d-inloc]
        [--queries 6] [--repeats 3] [--grid gamma=100,400,1600,6400 ...]

Both paths start from the per-query inputs (`ablation.cached_inputs`: masks, keypoints,
retrieval, raw matches), computed once before timing; a warm-up query compiles the kernels of
both. Prints seconds per query (median over repeats), the ratio, and checks that every setting
of every query gets the same pose from both.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from dinloc_jax import LocalizeConfig, Localizer
from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.ablation import cached_inputs, grid_settings, parse_grid, run_query_grid, run_query_loop
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.localization.pipeline import DatasetQueries
from dinloc_jax.threads import single_threaded_blas


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", default="query_dynamic")
    p.add_argument("--variant", default="d-inloc")
    p.add_argument("--queries", type=int, default=6)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--grid", nargs="*", default=None)
    args = p.parse_args()
    enable_compilation_cache()
    base = LocalizeConfig(variant=args.variant)
    settings = grid_settings(parse_grid(args.grid), base)
    ds = load(args.dataset, splits=(args.split,), check_files=False)
    queries = DatasetQueries(Localizer(load_map(args.map), base), ds, args.split)
    loc = queries.loc
    names = ds[args.split].names[:args.queries + 1]
    with tempfile.TemporaryDirectory() as tmp:
        inputs = cached_inputs(queries, names, Path(tmp), progress=False)
    rgbs = [ds.read_rgb(args.split, q.name) for q in inputs]
    index = [ds[args.split].index(q.name) for q in inputs]

    def run(fn, items):
        with single_threaded_blas():
            return [fn(loc, inputs[i], rgbs[i], index[i], settings) for i in items]

    run(run_query_grid, [0])                      # warm-up: compile both paths
    run(run_query_loop, [0])
    timed = list(range(1, len(inputs)))
    times: dict[str, list[float]] = {"batched grid (run_query_grid)": [], "loop over settings (run_query_loop)": []}
    answers = {}
    for _ in range(args.repeats):
        for label, fn in zip(times, (run_query_grid, run_query_loop)):
            t0 = time.perf_counter()
            answers[label] = run(fn, timed)
            times[label].append((time.perf_counter() - t0) / len(timed))
    a, b = answers.values()
    same = all(np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t) if x.R is not None else y.R is None
               for qa, qb in zip(a, b) for x, y in zip(qa, qb))
    loop = statistics.median(times["loop over settings (run_query_loop)"])
    table = Table(title=f"ablation grid: {len(settings)} settings x {len(timed)} queries ({args.variant}, "
                        f"{args.split}), median of {args.repeats} runs, same run")
    for col in ("method", "s / query", "ms / setting / query", "loop / this"):
        table.add_column(col, justify="right")
    for label, ts in times.items():
        m = statistics.median(ts)
        table.add_row(label, f"{m:.2f}", f"{1000 * m / len(settings):.1f}", f"{loop / m:.2f}")
    Console().print(table)
    print(f"identical poses for every setting and query: {same}")


if __name__ == "__main__":
    main()
