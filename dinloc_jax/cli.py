"""`dinloc` command line: generate datasets (and, as the pipeline lands, build maps, localize,
evaluate, demo). Errors in the user's input end with a one-line message and exit code 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cmd_generate(args) -> int:
    from render.generate import format_summary, generate

    summary = generate(args.preset, args.seed, args.out, args.occupancy, force=args.force)
    print(format_summary(summary))
    return 0


def _cmd_demo(args) -> int:
    from render.generate import format_summary, generate

    out = Path(args.out)
    data = out / "small"
    if (data / "summary.json").exists():
        import json

        print(f"dataset {data} exists; skipping generation")
        summary = json.loads((data / "summary.json").read_text())
    else:
        summary = generate("small", args.seed, data, force=True)
    print(format_summary(summary))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dinloc", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="render a dataset with movable objects (Mitsuba 3)")
    g.add_argument("--preset", required=True, help="tiny | small | paper")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True, help="output dataset folder")
    g.add_argument("--occupancy", type=float, default=0.20,
                   help="target mean dynamic occupancy of query_dynamic images, in (0, 0.9)")
    g.add_argument("--force", action="store_true", help="replace an existing non-empty --out")
    g.set_defaults(func=_cmd_generate)

    d = sub.add_parser("demo", help="run the main job on the `small` dataset")
    d.add_argument("--out", default="out")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from dinloc_jax.dataset import DatasetError
    from render.generate import GenerateError

    try:
        return args.func(args)
    except (GenerateError, DatasetError) as e:
        print(f"dinloc {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
