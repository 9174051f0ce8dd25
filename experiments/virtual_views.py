"""Virtual database views (`dinloc densify`) against today's map, on both query splits of one dataset:
the loss table (failed / retrieval / pose / selection) at (0.25 m, 10 deg), the rates at (5 cm,
2 deg) and (0.25 m, 10 deg) with the paired difference, the median seconds a query, and the
cost (densify, map building) beside the base map's.

    python experiments/virtual_views.py MAP DATASET --out OUT [--spacing 0.8] [--limit N]

MAP is DATASET's map (`dinloc build-map`). OUT/dense is the densified dataset, OUT/dense_map its
map, OUT/<base|virtual>-<static|dynamic>.txt the runs (default settings; `query_static` with inloc,
`query_dynamic` with d-inloc), OUT/table.md, OUT/metrics.json. Everything resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import candidate_steps as cs  # noqa: E402

from dinloc_jax.data.dataset import load  # noqa: E402
from dinloc_jax.data.virtual_views import DensifyConfig, densify  # noqa: E402
from dinloc_jax.jax_setup import enable_compilation_cache  # noqa: E402
from dinloc_jax.localization.config import LocalizeConfig  # noqa: E402
from dinloc_jax.localization.map_store import read_map_info  # noqa: E402
from dinloc_jax.localization.mapping import build_map  # noqa: E402
from dinloc_jax.localization.pipeline import localize  # noqa: E402


def build_seconds(map_root: Path) -> dict:
    """Seconds of a map's stages (map.json) and of its retrieval head and VLAD (retrieval.json)."""
    info = read_map_info(map_root)
    head = json.loads((map_root / "retrieval.json").read_text()) if (map_root / "retrieval.json").exists() else {}
    retrieval = head.get("overlap_seconds", 0.0) + head.get("train_seconds", 0.0) + head.get("vlad", {}).get(
        "seconds", 0.0)
    return {"map": round(sum(info["timings"].values()), 1), "retrieval_training": round(retrieval, 1),
            "images": info["num_images"]}


def dense_inputs(map_root: Path, dataset: Path, out: Path, config: DensifyConfig) -> tuple[Path, Path, dict]:
    """The densified dataset and its map under `out` (made once), and their seconds."""
    dense, dense_map, cost = out / "dense", out / "dense_map", out / "cost.json"
    seconds = json.loads(cost.read_text()) if cost.exists() else {}
    if not (dense / "densify.json").exists():
        t0 = time.perf_counter()
        densify(dataset, map_root, dense, config)
        seconds["densify"] = round(time.perf_counter() - t0, 1)
    if not (dense_map / "map.json").exists():
        build_map(dense, dense_map, force=True)
    cost.write_text(json.dumps(seconds))
    return dense, dense_map, seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--spacing", type=float, default=DensifyConfig().spacing, help="densify's grid step, m")
    p.add_argument("--splits", nargs="+", default=list(cs.SPLITS), choices=list(cs.SPLITS))
    p.add_argument("--limit", type=int, help="the first N queries of each split (a quick check)")
    a = p.parse_args(argv)
    enable_compilation_cache()
    a.out.mkdir(parents=True, exist_ok=True)
    dense, dense_map, seconds = dense_inputs(a.map, a.dataset, a.out, DensifyConfig(spacing=a.spacing))
    # the dense dataset knows the virtual views' poses (the loss table's "retrieval" column)
    runs = {"base": (a.map, a.dataset, load(a.dataset, check_files=False)),
            "virtual": (dense_map, dense, load(dense, check_files=False))}
    metrics: dict[str, dict[str, dict]] = {}
    for split in a.splits:
        for step, (m, d, ds) in runs.items():
            names = ds[split].names[:a.limit] if a.limit else ds[split].names
            res = a.out / f"{step}-{split.removeprefix('query_')}.txt"
            localize(m, d, split, res, LocalizeConfig(variant=cs.SPLITS[split]), limit=a.limit)
            metrics.setdefault(split, {})[step] = cs.step_metrics(res, ds, split, names)
    cost = {"base": build_seconds(a.map), "virtual": {**build_seconds(dense_map), **seconds}}
    b, v = cost["base"], cost["virtual"]
    ratio = (v["map"] + v.get("densify", 0.0)) / b["map"] if b["map"] else float("nan")
    text = (cs.format_table(metrics, "base") + "\n\n"
            f"Cost: base map {b['images']} images, {b['map']:.0f} s (+ {b['retrieval_training']:.0f} s retrieval "
            f"training); with virtual views {v['images']} images, densify {v.get('densify', float('nan')):.0f} s + "
            f"map {v['map']:.0f} s (+ {v['retrieval_training']:.0f} s retrieval training): {ratio:.2f}x the base "
            "map's stages\n")
    (a.out / "table.md").write_text(f"`python experiments/virtual_views.py {a.map} {a.dataset} --out {a.out} "
                                    f"--spacing {a.spacing}`\n\n" + text)
    (a.out / "metrics.json").write_text(json.dumps(
        {"cost": cost, **{s: {k: {"coarse": float(100 * m["coarse"].mean()), "fine": float(100 * m["fine"].mean()),
                                  "misses": m["analysis"]["misses"], "ceiling": m["analysis"]["ceiling"]["recall"],
                                  "seconds": m["seconds"]} for k, m in per.items()} for s, per in metrics.items()}},
        indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
