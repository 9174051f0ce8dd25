"""`dinloc densify DATASET --map MAP --out OUT`: the dataset with virtual database views rendered
from its map between the database's stations (`data.virtual_views`); build a map of OUT to use them."""

from __future__ import annotations


def cmd_densify(args) -> int:
    from dinloc_jax.data.virtual_views import DensifyConfig, densify

    config = DensifyConfig(spacing=args.spacing, max_from_db=args.max_from_db, max_tilt=args.max_tilt,
                           min_valid=args.min_valid, min_clearance=args.min_clearance, yaw_step=args.yaw_step)
    s = densify(args.dataset, args.map, args.out, config)
    print(f"{args.out}: {s['database']} database images + {s['virtual']} virtual views at {s['points']} points "
          f"({s['dropped_points']} points too near the mesh, {s['dropped_views']} views mostly off it); "
          f"next: dinloc build-map {args.out} --out MAP")
    return 0


def densify_parser(sub) -> None:
    """`dinloc densify DATASET --map MAP --out OUT [--spacing M] [--max-from-db M] [--max-tilt DEG]
    [--yaw-step DEG]`."""
    from dinloc_jax.data.virtual_views import DensifyConfig

    d = DensifyConfig()
    p = sub.add_parser("densify", help="a copy of a dataset whose database also holds views rendered from its map "
                                       "between the database's stations (virtual views)")
    p.add_argument("dataset", help="dataset folder the map was built from")
    p.add_argument("--map", required=True, help="its map (`dinloc build-map`): the mesh to render")
    p.add_argument("--out", required=True, help="new dataset folder (real files linked, virtual ones written)")
    p.add_argument("--spacing", type=float, default=d.spacing, help=f"m, grid step (default: {d.spacing})")
    p.add_argument("--max-from-db", type=float, default=d.max_from_db,
                   help=f"m, farthest a virtual camera may be from a database camera (default: {d.max_from_db})")
    p.add_argument("--max-tilt", type=float, default=d.max_tilt,
                   help=f"deg, copy the nearest station's rotations this close to level (default: {d.max_tilt})")
    p.add_argument("--min-valid", type=float, default=d.min_valid,
                   help=f"share of a view that must hit the mesh (default: {d.min_valid})")
    p.add_argument("--min-clearance", type=float, default=d.min_clearance,
                   help=f"m, a point is dropped when any view sees mesh nearer (default: {d.min_clearance})")
    p.add_argument("--yaw-step", type=float, default=d.yaw_step,
                   help=f"deg, headings kept at a point at least this far apart; 0 keeps all the nearest "
                        f"station's (default: {d.yaw_step})")
    p.set_defaults(func=cmd_densify)
