"""Retrieval recall@k against the ground truth of view overlap.

For every query of the splits: the map's database images ranked by the global descriptor (the
whole photo, and with the query's dynamic pixels left out as d-inloc retrieves), and the share of
the query's true view each database image sees (`RetrievalOracle`, from depth). A query counts as
retrieved at k when one of its top k images sees at least `--min-overlap` of its view; "any"
is the share of queries for which such an image exists at all (the oracle's ceiling).

`misses.md` lists each query d-inloc's retrieval (the fullest masked score the map has) misses at
`--misses-at` (10): the rank of its first right image (1 = top), the best overlap any image has, the share
of dynamic pixels, and where its top image stands from the truth (metres, degrees between the
optical axes): a wrong place, or the right place looking elsewhere.

    python experiments/retrieval_recall.py out/small_map out/small --out out/retrieval_recall
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.statistics import bootstrap_ci
from dinloc_jax.features.retrieval import cosine_similarity
from dinloc_jax.features.similarity_ranking import exact_weighted_similarity
from dinloc_jax.localization import stages
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.localizer import Localizer
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.localization.pipeline import DatasetQueries
from dinloc_jax.localization.retrieval_oracle import RetrievalOracle
from dinloc_jax.localization.retrieval_rerank import order_by_counts, rerank_by_matches
from dinloc_jax.localization.retrieval_training import load_retrieval_head
from dinloc_jax.localization.stage_types import Retrieved


def reranked_orders(loc: Localizer, features, order: np.ndarray, shortlists: tuple[int, ...], keypoints: int
                    ) -> dict[int, np.ndarray]:
    """{L: `order` (N,) with its first L images re-ranked by usable matches with `features` (the
    query's keypoints; `retrieval_rerank`, counted on `keypoints` per image, 0: all), the rest after
    them as they were} for each L of `shortlists`: an image's count does not depend on L, so the
    longest shortlist is matched once."""
    top = order[:max(shortlists)]
    _, _, counts = rerank_by_matches(loc.extractor, features, Retrieved(top, np.zeros(len(top), np.float32)),
                                     [loc.db_features(int(i)) for i in top], [loc.map.has_point(int(i)) for i in top],
                                     len(top), loc.size, keypoints=keypoints or None)
    return {n: np.concatenate([top[:n][order_by_counts(counts[:n], n)], order[n:]]) for n in shortlists}


def split_recall(loc: Localizer, dataset_root: Path, split: str, ks: list[int], min_overlap: float,
                 limit: int | None = None, head=None, rerank: tuple[int, ...] = (),
                 rerank_keypoints: tuple[int, ...] = (0,)) -> dict:
    """{"queries", "any": hits (Q,), HOW: {k: hits (Q,)}, HOW_first_rank: (Q,) rank of the first
    image over min_overlap (-1 none), "names", "miss_how": the ranking `misses.md` reads, "details":
    per query (`_miss_details`)} for one split; HOW is "unmasked" and "masked" (the global
    descriptor), "learned unmasked" / "learned masked" through `head` (a RetrievalHead) when given, and
    "learned+vlad ..." with the VLAD similarity of the local features added when the map has one,
    "learned+vlad+colour ..." with the colour layouts' too (weight `retrieval_colour_weight`), and
    "learned+vlad masked rerank L @n" for each L of `rerank` and n of `rerank_keypoints`: its top L
    re-ranked by local matches of the n strongest keypoints (0: all), the query's off dynamic masks
    (`retrieval_rerank`)."""
    ds = load(dataset_root, splits=(split, "db"), check_files=False)
    names = ds[split].names[:limit] if limit else ds[split].names
    oracle = RetrievalOracle(ds, split, loc.db_names)
    queries = DatasetQueries(loc, ds, split)
    hows = ["unmasked", "masked"] + (["learned unmasked", "learned masked"] if head is not None else [])
    vlad = loc.vlad if head is not None else None
    colour = vlad is not None and loc.colour is not None
    if vlad is not None:
        hows += ["learned+vlad unmasked", "learned+vlad masked"] + [f"learned+vlad masked rerank {n} @{m}"
                                                                    for n in rerank for m in rerank_keypoints]
    if colour:
        hows += ["learned+vlad+colour unmasked", "learned+vlad+colour masked"]
    ranks = {h: [] for h in hows}
    miss_how = next(h for h in ("learned+vlad+colour masked", "learned+vlad masked", "learned masked", "masked")
                    if h in hows)
    details = []                                    # per query: (best overlap, top image index) under miss_how
    db_learned = head.apply(loc.map.global_desc) if head is not None else None
    any_hit = []
    for name in tqdm(names, desc=f"recall {split}", unit="query"):
        rgb = stages.read_query(ds, split, name, loc.size)
        features = queries.features(name, rgb) if vlad is not None else None
        overlaps = oracle.overlaps(name)
        good = overlaps >= min_overlap
        any_hit.append(bool(good.any()))
        qm = stages.segment_query(loc.segmenter, ds, split, name, rgb, loc.config.gamma) \
            if "instances" in {p.name for p in ds[split].root.iterdir()} else None
        for how, keep in (("unmasked", None), ("masked", None if qm is None else ~qm.dynamic)):
            g = loc.describer(rgb, keep)
            sims = {how: cosine_similarity(g[None], loc.map.global_desc)[0]}      # each term computed once
            if head is not None:
                sims[f"learned {how}"] = cosine_similarity(head.apply(g)[None], db_learned)[0]
            if vlad is not None:
                sims[f"learned+vlad {how}"] = sims[f"learned {how}"] + loc.local_similarity(features, keep)
            if colour:
                sims[f"learned+vlad+colour {how}"] = (sims[f"learned+vlad {how}"]
                                                      + exact_weighted_similarity([loc.colour_part(rgb, keep)]))
            for label, sim in sims.items():
                order = np.lexsort((np.arange(len(sim)), -sim))
                orders = {label: order}
                if label == "learned+vlad masked" and rerank:
                    static = stages.query_keypoints(features, qm, loc.map.config.max_keypoints)
                    for m in rerank_keypoints:
                        orders.update({f"{label} rerank {n} @{m}": o
                                       for n, o in reranked_orders(loc, static, order, rerank, m).items()})
                for name_, o in orders.items():
                    hit_at = np.flatnonzero(good[o])
                    ranks[name_].append(int(hit_at[0]) if len(hit_at) else -1)
                if label == miss_how:
                    details.append((float(overlaps.max(initial=0.0)), int(order[0])))
    out = {"queries": len(names), "any": np.array(any_hit), "names": list(names), "miss_how": miss_how,
           "details": _miss_details(ds[split], names, details, loc.map.R, loc.map.t)}
    for how, r in ranks.items():
        r = np.array(r)
        out[how] = {k: (r >= 0) & (r < k) for k in ks}
        out[f"{how}_first_rank"] = r
    return out


def _miss_details(split, names: list[str], details: list[tuple[float, int]], db_R: np.ndarray,
                  db_t: np.ndarray) -> list[dict]:
    """Per query: best overlap, dynamic share, and the top image (index, metres and degrees from
    the truth). `db_R` (N, 3, 3), `db_t` (N, 3): the map's world-to-camera poses."""
    q_centres, db_centres = split.centers, -np.einsum("nji,nj->ni", db_R, db_t)
    rows = []
    for name, (best, top) in zip(names, details):
        i = split.index(name)
        cos = float(np.clip(split.R[i][2] @ db_R[top][2], -1.0, 1.0))       # optical axes (row 2 of R)
        rows.append({"best_overlap": best, "occupancy": split.occupancy.get(name), "top": top,
                     "top_m": float(np.linalg.norm(q_centres[i] - db_centres[top])),
                     "top_deg": float(np.degrees(np.arccos(cos)))})
    return rows


def format_misses(results: dict[str, dict], k: int, db_names: list[str]) -> str:
    """Markdown: the queries missed at k by each split's `miss_how` ranking, first right rank first."""
    lines = []
    for split, r in results.items():
        first = np.asarray(r[f"{r['miss_how']}_first_rank"])
        missed = [i for i in range(r["queries"]) if not 0 <= first[i] < k]
        lines += [f"## {split}: {len(missed)} of {r['queries']} queries missed at {k} ({r['miss_how']})", "",
                  "| query | first right rank | best overlap | dynamic share | top image | its distance (m) | "
                  "its angle (deg) |", "|---|---|---|---|---|---|---|"]
        for i in sorted(missed, key=lambda i: (first[i] < 0, first[i])):
            d = r["details"][i]
            occ = "-" if d["occupancy"] is None else f"{d['occupancy']:.2f}"
            rank = "none" if first[i] < 0 else str(first[i] + 1)
            lines.append(f"| {r['names'][i]} | {rank} | {d['best_overlap']:.2f} | {occ} | {db_names[d['top']]} | "
                         f"{d['top_m']:.1f} | {d['top_deg']:.0f} |")
        lines.append("")
    return "\n".join(lines)


_NOT_RANKINGS = ("queries", "any", "names", "miss_how", "details")


def format_table(results: dict[str, dict], ks: list[int], seed: int = 0) -> str:
    def cell(hits):
        lo, hi = bootstrap_ci(hits, seed=seed)
        return f"{100 * hits.mean():.1f} [{lo:.1f}, {hi:.1f}]"          # the interval is in percent

    head = ("| split | descriptor | queries | " + " | ".join(f"recall@{k}" for k in ks) + " | any image (oracle) |\n"
            "|---|---|---|" + "---|" * (len(ks) + 1) + "\n")
    rows = []
    for split, r in results.items():
        for how in [h for h in r if not h.endswith("_first_rank") and h not in _NOT_RANKINGS]:
            rows.append(f"| {split} | {how} | {r['queries']} | " + " | ".join(cell(r[how][k]) for k in ks)
                        + f" | {cell(r['any'])} |")
    return head + "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--splits", nargs="+", default=["query_static", "query_dynamic"])
    p.add_argument("--ks", type=int, nargs="+", default=[1, 5, 10, 25, 50])
    p.add_argument("--min-overlap", type=float, default=0.3)
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--rerank", type=int, nargs="*", default=[],
                   help="shortlist lengths re-ranked by local matches (rows 'learned+vlad masked rerank L @n')")
    p.add_argument("--rerank-keypoints", type=int, nargs="+", default=[0],
                   help="strongest keypoints an image the re-ranking counts on (0: all)")
    p.add_argument("--misses-at", type=int, default=10, help="k of the miss list (misses.md)")
    p.add_argument("--no-learned", action="store_true", help="only the global descriptor (a map without a head)")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    if a.misses_at < 1:
        p.error(f"--misses-at must be >= 1, got {a.misses_at}")
    map_ = load_map(a.map)
    loc = Localizer(map_, LocalizeConfig(variant="d-inloc", retrieval="global" if a.no_learned else "learned"))
    head = None if a.no_learned else load_retrieval_head(map_)
    results = {s: split_recall(loc, a.dataset, s, a.ks, a.min_overlap, a.limit, head, tuple(a.rerank),
                            tuple(a.rerank_keypoints))
               for s in a.splits}
    text = format_table(results, a.ks)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "recall.md").write_text(text)
    (a.out / "misses.md").write_text(format_misses(results, a.misses_at, list(loc.db_names)))
    (a.out / "recall.json").write_text(json.dumps(
        {s: {"queries": r["queries"], "any": r["any"].tolist(), "names": r["names"], "miss_how": r["miss_how"],
             **{k: v.tolist() for k, v in r.items() if k.endswith("_first_rank")}}
         for s, r in results.items()}, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
