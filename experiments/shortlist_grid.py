"""Accuracy against time over the shortlist sizes: k retrieved images x l rendered candidates, with
the l chosen by PnP inliers (the pipeline's line 31) and, with `--prune CKPT`, by a ranker trained
without the render cues (`dinloc train-ranker --before-render`, on training seeds only).

    python experiments/shortlist_grid.py MAP DATASET --split query_dynamic --variant d-inloc \\
        --ks 10 25 50 --ls 5 10 25 [--prune CKPT] --out OUT [--limit N]

Each cell is a `dinloc localize` run (OUT/SPLIT/k{k}_l{l}[_pruned].txt, resumable). OUT/SPLIT/grid.md
and grid.json: per cell the rate chosen and the ceiling (any rendered candidate within) at each
threshold with 95 % intervals, "picked the best of the l", the median seconds a query (the sum of
its stage timings, the first query left out) and, for pruned cells, the paired difference against
the same cell by inliers. Cells with l >= k are run once (pruning changes nothing there).

`--ranker CKPT` adds, for every cell, the choice a selection ranker (`dinloc localize --ranker`)
makes among the same rendered candidates, replayed from their recorded cues (exact without
`--refine`: the ranker sees the cues before refinement), with its paired difference against the
cell's own choice; with it every cell runs with `--no-refit` (a replayed choice is a recorded
candidate's pose, before any refit, and so is then the cell's own).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from dinloc_jax import LocalizeConfig, load_dataset, localize
from dinloc_jax.evaluation.evaluate import hits_at, pose_errors, read_results
from dinloc_jax.evaluation.statistics import bootstrap_ci, paired_comparison
from dinloc_jax.localization.records import read_records
from dinloc_jax.scoring.ranker import TrainedRanker

THRESHOLDS = ((0.05, 2.0), (0.25, 10.0), (1.0, 10.0))


def cell_metrics(results: Path, split, ranker: TrainedRanker | None = None) -> dict:
    """Chosen and ceiling hits (Q,) per threshold, picked-best share and median seconds of one run;
    with `ranker` also the hits of its choice among the recorded candidates."""
    pos, rot = pose_errors(read_results(results), split.names, split.R, split.t)
    records = read_records(results.with_name(results.name + ".jsonl"), strict=True)
    out: dict = {"hits": {}, "ceiling": {}, "ranker": {}}
    cand_err, ranked = [], []
    for i, n in enumerate(split.names):
        cands = records[n].candidates if n in records else []
        poses = {j: (np.asarray(c.R), np.asarray(c.t)) for j, c in enumerate(cands)}
        cand_err.append(pose_errors(poses, list(range(len(cands))), np.repeat(split.R[i][None], len(cands), 0),
                                    np.repeat(split.t[i][None], len(cands), 0)))
        usable = ranker is not None and n in records and records[n].localized and cands and all(
            c.cues is not None for c in cands)
        ranked.append(int(ranker.rank([c.cues for c in cands])[0]) if usable else -1)
    for d, a in THRESHOLDS:
        key = f"{d:g} m, {a:g} deg"
        out["hits"][key] = hits_at(pos, rot, d, a)
        out["ceiling"][key] = np.array([bool(np.any(hits_at(cp, cr, d, a))) for cp, cr in cand_err]) | out["hits"][key]
        if ranker is not None:
            out["ranker"][key] = np.array([j >= 0 and bool(hits_at(cp[j:j + 1], cr[j:j + 1], d, a)[0])
                                           for j, (cp, cr) in zip(ranked, cand_err)])
    picked = [bool((cr + 10 * cp)[records[n].selected] <= (cr + 10 * cp).min() + 1e-9)
              for n, (cp, cr) in zip(split.names, cand_err) if n in records and records[n].selected is not None]
    seconds = [sum(records[n].timings.values()) for n in split.names[1:] if n in records]
    out["picked_best"] = 100 * float(np.mean(picked)) if picked else 0.0
    out["seconds"] = float(np.median(seconds)) if seconds else float("nan")
    return out


def _rate(h: np.ndarray, seed: int) -> dict:
    return {"rate": 100 * float(np.mean(h)), "ci95": list(bootstrap_ci(h, seed=seed))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--split", required=True)
    p.add_argument("--variant", default="d-inloc")
    p.add_argument("--ks", type=int, nargs="+", default=[10, 25, 50])
    p.add_argument("--ls", type=int, nargs="+", default=[5, 10, 25])
    p.add_argument("--prune", type=Path, help="a ranker checkpoint trained with --before-render")
    p.add_argument("--ranker", type=Path, help="a selection ranker checkpoint, replayed on every cell's records")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--limit", type=int)
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    a = p.parse_args(argv)
    split = load_dataset(a.dataset, splits=(a.split,), check_files=False)[a.split]
    if a.limit:
        split = replace(split, names=split.names[:a.limit], R=split.R[:a.limit], t=split.t[:a.limit])
    out = a.out / a.split
    ranker = TrainedRanker.load(a.ranker) if a.ranker else None
    cells, rows, metrics = {}, [], {}
    for k in a.ks:
        for l in a.ls:
            if l > k:
                continue
            for pruned in ((False, True) if a.prune and l < k else (False,)):
                name = f"k{k}_l{l}" + ("_pruned" if pruned else "")
                cfg = LocalizeConfig(variant=a.variant, retrieval_k=k, candidates=l,
                                     prune=str(a.prune) if pruned else None, refit=ranker is None)
                res = out / f"{name}.txt"
                print(f"== {a.split} {name}", flush=True)
                localize(a.map, a.dataset, a.split, res, cfg, limit=a.limit)
                m = metrics[name] = cell_metrics(res, split, ranker)
                cells[name] = {"k": k, "l": l, "pruned": pruned, "picked_best": m["picked_best"],
                               "seconds": m["seconds"],
                               **{key: {"chosen": _rate(h, a.seed), "ceiling": _rate(m["ceiling"][key], a.seed)}
                                  for key, h in m["hits"].items()}}
                for key, h in m["ranker"].items():
                    c = paired_comparison(m["hits"][key], h, seed=a.seed)
                    cells[name][key]["ranker"] = {**_rate(h, a.seed), "diff": c.difference, "ci95_diff": list(c.ci95),
                                                  "won": c.won, "lost": c.lost}
                if pruned:
                    base = metrics[f"k{k}_l{l}"]          # the same cell by inliers, run just before
                    for key, h in m["hits"].items():
                        c = paired_comparison(base["hits"][key], h, seed=a.seed)
                        cells[name][key]["vs_inliers"] = {"diff": c.difference, "ci95": list(c.ci95), "won": c.won,
                                                          "lost": c.lost}
                rows.append(name)
    keys = [f"{d:g} m, {a_:g} deg" for d, a_ in THRESHOLDS]
    per = "chosen {0} | ranker {0} | ceiling {0}" if ranker else "chosen {0} | ceiling {0}"
    head = ("| k | l | rendered by | " + " | ".join(per.format(k_) for k_ in keys) + " | picked best | s / query |")
    lines = [f"`{a.split}`, {len(split.names)} queries, variant `{a.variant}`; 95 % bootstrap intervals; "
             "pruned cells: paired difference against the same k, l by inliers"
             + ("; ranker: its choice among the same candidates, paired against the cell's." if ranker else "."),
             "", head,
             "|" + "---|" * (5 + (3 if ranker else 2) * len(keys))]
    for name in rows:
        c = cells[name]
        parts = []
        for key in keys:
            ch, ce = c[key]["chosen"], c[key]["ceiling"]
            vs = c[key].get("vs_inliers")
            diff = f" ({vs['diff']:+.1f} [{vs['ci95'][0]:+.1f}, {vs['ci95'][1]:+.1f}])" if vs else ""
            parts.append(f"{ch['rate']:.1f} [{ch['ci95'][0]:.1f}, {ch['ci95'][1]:.1f}]{diff}")
            if ranker:
                rk = c[key]["ranker"]
                lo, hi = rk["ci95_diff"]
                parts.append(f"{rk['rate']:.1f} ({rk['diff']:+.1f} [{lo:+.1f}, {hi:+.1f}])")
            parts.append(f"{ce['rate']:.1f}")
        lines.append(f"| {c['k']} | {c['l']} | {'ranker' if c['pruned'] else 'inliers'} | " + " | ".join(parts)
                     + f" | {c['picked_best']:.1f} | {c['seconds']:.3f} |")
    text = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "grid.md").write_text(text)
    (out / "grid.json").write_text(json.dumps(cells, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
