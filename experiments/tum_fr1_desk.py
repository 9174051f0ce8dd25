"""TUM RGB-D fr1/desk (real frames, `../shared/data/tum_fr1_desk`): convert (queries in alternate
2-second blocks, or every N-th frame), build the map, localize with each variant, and print the
rates at (5 cm, 2 deg), (10 cm, 5 deg), (25 cm, 10 deg) with 95 % intervals and the median errors,
next to PoseLib's pose from the same matches, the split's difficulty and the time per query.

    python experiments/tum_fr1_desk.py [--src ../shared/data/tum_fr1_desk] [--out out/tum_fr1_desk]
        [--query-blocks 2 | --split-every N] [--frames N] [--variants inloc] [--segmenter none|yolo] [--refine]
        [--no-refit]

Writes OUT/data (the converted dataset), OUT/map, OUT/results/ (results, records, table.md,
metrics.json, failures/*.jpg: the worst queries beside the render at their estimated pose).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dinloc_jax.data.convert import convert_tum
from dinloc_jax.evaluation.realdata import add_experiment_arguments, run_experiment

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, default=ROOT.parent / "shared" / "data" / "tum_fr1_desk")
    ap.add_argument("--camera", default="fr1")
    add_experiment_arguments(ap, "out/tum_fr1_desk",
                             "alternate blocks of S seconds between map and queries (default 2)")
    args = ap.parse_args(argv)
    if args.split_every is None and args.query_blocks is None:
        args.query_blocks = 2.0

    def convert(data, rule):
        if not (data / "summary.json").exists():
            print(convert_tum(args.src, data, camera=args.camera, frames=args.frames, start=args.start,
                              force=True, **rule))

    return run_experiment(args, convert)


if __name__ == "__main__":
    sys.exit(main())
