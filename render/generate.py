"""`dinloc generate`: datasets in the paper's style (section 5) in the library's on-disk format.

Database cutouts: 36 per map sweep (12 yaws x pitch -30/0/+30). Queries: held-out sweeps,
pitch 0, 12 yaws, rendered twice: `query_static` (scene as mapped) and `query_dynamic` (people,
moved objects and copies of map objects added). Output is written to a temporary folder next
to `out` and renamed into place only when complete.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.locks import run_lock
from render import cameras, io, layout, models, placement
from render import textures as tx
from render.mitsuba_scene import PointLight, SceneRenderer, Shape, init_mitsuba
from render.primitives import merge

PRESETS: dict[str, dict] = {
    "tiny": dict(width=320, height=180, focal=1034 * 320 / 1344, room_height=2.7, rooms=[(5.4, 4.4)],
                 corridor=None, sweep_spacing=1.5, query_sweeps=1, models_per_class=1, map_copies=1,
                 supersample=2),
    "small": dict(width=672, height=378, focal=517.0, room_height=2.7, rooms=[(5.0, 4.6), (5.6, 4.6), (5.0, 4.6)],
                  corridor=(9.6, 2.2), sweep_spacing=1.5, query_sweeps=4, models_per_class=2, map_copies=1,
                  supersample=2),
    "medium": dict(width=672, height=378, focal=517.0, room_height=2.7,
                   rooms=[(5.0, 4.6), (5.6, 4.6), (5.0, 4.6), (5.4, 4.6), (5.0, 4.6), (5.6, 4.6), (5.0, 4.6),
                          (5.4, 4.6)],
                   corridor=(21.6, 2.2), sweep_spacing=1.5, query_sweeps=15, models_per_class=2, map_copies=1,
                   supersample=2),
    "paper": dict(width=1344, height=756, focal=1034.0, room_height=2.8,
                  rooms=[(6.0, 5.0), (5.5, 5.0), (6.5, 5.0), (6.0, 5.0), (5.0, 5.0), (6.5, 5.0), (6.0, 5.0),
                         (6.0, 5.0), (5.5, 5.0), (6.0, 5.0), (6.5, 5.0)],
                  corridor=(33.0, 2.4), sweep_spacing=1.5, query_sweeps=15, models_per_class=3, map_copies=2,
                  supersample=2),
}
DEFAULT_OCCUPANCY = 0.20
CAMERA_HEIGHT = 1.5
BATCH_PIXELS = 12 * 672 * 378   # pixels rendered per Mitsuba kernel launch
OCCUPANCY_TOLERANCE = 0.01      # accepted |measured mean occupancy - target|
OCCUPANCY_ATTEMPTS = 6          # placements tried, each aimed by the previous shortfall


class GenerateError(ValueError):
    """Bad generator input (reported by the CLI without a traceback)."""


@dataclass
class View:
    split: str
    name: str
    R: np.ndarray
    t: np.ndarray


def _library(rng, textures: dict, per_class: int) -> dict:
    lib = {}
    for cls in models.MOVABLE_CLASSES:
        for i in range(per_class):
            key = f"{cls}{i}"
            lib[key] = (cls, models.MOVABLE_BUILDERS[cls](rng, textures, key))
    return lib


def _select_query_sweeps(sweeps: list, spaces: list, n: int, rng) -> list[int]:
    """Held-out sweeps spread over the spaces, each with a map sweep within 2.2 m and no other
    query sweep within 2.5 m (relaxed to 2.0, then 1.6 m when the space holds fewer than n)."""
    pts = np.asarray(sweeps)
    perm = [int(i) for i in rng.permutation(len(sweeps))]
    seen: dict = {}
    rank = {}
    for i in perm:                      # interleave spaces: 1st of each space, then 2nd, ...
        rank[i] = seen.get(spaces[i], 0)
        seen[spaces[i]] = rank[i] + 1
    order = sorted(perm, key=lambda i: rank[i])
    for separation in (2.5, 2.0, 1.6):
        chosen: list[int] = []
        for i in order:
            if len(chosen) >= n:
                break
            others = [j for j in range(len(sweeps)) if j != i and j not in chosen]
            d_map = np.linalg.norm(pts[others] - pts[i], axis=1) if others else np.array([np.inf])
            if d_map.min() > 2.2 or sum(d_map < 2.2) < 2:
                continue
            if chosen and np.linalg.norm(pts[chosen] - pts[i], axis=1).min() < separation:
                continue
            chosen.append(i)
        if len(chosen) >= n:
            break
    return sorted(chosen)


def _part_of_building(sweeps: list, map_idx: list[int], q_idx: list[int], n: int) -> tuple[list[int], list[int]]:
    """The `n` map sweeps nearest the first query sweep, and the query sweeps with a kept map
    sweep within 2.2 m (the first always kept): a connected part of the building."""
    pts = np.asarray(sweeps, float)
    anchor = pts[q_idx[0]]
    kept = sorted(sorted(map_idx, key=lambda i: (float(np.linalg.norm(pts[i] - anchor)), i))[:n])
    queries = [q for q in q_idx if q == q_idx[0] or np.linalg.norm(pts[kept] - pts[q], axis=1).min() <= 2.2]
    return kept, queries


def _shapes(parts, linear_tex: dict, instance: int = 0) -> list[Shape]:
    return [Shape(p.vertices, p.faces, p.uv, linear_tex[p.texture], instance, p.emissive) for p in parts]


def _check_args(preset: str, occupancy: float, out: Path) -> None:
    if preset not in PRESETS:
        raise GenerateError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if not (0.0 < occupancy < 0.9) or not np.isfinite(occupancy):
        raise GenerateError(f"--occupancy must lie in (0, 0.9), got {occupancy}")
    parent = out.resolve().parent
    if not parent.exists():
        try:
            parent.mkdir(parents=True)
        except OSError as e:
            raise GenerateError(f"cannot create output folder {parent}: {e.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise GenerateError(f"output folder {parent} is not writable")
    if out.exists() and not out.is_dir():
        raise GenerateError(f"--out {out} exists and is not a folder")


def generate(preset: str, seed: int, out: str | Path, occupancy: float = DEFAULT_OCCUPANCY,
             force: bool = False, progress: bool = True, workers: int = 1, ray_address: str | None = None,
             sweeps: int | None = None) -> dict:
    """Generates a dataset into `out`; returns the summary dict (also written to summary.json).
    With `workers` > 1 (or a Ray cluster address) the views are rendered by Ray workers, each with
    its own Mitsuba scene, in the same batches: the files are byte-identical to one process's.
    `sweeps` renders only part of the building (the whole scene is still built and placed): the
    `sweeps` map sweeps nearest the first query sweep and the query sweeps among them (see
    `_part_of_building`); for measuring a large preset's costs without rendering all of it."""
    _check_args(preset, occupancy, Path(out))          # before the lock: a bad --out is a clear error
    with run_lock(out, "dinloc generate"):
        return _generate(preset, seed, out, occupancy, force, progress, workers, ray_address, sweeps)


def _generate(preset: str, seed: int, out: str | Path, occupancy: float, force: bool, progress: bool, workers: int,
              ray_address: str | None, sweeps: int | None) -> dict:
    """`generate` under its lock."""
    out = Path(out)
    _check_args(preset, occupancy, out)
    if sweeps is not None and sweeps < 2:
        raise GenerateError(f"--sweeps must be at least 2 (map sweeps to render), got {sweeps}")
    if out.exists() and any(out.iterdir()) and not force:
        raise GenerateError(f"--out {out} already exists and is not empty (pass --force to replace it)")
    t_start = time.perf_counter()
    cfg = dict(PRESETS[preset])
    rng = np.random.default_rng(seed)
    tx.new_print_deck(np.random.default_rng((seed, 7)))     # every print a region of its own
    textures: dict = {}
    lay = layout.build({"height": cfg["room_height"], "rooms": cfg["rooms"], "corridor": cfg["corridor"],
                        "sweep_spacing": cfg["sweep_spacing"]}, rng, textures)
    q_idx = _select_query_sweeps(lay.sweeps, lay.sweep_space, cfg["query_sweeps"], rng)
    if not q_idx:
        raise GenerateError(f"preset {preset!r} produced no usable query sweep (seed {seed}); try another seed")
    map_idx = [i for i in range(len(lay.sweeps)) if i not in q_idx]
    if sweeps is not None:
        map_idx, q_idx = _part_of_building(lay.sweeps, map_idx, q_idx, sweeps)
    intr = cameras.intrinsics(cfg["width"], cfg["height"], cfg["focal"])
    K = cameras.K_matrix(intr)
    W, H = intr["width"], intr["height"]

    # Views.
    views: list[View] = []
    for i in map_idx:
        c = (*lay.sweeps[i], CAMERA_HEIGHT)
        for p in cameras.DB_PITCHES:
            for y in cameras.DB_YAWS:
                views.append(View("db", cameras.image_name(i, y, p), *cameras.cutout_pose(c, y, p)))
    query_views = []
    for i in q_idx:
        c = (*lay.sweeps[i], CAMERA_HEIGHT)
        for y in cameras.DB_YAWS:
            query_views.append((cameras.image_name(i, y, 0), *cameras.cutout_pose(c, y, 0)))

    # Objects: map objects, then the dynamic additions driven by the occupancy target.
    library = _library(rng, textures, cfg["models_per_class"])
    floor = placement.Floor(lay.free_area, lay.sweeps)
    n_tv = len(lay.tvs)
    map_objs = placement.place_map_objects(floor, rng, library, cfg["map_copies"], first_id=n_tv + 1)
    linear = {k: tx.srgb_to_linear(v) for k, v in textures.items()}
    base_shapes = _shapes(lay.parts, linear)
    for k, tvp in enumerate(lay.tvs):
        base_shapes += _shapes(tvp, linear, k + 1)
    spaces = [(s.x0, s.y0, s.x1, s.y1) for s in lay.spaces]
    lights = [PointLight(*light) for light in lay.lights]
    init_mitsuba()
    map_shapes = base_shapes + [s for o in map_objs for s in _shapes(o.parts, linear, o.instance)]
    map_renderer = SceneRenderer(map_shapes, lights, spaces)
    t_scene = time.perf_counter()

    low = 8
    K_low = scale_intrinsics(K, (W, H), (W / low, H / low))
    wl, hl = W // low, H // low
    base_depth = map_renderer.cast_views(K_low, [(R, t) for _, R, t in query_views], wl, hl)[0]
    est = placement.SilhouetteEstimator(K_low, (wl, hl), [(R, t) for _, R, t in query_views], base_depth)
    q_sweeps = [lay.sweeps[i] for i in q_idx]

    def place(aim: float):
        """Dynamic objects for an estimated target `aim`, their renderer and the occupancy of every
        query view measured as occupancy.txt reports it (full resolution, added/moved pixels)."""
        q_floor = placement.Floor(lay.free_area, q_sweeps)
        q_floor.taken = list(floor.taken)
        added, moved, _ = placement.place_dynamic_objects(
            q_floor, rng, library, map_objs, textures, q_sweeps, len(cameras.DB_YAWS), est, aim,
            first_id=n_tv + len(map_objs) + 1)
        linear = {k: tx.srgb_to_linear(v) for k, v in textures.items()}
        dyn_objs = [o for o in map_objs if o.instance not in moved] + added
        renderer = SceneRenderer(base_shapes + [s for o in dyn_objs for s in _shapes(o.parts, linear, o.instance)],
                                 lights, spaces)
        ids = np.array(sorted(o.instance for o in added), np.int64)
        occ = measure_occupancy(renderer, K, [(R, t) for _, R, t in query_views], W, H, ids)
        return added, moved, renderer, occ

    added, moved, dyn_renderer, attempts = _place_to_target(place, occupancy)
    linear = {k: tx.srgb_to_linear(v) for k, v in textures.items()}
    for name, R, t in query_views:
        views.append(View("query_static", name, R, t))
    for name, R, t in query_views:
        views.append(View("query_dynamic", name, R, t))

    # Render and write into a temporary folder.
    classes = {f"{i + 1}": "tv" for i in range(n_tv)}
    classes.update({str(o.instance): o.cls for o in map_objs + added})
    dynamic_ids = np.array(sorted(o.instance for o in added), np.int64)
    tmp = out.resolve().parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        for split in ("db", "query_static", "query_dynamic"):
            for sub in ("rgb", "depth", "instances"):
                (tmp / split / sub).mkdir(parents=True)
        pose_lines: dict[str, list[str]] = {"db": [], "query_static": [], "query_dynamic": []}
        occupancy_lines, occ_values = [], []
        batch = BATCH_PIXELS // (W * H) or 1
        chunks = [views[b0:b0 + batch] for b0 in range(0, len(views), batch)]
        per_chunk: dict[int, tuple[dict, list, list]] = {}
        t_render, t_write = time.perf_counter(), 0.0
        for c, rendered in _render_chunks(chunks, map_renderer, dyn_renderer, K, W, H, cfg["supersample"], preset,
                                          workers, ray_address, progress):
            t0 = time.perf_counter()
            lines: dict[str, list[str]] = {"db": [], "query_static": [], "query_dynamic": []}
            occ_lines, occ_vals = [], []
            for sel, (rgbs, depths, insts) in rendered:
                for v, rgb, depth, inst in zip(sel, rgbs, depths, insts):
                    d = tmp / v.split
                    io.write_rgb(d / "rgb" / f"{v.name}.png", rgb)
                    io.write_u16(d / "depth" / f"{v.name}.png", io.depth_to_mm(depth))
                    io.write_u16(d / "instances" / f"{v.name}.png", inst.astype(np.uint16))
                    present = [int(i) for i in np.unique(inst) if i != 0]
                    io.write_json(d / "instances" / f"{v.name}.json", {str(i): classes[str(i)] for i in present})
                    lines[v.split].append(io.format_pose_line(v.name, v.R, v.t))
                    if v.split == "query_dynamic":
                        frac = float(np.isin(inst, dynamic_ids).mean())
                        occ_vals.append(frac)
                        occ_lines.append(f"{v.name} {frac:.6f}")
            per_chunk[c] = (lines, occ_lines, occ_vals)
            t_write += time.perf_counter() - t0
        timings = {"scene": t_scene - t_start, "placement": t_render - t_scene,
                   "render": time.perf_counter() - t_render - t_write, "write": t_write}
        for c in range(len(chunks)):                  # in view order, whatever order the chunks finished in
            lines, occ_lines, occ_vals = per_chunk[c]
            for split in pose_lines:
                pose_lines[split] += lines[split]
            occupancy_lines += occ_lines
            occ_values += occ_vals
        for split, lines in pose_lines.items():
            (tmp / split / "poses.txt").write_text("\n".join(lines) + "\n")
        (tmp / "query_dynamic" / "occupancy.txt").write_text("\n".join(occupancy_lines) + "\n")
        io.write_json(tmp / "intrinsics.json", intr)
        io.write_json(tmp / "classes.json", {k: v for k, v in models.CLASSES.items()})
        _write_scene(tmp / "scene", lay, map_objs, added, moved, q_idx, map_idx, cfg, preset, seed, occupancy)
        occ = np.asarray(occ_values)
        summary = {
            "preset": preset, "seed": seed, "images": {s: len(lines) for s, lines in pose_lines.items()},
            "sweeps": {"map": len(map_idx), "query": len(q_idx)},
            **({"part_of_building": {"sweeps_in_building": len(lay.sweeps)}} if sweeps is not None else {}),
            "objects": {"map": len(map_objs), "moved": len(moved),
                        "added": len(added), "people": sum(o.cls == "person" for o in added)},
            "occupancy_target": occupancy,
            "occupancy_attempts": attempts,
            "occupancy": {"mean": float(occ.mean()), "median": float(np.median(occ)), "min": float(occ.min()),
                          "max": float(occ.max()),
                          "histogram_0.1": np.histogram(occ, bins=np.linspace(0, 1, 11))[0].tolist()},
        }
        io.write_json(tmp / "summary.json", summary)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary["seconds"] = time.perf_counter() - t_start
    summary["timings"] = timings          # not in summary.json: the files do not depend on the run
    return summary


def _render_setup(map_args: tuple, dyn_args: tuple) -> dict:
    return {"map": SceneRenderer(*map_args), "dyn": SceneRenderer(*dyn_args)}


def _render_job(renderers: dict, job: tuple) -> list:
    K, W, H, supersample, parts = job
    return [(renderers["dyn"] if split == "query_dynamic" else renderers["map"]).render_views(
        K, poses, W, H, supersample) for split, poses in parts]


def _render_chunks(chunks: list, map_renderer, dyn_renderer, K, W: int, H: int, supersample: int, preset: str,
                   workers: int, ray_address: str | None, progress: bool):
    """Yields (chunk index, [(views of one split, (rgbs, depths, instances))]) for each chunk of
    views, rendered here or by Ray workers (in completion order then)."""
    from dinloc_jax import distributed

    def split_parts(chunk):
        splits = sorted({v.split for v in chunk})
        return [[v for v in chunk if v.split == s] for s in splits]

    parts = [split_parts(chunk) for chunk in chunks]
    jobs = [(K, W, H, supersample, [(sel[0].split, [(v.R, v.t) for v in sel]) for sel in p]) for p in parts]
    if not distributed.wanted(workers, ray_address):
        renderers = {"map": map_renderer, "dyn": dyn_renderer}
        bar = tqdm(total=sum(len(c) for c in chunks), desc=f"render {preset}", unit="img", disable=not progress,
                   mininterval=0.5 if sys.stderr.isatty() else 10.0)
        for c, job in enumerate(jobs):
            yield c, list(zip(parts[c], _render_job(renderers, job)))
            bar.update(len(chunks[c]))
        bar.close()
        return
    with distributed.ray_session(workers, ray_address):
        for c, rendered in distributed.run_pool(_render_setup, (map_renderer.build_args, dyn_renderer.build_args),
                                                _render_job, jobs, workers=workers, address=ray_address,
                                                desc=f"render {preset}", unit="img", progress=progress,
                                                weights=[len(ch) for ch in chunks]):
            yield c, list(zip(parts[c], rendered))


def measure_occupancy(renderer, K: np.ndarray, poses: list, width: int, height: int, dynamic_ids: np.ndarray
                      ) -> np.ndarray:
    """(V,) fraction of each view's pixels (at pixel centres, full resolution) whose nearest surface
    is one of `dynamic_ids`: the measure query_dynamic/occupancy.txt reports."""
    batch = max(1, BATCH_PIXELS // (width * height))
    out = []
    for b0 in range(0, len(poses), batch):
        _, inst = renderer.cast_views(K, poses[b0:b0 + batch], width, height)
        out += [float(np.isin(i, dynamic_ids).mean()) for i in inst]
    return np.asarray(out)


def _place_to_target(place, target: float):
    """Runs `place(aim)` -> (added, moved, renderer, per-view occupancy) with the aim corrected by
    the measured shortfall (the placement's estimate is at 1/8 resolution and biased) until the
    measured mean lies within OCCUPANCY_TOLERANCE of `target`, at most OCCUPANCY_ATTEMPTS times;
    keeps the closest attempt. Returns it and the attempts' (aim, measured mean) list."""
    aim, best, attempts = target, None, []
    for _ in range(OCCUPANCY_ATTEMPTS):
        added, moved, renderer, occ = place(aim)
        mean = float(occ.mean())
        attempts.append({"aim": round(aim, 4), "measured": round(mean, 4), "objects": len(added)})
        if best is None or abs(mean - target) < abs(best[3] - target):
            best = (added, moved, renderer, mean)
            for a in attempts:
                a["chosen"] = a is attempts[-1]
        if abs(mean - target) <= OCCUPANCY_TOLERANCE:
            break
        aim = float(np.clip(aim + (target - mean), 0.005, 0.95))
    if abs(best[3] - target) > 0.02:
        print(f"warning: query_dynamic occupancy {best[3]:.1%} misses the target {target:.0%} by "
              f"{100 * abs(best[3] - target):.1f} points after {len(attempts)} placements (the free floor near the "
              "query sweeps holds no more objects, or the target is too low for one object a view)", file=sys.stderr)
    return best[0], best[1], best[2], attempts


def _write_scene(d: Path, lay, map_objs, added, moved, q_idx, map_idx, cfg, preset, seed, occupancy):
    """scene/: static mesh (.ply), per-instance meshes, object placements, sweeps, config."""
    (d / "objects").mkdir(parents=True)
    v, f = merge(lay.parts + [p for tvp in lay.tvs for p in tvp])
    io.write_ply(d / "static_scene.ply", v, f)
    for o in map_objs + added:
        ov, of = merge(o.parts)
        io.write_ply(d / "objects" / f"{o.instance:04d}.ply", ov, of)
    io.write_json(d / "objects.json", {
        "objects": [o.record() for o in map_objs + added],
        "moved_map_instances": sorted(moved),
        "tv_instances": list(range(1, len(lay.tvs) + 1)),
        "splits": {"db": "static scene + tv + objects with status map",
                   "query_static": "same as db",
                   "query_dynamic": "static scene + tv + map objects not moved + objects moved/added"}})
    io.write_json(d / "sweeps.json", {
        "camera_height": CAMERA_HEIGHT,
        "sweeps": [{"id": i, "x": round(x, 4), "y": round(y, 4),
                    "role": "query" if i in q_idx else "map" if i in map_idx else "not rendered",
                    "space": lay.spaces[lay.sweep_space[i]].name} for i, (x, y) in enumerate(lay.sweeps)],
        "spaces": [{"name": s.name, "kind": s.kind, "x0": s.x0, "y0": s.y0, "x1": s.x1, "y1": s.y1,
                    "height": s.height} for s in lay.spaces]})
    io.write_json(d / "config.json", {"preset": preset, "seed": seed, "occupancy": occupancy,
                                      "settings": json.loads(json.dumps(cfg))})


def format_summary(s: dict) -> str:
    o = s["occupancy"]
    lines = [
        f"preset {s['preset']} seed {s['seed']}: "
        + ", ".join(f"{k} {v}" for k, v in s["images"].items()) + " images",
        f"sweeps: {s['sweeps']['map']} map, {s['sweeps']['query']} query; objects: {s['objects']['map']} in map "
        f"({s['objects']['moved']} moved in query_dynamic), {s['objects']['added']} added "
        f"({s['objects']['people']} people)",
        f"query_dynamic occupancy (target {s['occupancy_target']:.0%}): mean {o['mean']:.1%}, median "
        f"{o['median']:.1%}, min {o['min']:.1%}, max {o['max']:.1%}",
        "  histogram (0-10%, 10-20%, ...): " + " ".join(str(c) for c in o["histogram_0.1"]),
    ]
    if s.get("occupancy_attempts"):
        lines.append("  placements (estimated aim -> measured mean): " + ", ".join(
            f"{a['aim']:.1%} -> {a['measured']:.1%}" for a in s["occupancy_attempts"]))
    if "seconds" in s:
        lines.append(f"time {s['seconds']:.1f} s")
    if "timings" in s:
        lines.append("  of which " + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in s["timings"].items()))
    return "\n".join(lines)
