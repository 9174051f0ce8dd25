"""`dinloc` command line: generate or convert datasets, build maps, localize, evaluate, report, demo.
Errors in the user's input end with a one-line message and exit code 2. Each subcommand imports
the library's modules when it runs, not at the top: torch, Mitsuba and Ray take seconds to import,
and `dinloc --help` should not wait for them."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from dinloc_jax.cli_build_map import build_map_parser
from dinloc_jax.cli_common import add_ray_arguments as _add_ray_arguments
from dinloc_jax.cli_convert import convert_parser
from dinloc_jax.cli_densify import densify_parser
from dinloc_jax.cli_ranker import train_ranker_parser
from dinloc_jax.cli_retrieval import train_retrieval_parser

if TYPE_CHECKING:
    from dinloc_jax.localization.config import LocalizeConfig


def _cmd_generate(args) -> int:
    from render.generate import format_summary, generate

    summary = generate(args.preset, args.seed, args.out, args.occupancy, force=args.force, workers=args.workers,
                       ray_address=args.ray_address, sweeps=args.sweeps)
    print(format_summary(summary))
    return 0


# `dinloc localize` options that set a LocalizeConfig field: (flag, field, help); their defaults
# and types come from LocalizeConfig itself.
LOCALIZE_OPTIONS = (
    ("--k", "retrieval_k", "retrieved database images per query"),
    ("--candidates", "candidates", "poses verified by rendering (l)"),
    ("--retrieval", "retrieval", "global (the global descriptor), learned (through the map's learned head, "
                                 "`dinloc train-retrieval`), auto (learned when the map has a head, else global) or "
                                 "oracle (the k database images that see most of the "
                                 "true view: measures what better retrieval could reach; needs query depth)"),
    ("--retrieval-vlad-weight", "retrieval_vlad_weight", "learned retrieval: weight of the VLAD similarity of the "
                                                         "local features added to the head's (0: the head alone)"),
    ("--retrieval-colour-weight", "retrieval_colour_weight", "learned retrieval: weight of the colour-layout "
                                                             "similarity added (0: none)"),
    ("--rerank", "retrieval_rerank", "retrieve this many (> --k) and keep the --k with the most local-feature "
                                     "matches on a 3D point (0: off)"),
    ("--rerank-keypoints", "retrieval_rerank_keypoints", "with --rerank: matches counted on this many strongest "
                                                         "keypoints of each image (0: all)"),
    ("--seed", "seed", "seed of the RANSAC keys"),
    ("--pool", "pool", "add a PnP candidate from the matches of all k retrieved images pooled (hloc's problem)"),
    ("--covisible", "covisible", "add a PnP candidate for each cluster of retrieved images that share at least N "
                                 "map tracks (covisibility), their matches pooled (0: none)"),
    ("--correct", "correct", "correct the N candidates with most inliers by guided matching (the map points near "
                             "each pose projected into the query, matched within a radius, PnP again); each corrected "
                             "pose joins the candidates"),
    ("--correct-radius-px", "correct_radius_px", "with --correct: search radius (px) around each projected point"),
    ("--correct-views", "correct_views", "with --correct: database images nearest the pose whose points are "
                                         "projected"),
    ("--prune", "prune", "a ranker checkpoint trained without render cues (`dinloc train-ranker --before-render`): "
                         "choose the --candidates rendered among all PnP candidates by it (default: most inliers)"),
    ("--ranker", "ranker", "a ranker checkpoint (`dinloc train-ranker`): order the verified candidates by their cues "
                           "(default: lowest error, near-ties to most inliers)"),
    ("--roll-search", "roll_search", "deg: also try the photo turned by +-this about its optical axis (a tilted "
                                     "camera; --roll-steps turns each way) and keep the attempt with the most PnP "
                                     "inliers (0: off)"),
    ("--roll-steps", "roll_steps", "with --roll-search: turns tried each way"),
    ("--refine", "refine", "refine the best candidates featuremetrically against renders of the map"),
    ("--fuse", "fuse", "average the verified candidates that agree with the selected one (within --fuse-radius-m "
                       "and --fuse-radius-deg), weighted by PnP inliers"),
    ("--fuse-radius-m", "fuse_radius_m", "with --fuse: camera-centre distance (m) of an agreeing candidate"),
    ("--fuse-radius-deg", "fuse_radius_deg", "with --fuse: rotation (deg) of an agreeing candidate"),
    ("--refit", "refit", "re-fit the selected pose on its inliers among the matches of all k retrieved images "
                         "(a few Gauss-Newton rounds, each kept when no fewer matches agree)"),
    ("--refit-rounds", "refit_rounds", "with --refit: rounds of inliers-then-Gauss-Newton"),
    ("--refit-steps", "refit_steps", "with --refit: Gauss-Newton steps a round"),
    ("--refit-refined", "refit_refined", "with --refit and --refine: re-fit the selected pose also where its "
                                         "featuremetric refinement was accepted (default: keep the refined pose)"),
    ("--refine-top", "refine_top", "with --refine: candidates refined, best verified first"),
    ("--refine-texture", "refine_texture", "with --refine: database images whose colours are projected onto the "
                                           "renders (0: the mesh's vertex colours)"),
    ("--refine-keep-inliers", "refine_keep_inliers", "with --refine: share of the PnP pose's inliers a refined "
                                                     "pose must keep"),
    ("--refine-features", "refine_features", "with --refine: dense features, intensity (standardised intensity + "
                                             "gradients) or dsift (dense RootSIFT)"),
    ("--selection-tolerance", "selection_tolerance", "verification errors within this of the lowest are ties, "
                                                     "broken by most PnP inliers (default: the scorer's resolution, "
                                                     "0.005 for dense RootSIFT; 0: by error alone)"),
    ("--selection-min-inliers", "selection_min_inliers", "candidates with fewer PnP inliers than this share of "
                                                         "the most are selected only after all others (0: off; "
                                                         "default: 0.5 on a map with virtual views, else off)"),
    ("--verification-texture", "verification_texture", "database images whose values are projected onto the "
                                                       "verification renders (0: the mesh's vertex colours)"),
    ("--scorer-checkpoint", "scorer_checkpoint", "learned scorer (.npz of `dinloc train-scorer`) for inloc++ / "
                                                 "d-inloc++ (default: the shipped one)"),
)


def _add_config_option(p, flag: str, field: str, help_text: str) -> None:
    """A `dinloc localize` flag for one LocalizeConfig field; its parsed value is None unless given
    (`localize_config` fills in the preset's or LocalizeConfig's value)."""
    from dataclasses import fields

    from dinloc_jax.localization.config import LocalizeConfig

    default = getattr(LocalizeConfig(), field)
    if isinstance(default, bool):
        p.add_argument(flag, dest=field, action=argparse.BooleanOptionalAction, default=None,
                       help=help_text + f" (default: {'on' if default else 'off'})")
        return
    kind = {f.name: f.type for f in fields(LocalizeConfig)}[field]
    cast = float if "float" in str(kind) else int if "int" in str(kind) else str
    shown = "" if default is None else f" (default: {default})"
    p.add_argument(flag, dest=field, type=cast, default=None, help=help_text + shown)


def localize_config(args: argparse.Namespace) -> LocalizeConfig:
    """The LocalizeConfig of parsed `dinloc localize` arguments: the flags given, on top of
    `--preset`'s settings when one is named, on top of LocalizeConfig's defaults."""
    from dinloc_jax.localization.config import LocalizeConfig

    segmenter = args.segmenter or _map_segmenter(args.map)
    given = {field: v for _, field, _ in LOCALIZE_OPTIONS if (v := getattr(args, field)) is not None}
    fields = {"variant": args.variant, "scorer": args.scorer, "segmenter": segmenter, **given}
    return LocalizeConfig.from_preset(args.preset, **fields) if args.preset else LocalizeConfig(**fields)


def _map_segmenter(map_root: str) -> str:
    """The segmenter a map was built with (its map.json), `oracle` when that cannot be read (then
    `localize` itself reports the map's problem)."""
    from dinloc_jax.localization.map_store import MapError, read_map_info

    try:
        return read_map_info(map_root)["config"]["segmenter"]
    except (MapError, KeyError, TypeError):
        return "oracle"


def _cmd_localize(args) -> int:
    from dinloc_jax.jax_setup import enable_compilation_cache
    from dinloc_jax.localization.pipeline import localize

    enable_compilation_cache()
    cfg = localize_config(args)
    summary = localize(args.map, args.dataset, args.split, args.out, cfg, limit=args.limit, workers=args.workers,
                       ray_address=args.ray_address)
    print(f"{args.out}: {summary['localized']} of {summary['queries']} queries localized")
    for name, reason in list(summary["failed"].items())[:10]:
        print(f"  failed {name} [{summary['failure_codes'][name]}]: {reason}")
    print("time " + ", ".join(f"{k} {v:.1f} s" for k, v in summary["stage_seconds"].items()))
    return 0


def _cmd_evaluate(args) -> int:
    from dinloc_jax.evaluation.evaluate import evaluate

    labels = args.labels or [Path(r).name.removesuffix(".txt") for r in args.results]
    comparisons = []
    if args.compare:
        a, b = args.compare
        by_file = {str(Path(r)): lab for r, lab in zip(args.results, labels)}
        comparisons = [(by_file.get(str(Path(a)), a), by_file.get(str(Path(b)), b))]
    ev = evaluate(args.results, args.gt, args.split, args.out, labels=labels, seed=args.seed, comparisons=comparisons)
    print(ev["text"])
    print(f"wrote {args.out}/table.md, metrics.json, curves.png" + (", comparisons.json" if comparisons else ""))
    return 0


def _cmd_report(args) -> int:
    from dinloc_jax.evaluation.report import build_report

    index = build_report(args.results, args.map, args.dataset, args.split, args.out, label=args.label, seed=args.seed)
    size = sum(f.stat().st_size for f in Path(args.out).rglob("*") if f.is_file())
    print(f"wrote {index} ({size / 1e6:.1f} MB in {args.out}); open it in a browser, no server needed")
    return 0


def _cmd_train_scorer(args) -> int:
    from dinloc_jax.jax_setup import enable_compilation_cache
    from dinloc_jax.scoring.learned import ScorerConfig
    from dinloc_jax.scoring.training import sources_from_arguments, train_scorer

    enable_compilation_cache()
    cfg = ScorerConfig(head=args.head, width=args.width, height=args.height, frozen_blocks=args.frozen_blocks)
    sources = sources_from_arguments(args.dataset, args.map, args.splits, args.hard_negatives or [])
    r = train_scorer(sources, args.out, cfg, limit=args.limit, epochs=args.epochs, lr=args.lr, batch=args.batch,
                     seed=args.seed, ranking_weight=args.ranking_weight, selection_tolerance=args.selection_tolerance)
    print(f"pairs: {r['pairs']['images']} images, {r['pairs']['pairs']} pairs ({r['pairs']['hard']} hard negatives)")
    print(f"held out ({r['test_pairs']} pairs, {len(r['test_places'])} places): MSE {r['mse']:.4f}, "
          f"MAE {r['mae']:.4f}, Spearman {r['spearman']:.3f} (within an image's renders "
          f"{r['query_spearman']:.3f}); gate threshold {r['gate_threshold']:.3f}")
    if r.get("gate_calibration"):
        g = r["gate_calibration"]
        print(f"gate calibrated on {g['queries']} held-out queries: chosen within (0.25 m, 10 deg) "
              f"{100 * g['accuracy_without_gate']:.1f} % without, {100 * g['accuracy_with_gate']:.1f} % with the gate")
    if r.get("hard_negatives"):
        h = r["hard_negatives"]
        print(f"held-out hard negatives: MSE {h['mse']:.4f}, MAE {h['mae']:.4f}, Spearman {h['spearman']:.3f}")
    print("time " + ", ".join(f"{k} {v:.1f} s" for k, v in r["seconds"].items()))
    print(f"wrote {Path(args.out).with_suffix('.npz')} (+ .json)")
    return 0


def _cmd_demo(args) -> int:
    from dinloc_jax.demo import run_demo

    run_demo(Path(args.out), seed=args.seed, preset=args.preset)
    return 0


def _localize_parser(sub) -> None:
    from dinloc_jax.localization.config import PRESETS, LocalizeConfig
    from dinloc_jax.masks.segmenters import SEGMENTERS
    from dinloc_jax.plugins import scorer_names, variant_names

    base = LocalizeConfig()
    lo = sub.add_parser("localize", help="localize the queries of a split against a map")
    lo.add_argument("map")
    lo.add_argument("dataset")
    lo.add_argument("--split", required=True)
    lo.add_argument("--out", required=True, help="results file (name qw qx qy qz tx ty tz)")
    lo.add_argument("--variant", default=base.variant, choices=variant_names(),
                    help="which masks go where, and the scorer (registered variants, plug-ins included)")
    lo.add_argument("--scorer", default=None, choices=scorer_names(),
                    help="candidate scorer overriding the variant's (registered scorers, plug-ins included)")
    lo.add_argument("--segmenter", default=None, choices=list(SEGMENTERS),
                    help="query segmenter (default: the one the map was built with)")
    for flag, field, help_text in LOCALIZE_OPTIONS:
        _add_config_option(lo, flag, field, help_text)
    lo.add_argument("--limit", type=int, default=None, help="only the first N queries")
    lo.add_argument("--preset", default=None, choices=list(PRESETS),
                    help="named settings; real: photographs of real recordings (--refine --refine-features dsift "
                         "--selection-tolerance 0.01 --retrieval global --no-refit, chosen on the real-data tuning "
                         "splits); flags given override it")
    _add_ray_arguments(lo)
    lo.set_defaults(func=_cmd_localize)


def _generate_parser(sub) -> None:
    g = sub.add_parser("generate", help="render a dataset with movable objects (Mitsuba 3)")
    g.add_argument("--preset", required=True, help="tiny | small | medium | paper")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True, help="output dataset folder")
    g.add_argument("--occupancy", type=float, default=0.20,
                   help="target mean dynamic occupancy of query_dynamic images, in (0, 0.9)")
    g.add_argument("--force", action="store_true", help="replace an existing non-empty --out")
    g.add_argument("--sweeps", type=int, default=None,
                   help="render only part of the building: this many map sweeps (those nearest the first query "
                        "sweep) and the query sweeps among them; for measuring a large preset's costs")
    _add_ray_arguments(g)
    g.set_defaults(func=_cmd_generate)


def _evaluate_parser(sub) -> None:
    e = sub.add_parser("evaluate", help="accuracy table and curves of result files")
    e.add_argument("results", nargs="+")
    e.add_argument("--gt", required=True, help="dataset with the ground-truth poses")
    e.add_argument("--split", required=True)
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--labels", nargs="*", default=None)
    e.add_argument("--compare", nargs=2, metavar=("A", "B"), default=None,
                   help="paired comparison of B against A (labels, or results files given above)")
    e.add_argument("--seed", type=int, default=0, help="seed of the bootstrap intervals")
    e.set_defaults(func=_cmd_evaluate)


def _train_scorer_parser(sub) -> None:
    ts = sub.add_parser("train-scorer", help="train the learned pose scorer on pairs rendered from maps")
    ts.add_argument("dataset", nargs="+", help="training-seed datasets (never ones you evaluate on)")
    ts.add_argument("--map", nargs="+", required=True,
                    help="their maps, in the same order (renders come from the mesh)")
    ts.add_argument("--out", required=True,
                    help="checkpoint path (writes .npz + .json; pairs cached in OUT's folder, scorer_pairs/)")
    ts.add_argument("--splits", nargs="+", default=["db"], help="splits whose images are training queries")
    ts.add_argument("--hard-negatives", nargs="*", default=None,
                    help="`dinloc localize` results files of training-seed query splits: their verified "
                         "candidates become hard negatives (matched to dataset and split by their config)")
    ts.add_argument("--head", default="spatial", help="spatial | global")
    ts.add_argument("--width", type=int, default=448)
    ts.add_argument("--height", type=int, default=252)
    ts.add_argument("--frozen-blocks", type=int, default=16, help="encoder blocks kept at their ImageNet weights")
    ts.add_argument("--epochs", type=int, default=10)
    ts.add_argument("--lr", type=float, default=1e-4)
    ts.add_argument("--batch", type=int, default=16)
    ts.add_argument("--limit", type=int, default=None, help="first N images of each split only")
    ts.add_argument("--seed", type=int, default=0)
    ts.add_argument("--ranking-weight", type=float, default=0.0,
                    help="add this weight x a pairwise ranking loss over each training query's renders (0: MSE only)")
    ts.add_argument("--selection-tolerance", type=float, default=None,
                    help="calibrate the gate for this selection tolerance (default: dense RootSIFT's resolution, "
                         "as `localize` uses)")
    ts.set_defaults(func=_cmd_train_scorer)


def _report_parser(sub) -> None:
    r = sub.add_parser("report", help="static HTML page of a results file: tables, curves, per-query images, 3D view")
    r.add_argument("results")
    r.add_argument("--map", required=True)
    r.add_argument("--dataset", required=True, help="dataset with the queries and their ground truth")
    r.add_argument("--split", required=True)
    r.add_argument("--out", required=True, help="output folder (index.html and its files)")
    r.add_argument("--label", default=None, help="method name shown (default: the results file's name)")
    r.add_argument("--seed", type=int, default=0, help="seed of the bootstrap intervals")
    r.set_defaults(func=_cmd_report)


def _demo_parser(sub) -> None:
    d = sub.add_parser("demo", help="generate `small`, build its map, localize both query splits with every "
                                    "variant, print the table and write the plot")
    d.add_argument("--out", default="out")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--preset", default="small", help=argparse.SUPPRESS)
    d.set_defaults(func=_cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dinloc", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    _generate_parser(sub)
    build_map_parser(sub)
    _localize_parser(sub)
    _evaluate_parser(sub)
    convert_parser(sub)
    _train_scorer_parser(sub)
    train_ranker_parser(sub)
    train_retrieval_parser(sub)
    densify_parser(sub)
    _report_parser(sub)
    _demo_parser(sub)
    return p


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"dinloc: warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.formatwarning = _one_line_warning          # a user of the command line reads no source lines
    from dinloc_jax.data.convert import ConvertError
    from dinloc_jax.data.dataset import DatasetError
    from dinloc_jax.evaluation.evaluate import EvaluateError
    from dinloc_jax.features.local import FeatureError
    from dinloc_jax.localization.config import LocalizeError
    from dinloc_jax.localization.mapping import MapError
    from dinloc_jax.locks import LockError
    from dinloc_jax.scoring.learned import CheckpointError
    from dinloc_jax.scoring.ranker import RankerError
    from render.generate import GenerateError

    try:
        return args.func(args)
    except (GenerateError, ConvertError, CheckpointError, RankerError, DatasetError, MapError, LocalizeError,
            EvaluateError, FeatureError, LockError, ValueError) as e:
        print(f"dinloc {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
