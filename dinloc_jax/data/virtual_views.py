"""`dinloc densify`: a copy of a dataset whose database also holds virtual views rendered from its map.

Queries taken between the database's stations see surfaces from viewpoints 1-2 m from any
database image, where local features find few right matches (docs/results/candidates.md). Virtual
cameras on a grid between the stations (`geometry.view_placement`) are rendered from the map's
mesh (Mitsuba, `rendering.mesh`): depth from the mesh, colours projected from the nearest real
database images (`rendering.texturing`), so a virtual view looks like a photograph taken there.
The output is an ordinary dataset folder: the real files linked, the virtual ones written, their
names listed in `db/virtual.txt`; `dinloc build-map` on it fuses and pair-matches only the real
images and indexes every image for retrieval and matching.

A view is dropped when less than `min_valid` of it hits the mesh (it looks out of the map); a
grid point is dropped when any of its views has mesh nearer than `min_clearance` m (inside or
against furniture or a wall). Files are written to `.OUT.partial/` and renamed at the end; a
rerun resumes from the views already there.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dinloc_jax.data.dataset import DatasetError, load
from dinloc_jax.geometry.pose import format_pose_line
from dinloc_jax.geometry.view_placement import virtual_cameras

VIRTUAL_LIST = "virtual.txt"
TEXTURE_SOURCES = 6          # real database views whose colours a virtual view takes


@dataclass(frozen=True)
class DensifyConfig:
    spacing: float = 0.8          # m, grid step between virtual camera positions
    max_from_db: float = 2.0      # m, farthest a virtual camera may be from a database camera
    max_tilt: float = 15.0        # deg, only station rotations this close to level are copied
    min_valid: float = 0.8        # share of a view that must hit the mesh
    min_clearance: float = 0.3    # m, nearest mesh surface any view of a point may see
    yaw_step: float = 60.0        # deg, headings kept at a point at least this far apart (0: all the station's)


def _link(src: Path, dst: Path) -> None:
    if not dst.exists():
        os.symlink(src.resolve(), dst)


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):   # fast; pixels the same
        raise OSError(f"could not write {tmp}")
    os.replace(tmp, path)


class PngWriter:
    """PNG files written by one background thread (in the order given, each atomically) while the
    next views render; at most `pending` images wait in memory. Leaving the context waits for all
    and raises the first error."""

    def __init__(self, pending: int = 36):
        from concurrent.futures import ThreadPoolExecutor

        self._pool, self._futures, self._pending = ThreadPoolExecutor(max_workers=1), [], pending

    def write(self, path: Path, image: np.ndarray) -> None:
        self._futures.append(self._pool.submit(_write_png, path, image))
        while len(self._futures) > self._pending:
            self._futures.pop(0).result()

    def __enter__(self) -> "PngWriter":
        return self

    def __exit__(self, *exc) -> None:
        try:
            for f in self._futures:
                f.result()
        finally:
            self._pool.shutdown(wait=True)


def _by_sources(points: np.ndarray, point: np.ndarray, R_v: np.ndarray, t_v: np.ndarray, db) -> list[int]:
    """The grid points in the order their views are best rendered: by the median index of the
    database images they take colours from (`nearest_views`), so that consecutive points share
    sources and each source is read about once (a station's images are usually consecutive).
    Only the visiting order: every view is the same in any order."""
    from dinloc_jax.localization.texture_views import nearest_views

    key = {int(p): float(np.median([nearest_views(db.R, db.t, R_v[i], t_v[i], TEXTURE_SOURCES)
                                    for i in np.nonzero(point == p)[0]])) for p in points}
    return sorted(key, key=lambda p: (key[p], p))


def densify_inputs(dataset_root: str | Path, map_root: str | Path, config: DensifyConfig) -> dict:
    """What a densified dataset was made from ({"source", "map", "config"}, paths resolved): kept in
    `started.json` while it is written and in `densify.json` after; a run resumes only on the same."""
    return {"source": str(Path(dataset_root).resolve()), "map": str(Path(map_root).resolve()),
            "config": asdict(config)}


def densify(dataset_root: str | Path, map_root: str | Path, out: str | Path, config: DensifyConfig = DensifyConfig(),
            progress: bool = True) -> dict:
    """Writes `out`: the dataset at `dataset_root` with virtual database views rendered from the map
    at `map_root` (built from that dataset). Returns the summary also written to `out/densify.json`
    ({"virtual": views written, "points": grid points kept, "dropped_points", "dropped_views", config})."""
    from tqdm import tqdm

    from dinloc_jax.localization.map_store import load_map
    from dinloc_jax.localization.texture_views import DatabaseImages, texture_renders
    from dinloc_jax.rendering.mesh import ColoredMeshRenderer

    src, out = Path(dataset_root), Path(out)
    if out.exists():
        raise DatasetError(f"{out} exists; densify writes a new dataset folder")
    ds = load(src)
    db = ds["db"]
    if db.virtual:
        raise DatasetError(f"{src}: its database already holds virtual views ({db.root / VIRTUAL_LIST})")
    map_ = load_map(map_root)
    if list(map(str, map_.db_names)) != db.names:
        raise DatasetError(f"{map_root}: the map was not built from {src} (its database images differ)")
    K, W, H = ds.intrinsics.K, ds.intrinsics.width, ds.intrinsics.height
    R_v, t_v, point = virtual_cameras(db.R, db.t, config.spacing, config.max_from_db, config.max_tilt,
                                      config.yaw_step)

    work = out.parent / f".{out.name}.partial"
    started = densify_inputs(src, map_root, config)
    if work.exists() and (not (work / "started.json").exists()
                          or json.loads((work / "started.json").read_text()) != started):
        shutil.rmtree(work)                                  # a partial run of other inputs: start afresh
    (work / "db").mkdir(parents=True, exist_ok=True)
    (work / "started.json").write_text(json.dumps(started))
    for f in ("intrinsics.json", "classes.json"):
        shutil.copyfile(src / f, work / f)
    for s in ds.splits:
        if s != "db":
            _link(ds[s].root, work / s)
    kinds = [k for k in ("rgb", "depth", "instances") if (db.root / k).is_dir()]
    for k in kinds:
        (work / "db" / k).mkdir(exist_ok=True)
        for n in db.names:
            _link(db.root / k / f"{n}.png", work / "db" / k / f"{n}.png")
            if k == "instances":
                _link(db.root / k / f"{n}.json", work / "db" / k / f"{n}.json")

    renderer = ColoredMeshRenderer(map_.mesh_vertices, map_.mesh_faces, map_.mesh_colors)
    views = DatabaseImages(ds, db.names, db.R, db.t, keep=256, colour=True).nearest(TEXTURE_SOURCES)
    kept: list[tuple[int, int, str, int]] = []
    dropped_points = dropped_views = 0
    points = np.unique(point)
    with PngWriter() as writer:
        for p in tqdm(_by_sources(points, point, R_v, t_v, db), desc="virtual views", unit="point",
                      disable=not progress):
            idx = np.nonzero(point == p)[0]
            names = [f"virtual_{p:04d}_{j:02d}" for j in range(len(idx))]
            done = all((work / "db" / "rgb" / f"{n}.png").exists() for n in names)
            poses = [(R_v[i], t_v[i]) for i in idx]
            rgb, depth, valid = renderer.render_views(K, poses, W, H)
            hit = depth[depth > 0]
            if len(hit) == 0 or hit.min() < config.min_clearance:
                dropped_points += 1
                continue
            share = valid.reshape(len(idx), -1).mean(1)
            if not done:
                tex, _ = texture_renders(rgb.astype(np.float32) / 255.0, depth, K, R_v[idx], t_v[idx], views, K)
            for j, i in enumerate(idx):
                if share[j] < config.min_valid:
                    dropped_views += 1
                    continue
                n = names[j]
                if not done:
                    writer.write(work / "db" / "depth" / f"{n}.png",
                                 np.clip(np.rint(depth[j] * 1000.0), 0, 65535).astype(np.uint16))
                    if "instances" in kinds:
                        writer.write(work / "db" / "instances" / f"{n}.png", np.zeros((H, W), np.uint16))
                        (work / "db" / "instances" / f"{n}.json").write_text("{}")
                    bgr = np.clip(np.rint(tex[j][..., ::-1] * 255.0), 0, 255).astype(np.uint8)
                    writer.write(work / "db" / "rgb" / f"{n}.png", bgr)   # last: marks the view as done
                kept.append((int(p), j, n, int(i)))
    kept = [(n, i) for _, _, n, i in sorted(kept)]           # listed by point and view, whatever the visiting order

    lines = (db.root / "poses.txt").read_text().rstrip("\n").split("\n")
    lines += [format_pose_line(n, R_v[i], t_v[i]) for n, i in kept]
    (work / "db" / "poses.txt").write_text("\n".join(lines) + "\n")
    (work / "db" / VIRTUAL_LIST).write_text("".join(f"{n}\n" for n, _ in kept))
    summary = {"virtual": len(kept), "points": int(len(points) - dropped_points),
               "dropped_points": dropped_points, "dropped_views": dropped_views, "database": len(db.names),
               **started}
    (work / "densify.json").write_text(json.dumps(summary, indent=1))
    (work / "started.json").unlink()
    os.replace(work, out)
    return summary
