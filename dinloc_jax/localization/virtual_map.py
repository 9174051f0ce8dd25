"""`dinloc build-map DATASET --out MAP --virtual-views`: the map with virtual database views in one
command (`build_virtual_map`): the map of the real images, the virtual views rendered from it
(`data.virtual_views.densify`), and the map of both that reuses the first one's real part
(`map_reuse`), so the real images are matched and fused once.

Beside MAP it leaves `MAP-base` (the map of the real images, without a retrieval head) and
`MAP-views` (the dataset with the virtual views, which MAP reads its database images from). Each
step is atomic, and a rerun keeps a step already done with the same inputs and settings: an
interrupted run resumes. `MAP/virtual_build.json` records the seconds of each step.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

from dinloc_jax.data.virtual_views import DensifyConfig, densify, densify_inputs
from dinloc_jax.localization.map_store import Map, MapConfig, MapError, load_map
from dinloc_jax.localization.mapping import build_map
from dinloc_jax.localization.retrieval_training import retrieval_training_seconds

BUILD_INFO = "virtual_build.json"


def side_folders(out: str | Path) -> tuple[Path, Path]:
    """(MAP-base, MAP-views): the map of the real images and the densified dataset beside `out`."""
    out = Path(out)
    return out.parent / f"{out.name}-base", out.parent / f"{out.name}-views"


def _base_fits(base: Path, dataset_root: Path, config: MapConfig) -> bool:
    try:
        m = load_map(base)
    except MapError:
        return False
    return m.config == config and Path(m.info["dataset"]).resolve() == dataset_root.resolve()


def _views_fit(views: Path, dataset_root: Path, base: Path, config: DensifyConfig) -> bool:
    try:
        meta = json.loads((views / "densify.json").read_text())
    except (OSError, ValueError):
        return False
    made_from = densify_inputs(dataset_root, base, config)
    return isinstance(meta, dict) and {k: meta.get(k) for k in made_from} == made_from


def build_virtual_map(dataset_root: str | Path, out: str | Path, config: MapConfig = MapConfig(),
                      densify_config: DensifyConfig = DensifyConfig(), *, progress: bool = True,
                      force: bool = False, workers: int = 1, ray_address: str | None = None) -> Map:
    """Builds the map of `dataset_root` with virtual views into `out` (see the module); returns it.
    `force` rebuilds `out` only; the side folders are kept where they fit."""
    dataset_root, out = Path(dataset_root), Path(out)
    if (out / "map.json").exists() and not force:
        raise MapError(f"{out} already holds a map; pass force=True (--force) to rebuild it")
    base, views = side_folders(out)
    seconds = {}
    t0 = time.perf_counter()
    if not _base_fits(base, dataset_root, config):
        build_map(dataset_root, base, config, progress=progress, force=True, workers=workers,
                  ray_address=ray_address, train_head=False)
    seconds["base_map"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if not _views_fit(views, dataset_root, base, densify_config):
        if views.exists():
            shutil.rmtree(views)
        densify(dataset_root, base, views, densify_config, progress=progress)
    seconds["virtual_views"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    map_ = build_map(views, out, config, progress=progress, force=force, workers=workers, ray_address=ray_address)
    seconds["map_with_views"] = time.perf_counter() - t0
    head = retrieval_training_seconds(out)
    summary = {"seconds": {k: round(v, 1) for k, v in seconds.items()}, "retrieval_head_seconds": head,
               "base": str(base.resolve()), "views": str(views.resolve()), "densify": asdict(densify_config),
               "virtual": map_.info.get("num_virtual", 0)}
    tmp = out / (BUILD_INFO + ".tmp")
    tmp.write_text(json.dumps(summary, indent=1))
    os.replace(tmp, out / BUILD_INFO)
    return map_
