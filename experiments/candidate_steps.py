"""Each candidate-side step alone against the default, on both query splits of one dataset (issue
25's ablation rows): the loss table (failed / retrieval / pose / selection) at (0.25 m, 10 deg),
the ceiling among the candidates, the rates at (5 cm, 2 deg) and (0.25 m, 10 deg) with the paired
difference against the default, and the median seconds a query.

    python experiments/candidate_steps.py MAP DATASET --out OUT [--steps base correct3 ...] [--limit N]

Steps (`query_static` with inloc, `query_dynamic` with d-inloc; k 10 / l 10 unless named), each
on top of `base`: base (the defaults before session 6: `--retrieval global --no-refit`), head (the learned
head alone, session 6's default: `--retrieval learned --retrieval-vlad-weight 0`), learned
(`--retrieval learned`: head + VLAD, what the default `auto` does on a map with a head), pool (`--pool`),
correct3 (`--correct 3`), learned+correct3, learned+pool, learned+covisibleN (`--covisible N`: one pooled
candidate per cluster of retrieved images sharing >= N map tracks), learned+refit (`--refit`: the selected
pose re-fitted on all k images' matches, today's default on a map with a head; refit1 / refit6 with 1 / 6
rounds), k25 (k 25 / l 25), oracle (`--retrieval oracle`: the ceiling better retrieval can reach; needs the
queries' depth and poses), hloc (hloc's InLoc recipe, `evaluation.hloc_recipe`).
`--against STEP` names the row the paired differences are taken against (default base; `learned` for
the steps on top of today's retrieval). Runs resume (`dinloc localize`'s records);
OUT/<step>-<static|dynamic>.txt, OUT/table.md, OUT/metrics.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import load
from dinloc_jax.evaluation.evaluate import hits_at, miss_analysis, pose_errors, read_results, threshold_key
from dinloc_jax.evaluation.hloc_recipe import run_hloc_recipe
from dinloc_jax.evaluation.statistics import bootstrap_ci, paired_comparison
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.config import LocalizeConfig
from dinloc_jax.localization.pipeline import localize
from dinloc_jax.localization.records import read_records

BASE = {"retrieval": "global", "refit": False}   # the defaults before session 6 (by the global descriptor, no refit)
STEPS = {
    "base": {},
    "head": {"retrieval": "learned", "retrieval_vlad_weight": 0.0},
    "learned": {"retrieval": "learned"},
    "pool": {"pool": True},
    "correct3": {"correct": 3},
    "learned+correct3": {"retrieval": "learned", "correct": 3},
    "learned+pool": {"retrieval": "learned", "pool": True},
    "learned+covisible1": {"retrieval": "learned", "covisible": 1},
    "learned+covisible10": {"retrieval": "learned", "covisible": 10},
    "learned+refit": {"retrieval": "learned", "refit": True},
    "learned+refit1": {"retrieval": "learned", "refit": True, "refit_rounds": 1},
    "learned+refit6": {"retrieval": "learned", "refit": True, "refit_rounds": 6},
    "k25": {"retrieval_k": 25, "candidates": 25},
    "oracle": {"retrieval": "oracle"},
    "hloc": None,
}
SPLITS = {"query_static": "inloc", "query_dynamic": "d-inloc"}
FINE, COARSE = (0.05, 2.0), (0.25, 10.0)


def run_step(step: str, map_root: Path, dataset: Path, split: str, out: Path, limit: int | None) -> Path:
    """Results file of `step` on `split` (computed once; `localize` resumes an interrupted run)."""
    res = out / f"{step}-{split.removeprefix('query_')}.txt"
    if STEPS[step] is None:
        if not res.exists():
            run_hloc_recipe(map_root, dataset, split, res)
    else:
        settings = {**BASE, **STEPS[step]}
        localize(map_root, dataset, split, res, LocalizeConfig(variant=SPLITS[split], **settings), limit=limit)
    return res


def step_metrics(res: Path, ds, split: str, names: list[str]) -> dict:
    """hits at FINE and COARSE (Q,), the miss analysis at COARSE, the median seconds a query."""
    sp, db = ds[split], ds["db"]
    poses = read_results(res)
    pos, rot = pose_errors(poses, names, sp.R[:len(names)], sp.t[:len(names)])
    records = read_records(Path(str(res) + ".jsonl"))
    db_poses = {n: (db.R[i], db.t[i]) for i, n in enumerate(db.names)}
    analysis = miss_analysis(records, names, pos, rot, sp.R[:len(names)], sp.t[:len(names)], db_poses)
    seconds = [sum(records[n].timings.values()) for n in names if n in records]
    return {"fine": hits_at(pos, rot, *FINE), "coarse": hits_at(pos, rot, *COARSE),
            "analysis": analysis[threshold_key(*COARSE)], "seconds": float(np.median(seconds)) if seconds else None}


def _rate(h: np.ndarray) -> str:
    lo, hi = bootstrap_ci(h)
    return f"{100 * h.mean():.1f} [{lo:.1f}, {hi:.1f}]"


def _diff(a: np.ndarray, b: np.ndarray) -> str:
    c = paired_comparison(a, b)
    sig = "significant" if c.ci95[0] > 0 or c.ci95[1] < 0 else "within noise"
    return f"{c.difference:+.1f} [{c.ci95[0]:+.1f}, {c.ci95[1]:+.1f}] ({c.won}/{c.lost}, {sig})"


def format_table(metrics: dict[str, dict[str, dict]], against: str = "base") -> str:
    lines = [f"| split | step | (0.25 m, 10 deg) | vs {against} (won/lost) | (5 cm, 2 deg) | vs {against} (won/lost) | "
             "ceiling "
             "(0.25 m, 10 deg) | lost: failed / retrieval / pose / selection | s / query |",
             "|---|---|---|---|---|---|---|---|---|"]
    for split, per in metrics.items():
        base = per.get(against)
        for step, m in per.items():
            a = m["analysis"]
            vs_c = _diff(base["coarse"], m["coarse"]) if base is not None and step != against else ""
            vs_f = _diff(base["fine"], m["fine"]) if base is not None and step != against else ""
            lost = " / ".join(str(a["misses"][c]) for c in ("failed", "retrieval", "pose", "selection"))
            sec = f"{m['seconds']:.3f}" if m["seconds"] is not None else "-"
            lines.append(f"| {split} | {step} | {_rate(m['coarse'])} | {vs_c} | {_rate(m['fine'])} | {vs_f} | "
                         f"{a['ceiling']['recall']:.1f} | {lost} | {sec} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("dataset", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", nargs="+", default=list(STEPS), choices=list(STEPS))
    p.add_argument("--splits", nargs="+", default=list(SPLITS), choices=list(SPLITS))
    p.add_argument("--limit", type=int, help="the first N queries of each split (a quick check)")
    p.add_argument("--against", default="base", choices=list(STEPS), help="the row the differences are taken against")
    a = p.parse_args(argv)
    if a.against not in a.steps:
        a.steps = [a.against] + a.steps
    enable_compilation_cache()
    a.out.mkdir(parents=True, exist_ok=True)
    ds = load(a.dataset, check_files=False)
    metrics: dict[str, dict[str, dict]] = {}
    for split in a.splits:
        names = ds[split].names[:a.limit] if a.limit else ds[split].names
        for step in a.steps:
            if STEPS[step] is None and a.limit:
                continue                                     # the recipe runs whole splits only
            res = run_step(step, a.map, a.dataset, split, a.out, a.limit)
            metrics.setdefault(split, {})[step] = step_metrics(res, ds, split, names)
    text = format_table(metrics, a.against)
    (a.out / "table.md").write_text(f"`python experiments/candidate_steps.py {a.map} {a.dataset} --out {a.out} "
                                    f"--against {a.against}`\n\n"
                                    + text + "\n")
    (a.out / "metrics.json").write_text(json.dumps(
        {s: {k: {"coarse": float(100 * m["coarse"].mean()), "fine": float(100 * m["fine"].mean()),
                 "misses": m["analysis"]["misses"], "ceiling": m["analysis"]["ceiling"]["recall"],
                 "seconds": m["seconds"]} for k, m in per.items()} for s, per in metrics.items()}, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
