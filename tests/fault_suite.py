"""The corruption suite: every file the library reads x every fault, run through the command line
in this process (`dinloc_jax.cli.main`), each outcome classified.

A case damages one file of a symlinked copy of `tiny` (its dataset, map, results, a checkpoint) or
of a converter source, runs the command that reads it and classifies what happened:
- `error`: exit status 2, one line on stderr naming the file, nothing of the run's output left;
- `query failure`: the run goes on, and that query's record is a failure naming the file;
- `rebuilt`: a cache, moved aside (or its entry dropped) and rebuilt, with the results unchanged;
- `n/a`: the fault cannot be expressed in that kind of file (NaN in a PNG);
- anything else (a traceback, exit 0 with a silent wrong answer, a leftover output) is a defect.

`python tests/fault_suite.py OUT_DIR` prints the table (docs/results/robustness.md) on a fresh `tiny`.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import sys
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FAULTS = ("missing", "empty", "truncated", "wrong type", "wrong shape", "NaN", "wrong dtype")
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TARGET_LABELS = (
    "dataset intrinsics.json", "dataset classes.json", "query poses.txt", "query occupancy.txt", "query rgb png",
    "query instance png", "query instance json", "db poses.txt", "db rgb png", "db depth png", "db instance png",
    "db instance json", "map.json", "map.npz", "mesh.npz", "local feature cache", "global descriptor cache",
    "results txt", "results jsonl", "results config json", "scorer checkpoint npz", "scorer checkpoint json",
    "TUM groundtruth.txt", "TUM associations.txt", "TUM rgb png", "TUM depth png", "7-Scenes pose.txt",
    "7-Scenes color png", "7-Scenes depth png")


@dataclass(frozen=True)
class Target:
    """One input file: `root` is the tree it lives in (dataset | map | results | checkpoint | tum |
    7scenes), `rel` its path there, `kind` how it is damaged, `command` the run that reads it and
    `expect` the outcome wanted (error | query failure | rebuilt); `warned` faults may instead let
    the run go on with a warning naming the file (a results file with fewer queries, a resume that
    starts over), `optional` ones (missing, empty) are files a dataset may leave out."""
    label: str
    root: str
    rel: str
    kind: str
    command: str
    expect: str = "error"
    warned: tuple[str, ...] = ()
    optional: bool = False


def targets(dataset: Path, map_dir: Path) -> list[Target]:
    """The inputs (labels as in `TARGET_LABELS`) of `tiny`'s dataset and map."""
    first_q = sorted((dataset / "query_static" / "rgb").iterdir())[0].stem
    first_db = sorted((dataset / "db" / "rgb").iterdir())[0].stem
    cache = next((map_dir / "cache").iterdir()).name
    return [
        Target("dataset intrinsics.json", "dataset", "intrinsics.json", "json", "localize"),
        Target("dataset classes.json", "dataset", "classes.json", "json", "localize"),
        Target("query poses.txt", "dataset", "query_static/poses.txt", "poses", "localize"),
        Target("query occupancy.txt", "dataset", "query_dynamic/occupancy.txt", "occupancy", "localize-dynamic",
               optional=True),
        Target("query rgb png", "dataset", f"query_static/rgb/{first_q}.png", "rgb", "localize", "query failure"),
        Target("query instance png", "dataset", f"query_static/instances/{first_q}.png", "ids", "localize",
               "query failure"),
        Target("query instance json", "dataset", f"query_static/instances/{first_q}.json", "json", "localize",
               "query failure"),
        Target("db poses.txt", "dataset", "db/poses.txt", "poses", "build-map"),
        Target("db rgb png", "dataset", f"db/rgb/{first_db}.png", "rgb", "build-map"),
        Target("db depth png", "dataset", f"db/depth/{first_db}.png", "depth", "build-map"),
        Target("db instance png", "dataset", f"db/instances/{first_db}.png", "ids", "build-map"),
        Target("db instance json", "dataset", f"db/instances/{first_db}.json", "json", "build-map"),
        Target("map.json", "map", "map.json", "json", "localize"),
        Target("map.npz", "map", "map.npz", "npz", "localize"),
        Target("mesh.npz", "map", "mesh.npz", "npz", "localize"),
        Target("local feature cache", "map", f"cache/{cache}/features-xfeat_mnn.h5", "h5", "localize", "rebuilt"),
        Target("global descriptor cache", "map", f"cache/{cache}/global-efficientnet_lite0.h5", "h5", "localize",
               "rebuilt"),
        Target("results txt", "results", "r.txt", "results", "evaluate", warned=("empty",)),
        Target("results jsonl", "results", "r.txt.jsonl", "jsonl", "report", warned=("missing", "empty", "truncated")),
        Target("results config json", "results", "r.txt.config.json", "json", "resume", warned=FAULTS),
        Target("scorer checkpoint npz", "checkpoint", "ckpt.npz", "npz", "localize-learned"),
        Target("scorer checkpoint json", "checkpoint", "ckpt.json", "json", "localize-learned"),
        Target("TUM groundtruth.txt", "tum", "groundtruth.txt", "poses", "convert-tum"),
        Target("TUM associations.txt", "tum", "associations.txt", "assoc", "convert-tum"),
        Target("TUM rgb png", "tum", "rgb/FIRST.png", "rgb", "convert-tum"),
        Target("TUM depth png", "tum", "depth/FIRST.png", "depth", "convert-tum"),
        Target("7-Scenes pose.txt", "7scenes", "frame-000150.pose.txt", "matrix", "convert-7scenes"),
        Target("7-Scenes color png", "7scenes", "frame-000150.color.png", "rgb", "convert-7scenes"),
        Target("7-Scenes depth png", "7scenes", "frame-000150.depth.png", "depth", "convert-7scenes"),
    ]


# ---------------------------------------------------------------- damage

def _nan_json(obj):
    if isinstance(obj, dict):
        return {k: _nan_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_json(v) for v in obj]
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return float("nan")
    return obj


def _str_json(obj):
    if isinstance(obj, dict):
        return {k: _str_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_str_json(v) for v in obj]
    return str(obj)


def _numbers_to(text: str, token: str, columns: slice | None = None) -> str:
    """Every numeric field after the first of each non-comment line replaced by `token`."""
    out = []
    for line in text.splitlines():
        parts = line.split()
        if not parts or line.startswith("#"):
            out.append(line)
            continue
        out.append(" ".join(parts[:1] + [token if _is_number(p) else p for p in parts[1:]]))
    return "\n".join(out) + "\n"


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def damage(path: Path, kind: str, fault: str) -> bool:
    """Damages `path` (a symlink or file: replaced, never written through); False when `fault`
    cannot be expressed in a file of this kind."""
    import cv2

    data = path.read_bytes()
    text = data.decode("utf-8", "replace")
    new: bytes | None = None
    if fault == "missing":
        path.unlink()
        return True
    if fault == "empty":
        new = b""
    elif fault == "truncated":
        cut = len(data) // 2
        new = data[: cut + 5 if data[cut - 1: cut] == b"\n" else cut]     # mid-line, mid-record
    elif fault == "wrong type":
        new = b"[1, 2, 3]\n" if kind == "json" else b"\x89\x00garbage, not this kind of file\n"
    elif kind in ("rgb", "depth", "ids"):
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if fault == "wrong shape":
            img = img[: img.shape[0] // 2, : img.shape[1] // 2]
        elif fault == "wrong dtype":
            img = (img.astype(np.uint16) * 257) if img.dtype == np.uint8 else (img // 256).astype(np.uint8)
        else:
            return False                                  # PNG holds no NaN
        new = cv2.imencode(".png", img)[1].tobytes()
    elif kind in ("json", "results", "jsonl", "config"):
        if kind in ("results", "jsonl") and fault == "wrong shape":
            rows = [" ".join(ln.split()[:4]) if kind == "results" else "[1, 2]" for ln in text.splitlines()]
            new = ("\n".join(rows) + "\n").encode()
        elif kind == "results":
            new = _numbers_to(text, {"NaN": "nan", "wrong dtype": "abc"}[fault]).encode()
        elif kind == "jsonl":
            recs = [json.loads(ln) for ln in text.splitlines()]
            fn = _nan_json if fault == "NaN" else _str_json
            new = ("\n".join(json.dumps(fn(r)) for r in recs) + "\n").encode()
        else:
            obj = json.loads(text)
            if fault == "wrong shape":
                changed = {"unexpected": obj} if isinstance(obj, dict) else [obj]
            else:
                changed = _nan_json(obj) if fault == "NaN" else _str_json(obj)
            if json.dumps(changed) == json.dumps(obj):     # nothing of that kind in it (no numbers)
                return False
            new = json.dumps(changed).encode()
    elif kind in ("poses", "occupancy", "assoc", "matrix"):
        if fault == "wrong shape":                         # one field fewer on every line
            new = "\n".join(" ".join(ln.split()[:-1]) if not ln.startswith("#") else ln
                            for ln in text.splitlines()).encode() + b"\n"
        elif kind == "matrix":                            # the last entry of the 4 x 4
            head, _, last = text.rstrip().rpartition(" ")
            new = (head + " " + ("nan" if fault == "NaN" else "abc") + "\n").encode()
        else:
            new = _numbers_to(text, "nan" if fault == "NaN" else "abc").encode()
    elif kind == "npz":
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        floats = [k for k, v in arrays.items() if v.dtype.kind == "f" and v.size]
        if fault == "wrong shape":
            k = max(arrays, key=lambda k: arrays[k].size)
            arrays[k] = arrays[k].reshape(-1)[: arrays[k].size // 2]
        elif fault == "NaN":
            if not floats:
                return False
            for k in floats:
                arrays[k] = np.full_like(arrays[k], np.nan)
        else:
            if not floats:
                return False
            for k in floats:
                arrays[k] = arrays[k].astype(np.float16)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        new = buf.getvalue()
    elif kind == "h5":
        import h5py

        path.unlink()
        path.write_bytes(data)
        with h5py.File(path, "a") as f:
            keys = []
            f.visit(lambda k: keys.append(k) if isinstance(f[k], h5py.Dataset) else None)
            for k in keys:
                d = f[k][()]
                if fault == "wrong shape":
                    del f[k]
                    f[k] = d.reshape(-1)[: max(d.size // 2, 1)]
                elif fault == "NaN" and d.dtype.kind == "f":
                    f[k][...] = np.nan
                elif fault == "wrong dtype":
                    del f[k]
                    f[k] = d.astype(np.int8)
        return True
    else:
        raise ValueError(f"no damage for kind {kind} / {fault}")
    if new == data:                                   # e.g. NaN in a file without numbers
        return False
    path.unlink()
    path.write_bytes(new)
    return True


# ---------------------------------------------------------------- runs

def link_tree(src: Path, dst: Path) -> None:
    """`dst` mirrors `src` with a symlink per file (so damaging a file replaces only its link)."""
    for dirpath, _, files in os.walk(src):
        d = dst / Path(dirpath).relative_to(src)
        d.mkdir(parents=True, exist_ok=True)
        for f in files:
            (d / f).symlink_to(Path(dirpath) / f)


def run_cli(*args: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `dinloc ARGS` in this process; a traceback becomes rc -1."""
    from dinloc_jax.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")                     # every warning, as a fresh process shows it
        try:
            rc = main(list(args))
        except SystemExit as e:
            rc = int(e.code or 0)
        except Exception:                                   # noqa: BLE001 - a traceback is the defect here
            traceback.print_exc(file=err)
            rc = -1
    shown = "".join(f"dinloc: warning: {w.message}\n" for w in caught)
    return rc, out.getvalue(), shown + err.getvalue()


@dataclass
class Fixture:
    """The undamaged inputs: `tiny` dataset, its map, a results file of it, a scorer checkpoint and
    two converter sources (symlinked frames of ../shared/data)."""
    dataset: Path
    map: Path
    results: Path           # folder with r.txt, r.txt.jsonl, r.txt.config.json
    checkpoint: Path        # folder with ckpt.npz, ckpt.json
    tum: Path
    sevenscenes: Path


def link_tum_source(tum: Path, frames: int) -> Path:
    """`tum`: a TUM source folder of the first `frames` frames of ../shared/data's fr1/desk
    (symlinked images, its own associations.txt), made once; left absent without ../shared."""
    if not tum.exists() and SHARED_DATA.is_dir():
        src = SHARED_DATA / "tum_fr1_desk"
        lines = [ln for ln in (src / "associations.txt").read_text().splitlines() if not ln.startswith("#")][:frames]
        for sub in ("rgb", "depth"):
            (tum / sub).mkdir(parents=True)
        for ln in lines:
            _, rgb, _, depth = ln.split()
            (tum / rgb).symlink_to(src / rgb)
            (tum / depth).symlink_to(src / depth)
        (tum / "associations.txt").write_text("\n".join(lines) + "\n")
        (tum / "groundtruth.txt").symlink_to(src / "groundtruth.txt")
    return tum


def make_fixture(dataset: Path, map_dir: Path, work: Path) -> Fixture:
    from dinloc_jax.scoring.learned import DEFAULT_CHECKPOINT

    res = work / "results"
    res.mkdir(parents=True, exist_ok=True)
    if not (res / "r.txt").exists():
        rc, _, err = run_cli("localize", str(map_dir), str(dataset), "--split", "query_static", "--out",
                             str(res / "r.txt"), "--limit", "2")
        assert rc == 0, err
    ck = work / "checkpoint"
    ck.mkdir(exist_ok=True)
    for suffix in (".npz", ".json"):
        shutil.copyfile(Path(DEFAULT_CHECKPOINT).with_suffix(suffix), ck / f"ckpt{suffix}")
    tum = link_tum_source(work / "tum_src", 8)
    seven = work / "7scenes_src"
    if not seven.exists() and SHARED_DATA.is_dir():
        seven.mkdir()
        src = SHARED_DATA / "sevenscenes_redkitchen_sample"
        for f in sorted(src.glob("frame-0001[5-5][0-7].*")):
            (seven / f.name).symlink_to(f)
    return Fixture(dataset, map_dir, res, ck, tum, seven)


def _first_tum_frame(tum: Path, sub: str) -> str:
    line = next(ln for ln in (tum / "associations.txt").read_text().splitlines() if not ln.startswith("#"))
    _, rgb, _, depth = line.split()
    return rgb if sub == "rgb" else depth


def run_case(fx: Fixture, target: Target, fault: str, work: Path) -> tuple[str, str]:
    """(outcome, detail) of one damaged input: outcome as in the module docstring, or `DEFECT`."""
    roots = {"dataset": fx.dataset, "map": fx.map, "results": fx.results, "checkpoint": fx.checkpoint,
             "tum": fx.tum, "7scenes": fx.sevenscenes}
    trees = {}
    # the map is always a linked copy (runs write caches into it); the dataset too, but for the map's
    # own files: the cache folder's name comes from the dataset's path
    linked = {target.root, "map"} | ({"dataset"} if target.root != "map" else set())
    for name in sorted(linked):
        trees[name] = work / name
        link_tree(roots[name], trees[name])
    rel = target.rel
    if target.root == "tum" and "FIRST" in rel:
        rel = _first_tum_frame(fx.tum, rel.split("/")[0])
    damaged = trees[target.root] / rel
    if not damage(damaged, target.kind, fault):
        return "n/a", ""
    data = trees.get("dataset", fx.dataset)
    map_dir = trees.get("map", fx.map)
    out = work / "out"
    split = "query_dynamic" if target.command == "localize-dynamic" else "query_static"
    if target.command in ("localize", "localize-dynamic"):
        args = ["localize", str(map_dir), str(data), "--split", split, "--out", str(out / "r.txt"), "--limit", "1"]
        if target.rel.startswith("query_static/instances"):
            args += ["--variant", "d-inloc"]
    elif target.command == "localize-learned":
        args = ["localize", str(map_dir), str(data), "--split", split, "--out", str(out / "r.txt"), "--limit", "1",
                "--variant", "d-inloc++", "--scorer-checkpoint", str(trees["checkpoint"] / "ckpt.npz")]
    elif target.command == "build-map":
        args = ["build-map", str(data), "--out", str(out / "map"), "--virtual-views", "off"]
    elif target.command == "evaluate":
        args = ["evaluate", str(trees["results"] / "r.txt"), "--gt", str(data), "--split", split, "--out", str(out)]
    elif target.command == "report":
        args = ["report", str(trees["results"] / "r.txt"), "--map", str(map_dir), "--dataset", str(data), "--split",
                split, "--out", str(out)]
    elif target.command == "resume":
        for f in ("r.txt", "r.txt.jsonl"):             # a resume writes the results: real files, not links
            p = trees["results"] / f
            p.unlink()
            shutil.copyfile(fx.results / f, p)
        args = ["localize", str(map_dir), str(data), "--split", split, "--out", str(trees["results"] / "r.txt"),
                "--limit", "2"]
    elif target.command == "convert-tum":
        args = ["convert", "tum", str(trees["tum"]), "--out", str(out / "conv"), "--split-every", "2"]
    else:
        args = ["convert", "7scenes", str(trees["7scenes"]), "--out", str(out / "conv"), "--split-every", "2"]
    rc, stdout, stderr = run_cli(*args)
    return classify(target, fault, damaged, rc, stdout, stderr, out)


def classify(target: Target, fault: str, damaged: Path, rc: int, stdout: str, stderr: str,
             out: Path) -> tuple[str, str]:
    # progress bars (tqdm's carriage-return lines) and warnings are not messages
    lines = [ln for ln in stderr.splitlines()
             if ln.strip() and "\r" not in ln and "%|" not in ln and not ln.startswith("dinloc: warning:")]
    named = damaged.name in stderr
    if rc == -1:
        return "DEFECT", "traceback: " + stderr.strip().splitlines()[-1][:200]
    if rc == 2:
        if not named:
            return "DEFECT", "error without the file's name: " + stderr.strip()[:200]
        if len(lines) != 1:
            return "DEFECT", f"{len(lines)} lines on stderr"
        left = [p for p in (out / "r.txt", out / "map" / "map.json", out / "conv", out / "conv.partial",
                            out / "index.html", out / "table.md") if p.exists()]
        if left:
            return "DEFECT", f"output left behind: {left[0]}"
        return "error", lines[0][:160]
    if rc == 0 and target.expect == "query failure":
        recs = [json.loads(ln) for ln in (out / "r.txt.jsonl").read_text().splitlines()]
        failed = [r for r in recs if r.get("failure")]
        if failed and damaged.name in json.dumps(failed[0]):
            return "query failure", str(failed[0].get("failure"))[:160]
        return "DEFECT", f"exit 0 without a failure naming {damaged.name}"
    if rc == 0 and target.expect == "rebuilt":
        return "rebuilt", (stderr.strip().splitlines() or [""])[-1][:160]
    if rc == 0 and fault in target.warned and named:
        return "warned", next(ln for ln in stderr.splitlines() if damaged.name in ln).strip()[:160]
    if rc == 0 and target.optional and fault in ("missing", "empty"):
        return "optional", ""
    return "DEFECT", f"exit {rc}: {stderr.strip()[-200:]}"


def suite(dataset: Path, map_dir: Path, work: Path, progress: bool = False) -> list[tuple[Target, str, str, str]]:
    """Every target x fault: rows (target, fault, outcome, detail, seconds)."""
    from tqdm import tqdm

    fx = make_fixture(dataset, map_dir, work / "fixture")
    cases = [(t, f) for t in targets(dataset, map_dir) for f in FAULTS]
    rows = []
    for i, (t, f) in enumerate(tqdm(cases, desc="faults", disable=not progress)):
        case_dir = work / f"case{i:03d}"
        start = time.perf_counter()
        outcome, detail = run_case(fx, t, f, case_dir)
        shutil.rmtree(case_dir, ignore_errors=True)
        rows.append((t, f, outcome, detail, time.perf_counter() - start))
    return rows


def table(rows) -> str:
    by_target: dict[str, dict[str, str]] = {}
    for t, f, outcome, *_ in rows:
        by_target.setdefault(t.label, {})[f] = outcome
    head = "| input | " + " | ".join(FAULTS) + " |\n|---|" + "---|" * len(FAULTS) + "\n"
    return head + "".join(f"| {label} | " + " | ".join(cells.get(f, "") for f in FAULTS) + " |\n"
                          for label, cells in by_target.items())


if __name__ == "__main__":
    from dinloc_jax.localization.mapping import build_map
    from render.generate import generate

    work = Path(sys.argv[1])
    data, map_dir = work / "tiny", work / "tiny_map"
    if not data.exists():
        generate("tiny", 0, data, progress=False)
    if not (map_dir / "map.json").exists():
        build_map(data, map_dir, progress=False)
    rows = suite(data, map_dir, work / "suite", progress=True)
    print(table(rows))
    for t, f, outcome, detail, seconds in rows:
        print(f"{outcome:14s} {t.label:28s} {f:12s} {seconds:5.1f} s  {detail}")
