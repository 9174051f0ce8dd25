"""TUM RGB-D fr1/desk (real frames, `../shared/data/tum_fr1_desk`): convert (queries in alternate
2-second blocks, or every N-th frame), build the map, localize with each variant, and print the
rates at (5 cm, 2 deg), (10 cm, 5 deg), (25 cm, 10 deg) with 95 % intervals and the median errors,
next to PoseLib's pose from the same matches, the split's difficulty and the time per query.

    python experiments/tum_fr1_desk.py [--src ../shared/data/tum_fr1_desk] [--out out/tum_fr1_desk]
        [--query-blocks 2 | --split-every N] [--frames N] [--variants inloc] [--segmenter none|yolo] [--refine]

Writes OUT/data (the converted dataset), OUT/map, OUT/results/ (results, records, table.md,
metrics.json, failures/*.jpg: the worst queries beside the render at their estimated pose).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dinloc_jax.convert import convert_tum
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.mapping import MapConfig, MapError, build_map, load_map
from dinloc_jax.realdata import run_real

ROOT = Path(__file__).resolve().parents[1]


def run(args, convert) -> int:
    enable_compilation_cache()
    data, map_dir = args.out / "data", args.out / "map"
    rule = {"split_every": args.split_every, "query_blocks": args.query_blocks}
    convert(data, rule)
    config = MapConfig(segmenter=args.segmenter)
    try:
        m = load_map(map_dir)
        if m.config != config or Path(m.info["dataset"]).resolve() != data.resolve():
            raise MapError("settings changed")
    except MapError:
        build_map(data, map_dir, config, force=True)
    res = run_real(map_dir, data, args.out / "results", args.variants, segmenter=args.segmenter, refine=args.refine)
    print(res["text"])
    return 0


def add_common(ap: argparse.ArgumentParser, default_out: str, block_help: str) -> None:
    ap.add_argument("--out", type=Path, default=Path(default_out))
    rule = ap.add_mutually_exclusive_group()
    rule.add_argument("--query-blocks", type=float, default=None, help=block_help)
    rule.add_argument("--split-every", type=int, default=None, help="every N-th frame is a query")
    ap.add_argument("--frames", type=int, default=None, help="the first N frames only")
    ap.add_argument("--variants", nargs="+", default=["inloc"],
                    help="variants with masks need a real segmenter (--segmenter yolo)")
    ap.add_argument("--segmenter", default="none", help="none | yolo (the optional extra)")
    ap.add_argument("--refine", action="store_true")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, default=ROOT.parent / "shared" / "data" / "tum_fr1_desk")
    ap.add_argument("--camera", default="fr1")
    add_common(ap, "out/tum_fr1_desk", "alternate blocks of S seconds between map and queries (default 2)")
    args = ap.parse_args(argv)
    if args.split_every is None and args.query_blocks is None:
        args.query_blocks = 2.0

    def convert(data, rule):
        if not (data / "summary.json").exists():
            print(convert_tum(args.src, data, camera=args.camera, frames=args.frames, force=True, **rule))

    return run(args, convert)


if __name__ == "__main__":
    sys.exit(main())
