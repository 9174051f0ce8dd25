"""Collision-free placement of movable objects on the floor, and the occupancy-driven choice
of what to add to the dynamic queries.

Map objects (class unknown, e.g. chairs, boxes) stand in the map and in both query splits;
some of them are *moved* in `query_dynamic`: nudged a short way where they stand (a chair pushed
back: its features lie close to the map's, the outliers of the paper's section 3) or carried in
front of a query view. The dynamic split also gets people and further copies of the map's models
at other places (the repetitive-structure trap of the paper), added one by one near the query
sweeps, each in front of the emptiest query view not yet full, until the estimated mean dynamic
occupancy reaches the target (the generator corrects the estimate by measuring).
Collisions are checked on floor footprints (convex hulls of the meshes, shapely): an object
must lie inside the free floor (spaces minus furniture and door zones), clear of every other
object and of the camera positions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import MultiPoint, Point
from shapely.ops import unary_union

from render import models
from render.primitives import Part, merge

CAMERA_CLEARANCE = 0.45  # m between a camera position and any object
MAX_VIEW_FAILS = 40      # failed placements before a query view counts as full
NUDGE_RADIUS = 4.5       # m: map objects this close to a query sweep may be nudged
NUDGE_DISTANCE = (0.25, 0.9)   # m a nudged object moves


@dataclass
class Placement:
    instance: int
    cls: str
    model: str
    x: float
    y: float
    yaw: float
    status: str                 # "map" (static in truth), "moved" or "added" (query_dynamic only)
    parts: list[Part] = field(repr=False, default_factory=list)
    moved_from: int | None = None

    def footprint(self):
        return MultiPoint(np.vstack([p.vertices[:, :2] for p in self.parts])).convex_hull

    def record(self) -> dict:
        fp = np.round(np.asarray(self.footprint().exterior.coords), 4).tolist()
        return {"instance": self.instance, "class": self.cls, "model": self.model, "x": round(self.x, 4),
                "y": round(self.y, 4), "yaw": round(self.yaw, 4), "status": self.status,
                "moved_from": self.moved_from, "footprint": fp}


def posed(parts: list[Part], x: float, y: float, yaw: float) -> list[Part]:
    return [p.transformed(yaw, (x, y, 0.0)) for p in parts]


class Floor:
    """Free floor area and the footprints taken so far."""

    def __init__(self, free_area, cameras: list[tuple[float, float]]):
        self.free = free_area.difference(unary_union([Point(c).buffer(CAMERA_CLEARANCE) for c in cameras]))
        self.taken: list = []

    def fits(self, footprint) -> bool:
        if not self.free.contains(footprint):
            return False
        return all(not footprint.buffer(0.03).intersects(t) for t in self.taken)

    def random_point(self, rng: np.random.Generator) -> tuple[float, float]:
        x0, y0, x1, y1 = self.free.bounds
        return float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))


def try_place(floor: Floor, rng, parts, sampler, tries: int = 60):
    """Samples (x, y, yaw) from `sampler` until the footprint fits; None if it never does."""
    for _ in range(tries):
        x, y = sampler()
        yaw = float(rng.uniform(0, 2 * np.pi))
        p = posed(parts, x, y, yaw)
        fp = MultiPoint(np.vstack([q.vertices[:, :2] for q in p])).convex_hull
        if floor.fits(fp):
            return x, y, yaw, p, fp
    return None


class SilhouetteEstimator:
    """Low-resolution occupancy of candidate objects in all query views, occlusion-aware
    against a base depth (static scene + map objects), by embree ray casting (trimesh)."""

    def __init__(self, K_low: np.ndarray, size_low: tuple[int, int], poses: list, base_depth: np.ndarray):
        import trimesh  # noqa: F401  (ray backend)

        self.w, self.h = size_low
        v, u = np.mgrid[0:self.h, 0:self.w].astype(float)
        d_cam = np.column_stack([u.ravel(), v.ravel(), np.ones(u.size)]) @ np.linalg.inv(K_low).T
        self.norm = np.linalg.norm(d_cam, axis=1)
        self.origins, self.dirs = [], []
        for R, t in poses:
            self.origins.append(np.repeat((-R.T @ t)[None], u.size, 0))
            self.dirs.append((d_cam / self.norm[:, None]) @ R)
        self.origins, self.dirs = np.vstack(self.origins), np.vstack(self.dirs)
        self.base = base_depth.reshape(-1)   # (V * h * w,) z-depth, 0 = none
        self.n_views = len(poses)
        self.headings = np.array([np.arctan2(R[2, 1], R[2, 0]) for R, _ in poses])  # optical-axis yaw

    def silhouette(self, parts: list[Part]) -> np.ndarray:
        """(V, h, w) bool: pixels where the object is the nearest surface."""
        import trimesh

        v, f = merge(parts)
        mesh = trimesh.Trimesh(v, f, process=False)
        idx_tri, idx_ray, locs = mesh.ray.intersects_id(self.origins, self.dirs, multiple_hits=False,
                                                        return_locations=True)
        out = np.zeros(len(self.origins), bool)
        if len(idx_ray):
            dist = np.linalg.norm(locs - self.origins[idx_ray], axis=1)
            z = dist / np.tile(self.norm, self.n_views)[idx_ray]
            base = self.base[idx_ray]
            out[idx_ray[(base <= 0) | (z < base)]] = True
        return out.reshape(self.n_views, self.h, self.w)


def place_map_objects(floor: Floor, rng, library: dict, copies: int, first_id: int) -> list[Placement]:
    """Each library model stands `copies` times somewhere in the map."""
    placed, nid = [], first_id
    for key, (cls, parts) in library.items():
        for _ in range(copies):
            res = try_place(floor, rng, parts, lambda: floor.random_point(rng))
            if res is None:
                continue
            x, y, yaw, p, fp = res
            floor.taken.append(fp)
            placed.append(Placement(nid, cls, key, x, y, yaw, "map", p))
            nid += 1
    return placed


def place_dynamic_objects(floor: Floor, rng, library: dict, map_objects: list[Placement], textures: dict,
                          query_sweeps: list[tuple[float, float]], views_per_sweep: int,
                          estimator: SilhouetteEstimator, target: float, first_id: int,
                          max_objects: int = 400) -> tuple[list[Placement], list[int], np.ndarray]:
    """Adds people, moved map objects and copies of map models near the query sweeps until the
    estimated mean dynamic occupancy of the query views reaches `target`.

    Returns the added placements, the instance ids of moved map objects (absent from
    query_dynamic) and the estimated per-view occupancy (V,).
    """
    n_views = estimator.n_views
    occ = np.zeros((n_views, estimator.h, estimator.w), bool)
    added: list[Placement] = []
    moved: list[int] = []
    movable_map = list(map_objects)
    rng.shuffle(movable_map)
    nid, n_people = first_id, 0
    view_fails = np.zeros(n_views, int)       # a view whose floor is full (a wall close ahead) is given up
    while occ.mean() < target and len(added) < max_objects and np.any(view_fails < MAX_VIEW_FAILS):
        # Fill the emptiest open view: spreads objects over views instead of crowding a few.
        per_view = np.where(view_fails < MAX_VIEW_FAILS, occ.reshape(n_views, -1).mean(1), np.inf)
        emptiest = np.flatnonzero(per_view == per_view.min())
        view = int(emptiest[rng.integers(len(emptiest))])
        cx, cy = query_sweeps[view // views_per_sweep]
        heading = estimator.headings[view]

        def near():
            a, d = heading + rng.uniform(-0.5, 0.5), rng.uniform(0.7, 3.5)
            return cx + d * np.cos(a), cy + d * np.sin(a)

        r = rng.random()
        src, sampler = None, near
        nearby = [o for o in movable_map if np.hypot(o.x - cx, o.y - cy) < NUDGE_RADIUS]
        if r < 0.45:
            key = f"person{n_people}"
            cls, parts = "person", models.person(rng, textures, key)
        elif r < 0.53 and nearby:
            # Nudged: a map object in view shifted a short way and turned (a chair pushed back), so
            # its features lie close to where the map has them (the paper's section 3 failure).
            src = nearby[int(rng.integers(len(nearby)))]

            def sampler(o=src):
                a, d = rng.uniform(0, 2 * np.pi), rng.uniform(*NUDGE_DISTANCE)
                return o.x + d * np.cos(a), o.y + d * np.sin(a)
        elif r < 0.6 and movable_map:
            src = movable_map[-1]                        # carried elsewhere, in front of this view
        elif r < 0.9:
            key = list(library)[int(rng.integers(len(library)))]
            cls, parts = library[key]
        else:
            cls = str(rng.choice(models.MOVABLE_CLASSES))
            key = f"new_{cls}{nid}"
            parts = models.MOVABLE_BUILDERS[cls](rng, textures, key)
        if src is not None:
            key, cls, parts = src.model, src.cls, library[src.model][1]
        taken = floor.taken
        if src is not None:                              # the object leaves its own place
            floor.taken = [t for t in taken if not t.equals(src.footprint())]
        res = try_place(floor, rng, parts, sampler, tries=20)
        sil = estimator.silhouette(res[3]) if res is not None else None
        if res is None or not (sil & ~occ).any():
            floor.taken = taken
            view_fails[view] += 1
            continue
        x, y, yaw, p, fp = res
        if src is not None:
            movable_map.remove(src)
            moved.append(src.instance)
        if cls == "person":
            n_people += 1
        floor.taken.append(fp)
        occ |= sil
        added.append(Placement(nid, cls, key, x, y, yaw, "moved" if src is not None else "added", p,
                               src.instance if src is not None else None))
        nid += 1
    return added, moved, occ.reshape(n_views, -1).mean(1)
