"""Mask accuracy of a segmenter against the dataset's ground-truth instance masks (the paper
reports 86.9 % for YOLACT): per image, the pixel accuracy and the IoU of the dynamic-pixel mask,
and the share of ground-truth dynamic instances that a predicted dynamic mask covers with IoU
>= 0.5; means over images with 95 % bootstrap intervals.

    python experiments/mask_accuracy.py DATASET --split query_dynamic --out DIR [--segmenter oracle] [--limit N]

Writes DIR/mask_accuracy.md and DIR/mask_accuracy.json. With the default `oracle` segmenter (the
generator's own masks) every figure is 100 %: the line a real segmenter is measured against.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.statistics import bootstrap_mean_ci
from dinloc_jax.masks import criteria as masks
from dinloc_jax.masks.segmenters import SEGMENTERS, make_segmenter, segment_compact


def image_scores(gt_inst, gt_cat, pr_inst, pr_cat) -> dict:
    """Pixel accuracy and IoU of the dynamic masks, and (hits, count) of ground-truth dynamic
    instances matched by a predicted dynamic mask with IoU >= 0.5."""
    gt_dyn = (gt_cat[gt_inst] == masks.DYNAMIC) & (gt_inst > 0)
    pr_dyn = (pr_cat[pr_inst] == masks.DYNAMIC) & (pr_inst > 0)
    union = np.sum(gt_dyn | pr_dyn)
    hits = count = 0
    pred_ids = [i for i in np.unique(pr_inst) if i > 0 and pr_cat[i] == masks.DYNAMIC]
    for g in np.unique(gt_inst):
        if g == 0 or gt_cat[g] != masks.DYNAMIC:
            continue
        count += 1
        m = gt_inst == g
        best = max((np.sum(m & (pr_inst == p)) / np.sum(m | (pr_inst == p)) for p in pred_ids), default=0.0)
        hits += best >= 0.5
    return {"pixel_accuracy": float(np.mean(gt_dyn == pr_dyn)),
            "iou": float(np.sum(gt_dyn & pr_dyn) / union) if union else None, "hits": int(hits), "count": int(count)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--split", default="query_dynamic")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--segmenter", default="oracle", help=" | ".join(SEGMENTERS))
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    ds = load(args.dataset, splits=(args.split,), check_files=False)
    seg, truth = make_segmenter(args.segmenter), make_segmenter("oracle")
    names = ds[args.split].names[:args.limit] if args.limit else ds[args.split].names
    per_image = {}
    for name in names:
        rgb = ds.read_rgb(args.split, name)
        g = segment_compact(truth, ds, args.split, name, rgb, masks.NUM_INSTANCES)
        p = segment_compact(seg, ds, args.split, name, rgb, masks.NUM_INSTANCES)
        per_image[name] = image_scores(*g, *p)
    acc = np.array([s["pixel_accuracy"] for s in per_image.values()])
    iou = np.array([s["iou"] for s in per_image.values() if s["iou"] is not None])
    inst = np.concatenate([np.r_[np.ones(s["hits"]), np.zeros(s["count"] - s["hits"])] for s in per_image.values()]
                          + [np.zeros(0)])
    summary = {}
    for key, v in (("pixel_accuracy", acc), ("dynamic_iou", iou), ("instance_recall", inst)):
        lo, hi = bootstrap_mean_ci(v, seed=args.seed)
        summary[key] = {"mean": float(100 * v.mean()) if len(v) else float("nan"), "ci95": [100 * lo, 100 * hi],
                        "n": len(v)}
    text = "\n".join([f"Segmenter `{args.segmenter}` on {args.split} ({len(names)} images) against the ground truth:",
                      "", "| measure | % [95 % CI] | over |", "|---|---|---|"]
                     + [f"| {k.replace('_', ' ')} | {v['mean']:.1f} [{v['ci95'][0]:.1f}, {v['ci95'][1]:.1f}] | "
                        f"{v['n']} {'instances' if k == 'instance_recall' else 'images'} |"
                        for k, v in summary.items()])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mask_accuracy.md").write_text(text + "\n")
    (args.out / "mask_accuracy.json").write_text(json.dumps({"summary": summary, "images": per_image}, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
