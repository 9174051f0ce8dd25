"""Queries held tilted: the fr1/desk tune / test splits of `real_protocol.py` with every query photo
turned about its optical axis by a set of angles (the exact homography K Rz K^-1 at the same
intrinsics, the ground truth turned with it; the corners the photo does not reach are black), each
localized with and without `--roll-search` (`localization.roll_search`).

    python experiments/rolled_queries.py [--out out/rolled] [--turns 0 15 30 45]
        [--searches off 30x1 20x2 45x1] [--preset-real] [--no-refit]
    python experiments/rolled_queries.py --data DIR --map MAP [--split query] [--limit N] ...

With `--data` / `--map` (any converted dataset and its map, e.g. your own recording) the one split
is reported, no rule applied.

The rule: the search setting with the most hits at (10 cm, 5 deg) on the `tune` split, all turns
pooled (ties: the cheaper, fewer attempts); `test` is reported, never used to choose. Each (split,
setting, turn) keeps its errors in OUT/<split>/<setting>/turn<T>.json, so a second call only adds
what is missing. Writes OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_protocol as rp  # noqa: E402

from dinloc_jax.data.dataset import load  # noqa: E402
from dinloc_jax.evaluation.evaluate import pose_errors  # noqa: E402
from dinloc_jax.evaluation.statistics import bootstrap_ci  # noqa: E402
from dinloc_jax.localization.config import PRESETS, LocalizeConfig  # noqa: E402
from dinloc_jax.localization.localizer import Localizer  # noqa: E402
from dinloc_jax.localization.mapping import MapConfig, MapError, build_map, load_map  # noqa: E402
from dinloc_jax.localization.roll_search import roll_image, roll_rotation  # noqa: E402

THRESHOLDS = ((0.05, 2.0), (0.1, 5.0), (0.25, 10.0))


def _search(name: str) -> dict:
    """'off' | 'AxS' -> LocalizeConfig fields."""
    if name == "off":
        return {}
    a, s = name.split("x")
    return {"roll_search": float(a), "roll_steps": int(s)}


def split_paths(split: str, out: Path, given: tuple[Path, Path] | None = None) -> tuple[Path, Path]:
    """(dataset, map) of a real_protocol fr1 split, converted and mapped once (`given`: those)."""
    if given is not None:
        return given
    data = out / "fr1" / split / "data"
    rp.convert_split("fr1", split, {}, data)
    map_dir = data.parent / "map"
    try:
        load_map(map_dir)
    except MapError:
        build_map(data, map_dir, MapConfig(segmenter="none"), force=True, progress=False)
    return data, map_dir


def run(split: str, setting: str, turn: float, preset: bool, out: Path, given: tuple[Path, Path] | None = None,
        limit: int | None = None, refit: bool = False) -> np.ndarray:
    """(Q, 2) position (m) and rotation (deg) errors of one (split, search setting, turn); inf: failed.
    `given`: (dataset, map) instead of real_protocol's fr1 split; `limit`: the first queries only;
    `refit`: re-fit the selected pose (rows without the preset; the preset's own setting is off)."""
    refit = refit and not preset
    tag = ("preset-real-" if preset else "") + setting + ("-refit" if refit else "")   # no suffix: runs before it
    path = out / split / tag / (f"turn{turn:g}" + (f"-first{limit}" if limit else "") + ".json")
    if path.exists():
        return np.array(json.loads(path.read_text()), float)
    data, map_dir = split_paths(split, out, given)
    query = split if given is not None else "query"
    ds = load(data, splits=("db", query))
    fields = {"variant": "inloc", "retrieval": "global", "refit": refit, **(PRESETS["real"] if preset else {}),
              **_search(setting)}
    loc = Localizer(load_map(map_dir), LocalizeConfig(**fields))
    q, Rz = ds[query], roll_rotation(turn)
    names, found = q.names[:limit], {}
    for name in names:
        res = loc.localize(roll_image(ds.read_rgb(query, name), loc.K, turn))
        if res.pose is not None:
            found[name] = (np.asarray(res.pose.R, np.float64), np.asarray(res.pose.t, np.float64))
    pos, rot = pose_errors(found, names, Rz @ q.R[:len(names)], q.t[:len(names)] @ Rz.T)   # the turned truth
    errors = np.stack([pos, rot], 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(errors.tolist()))
    tmp.replace(path)
    return errors


def _rate(e: np.ndarray, d: float, a: float) -> str:
    hits = (e[:, 0] < d) & (e[:, 1] < a)
    lo, hi = bootstrap_ci(hits)
    return f"{100 * hits.mean():.1f} [{lo:.1f}, {hi:.1f}]"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/rolled"))
    ap.add_argument("--turns", nargs="+", type=float, default=[0.0, 15.0, 30.0, 45.0])
    ap.add_argument("--searches", nargs="+", default=["off", "30x1", "20x2", "45x1"])
    ap.add_argument("--preset-real", action="store_true", help="also the chosen search with --preset real on test")
    ap.add_argument("--data", type=Path, help="a converted dataset instead of real_protocol's fr1 splits")
    ap.add_argument("--map", type=Path, help="with --data: its map")
    ap.add_argument("--split", default="query", help="with --data: the query split")
    ap.add_argument("--limit", type=int, default=None, help="the first N queries of each split")
    ap.add_argument("--refit", action=argparse.BooleanOptionalAction, default=LocalizeConfig().refit,
                    help="re-fit the selected pose, rows without the preset (the default since session 21; "
                         "real-data.md's table was made before it: --no-refit)")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    if (args.data is None) != (args.map is None):
        ap.error("--data and --map go together")
    given = (args.data, args.map) if args.data is not None else None
    source = {"data": str(args.data.resolve()), "map": str(args.map.resolve())} if given else {"data": "fr1 splits"}
    record = args.out / "source.json"
    if record.exists() and json.loads(record.read_text()) != source:
        ap.error(f"--out {args.out} holds the runs of {json.loads(record.read_text())}: choose another --out")
    args.out.mkdir(parents=True, exist_ok=True)
    record.write_text(json.dumps(source))
    splits = [args.split] if given else ["tune", "test"]
    runs = [(s, c, t) for s in splits for c in args.searches for t in args.turns]
    res = {r: run(*r, False, args.out, given, args.limit, args.refit)
           for r in tqdm(runs, desc="split x setting x turn", unit="run")}

    def hits(split, setting):
        e = np.concatenate([res[(split, setting, t)] for t in args.turns])
        return int(((e[:, 0] < 0.1) & (e[:, 1] < 5.0)).sum())

    cost = {c: 2 * _search(c)["roll_steps"] if _search(c) else 0 for c in args.searches}   # extra attempts
    chosen = None if given else max(args.searches, key=lambda c: (hits("tune", c), -cost[c]))
    head = (f"Chosen on tune (hits at (10 cm, 5 deg), turns {', '.join(f'{t:g}' for t in args.turns)} pooled): "
            f"**{chosen}**\n") if chosen else f"{args.data} `{args.split}` (no tuning split: reported only)\n"
    head += f"Selected pose re-fitted (rows without the preset): {'yes' if args.refit else 'no (--no-refit)'}\n"
    lines = [head, "| split | search | turn (deg) | (5 cm, 2 deg) | (10 cm, 5 deg) | (0.25 m, 10 deg) |",
             "|---|---|---|---|---|---|"]
    for (split, setting, turn), e in res.items():
        mark = " **(chosen)**" if setting == chosen else ""
        lines.append(f"| {split} | {setting}{mark} | {turn:g} | " + " | ".join(_rate(e, d, a) for d, a in THRESHOLDS)
                     + " |")
    if args.preset_real:
        for setting in dict.fromkeys(["off", chosen or "off"]):
            for turn in args.turns:
                e = run(splits[-1], setting, turn, True, args.out, given, args.limit)
                lines.append(f"| {splits[-1]} | `--preset real` + {setting} | {turn:g} | "
                             + " | ".join(_rate(e, d, a) for d, a in THRESHOLDS) + " |")
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
