"""`dinloc demo`: the whole job on the generated `small` dataset: generate (if absent), build
the map (if absent), localize `query_static` and `query_dynamic` with every variant, evaluate,
print the tables and a per-stage timing breakdown; write `OUT/report.md`, plots and results."""

from __future__ import annotations

import json
import time
from pathlib import Path

DEMO_VARIANTS = ("inloc", "d-inloc-alg1", "d-inloc", "inloc++", "d-inloc++")
DEMO_SPLITS = ("query_static", "query_dynamic")


def run_demo(out: Path, seed: int = 0, preset: str = "small", progress: bool = True) -> dict:
    from dinloc_jax import LocalizeConfig, localize
    from dinloc_jax.evaluation.evaluate import evaluate
    from dinloc_jax.jax_setup import enable_compilation_cache
    from dinloc_jax.localization.mapping import MapConfig, MapError, build_map, load_map
    from render.generate import format_summary, generate

    enable_compilation_cache()
    out = Path(out)
    data, map_dir = out / preset, out / f"{preset}_map"
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if (data / "summary.json").exists():
        print(f"dataset {data} exists; skipping generation")
    else:
        print(format_summary(generate(preset, seed, data, force=True, progress=progress)))
    timings["generate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    config = MapConfig()
    try:
        m = load_map(map_dir)
        if m.config != config:
            raise MapError("settings changed")
        print(f"map {map_dir} exists; skipping map building")
    except MapError:
        m = build_map(data, map_dir, config, progress=progress, force=True)
    timings["build_map"] = time.perf_counter() - t0
    stage_totals = {f"map: {k}": v for k, v in m.info["timings"].items()}

    tables, results = {}, {}
    for split in DEMO_SPLITS:
        files = []
        for variant in DEMO_VARIANTS:
            t0 = time.perf_counter()
            path = out / "results" / f"{variant}_{split}.txt"
            summary = localize(map_dir, data, split, path, LocalizeConfig(variant=variant, seed=seed),
                               progress=progress)
            timings[f"localize {variant} {split}"] = time.perf_counter() - t0
            for k, v in summary["stage_seconds"].items():
                stage_totals[f"query: {k}"] = stage_totals.get(f"query: {k}", 0.0) + v
            files.append(path)
            results[f"{variant} {split}"] = {"localized": summary["localized"], "queries": summary["queries"]}
        ev = evaluate(files, data, split, out / "eval" / split, labels=list(DEMO_VARIANTS), seed=seed,
                      comparisons=[("inloc", "d-inloc"), ("inloc", "d-inloc-alg1"), ("inloc", "inloc++"),
                                   ("d-inloc", "d-inloc++")])
        tables[split] = ev["text"]
        print(f"\n{split}\n" + ev["text"])
    total = sum(timings.values())
    lines = ["| step | seconds | share |", "|---|---|---|"]
    lines += [f"| {k} | {v:.1f} | {100 * v / total:.1f}% |" for k, v in timings.items()]
    stage_sum = sum(stage_totals.values()) or 1.0
    stage_lines = ["| stage | seconds | share |", "|---|---|---|"]
    stage_lines += [f"| {k} | {v:.1f} | {100 * v / stage_sum:.1f}% |" for k, v in stage_totals.items()]
    print("\ntiming\n" + "\n".join(lines) + f"\ntotal {total:.1f} s\n\nper stage\n" + "\n".join(stage_lines))
    report = [f"# dinloc demo ({preset}, seed {seed})", ""]
    for split, text in tables.items():
        report += [f"## {split}", "", text, "", f"![curves](eval/{split}/curves.png)", ""]
    report += ["## Timing", "", *lines, f"\ntotal {total:.1f} s", "", *stage_lines, ""]
    (out / "report.md").write_text("\n".join(report))
    (out / "timings.json").write_text(json.dumps({"steps": timings, "stages": stage_totals}, indent=1))
    print(f"\nwrote {out / 'report.md'} and plots under {out / 'eval'}")
    return {"tables": tables, "timings": timings, "stages": stage_totals, "results": results}
