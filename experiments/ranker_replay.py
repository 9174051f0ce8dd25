"""A selection ranker replayed on the recorded candidates of `dinloc localize` runs: the poses it would
have chosen, written as results files that `dinloc evaluate` pairs with anything (the default's
choice, the hloc recipe, another ranker) without localizing again.

    python experiments/ranker_replay.py RESULTS... --ranker CKPT|shipped --out OUT

For every RESULTS file (with its .jsonl records and .config.json) OUT/<name> holds, per query, the
candidate the ranker ranks first among those whose cues were recorded, and the run's own pose where
the ranker has nothing to choose between (failed queries, fewer than two candidates with cues);
the records and settings are copied beside it so that `dinloc evaluate` gives the loss table too.
Exact for runs without `--refine` (the ranker sees the cues before refinement), so it equals
`dinloc localize ... --ranker CKPT` on the same candidates (tests/test_experiments.py). Runs made
with `--refit` (the default) are refused: their recorded candidates are the poses before the refit;
replay runs made with `--no-refit`.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from dinloc_jax.evaluation.evaluate import EvaluateError, read_results
from dinloc_jax.geometry.pose import Pose, write_pose_file
from dinloc_jax.localization.records import RecordError, read_records
from dinloc_jax.scoring.ranker import RankerError, TrainedRanker


def replayed_poses(results: Path, ranker: TrainedRanker) -> tuple[dict[str, Pose], int]:
    """{query: pose} the ranker picks among `results`' recorded candidates (the run's pose where it
    cannot choose) and how many queries' choice changed."""
    chosen = {n: Pose(np.asarray(R), np.asarray(t)) for n, (R, t) in read_results(results).items()}
    records = read_records(results.with_name(results.name + ".jsonl"), strict=True)
    changed = 0
    for name, rec in records.items():
        cands = rec.candidates
        if not rec.localized or len(cands) < 2 or any(c.cues is None for c in cands):
            continue
        j = int(ranker.rank([c.cues for c in cands])[0])
        changed += j != rec.selected
        chosen[name] = Pose(np.asarray(cands[j].R, np.float64), np.asarray(cands[j].t, np.float64))
    return chosen, changed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", type=Path, help="`dinloc localize` results files (records beside them)")
    p.add_argument("--ranker", required=True, help="a `dinloc train-ranker` checkpoint, or `shipped`")
    p.add_argument("--out", type=Path, required=True, help="folder for the replayed results files")
    args = p.parse_args(argv)
    try:
        ranker = TrainedRanker.load(args.ranker)
    except RankerError as e:
        p.error(f"--ranker: {e}")
    args.out.mkdir(parents=True, exist_ok=True)
    names = [r.name for r in args.results]
    if len(set(names)) != len(names):
        p.error(f"results files share a name ({names}): they would overwrite each other in {args.out}")
    for res in args.results:
        for suffix in ("", ".jsonl", ".config.json"):
            if not res.with_name(res.name + suffix).is_file():
                p.error(f"{res}: no {res.name + suffix} (a `dinloc localize` results file with its records)")
        try:
            refit = json.loads(res.with_name(res.name + ".config.json").read_text())["config"].get("refit", False)
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            p.error(f"{res}.config.json: not the settings of a `dinloc localize` run ({e})")
        if refit:
            p.error(f"{res}: localized with --refit (the default); its recorded candidates are the poses before the "
                    "refit, so a replay would mix re-fitted and raw poses (replay a run made with --no-refit)")
        try:
            poses, changed = replayed_poses(res, ranker)
        except (EvaluateError, RecordError, RankerError) as e:
            p.error(str(e))
        out = args.out / res.name
        write_pose_file(out, poses)
        for suffix in (".jsonl", ".config.json"):
            shutil.copyfile(res.with_name(res.name + suffix), out.with_name(out.name + suffix))
        print(f"{out}: {len(poses)} queries, the ranker's choice differs from the run's on {changed}")
    (args.out / "replay.json").write_text(json.dumps({"ranker": str(args.ranker),
                                                      "results": [str(r.resolve()) for r in args.results]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
