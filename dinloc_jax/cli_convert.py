"""`dinloc convert`: TUM RGB-D and 7-Scenes recordings into the dataset format (`dinloc_jax.data`)."""

from __future__ import annotations

import argparse


def _focal(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a focal length in pixels or 'auto'") from None


def cmd_convert(args) -> int:
    from dinloc_jax.data.convert import convert_tum
    from dinloc_jax.data.sevenscenes import convert_7scenes

    rule = {"split_every": args.split_every, "query_blocks": args.query_blocks, "queries": args.queries}
    if args.format == "tum":
        if args.poses is not None:
            raise SystemExit("dinloc convert tum: --poses is for 7scenes (TUM poses come from groundtruth.txt)")
        camera = args.intrinsics if args.intrinsics else args.camera
        s = convert_tum(args.src, args.out, camera=camera, max_time_diff=args.max_time_diff, frames=args.frames,
                        start=args.start, force=args.force, **rule)
    else:
        if args.query_blocks is not None:
            rule["query_blocks"] = int(args.query_blocks)
        s = convert_7scenes(args.src, args.out, frames=args.frames, start=args.start, registration=args.registration,
                            colour_focal=args.colour_focal, poses=args.poses,
                            poses_sequence=args.poses_sequence, force=args.force, **rule)
    print(f"{args.out}: {s['db']} database and {s['query']} query frames (split 'db' and 'query'); "
          f"mean depth-hole fraction {s['depth_hole_fraction_mean']:.3f}"
          + ("; lens distortion removed" if s["distortion_removed"] else ""))
    return 0


def convert_parser(sub) -> None:
    """`dinloc convert`."""
    cv = sub.add_parser("convert", help="convert a TUM RGB-D or 7-Scenes folder into the dataset format")
    cv.add_argument("format", choices=("tum", "7scenes"))
    cv.add_argument("src", help="source folder (TUM: rgb/, depth/, associations.txt, groundtruth.txt; "
                                "7-Scenes: frame-XXXXXX.{color,depth}.png, .pose.txt)")
    cv.add_argument("--out", required=True, help="dataset folder to write (splits db and query)")
    rule = cv.add_mutually_exclusive_group()
    rule.add_argument("--split-every", type=int, default=None, help="every N-th frame is a query")
    rule.add_argument("--query-blocks", type=float, default=None,
                      help="alternate blocks between db (even) and query (odd): seconds (tum) or frames (7scenes)")
    rule.add_argument("--queries", default=None, help="file listing the query frames (rgb timestamps or frame names)")
    cv.add_argument("--camera", default="fr1", help="TUM camera by name: fr1 | fr2 | fr3 (intrinsics + distortion)")
    cv.add_argument("--intrinsics", type=float, nargs="+", default=None, metavar="X",
                    help="TUM camera by numbers: fx fy cx cy [d0 .. d4] (overrides --camera)")
    cv.add_argument("--max-time-diff", type=float, default=0.02, help="TUM: largest rgb-to-ground-truth gap (s)")
    cv.add_argument("--frames", type=int, default=None, help="convert N frames only (from --start)")
    cv.add_argument("--start", type=int, default=0, help="skip the first N frames (a later part of the recording)")
    cv.add_argument("--registration", default="focal", choices=("focal", "kinect", "kinect-poses", "none"),
                    help="7scenes: depth re-projected into the colour camera by the two focal lengths (focal), also "
                         "with the Kinect's depth-to-colour extrinsics (kinect), and with the poses moved to the "
                         "colour camera (kinect-poses), or used as recorded (none: f 585)")
    cv.add_argument("--colour-focal", type=_focal, default=None,
                    help="7scenes: the colour camera's focal length (px), or 'auto': estimated from the database "
                         "frames' matches and poses (default 525, or the --poses file's f)")
    cv.add_argument("--poses", default=None,
                    help="7scenes: reference poses of the colour camera replacing the pose files, one line an image "
                         "'rgb_file qw qx qy qz tx ty tz [f]' (world-to-camera, COLMAP's convention: the SfM pseudo "
                         "ground truth of Brachmann et al. 2021); use with --registration kinect or focal")
    cv.add_argument("--poses-sequence", default=None,
                    help="7scenes, with --poses: the file's lines of this sequence folder (e.g. seq-01)")
    cv.add_argument("--force", action="store_true", help="replace a non-empty --out")
    cv.set_defaults(func=cmd_convert)
