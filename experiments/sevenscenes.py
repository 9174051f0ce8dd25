"""Microsoft 7-Scenes (the shared `redkitchen` sample, or any 7-Scenes sequence folder): convert
(queries in alternate blocks of 10 frames, or every N-th frame), build the map, localize with each
variant and print the same table as `tum_fr1_desk.py` (rates at (5 cm, 2 deg), (10 cm, 5 deg),
(25 cm, 10 deg), medians, PoseLib on the same matches, split difficulty, time per query).

    python experiments/sevenscenes.py [--src ../shared/data/sevenscenes_redkitchen_sample] [--out out/sevenscenes]
        [--query-blocks 10 | --split-every N] [--frames N] [--variants inloc] [--segmenter none|yolo] [--refine]
        [--no-refit]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dinloc_jax.data.sevenscenes import convert_7scenes
from dinloc_jax.evaluation.realdata import add_experiment_arguments, run_experiment

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, default=HERE.parents[1] / "shared" / "data" / "sevenscenes_redkitchen_sample")
    add_experiment_arguments(ap, "out/sevenscenes", "alternate blocks of N frames between map and queries (default 10)")
    ap.add_argument("--registration", default="focal", choices=("focal", "kinect", "none"),
                    help="depth to colour registration (dinloc convert 7scenes --registration)")
    args = ap.parse_args(argv)
    if args.split_every is None and args.query_blocks is None:
        args.query_blocks = 10

    def convert(data, rule):
        if rule["query_blocks"] is not None:
            rule["query_blocks"] = int(rule["query_blocks"])
        if not (data / "summary.json").exists():
            print(convert_7scenes(args.src, data, frames=args.frames, start=args.start,
                                  registration=args.registration, force=True, **rule))

    return run_experiment(args, convert)


if __name__ == "__main__":
    sys.exit(main())
