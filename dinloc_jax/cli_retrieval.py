"""`dinloc train-retrieval MAP`: the map's learned retrieval head (`features.retrieval_head`),
trained on the map's own database images (`localization.retrieval_training`). `dinloc build-map`
runs it by itself; this command (re)trains the head of an existing map, e.g. one built before."""

from __future__ import annotations


def cmd_train_retrieval(args) -> int:
    from dinloc_jax.features.colour_layout import ColourConfig
    from dinloc_jax.features.local_vlad import VladConfig
    from dinloc_jax.features.retrieval_head import WhiteningConfig
    from dinloc_jax.localization.retrieval_training import COLOUR_FILE, HEAD_FILE, VLAD_FILE, train_retrieval

    config = WhiteningConfig(positive_overlap=args.positive_overlap, negative_overlap=args.negative_overlap,
                             shrinkage=args.shrinkage, dim=args.dim)
    vlad = VladConfig(words=args.vlad_words) if args.vlad_words > 0 else None
    colour = ColourConfig(args.colour_bins, args.colour_grid) if args.colour_bins > 0 else None
    info = train_retrieval(args.map, config, vlad=vlad, colour=colour)
    print(f"{args.map}/{HEAD_FILE}: {info['dim']}-D head from {info['images']} images, {info['positive_pairs']} "
          f"matching and {info['negative_pairs']} non-matching pairs; view overlaps {info['overlap_seconds']:.1f} s, "
          f"training {info['train_seconds']:.1f} s")
    if "vlad" in info:
        v = info["vlad"]
        print(f"{args.map}/{VLAD_FILE}: {v['words']}-word VLAD codebook ({v['dim']}-D) from {v['descriptors']} "
              f"database descriptors, {v['seconds']:.1f} s")
    if "colour" in info:
        c = info["colour"]
        print(f"{args.map}/{COLOUR_FILE}: colour layouts ({c['grid']} x {c['grid']} cells, {c['bins']} levels a "
              f"channel, {c['dim']}-D), {c['seconds']:.1f} s")
    return 0


def train_retrieval_parser(sub) -> None:
    """`dinloc train-retrieval MAP [--dim D] [--shrinkage S] [--positive-overlap P] [--negative-overlap N]
    [--vlad-words W] [--colour-bins B] [--colour-grid G]`."""
    from dinloc_jax.features.colour_layout import ColourConfig
    from dinloc_jax.features.local_vlad import VladConfig
    from dinloc_jax.features.retrieval_head import WhiteningConfig

    d = WhiteningConfig()
    tr = sub.add_parser("train-retrieval", help="learn the map's retrieval head from its database images' view "
                                                "overlaps (build-map does this by itself)")
    tr.add_argument("map", help="map folder (`dinloc build-map`)")
    tr.add_argument("--dim", type=int, default=d.dim, help="descriptor dimensions after the head")
    tr.add_argument("--shrinkage", type=float, default=d.shrinkage,
                    help="matching-pair covariance shrunk towards the identity by this x its mean eigenvalue")
    tr.add_argument("--positive-overlap", type=float, default=d.positive_overlap,
                    help="two database images match when they see this share of each other's view")
    tr.add_argument("--negative-overlap", type=float, default=d.negative_overlap,
                    help="... and do not match below this share")
    tr.add_argument("--vlad-words", type=int, default=VladConfig().words,
                    help="codewords of the local features' VLAD learned beside the head (0: none)")
    tr.add_argument("--colour-bins", type=int, default=ColourConfig().bins,
                    help="levels a channel of the database images' colour layouts (a divisor of 256; 0: none)")
    tr.add_argument("--colour-grid", type=int, default=ColourConfig().grid, help="cells a side of the colour layouts")
    tr.set_defaults(func=cmd_train_retrieval)
