"""The benchmark later work reports with: for each preset and seed, generate the dataset (if
missing), build its map (if missing), localize both query splits with every variant asked for
(resuming finished queries), evaluate with 95 % bootstrap intervals, and compare each variant
with the first one on the same queries (paired bootstrap). Prints and writes one table per
preset and seed, and one pooled over the seeds (the queries of all seeds together), with the
curves plot of the pooled errors.

    python experiments/benchmark.py [--presets medium] [--seeds 0 1] [--variants inloc d-inloc-alg1 d-inloc]
                                    [--splits query_static query_dynamic] [--occupancy 0.2] [--out out/benchmark]
                                    [--compare d-inloc d-inloc++] [--k 10] [--candidates 10]
                                    [--scorer-checkpoint CKPT]

Every variant is compared (paired) with the first; `--compare A B` adds B against A (repeatable).
With --k / --candidates other than 10 the files carry a `_k<k>_l<l>` tag.

Layout under --out: <preset>_s<seed>/data, .../map, .../results/<variant>_<split>.txt(.jsonl),
.../eval/<split>/ (table.md, metrics.json, comparisons.json, curves.png); <preset>_pooled/<split>/
(table.md, metrics.json, comparisons.json, curves.png); report.md with every table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dinloc_jax import LocalizeConfig, localize
from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import (
    THRESHOLDS,
    comparisons_json,
    evaluate,
    format_comparisons,
    format_table,
    hits_at,
    plot_curves,
    pose_errors,
    read_results,
    summarize,
    threshold_key,
)
from dinloc_jax.evaluation.statistics import paired_comparison
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.mapping import MapError, build_map, load_map


def run_seed(preset: str, seed: int, args, log: list[str]) -> dict:
    """Generates, maps, localizes and evaluates one (preset, seed); returns {split: {variant: (pos, rot)}}."""
    from render.generate import format_summary, generate

    root = args.out / f"{preset}_s{seed}"
    data, map_dir = root / "data", root / "map"
    if not (data / "summary.json").exists():
        t0 = time.perf_counter()
        summary = generate(preset, seed, data, occupancy=args.occupancy, force=True)
        summary["seconds"] = time.perf_counter() - t0
        (root / "generate_seconds.txt").write_text(f"{summary['seconds']:.1f}\n")
    summary = json.loads((data / "summary.json").read_text())
    if (root / "generate_seconds.txt").exists():
        summary["seconds"] = float((root / "generate_seconds.txt").read_text())
    try:
        m = load_map(map_dir)
    except MapError:
        m = build_map(data, map_dir, force=True)
    map_seconds = sum(m.info["timings"].values())
    log.append(f"## {preset}, seed {seed}: data and map\n\n```\n{format_summary(summary)}\n"
               f"map: {m.info['num_images']} images, built in {map_seconds:.0f} s\n```")
    print(log[-1])
    errors: dict = {}
    tag = "" if (args.k, args.candidates) == (10, 10) else f"_k{args.k}_l{args.candidates}"
    for split in args.splits:
        files = []
        for variant in args.variants:
            path = root / "results" / f"{variant}{tag}_{split}.txt"
            localize(map_dir, data, split, path,
                     LocalizeConfig(variant=variant, seed=seed, retrieval_k=args.k, candidates=args.candidates,
                                    scorer_checkpoint=args.scorer_checkpoint), limit=args.limit)
            files.append(path)
        comparisons = [(args.variants[0], v) for v in args.variants[1:]] + [tuple(c) for c in args.compare or []]
        ev = evaluate(files, data, split, root / f"eval{tag}" / split, labels=list(args.variants), seed=seed,
                      comparisons=comparisons)
        log.append(f"## {preset}, seed {seed}, {split}{tag.replace('_', ' ')}\n\n{ev['text']}\n"
                   f"![curves]({root.name}/eval{tag}/{split}/curves.png)")
        print(log[-1])
        sp = load(data, splits=(split,), check_files=False)[split]
        errors[split] = {v: pose_errors(read_results(f), sp.names, sp.R, sp.t) for v, f in zip(args.variants, files)}
    return errors


def pooled(preset: str, per_seed: list[dict], args, log: list[str]) -> None:
    """Tables and curves over the queries of all seeds together."""
    for split in args.splits:
        out = args.out / f"{preset}_pooled" / split
        out.mkdir(parents=True, exist_ok=True)
        err = {v: tuple(np.concatenate([e[split][v][j] for e in per_seed]) for j in range(2)) for v in args.variants}
        rows = {v: summarize(*err[v], seed=0) for v in args.variants}
        pairs = [(args.variants[0], v) for v in args.variants[1:]] + [tuple(c) for c in args.compare or []]
        paired = {f"{b} vs {a}": {threshold_key(d, ang): paired_comparison(hits_at(*err[a], d, ang),
                                                                           hits_at(*err[b], d, ang))
                                  for d, ang in THRESHOLDS} for a, b in pairs}
        text = format_table(rows) + "\n"
        if paired:
            text += ("\nPaired comparisons (percentage points, paired bootstrap 95 % CI):\n\n"
                     + format_comparisons(paired))
        (out / "table.md").write_text(text + "\n")
        (out / "metrics.json").write_text(json.dumps(rows, indent=1))
        (out / "comparisons.json").write_text(comparisons_json(paired))
        n = len(err[args.variants[0]][0])
        plot_curves(out / "curves.png", err, [(f"{preset} {split}, seeds {' '.join(map(str, args.seeds))} ({n})",
                                               np.ones(n, bool))])
        log.append(f"## {preset}, pooled over seeds {', '.join(map(str, args.seeds))}, {split}\n\n{text}\n"
                   f"![curves]({preset}_pooled/{split}/curves.png)")
        print(log[-1])


def main(argv: list[str] | None = None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["medium"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--variants", nargs="+", default=["inloc", "d-inloc-alg1", "d-inloc"],
                    help="the first is the reference of the paired comparisons")
    ap.add_argument("--splits", nargs="+", default=["query_static", "query_dynamic"])
    ap.add_argument("--occupancy", type=float, default=0.20)
    ap.add_argument("--out", type=Path, default=Path("out/benchmark"))
    ap.add_argument("--limit", type=int, default=None, help="first N queries of each split only (a smoke test)")
    ap.add_argument("--compare", nargs=2, action="append", metavar=("A", "B"),
                    help="also compare variant B against A (paired); repeatable")
    ap.add_argument("--k", type=int, default=10, help="retrieved database images per query")
    ap.add_argument("--candidates", type=int, default=10, help="poses verified by rendering (l)")
    ap.add_argument("--scorer-checkpoint", default=None, help="learned scorer for the ++ variants (default: shipped)")
    args = ap.parse_args(argv)
    for a, b in args.compare or []:
        for v in (a, b):
            if v not in args.variants:
                ap.error(f"--compare {a} {b}: {v} is not one of --variants")
    enable_compilation_cache()
    args.out.mkdir(parents=True, exist_ok=True)
    log: list[str] = []
    for preset in args.presets:
        per_seed = [run_seed(preset, seed, args, log) for seed in args.seeds]
        if len(args.seeds) > 1:
            pooled(preset, per_seed, args, log)
    (args.out / "report.md").write_text("# dinloc benchmark\n\n" + "\n\n".join(log) + "\n")
    print(f"wrote {args.out / 'report.md'}")


if __name__ == "__main__":
    main()
