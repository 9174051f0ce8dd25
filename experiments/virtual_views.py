"""Virtual database views (`dinloc densify`) against today's map, on both query splits of one dataset:
the loss table (failed / retrieval / pose / selection) at (0.25 m, 10 deg), the rates at (5 cm,
2 deg) and (0.25 m, 10 deg) with the paired difference, the median seconds a query, and the
cost (densify, map building) beside the base map's.

    python experiments/virtual_views.py MAP DATASET --out OUT [--spacing 0.8] [--yaw-step 60] [--limit N]

MAP is DATASET's map (`dinloc build-map`). OUT/virtual_map is the map with virtual views
(`build-map --virtual-views`, MAP linked as its base: OUT/virtual_map-base), OUT/virtual_map-views
the densified dataset, OUT/<base|virtual>-<static|dynamic>.txt the runs (default settings; `query_static` with inloc,
`query_dynamic` with d-inloc), OUT/table.md, OUT/metrics.json. Everything resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import candidate_steps as cs  # noqa: E402

from dinloc_jax.data.dataset import load  # noqa: E402
from dinloc_jax.data.virtual_views import DensifyConfig  # noqa: E402
from dinloc_jax.jax_setup import enable_compilation_cache  # noqa: E402
from dinloc_jax.localization.config import LocalizeConfig  # noqa: E402
from dinloc_jax.localization.map_store import MapConfig, read_map_info  # noqa: E402
from dinloc_jax.localization.pipeline import localize  # noqa: E402
from dinloc_jax.localization.retrieval_training import retrieval_training_seconds  # noqa: E402
from dinloc_jax.localization.virtual_map import BUILD_INFO, build_virtual_map, side_folders  # noqa: E402


def build_seconds(map_root: Path) -> dict:
    """Seconds of a map's stages (map.json) and of its retrieval head and VLAD (retrieval.json)."""
    info = read_map_info(map_root)
    return {"map": round(sum(info["timings"].values()), 1),
            "retrieval_training": retrieval_training_seconds(map_root) or 0.0, "images": info["num_images"]}


def dense_inputs(map_root: Path, dataset: Path, out: Path, config: DensifyConfig) -> tuple[Path, Path, dict]:
    """The map with virtual views of `dataset` under `out` (`build_virtual_map`, made once: OUT/virtual_map,
    its views in OUT/virtual_map-views, the base map MAP linked as OUT/virtual_map-base so it is not
    rebuilt), the densified dataset, and the seconds of its steps."""
    vmap = out / "virtual_map"
    base, views = side_folders(vmap)
    if not base.exists():
        base.symlink_to(map_root.resolve())
    if not (vmap / "map.json").exists():
        build_virtual_map(dataset, vmap, MapConfig(**read_map_info(map_root)["config"]), config, force=True)
    done = vmap / BUILD_INFO
    seconds = json.loads(done.read_text())["seconds"] if done.exists() else {}
    return views, vmap, seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--spacing", type=float, default=DensifyConfig().spacing, help="densify's grid step, m")
    p.add_argument("--yaw-step", type=float, default=DensifyConfig().yaw_step, help="densify's heading step, deg")
    p.add_argument("--splits", nargs="+", default=list(cs.SPLITS), choices=list(cs.SPLITS))
    p.add_argument("--limit", type=int, help="the first N queries of each split (a quick check)")
    a = p.parse_args(argv)
    enable_compilation_cache()
    a.out.mkdir(parents=True, exist_ok=True)
    dense, dense_map, seconds = dense_inputs(a.map, a.dataset, a.out,
                                             DensifyConfig(spacing=a.spacing, yaw_step=a.yaw_step))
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
    own_base = build_seconds(side_folders(dense_map)[0])      # the base step of the virtual map (MAP when linked)
    cost = {"base": build_seconds(a.map), "virtual": {**build_seconds(dense_map), **seconds,
                                                       "own_base": own_base["map"]}}
    b, v = cost["base"], cost["virtual"]
    views, both = seconds.get("virtual_views", float("nan")), v["map"]
    ratio = (own_base["map"] + views + both) / b["map"] if b["map"] else float("nan")
    text = (cs.format_table(metrics, "base") + "\n\n"
            f"Cost: base map {b['images']} images, {b['map']:.0f} s (+ {b['retrieval_training']:.0f} s retrieval "
            f"training); with virtual views {v['images']} images: its base map {own_base['map']:.0f} s, views "
            f"{views:.0f} s, map {both:.0f} s (+ {v['retrieval_training']:.0f} s retrieval training): {ratio:.2f}x "
            "the base map's stages\n")
    (a.out / "table.md").write_text(f"`python experiments/virtual_views.py {a.map} {a.dataset} --out {a.out} "
                                    f"--spacing {a.spacing} --yaw-step {a.yaw_step}`\n\n" + text)
    (a.out / "metrics.json").write_text(json.dumps(
        {"cost": cost, **{s: {k: {"coarse": float(100 * m["coarse"].mean()), "fine": float(100 * m["fine"].mean()),
                                  "misses": m["analysis"]["misses"], "ceiling": m["analysis"]["ceiling"]["recall"],
                                  "seconds": m["seconds"]} for k, m in per.items()} for s, per in metrics.items()}},
        indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
