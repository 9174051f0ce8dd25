"""`dinloc build-map DATASET --out MAP`: the offline map (`localization.mapping`), with virtual views
between the stations where the database allows them (`localization.virtual_map`)."""

from __future__ import annotations

import json
from pathlib import Path

from dinloc_jax.cli_common import add_ray_arguments


def _wants_virtual_views(dataset: str, choice: str) -> bool:
    """`--virtual-views on | off | auto`; auto: on for a level database of stations not yet densified
    (`geometry.view_placement.placement_problem`), with a line saying which and why."""
    if choice != "auto":
        return choice == "on"
    from dinloc_jax.data.dataset import load
    from dinloc_jax.geometry.view_placement import placement_problem

    db = load(dataset, splits=("db",), check_files=False)["db"]
    if db.virtual:
        return False
    problem = placement_problem(db.R, db.t)
    if problem:
        print(f"{dataset}: the map alone, no virtual views: {problem}")
    else:
        print(f"{dataset}: a level database of stations: the map with virtual views between them "
              "(--virtual-views off for the map alone)")
    return problem is None


def _cmd_build_map(args) -> int:
    from dinloc_jax.jax_setup import enable_compilation_cache
    from dinloc_jax.localization.mapping import MapConfig, build_map, default_segmenter

    enable_compilation_cache()
    segmenter = args.segmenter or default_segmenter(args.dataset)
    if args.segmenter is None and segmenter == "none":
        print(f"{args.dataset}: no instance masks (db/instances/ is absent): building with --segmenter none")
    config = MapConfig(features=args.features, pairs_per_image=args.pairs, segmenter=segmenter)
    if _wants_virtual_views(args.dataset, args.virtual_views):
        from dinloc_jax.localization.virtual_map import BUILD_INFO, build_virtual_map, side_folders

        m = build_virtual_map(args.dataset, args.out, config, force=args.force, workers=args.workers,
                              ray_address=args.ray_address)
        done = json.loads((Path(args.out) / BUILD_INFO).read_text())
        base, views = side_folders(args.out)
        print(f"virtual views: {done['virtual']} in {views} (the map's database images); the map without them: "
              f"{base}; " + ", ".join(f"{k.replace('_', ' ')} {v:.0f} s" for k, v in done["seconds"].items()))
    else:
        m = build_map(args.dataset, args.out, config, force=args.force, workers=args.workers,
                      ray_address=args.ray_address)
    info = m.info
    print(f"map {args.out}: {info['num_images']} images, {info['num_keypoints']} keypoints, {info['num_pairs']} pairs, "
          f"{info['num_verified_matches']} verified matches, {info['num_tracks']} tracks "
          f"({info['tracks_length_ge3']} of length >= 3), mesh {info['mesh_faces']} faces")
    print("time " + ", ".join(f"{k} {v:.1f} s" for k, v in info["timings"].items()))
    return 0


def build_map_parser(sub) -> None:
    """`dinloc build-map DATASET --out MAP [--virtual-views auto|on|off] ...`."""
    from dinloc_jax.masks.segmenters import SEGMENTERS

    b = sub.add_parser("build-map", help="build the offline map of a dataset's db split")
    b.add_argument("dataset")
    b.add_argument("--out", required=True, help="map folder")
    b.add_argument("--features", default="xfeat+mnn",
                   help="xfeat+mnn | xfeat+lighterglue | aliked+lightglue | sift+mnn")
    b.add_argument("--pairs", type=int, default=5, help="retrieved database neighbours matched per image")
    b.add_argument("--segmenter", default=None, help="instance segmenter of the database images (default: oracle, "
                   "the dataset's masks, or none when it has no masks): "
                   + " | ".join(SEGMENTERS))
    b.add_argument("--force", action="store_true", help="rebuild an existing map")
    b.add_argument("--virtual-views", choices=("auto", "on", "off"), default="auto",
                   help="render virtual database views between the stations (`dinloc densify` with its defaults) "
                        "and index them, writing OUT-base and OUT-views beside OUT; auto (default): on for a "
                        "level database of stations, off for a hand-held recording or a densified dataset")
    add_ray_arguments(b)
    b.set_defaults(func=_cmd_build_map)
