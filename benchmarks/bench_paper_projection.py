"""The `paper` preset's cost, measured on part of its building, and projected to the whole of it.

    python benchmarks/bench_paper_projection.py --work out/paper [--sweeps 12] [--scaling-sweeps 2]
        [--queries 48]

Runs, each as its own process with its memory sampled (peak RSS of the driver and of every Ray
worker, read from /proc), and resuming finished runs (one json each under WORK/runs/):
  1. `generate --preset paper --sweeps S` (one worker), `build-map`, `localize` of `query_dynamic`
     (d-inloc, the first `--queries`): the per-image and per-query costs at 1344 x 756;
  2. the same on a smaller part (`--scaling-sweeps`) with 1 and 2 workers: the 2-worker scaling and
     the per-worker memory at this resolution.
Then prints the projection for the whole building (3636 database cutouts + 2 x 180 queries) on
1, 2, 8 and 32 workers and writes it to WORK/projection.json. The model, per stage:
T(n) = fixed + serial + parallel / n (Ray's start-up, seconds, left out), where `serial` is the
driver's own per-item work (writing files, verification, tracks, the mesh) and `parallel` the work
items Ray hands out; each worker is assumed to have this machine's 2 cores to itself.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

PAPER_DB, PAPER_QUERIES = 3636, 180          # the paper preset: 101 map sweeps x 36, 15 query sweeps x 12
WORKERS = (1, 2, 8, 32)


def _tree(root: int) -> list[int]:
    """`root` and all its descendants (from /proc's parent links)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def _status(pid: int) -> tuple[str, int, int]:
    """(process name as its cmdline shows it, VmHWM kB, VmRSS kB)."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                      if ":" in line)
        return cmd, int(fields.get("VmHWM", "0 kB").split()[0]), int(fields.get("VmRSS", "0 kB").split()[0])
    except (OSError, ValueError):
        return "", 0, 0


def run_sampled(cmd: list[str]) -> dict:
    """Runs `cmd`; wall seconds and peak memory (GB): the driver, the largest Ray worker, all
    processes of the tree together."""
    proc = subprocess.Popen(cmd)
    peaks: dict[int, tuple[str, int]] = {}
    total = [0]

    def sample():
        while proc.poll() is None:
            rss_sum = 0
            for pid in _tree(proc.pid):
                name, hwm, rss = _status(pid)
                rss_sum += rss
                if hwm and hwm >= peaks.get(pid, ("", 0))[1]:
                    peaks[pid] = (name, hwm)
            total[0] = max(total[0], rss_sum)
            time.sleep(0.25)

    t0 = time.perf_counter()
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    rc = proc.wait()
    wall = time.perf_counter() - t0
    th.join()
    if rc:
        raise SystemExit(f"{' '.join(cmd)} failed with exit status {rc}")
    gb = 1 / 1024 ** 2
    workers = [h for pid, (name, h) in peaks.items() if pid != proc.pid and name.startswith("ray::")]
    return {"wall_s": wall, "driver_peak_gb": peaks.get(proc.pid, ("", 0))[1] * gb,
            "worker_peak_gb": max(workers, default=0) * gb, "tree_peak_gb": total[0] * gb}


def _stage(work: Path, key: str, cmd: list[str], collect) -> dict:
    """One measured run, resumed from WORK/runs/KEY.json when it finished before."""
    f = work / "runs" / f"{key}.json"
    if f.exists():
        return json.loads(f.read_text())
    print(f"[bench] {key}: {' '.join(cmd)}", file=sys.stderr)
    rec = run_sampled(cmd)
    rec.update(collect())
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=1))
    os.replace(tmp, f)
    return rec


def _dir_gb(d: Path) -> float:
    return sum(p.stat().st_size for p in d.rglob("*") if p.is_file()) / 1024 ** 3


def measure_part(work: Path, sweeps: int, workers: int, queries: int, seed: int) -> dict:
    """generate, build-map and localize of one part of the building with `workers` workers."""
    data, mp = work / f"paper_s{sweeps}_w{workers}", work / f"paper_s{sweeps}_w{workers}_map"
    res = work / f"paper_s{sweeps}_w{workers}_d-inloc.txt"
    ray = ["--workers", str(workers)]
    gen_json = work / "runs" / f"generate_s{sweeps}_w{workers}.summary.json"
    gen_code = ("import json, sys; from render.generate import generate; "
                f"s = generate('paper', {seed}, {str(data)!r}, force=True, workers={workers}, sweeps={sweeps}); "
                f"open({str(gen_json)!r}, 'w').write(json.dumps(s))")
    out = {"generate": _stage(work, f"generate_s{sweeps}_w{workers}", [sys.executable, "-c", gen_code],
                              lambda: {"summary": json.loads(gen_json.read_text()), "dataset_gb": _dir_gb(data)})}
    out["build_map"] = _stage(
        work, f"build_map_s{sweeps}_w{workers}",
        ["dinloc", "build-map", str(data), "--out", str(mp), "--force", "--virtual-views", "off", *ray],
        lambda: {"map": json.loads((mp / "map.json").read_text()), "map_gb": _dir_gb(mp)})

    def localize_info():
        recs = [json.loads(line) for line in Path(str(res) + ".jsonl").read_text().splitlines() if line.strip()]
        return {"queries": len(recs), "per_query_s": [sum(r["timings"].values()) for r in recs]}

    out["localize"] = _stage(
        work, f"localize_s{sweeps}_w{workers}",
        ["dinloc", "localize", str(mp), str(data), "--split", "query_dynamic", "--variant", "d-inloc",
         "--out", str(res), "--limit", str(queries), *ray], localize_info)
    return out


def building_voxels(data: Path, voxel: float = 0.05, margin: int = 5) -> float:
    """Voxels of a TSDF grid over the whole building (its spaces' bounding box, scene/sweeps.json)."""
    spaces = json.loads((data / "scene" / "sweeps.json").read_text())["spaces"]
    ext = [max(s["x1"] for s in spaces) - min(s["x0"] for s in spaces),
           max(s["y1"] for s in spaces) - min(s["y0"] for s in spaces), max(s["height"] for s in spaces)]
    return float(np.prod([np.ceil(e / voxel) + margin for e in ext]))


def projection(main: dict, one: dict) -> dict:
    """Per-stage fixed / serial / parallel seconds for the whole paper building, and T(n)."""
    g = main["generate"]
    gs, gt = g["summary"], g["summary"]["timings"]
    n_img = sum(gs["images"].values())
    n_q = gs["images"]["query_dynamic"]
    # Scene building is for the whole building already; placement (occupancy renders) grows with the queries.
    gen = {"fixed": gt["scene"] + gt["placement"] * PAPER_QUERIES / n_q,
           "serial": gt["write"] / n_img * (PAPER_DB + 2 * PAPER_QUERIES),
           "parallel": gt["render"] / n_img * (PAPER_DB + 2 * PAPER_QUERIES)}
    m = main["build_map"]["map"]
    mt, n_db = m["timings"], m["num_images"]
    scale = PAPER_DB / n_db
    # Fusing an image touches every voxel of the map's grid: scale by the whole building's grid.
    ratio = max(1.0, main["building_voxels"] / float(np.prod(m["volume_dims"])))
    par = mt["features"] + mt["retrieval"] + mt["pair_matching"] + mt["tsdf_fusion"] * ratio
    ser = mt["segmentation"] + mt["verification_tracks"] + mt["points_bounds"]
    other = main["build_map"]["wall_s"] - sum(mt.values())    # start-up, imports, writing the map
    bmap = {"fixed": other + mt["mesh"] * ratio, "serial": ser * scale, "parallel": par * scale}
    lz = main["localize"]
    per_q = float(np.median(lz["per_query_s"]))
    loc = {"fixed": lz["wall_s"] - sum(lz["per_query_s"]), "serial": 0.0, "parallel": per_q * 2 * PAPER_QUERIES}
    stages = {"generate": gen, "build_map": bmap, "localize (both query splits)": loc}
    table = {k: {n: st["fixed"] + st["serial"] + st["parallel"] / n for n in WORKERS} for k, st in stages.items()}
    table["total"] = {n: sum(table[k][n] for k in stages) for n in WORKERS}
    # Memory and disk grow with the database: a line through the two parts' 1-worker runs, at 3636 images.
    n1, n2 = one["build_map"]["map"]["num_images"], n_db

    def at_paper(v1: float, v2: float) -> float:
        return v2 + (v2 - v1) / (n2 - n1) * (PAPER_DB - n2) if n2 != n1 else v2 * scale

    memory = {"build_map_driver_gb": at_paper(one["build_map"]["driver_peak_gb"], main["build_map"]["driver_peak_gb"]),
              "localize_driver_gb": at_paper(one["localize"]["driver_peak_gb"], main["localize"]["driver_peak_gb"]),
              "map_gb": at_paper(one["build_map"]["map_gb"], main["build_map"]["map_gb"]),
              "dataset_gb": main["generate"]["dataset_gb"] / n_img * (PAPER_DB + 2 * PAPER_QUERIES)}
    return {"stages": stages, "hours": {k: {n: v / 3600 for n, v in row.items()} for k, row in table.items()},
            "memory_at_paper": memory}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True, type=Path)
    ap.add_argument("--sweeps", type=int, default=12, help="map sweeps of the part measured with one worker")
    ap.add_argument("--scaling-sweeps", type=int, default=2, help="map sweeps of the part run with 1 and 2 workers")
    ap.add_argument("--queries", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    (args.work / "runs").mkdir(parents=True, exist_ok=True)
    main_run = measure_part(args.work, args.sweeps, 1, args.queries, args.seed)
    main_run["building_voxels"] = building_voxels(args.work / f"paper_s{args.sweeps}_w1")
    one = measure_part(args.work, args.scaling_sweeps, 1, args.queries, args.seed)
    two = measure_part(args.work, args.scaling_sweeps, 2, args.queries, args.seed)
    proj = projection(main_run, one)
    con = Console()
    t = Table(title=f"measured: paper preset, part of {args.sweeps} map sweeps, 1 worker")
    for c in ("stage", "items", "wall s", "per item s", "driver peak GB", "output GB"):
        t.add_column(c)
    g, b, lz = main_run["generate"], main_run["build_map"], main_run["localize"]
    n_img = sum(g["summary"]["images"].values())
    t.add_row("generate", f"{n_img} images", f"{g['wall_s']:.0f}", f"{g['summary']['timings']['render'] / n_img:.2f} "
              f"render + {g['summary']['timings']['write'] / n_img:.2f} write", f"{g['driver_peak_gb']:.2f}",
              f"{g['dataset_gb']:.2f}")
    t.add_row("build-map", f"{b['map']['num_images']} db images", f"{b['wall_s']:.0f}",
              f"{b['wall_s'] / b['map']['num_images']:.2f}", f"{b['driver_peak_gb']:.2f}", f"{b['map_gb']:.2f}")
    t.add_row("localize", f"{lz['queries']} queries", f"{lz['wall_s']:.0f}", f"{np.median(lz['per_query_s']):.2f}",
              f"{lz['driver_peak_gb']:.2f}", "")
    con.print(t)
    s = Table(title=f"scaling: part of {args.scaling_sweeps} map sweeps, 1 vs 2 workers on this machine")
    for c in ("stage", "1 worker s", "2 workers s", "speed-up", "driver / worker peak GB (2 workers)"):
        s.add_column(c)
    for key in ("generate", "build_map", "localize"):
        s.add_row(key, f"{one[key]['wall_s']:.0f}", f"{two[key]['wall_s']:.0f}",
                  f"{one[key]['wall_s'] / two[key]['wall_s']:.2f}x",
                  f"{two[key]['driver_peak_gb']:.2f} / {two[key]['worker_peak_gb']:.2f}")
    con.print(s)
    p = Table(title="projected: whole paper building (3636 db + 2 x 180 queries), hours")
    p.add_column("stage")
    p.add_column("fixed / serial / parallel h")
    for n in WORKERS:
        p.add_column(f"{n} worker{'s' if n > 1 else ''}")
    for k, row in proj["hours"].items():
        st = proj["stages"].get(k)
        split = "" if st is None else " / ".join(f"{st[x] / 3600:.2f}" for x in ("fixed", "serial", "parallel"))
        p.add_row(k, split, *(f"{row[n]:.2f}" for n in WORKERS))
    con.print(p)
    con.print("projected sizes for the whole building (GB): " + ", ".join(
        f"{k} {v:.1f}" for k, v in proj["memory_at_paper"].items()))
    (args.work / "projection.json").write_text(json.dumps({"main": main_run, "one": one, "two": two,
                                                          "projection": proj}, indent=1))


if __name__ == "__main__":
    main()
