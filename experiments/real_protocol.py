"""Real data on frames not used to choose: every real-data setting is chosen on a tuning split and
reported on a test split that shares no frame with it (neither map nor query), plus cross splits
(the map from one part of the recording, the queries from another).

    python experiments/real_protocol.py [--out out/real_protocol] [--data fr1 7scenes] [--configs NAME ...]

Splits (the shared frames, `../shared/data`):
- fr1/desk (115 frames, every 5th of the recording): `tune` = the first 57 frames, `test` = the other
  58, each converted and mapped on its own with alternate 2 s blocks (map / queries); `cross` = map
  from the first 57 frames, queries all of the last 58 (a later pass over the desk).
- 7-Scenes redkitchen sample (50 frames, 150-199): `tune` = frames 150-174, `test` = 175-199, each
  in 12-frame blocks (12 map frames, then 12 queries 1-12 frames after them, and one more map frame);
  `cross` = map 150-174 / queries 175-199 and `cross-back` = map 175-199 / queries 150-174 (queries
  up to 25 frames from the map on one side, like the 60-frame blocks of a full sequence).
The rule: per data set, the configuration with the highest rate at (5 cm, 2 deg) on `tune` (ties:
the lower median position error) is the chosen one; `test` (and `cross`) are reported, never looked
at to choose. Each (split, configuration) run keeps its results (OUT/<data>/<split>/<config>/), so
a second call only adds what is missing. Writes OUT/table.md and OUT/metrics.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dinloc_jax.data.convert import convert_7scenes, convert_tum, sevenscenes_frames, tum_frames
from dinloc_jax.evaluation.realdata import REAL_THRESHOLDS, run_real
from dinloc_jax.jax_setup import enable_compilation_cache
from dinloc_jax.localization.mapping import MapConfig, MapError, build_map, load_map

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
FR1_HALF = 57

# name -> (convert overrides, LocalizeConfig settings, refine)
CONFIGS = {
    "fr1": {
        "inloc, tolerance 0 (paper)": ({}, {"selection_tolerance": 0.0}, False),
        "inloc, tolerance 0.002": ({}, {"selection_tolerance": 0.002}, False),
        "inloc, tolerance 0.005 (default)": ({}, {}, False),
        "inloc, tolerance 0.01": ({}, {"selection_tolerance": 0.01}, False),
        "inloc, tolerance 0.02": ({}, {"selection_tolerance": 0.02}, False),
        "inloc --refine": ({}, {}, True),
        "inloc --refine, dsift features": ({}, {"refine_features": "dsift"}, True),
    },
    "7scenes": {
        "inloc, depth as recorded, f 585 (before 0.6)": ({"registration": "none"}, {}, False),
        "inloc, depth re-projected by focal lengths (default)": ({"registration": "focal"}, {}, False),
        "inloc, depth registered (Kinect extrinsics)": ({"registration": "kinect"}, {}, False),
        "inloc --refine, depth as recorded": ({"registration": "none"}, {}, True),
        "inloc --refine, depth re-projected by focal lengths": ({"registration": "focal"}, {}, True),
        "inloc --refine, depth registered": ({"registration": "kinect"}, {}, True),
    },
}
SPLITS = {"fr1": ("tune", "test", "cross"), "7scenes": ("tune", "test", "cross", "cross-back")}
SEVEN_HALF, SEVEN_BLOCK = 25, 12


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
        if split in ("tune", "test"):
            rule = {"query_blocks": SEVEN_BLOCK, "start": 0 if split == "tune" else SEVEN_HALF,
                    "frames": SEVEN_HALF if split == "tune" else None}
        else:
            names = [f.name for f in sevenscenes_frames(src)]
            queries = names[SEVEN_HALF:] if split == "cross" else names[:SEVEN_HALF]
            rule = {"queries": _queries_file(out.parent / f"{out.name}.queries.txt", queries)}
        convert_7scenes(src, out, force=True, progress=False, **rule, **overrides)


def run_one(data: str, split: str, config: str, out: Path) -> dict:
    """The metrics row of one configuration on one split (computed once, then read back)."""
    overrides, settings, refine = CONFIGS[data][config]
    tag = "-".join(f"{k}={v}" for k, v in sorted(overrides.items())) or "default"
    data_dir, map_dir = out / data / f"{split}.{tag}" / "data", out / data / f"{split}.{tag}" / "map"
    res_dir = out / data / split / config.replace(" ", "_").replace(",", "").replace("/", "_")
    done = res_dir / "metrics.json"
    if done.exists():
        return json.loads(done.read_text())["rows"]
    convert_split(data, split, overrides, data_dir)
    try:
        m = load_map(map_dir)
        if Path(m.info["dataset"]).resolve() != data_dir.resolve():
            raise MapError("another dataset")
    except MapError:
        build_map(data_dir, map_dir, MapConfig(segmenter="none"), force=True, progress=False)
    return run_real(map_dir, data_dir, res_dir, ["inloc"], refine=refine, settings=settings, progress=False)["rows"]


def _cell(row: dict, d: float, a: float) -> str:
    r = row[f"{d:g}m_{a:g}deg"]
    return f"{r['recall']:.1f} [{r['ci95'][0]:.1f}, {r['ci95'][1]:.1f}]"


def table(data: str, results: dict) -> tuple[str, str]:
    """Markdown table of one data set's configurations by split, and the chosen configuration."""
    d, a = REAL_THRESHOLDS[0]
    key = f"{d:g}m_{a:g}deg"
    tune = {c: r["tune"] for c, r in results.items()}
    chosen = max(tune, key=lambda c: (tune[c][key]["recall"], -tune[c]["median_position_m"]))
    splits = SPLITS[data]
    head = " | ".join(f"{s} ({d:g} m, {a:g} deg)" for s in splits)
    lines = [f"| configuration | {head} | test (10 cm, 5 deg) | test median (cm, deg) | test s / query |",
             "|" + "---|" * (len(splits) + 4)]
    for c, r in results.items():
        t = r["test"]
        mark = " **(chosen on tune)**" if c == chosen else ""
        lines.append(f"| {c}{mark} | " + " | ".join(_cell(r[s], d, a) + f" ({r[s]['queries']})" for s in splits)
                     + f" | {_cell(t, 0.1, 5.0)} | {100 * t['median_position_m']:.2f}, {t['median_rotation_deg']:.2f}"
                     f" | {t.get('seconds_per_query', float('nan')):.2f} |")
    return "\n".join(lines), chosen


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/real_protocol"))
    ap.add_argument("--data", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--configs", nargs="+", default=None, help="configuration names (default: all of the data set)")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    enable_compilation_cache()
    report, metrics = [], {}
    for data in args.data:
        configs = [c for c in CONFIGS[data] if args.configs is None or c in args.configs]
        jobs = [(c, s) for c in configs for s in SPLITS[data]]
        results: dict = {c: {} for c in configs}
        for c, s in tqdm(jobs, desc=f"{data} splits x configurations", unit="run"):
            rows = run_one(data, s, c, args.out)
            results[c][s] = next(v for k, v in rows.items() if not k.startswith("PoseLib"))
        text, chosen = table(data, results)
        report.append(f"## {data}\n\n{text}\n\nChosen on `tune`: {chosen}.\n")
        metrics[data] = {"results": results, "chosen": chosen}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text("\n".join(report))
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    print("\n".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
