"""Real data on frames not used to choose: every real-data setting is chosen on a tuning split and
reported on a test split whose queries were never looked at to choose.

    python experiments/real_protocol.py [--out out/real_protocol] [--data fr1 7scenes]
        [--localize NAME ...] [--converters NAME ...] [--splits tune test ...]

Splits (the shared frames, `../shared/data`):
- fr1/desk (115 frames, every 5th of the recording): `tune` = the first 57 frames, `test` = the other
  58, each converted and mapped on its own with alternate 2 s blocks (map / queries): no frame in
  common; `cross` = map from the first 57 frames, queries all of the last 58 (a later pass over the
  desk, a check beside the test split).
- 7-Scenes redkitchen sample (50 frames, 150-199): `tune` = map 150-174, queries 175-199; `test` =
  map 175-199, queries 150-174 (the halves swap roles: the test queries' poses were never used to
  choose; 50 frames are too few for halves with blocks of their own, and queries next to their map
  frames are all within (5 cm, 2 deg), which cannot separate settings).
The rule, in two steps: (1) the 7-Scenes converter setting with the highest rate at (5 cm, 2 deg) on
`tune` with the default localization; (2) the localization configuration with the most hits at
(5 cm, 2 deg) on both `tune` splits together (fr1/desk with its converter, 7-Scenes with the one of
step 1). Ties go to the lower median position error on `tune`. `test` and `cross` are reported, never
used to choose. Each (split, setting) run keeps its results under OUT/<data>/<split>/, so a second
call only adds what is missing (a run whose recorded LocalizeConfig differs from today's is made again).
Writes OUT/table.md and OUT/metrics.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dinloc_jax.data.convert import convert_tum, tum_frames
from dinloc_jax.data.sevenscenes import convert_7scenes, sevenscenes_frames
from dinloc_jax.evaluation.realdata import REAL_THRESHOLDS, real_config, run_real
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.mapping import MapConfig, MapError, build_map, load_map

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
FR1_HALF = 57

# localize configurations: name -> (LocalizeConfig settings, refine); the same on every data set
LOCALIZE = {
    "inloc (default: tolerance 0.005)": ({}, False),
    "inloc, tolerance 0 (paper)": ({"selection_tolerance": 0.0}, False),
    "inloc, tolerance 0.002": ({"selection_tolerance": 0.002}, False),
    "inloc, tolerance 0.01": ({"selection_tolerance": 0.01}, False),
    "inloc, tolerance 0.02": ({"selection_tolerance": 0.02}, False),
    "inloc --refine": ({}, True),
    "inloc --refine, dsift features": ({"refine_features": "dsift"}, True),
    "inloc --refine, dsift features, tolerance 0.01": ({"refine_features": "dsift", "selection_tolerance": 0.01},
                                                       True),
    "inloc --correct 3": ({"correct": 3}, False),
    "inloc --correct 3 --refine, dsift features, tolerance 0.01": ({"correct": 3, "refine_features": "dsift",
                                                                    "selection_tolerance": 0.01}, True),
    "inloc, the shipped ranker (as inloc++)": ({"ranker": "shipped"}, False),
    "inloc, global retrieval (the default before session 6)": ({"retrieval": "global"}, False),
    "inloc, no colour layout in retrieval (the default before session 14)": ({"retrieval_colour_weight": 0.0}, False),
    "inloc --refine, dsift features, tolerance 0.01, global retrieval (--preset real)": (
        {"refine_features": "dsift", "selection_tolerance": 0.01, "retrieval": "global", "refit": False}, True),
    "inloc --correct 3, global retrieval": ({"correct": 3, "retrieval": "global"}, False),
    "inloc, the shipped ranker (as inloc++), global retrieval": ({"ranker": "shipped", "retrieval": "global"}, False),
    "inloc --refine, dsift features, tolerance 0.01, global retrieval, --roll-search 20 --roll-steps 2": (
        {"refine_features": "dsift", "selection_tolerance": 0.01, "retrieval": "global", "roll_search": 20.0,
         "roll_steps": 2, "refit": False}, True),
    "inloc --fuse": ({"fuse": True}, False),
    "inloc --fuse --refine": ({"fuse": True}, True),
    "inloc --no-refit (the default before session 21)": ({"refit": False}, False),
    "inloc --refine, dsift features, tolerance 0.01, global retrieval, --refit (--preset real + the refit)": (
        {"refine_features": "dsift", "selection_tolerance": 0.01, "retrieval": "global"}, True),
}
# converter settings: name -> `dinloc convert` overrides; the first is the default, the "before" the last release's
CONVERTERS = {
    "fr1": {"TUM converter (default)": {}},
    "7scenes": {
        "depth re-projected by the focal lengths 585 -> 525 (default)": {"registration": "focal"},
        "depth registered with the Kinect extrinsics": {"registration": "kinect"},
        "depth re-projected, colour focal auto": {"registration": "focal", "colour_focal": "auto"},
        "depth re-projected, colour focal 500": {"registration": "focal", "colour_focal": 500.0},
        "depth re-projected, colour focal 475": {"registration": "focal", "colour_focal": 475.0},
        "depth and poses moved to the colour camera (Kinect extrinsics)": {"registration": "kinect-poses"},
        "depth and poses moved to the colour camera, colour focal auto": {"registration": "kinect-poses",
                                                                          "colour_focal": "auto"},
        "depth as recorded, f 585 (before 0.6)": {"registration": "none"},
    },
}
BEFORE = {"fr1": ("TUM converter (default)", "inloc --no-refit (the default before session 21)"),
          "7scenes": ("depth as recorded, f 585 (before 0.6)", "inloc --no-refit (the default before session 21)")}
SPLITS = {"fr1": ("tune", "test", "cross"), "7scenes": ("tune", "test")}

SEVEN_HALF = 25


def _queries_file(path: Path, names: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(n + "\n" for n in names))
    return path


def convert_split(data: str, split: str, overrides: dict, out: Path) -> None:
    """Writes the dataset of one split of `data` ("fr1" | "7scenes") into `out` (kept if complete)."""
    if (out / "summary.json").exists():
        return
    if data == "fr1":
        src = SHARED / "tum_fr1_desk"
        if split == "cross":
            names = [f.name for f in tum_frames(src)][FR1_HALF:]
            rule = {"queries": _queries_file(out.parent / f"{out.name}.queries.txt", names)}
        else:
            rule = {"query_blocks": 2.0, "start": 0 if split == "tune" else FR1_HALF,
                    "frames": FR1_HALF if split == "tune" else None}
        convert_tum(src, out, force=True, progress=False, **rule, **overrides)
    else:
        src = SHARED / "sevenscenes_redkitchen_sample"
        names = [f.name for f in sevenscenes_frames(src)]
        queries = names[SEVEN_HALF:] if split == "tune" else names[:SEVEN_HALF]
        convert_7scenes(src, out, queries=_queries_file(out.parent / f"{out.name}.queries.txt", queries), force=True,
                        progress=False, **overrides)


def _dirs(data: str, split: str, converter: str, localize: str, out: Path) -> tuple[Path, Path]:
    """(dataset folder, results folder) of one run; runs with the same settings share them."""
    overrides = CONVERTERS[data][converter]
    settings, refine = LOCALIZE[localize]
    tag = "-".join(f"{k}={Path(v).stem if k == 'poses' else v}" for k, v in sorted(overrides.items())) or "default"
    run = "-".join(f"{k}={v}" for k, v in sorted(settings.items())) or "defaults"
    return out / data / f"{split}.{tag}" / "data", out / data / split / f"{tag}.{run}{'.refine' if refine else ''}"


def run_one(data: str, split: str, converter: str, localize: str, out: Path) -> dict:
    """The metrics row of one (converter, localization) setting on one split (computed once, then read back)."""
    settings, refine = LOCALIZE[localize]
    data_dir, res_dir = _dirs(data, split, converter, localize, out)
    done = res_dir / "metrics.json"
    if done.exists() and stale_run(done, settings, refine):
        print(f"{res_dir}: made with other settings than today's (a changed default); localizing again")
        done.unlink()
    if not done.exists():
        convert_split(data, split, CONVERTERS[data][converter], data_dir)
        map_dir = data_dir.parent / "map"
        try:
            m = load_map(map_dir)
            if Path(m.info["dataset"]).resolve() != data_dir.resolve():
                raise MapError("another dataset")
        except MapError:
            build_map(data_dir, map_dir, MapConfig(segmenter="none"), force=True, progress=False)
        run_real(map_dir, data_dir, res_dir, ["inloc"], refine=refine, settings=settings, progress=False)
    rows = json.loads(done.read_text())["rows"]
    return next(v for k, v in rows.items() if not k.startswith("PoseLib"))


def stale_run(metrics: Path, settings: dict, refine: bool) -> bool:
    """Whether a cached run's metrics.json was made with another LocalizeConfig than `settings` and
    `refine` give today (a library default changed since, or a cache from before the configs were
    recorded): its folder is keyed by `settings` alone."""
    want = asdict(real_config("inloc", refine=refine, settings=settings))
    got = json.loads(metrics.read_text()).get("configs", {}).get("inloc")
    return got != json.loads(json.dumps(want))


def _unrefitted(localize: str) -> str | None:
    """The localization configuration that differs from `localize` only by `refit` off (`--no-refit`)."""
    settings, refine = LOCALIZE[localize]
    if settings.get("refit", True) is False:
        return None
    plain = {**settings, "refit": False}
    return next((c for c, (s, r) in LOCALIZE.items() if r == refine and s == plain), None)


def _unrefined(localize: str) -> str | None:
    """The localization configuration that differs from `localize` only by not refining."""
    settings, refine = LOCALIZE[localize]
    plain = {k: v for k, v in settings.items() if not k.startswith("refine")}
    return next((c for c, (s, r) in LOCALIZE.items() if refine and not r and s == plain), None)


@functools.lru_cache(maxsize=None)
def _dataset(data_dir: Path):
    """A converted split's dataset (db and query), read once per run of this script."""
    from dinloc_jax.data.dataset import load

    return load(data_dir, splits=("db", "query"), check_files=False)


def hits(data: str, split: str, converter: str, localize: str, out: Path, threshold: tuple[float, float]):
    """(Q,) bool: the queries of one run within `threshold` (metres, degrees)."""
    from dinloc_jax.evaluation.evaluate import hits_at, pose_errors, read_results

    data_dir, res_dir = _dirs(data, split, converter, localize, out)
    q = _dataset(data_dir)["query"]
    return hits_at(*pose_errors(read_results(res_dir / "inloc.txt"), q.names, q.R, q.t), *threshold)


def misses(data: str, split: str, converter: str, localize: str, out: Path) -> list[dict]:
    """The per-miss rows (`real_misses.classify_misses`) of one run; the `refinement` cause against
    the same configuration without refinement when it was run."""
    from dinloc_jax.evaluation.evaluate import read_results
    from dinloc_jax.evaluation.real_misses import classify_misses
    from dinloc_jax.evaluation.realdata import angular_speed
    from dinloc_jax.localization.records import read_records

    data_dir, res_dir = _dirs(data, split, converter, localize, out)
    ds = _dataset(data_dir)
    plain = _unrefined(localize)
    base = _dirs(data, split, converter, plain, out)[1] / "inloc.txt" if plain else None
    return classify_misses(read_records(res_dir / "inloc.txt.jsonl"), ds["query"].names, ds["query"].R,
                           ds["query"].t, threshold=REAL_THRESHOLDS[0], angular_speed=angular_speed(ds, "query"),
                           unrefined=read_results(base) if base is not None and base.exists() else None)


def _cell(row: dict, d: float, a: float) -> str:
    r = row[f"{d:g}m_{a:g}deg"]
    return f"{r['recall']:.1f} [{r['ci95'][0]:.1f}, {r['ci95'][1]:.1f}]"


def _rank(rows: list[dict]) -> tuple[float, float]:
    """Sort key of the rule: (hits at the first threshold, -median position error), pooled over rows."""
    d, a = REAL_THRESHOLDS[0]
    k = f"{d:g}m_{a:g}deg"
    return (sum(r[k]["recall"] * r["queries"] / 100 for r in rows),
            -float(np.median([r["median_position_m"] for r in rows])))


def format_rows(results: dict[str, dict[str, dict]], splits: list[str], chosen: str | None) -> str:
    """Markdown: one line a setting, per split the rate at (5 cm, 2 deg) [95 % CI] (queries), then
    the last split's (10 cm, 5 deg), medians and seconds a query."""
    d, a = REAL_THRESHOLDS[0]
    last = splits[-1]
    head = " | ".join(f"{s} ({d:g} m, {a:g} deg)" for s in splits)
    lines = [f"| setting | {head} | {last} (10 cm, 5 deg) | {last} median (cm, deg) | {last} s / query |",
             "|" + "---|" * (len(splits) + 4)]
    for c, r in results.items():
        t = r[last]
        mark = " **(chosen on tune)**" if c == chosen else ""
        lines.append(f"| {c}{mark} | " + " | ".join(_cell(r[s], d, a) + f" ({r[s]['queries']})" for s in splits)
                     + f" | {_cell(t, 0.1, 5.0)} | {100 * t['median_position_m']:.2f}, {t['median_rotation_deg']:.2f}"
                     f" | {t.get('seconds_per_query', float('nan')):.2f} |")
    return "\n".join(lines)


def miss_report(data: str, splits: list[str], chosen: tuple[str, str], out: Path) -> str:
    """Misses by cause before (BEFORE) and after (the chosen setting) on each reported split, and
    the chosen one's misses one by one."""
    from dinloc_jax.evaluation.real_misses import cause_counts, format_misses

    d, a = REAL_THRESHOLDS[0]
    names = list(cause_counts([]))
    lines = [f"Misses at ({d:g} m, {a:g} deg) by cause:", "", "| split | setting | " + " | ".join(names) + " |",
             "|" + "---|" * (2 + len(names))]
    detail = []
    for s in splits:
        for setting, label in ((BEFORE[data], "before"), (chosen, "chosen")):
            rows = misses(data, s, *setting, out)
            lines.append(f"| {s} | {label}: {' + '.join(setting)} | "
                         + " | ".join(str(v) for v in cause_counts(rows).values()) + " |")
            if label == "chosen" and rows:
                detail.append(f"\n{s}, {' + '.join(setting)}:\n\n" + format_misses(rows))
    return "\n".join(lines) + "\n" + "\n".join(detail) + "\n"


def paired_report(data: str, splits: list[str], chosen: tuple[str, str], localize: list[str], out: Path) -> str:
    """Paired differences (percentage points, 95 % paired-bootstrap interval) per split and
    threshold: the chosen setting against BEFORE, every refining configuration against the same
    without refinement and every re-fitting one against the same with `--no-refit` (all with the
    chosen converter)."""
    from dinloc_jax.evaluation.statistics import paired_comparison

    conv = chosen[0]
    pairs = [(BEFORE[data], chosen)] if chosen != BEFORE[data] else []
    pairs += [((conv, p), (conv, c)) for c in localize if (p := _unrefined(c)) in localize]
    pairs += [((conv, p), (conv, c)) for c in localize if (p := _unrefitted(c)) in localize]
    head = " | ".join(f"{s} ({d:g} m, {a:g} deg)" for s in splits for d, a in REAL_THRESHOLDS[:2])
    lines = [f"| B against A | {head} |", "|" + "---|" * (1 + 2 * len(splits))]
    for sa, sb in pairs:
        cells = [paired_comparison(hits(data, s, *sa, out, t), hits(data, s, *sb, out, t)).describe()
                 for s in splits for t in REAL_THRESHOLDS[:2]]
        lines.append(f"| {' + '.join(sb)} against {' + '.join(sa)} | " + " | ".join(cells) + " |")
    return "Paired (B - A, the same queries):\n\n" + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/real_protocol"))
    ap.add_argument("--data", nargs="+", default=list(CONVERTERS), choices=list(CONVERTERS))
    ap.add_argument("--localize", nargs="+", default=list(LOCALIZE), choices=list(LOCALIZE))
    ap.add_argument("--converters", nargs="+", default=None, help="7-Scenes converter settings (default: all)")
    ap.add_argument("--splits", nargs="+", default=None, help="these splits only (default: all; the rule needs tune)")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    enable_compilation_cache()
    splits = {d: [s for s in SPLITS[d] if args.splits is None or s in args.splits] for d in args.data}
    default_loc = next(iter(LOCALIZE))
    report, metrics, converter = [], {}, {}
    for data in args.data:                                   # step 1: the converter setting
        convs = [c for c in CONVERTERS[data] if args.converters is None or c in args.converters
                 or c == next(iter(CONVERTERS[data]))]
        res = {c: {s: run_one(data, s, c, default_loc, args.out) for s in splits[data]}
               for c in tqdm(convs, desc=f"{data}: converter settings", unit="setting")}
        converter[data] = max(convs, key=lambda c: _rank([res[c]["tune"]])) if "tune" in splits[data] else convs[0]
        if len(convs) > 1:
            report.append(f"## {data}: converter settings (with `{default_loc}`)\n\n"
                          + format_rows(res, splits[data], converter[data]) + "\n")
        metrics[data] = {"converters": res, "converter": converter[data]}
    loc_res = {}
    for data in args.data:                                   # step 2: the localization configuration
        loc_res[data] = {c: {s: run_one(data, s, converter[data], c, args.out) for s in splits[data]}
                         for c in tqdm(args.localize, desc=f"{data}: localization settings", unit="setting")}
    pooled = [d for d in args.data if "tune" in splits[d]]
    chosen = max(args.localize, key=lambda c: _rank([loc_res[d][c]["tune"] for d in pooled])) if pooled else None
    for data in args.data:
        report.append(f"## {data}: localization settings (converter: {converter[data]})\n\n"
                      + format_rows(loc_res[data], splits[data], chosen) + "\n")
        metrics[data].update({"localize": loc_res[data], "chosen": chosen})
        reported = [s for s in splits[data] if s != "tune"]
        if chosen is not None and reported:
            setting = (converter[data], chosen)
            for s in splits[data]:                           # the "before" rows need its runs (cached)
                run_one(data, s, *BEFORE[data], args.out)
            report.append(miss_report(data, reported, setting, args.out))
            report.append(paired_report(data, splits[data], setting, args.localize, args.out))
    report.insert(0, f"Chosen on the tuning splits: {chosen}; 7-Scenes converter: {converter.get('7scenes')}.\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text("\n".join(report))
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    print("\n".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
