"""`dinloc train-ranker`: the learned ranker over candidate cues (`dinloc_jax.scoring.ranker`),
trained on the records of `dinloc localize` runs of training seeds."""

from __future__ import annotations


def cmd_train_ranker(args) -> int:
    import time

    from dinloc_jax.scoring.ranker import RENDER_CUES, save_ranker, train_ranker
    from dinloc_jax.scoring.ranker_data import ranker_examples

    t0 = time.perf_counter()
    drop = tuple(dict.fromkeys((*(RENDER_CUES if args.before_render else ()), *(args.drop_cue or ()))))
    x, err, valid, sources = ranker_examples(args.results, (args.threshold_m, args.threshold_deg), drop)
    params, report = train_ranker(x, err, valid, model=args.model, hidden=args.hidden, epochs=args.epochs, lr=args.lr,
                                  temperature=args.temperature, seed=args.seed)
    report["seconds"] = time.perf_counter() - t0
    provenance = {"results": sources, "queries": int(len(x)), "seed": args.seed, "dropped_cues": list(drop),
                  "threshold": [args.threshold_m, args.threshold_deg], "report": report}
    path = save_ranker(args.out, params, provenance)
    print(f"{path}: {args.model} ranker on {report['train_queries']} queries ({report['held_out_queries']} held out), "
          f"{report['epochs']} epochs, {report['seconds']:.1f} s; held out: picked the best candidate "
          f"{100 * report['held_out_picked_best']:.1f} % (train {100 * report['train_picked_best']:.1f} %)"
          + (f"; without {', '.join(drop)}" if drop else ""))
    return 0


def train_ranker_parser(sub) -> None:
    """`dinloc train-ranker RESULTS... --out CKPT`."""
    tr = sub.add_parser("train-ranker", help="train the ranker over candidate cues on localize records")
    tr.add_argument("results", nargs="+", help="`dinloc localize` results (or their .jsonl) of training seeds, "
                                               "with their .config.json (never ones you evaluate on)")
    tr.add_argument("--out", required=True, help="checkpoint path (writes .npz + .json)")
    tr.add_argument("--model", default="linear", choices=("linear", "mlp"))
    tr.add_argument("--hidden", type=int, default=16, help="mlp: hidden units")
    tr.add_argument("--epochs", type=int, default=400)
    tr.add_argument("--lr", type=float, default=0.02)
    tr.add_argument("--temperature", type=float, default=0.5, help="targets softmax(-error / temperature)")
    tr.add_argument("--threshold-m", type=float, default=0.25, help="errors in units of this distance (m)")
    tr.add_argument("--threshold-deg", type=float, default=10.0, help="... and this rotation (deg)")
    tr.add_argument("--seed", type=int, default=0, help="held-out split and initialisation")
    tr.add_argument("--drop-cue", action="append", metavar="CUE",
                    help="train without this cue (repeatable; a cue ablation): a name of "
                         "`dinloc_jax.localization.verification_cues.CUE_NAMES`, e.g. inliers, coverage")
    tr.add_argument("--before-render", action="store_true",
                    help="train without the cues known only after rendering (dense_error, render_valid_share, "
                         "refine_cost_change): a ranker for `dinloc localize --prune`, which orders the PnP "
                         "candidates before any is rendered")
    tr.set_defaults(func=cmd_train_ranker)
