"""Floor plan of the procedural indoor space: rooms and a corridor joined by doors, walls with
door openings, static furniture against the walls, posters, ceiling lights and the sweep
(scanner) positions.

World frame: metres, z up, floor at z = 0. Spaces are axis-aligned rectangles; walls are
single-sided quads facing into their space (two spaces sharing a wall each get their own face,
`WALL` metres apart), so each side of a wall has its own texture.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Point
from shapely.geometry import box as sbox
from shapely.ops import unary_union

from render import models
from render import textures as tx
from render.primitives import Part, quad

WALL = 0.1          # wall thickness, m
DOOR_W, DOOR_H = 0.9, 2.1


@dataclass
class Space:
    name: str
    x0: float
    y0: float
    x1: float
    y1: float
    height: float
    kind: str  # "room" | "corridor"

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin

    @property
    def polygon(self):
        return sbox(self.x0, self.y0, self.x1, self.y1)


@dataclass
class Door:
    """Opening in the wall between two spaces. `axis` "x": the wall runs along x at y = `at`."""

    axis: str
    at: float
    c0: float
    c1: float


@dataclass
class Layout:
    spaces: list[Space]
    doors: list[Door]
    parts: list[Part] = field(default_factory=list)          # static background geometry
    tvs: list[list[Part]] = field(default_factory=list)      # static instances of class "tv"
    footprints: list = field(default_factory=list)           # shapely polygons of furniture
    lights: list[tuple[np.ndarray, float, int]] = field(default_factory=list)  # (pos, intensity, space)
    sweeps: list[tuple[float, float]] = field(default_factory=list)
    sweep_space: list[int] = field(default_factory=list)

    @property
    def free_area(self):
        """Floor area where objects may stand: spaces minus furniture, away from doors."""
        inner = unary_union([s.polygon.buffer(-0.05) for s in self.spaces])
        blocked = unary_union(self.footprints + [self.door_zone(d) for d in self.doors])
        return inner.difference(blocked)

    @staticmethod
    def door_zone(d: Door):
        """Keep-clear rectangle in front of and behind a door."""
        if d.axis == "x":
            return sbox(d.c0 - 0.1, d.at - 0.8, d.c1 + 0.1, d.at + 0.8)
        return sbox(d.at - 0.8, d.c0 - 0.1, d.at + 0.8, d.c1 + 0.1)


def plan(preset: dict, rng: np.random.Generator) -> tuple[list[Space], list[Door]]:
    """Spaces and doors: a corridor along x with rooms above and below it (or one room)."""
    H = preset["height"]
    rooms = preset["rooms"]
    if preset.get("corridor") is None:
        w, d = rooms[0]
        return [Space("room0", 0.0, 0.0, w, d, H, "room")], []
    L, cw = preset["corridor"]
    spaces = [Space("corridor", 0.0, 0.0, L, cw, H, "corridor")]
    doors = []
    xa = xb = 0.0
    for i, (w, d) in enumerate(rooms):
        above = i % 2 == 0
        x0 = xa if above else xb
        x1 = min(x0 + w, L)
        if above:
            s = Space(f"room{i}", x0, cw + WALL, x1, cw + WALL + d, H, "room")
            xa = x1 + WALL
            at = cw + WALL / 2
        else:
            s = Space(f"room{i}", x0, -WALL - d, x1, -WALL, H, "room")
            xb = x1 + WALL
            at = -WALL / 2
        spaces.append(s)
        c = rng.uniform(x0 + 0.8, x1 - 0.8 - DOOR_W)
        doors.append(Door("x", at, c, c + DOOR_W))
    return spaces, doors


def _wall_openings(space: Space, doors: list[Door], side: str) -> list[tuple[float, float]]:
    """Door intervals along one wall of `space` (side in -y, +y, -x, +x)."""
    out = []
    for d in doors:
        if side in ("-y", "+y") and d.axis == "x":
            y = space.y0 if side == "-y" else space.y1
            if abs(d.at - y) <= WALL and space.x0 <= d.c0 <= space.x1:
                out.append((d.c0, d.c1))
        if side in ("-x", "+x") and d.axis == "y":
            x = space.x0 if side == "-x" else space.x1
            if abs(d.at - x) <= WALL and space.y0 <= d.c0 <= space.y1:
                out.append((d.c0, d.c1))
    return sorted(out)


def _wall_frame(space: Space, side: str):
    """Start point, unit direction along the wall (space on the left when seen from inside), length."""
    if side == "-y":
        return np.array([space.x0, space.y0]), np.array([1.0, 0.0]), space.x1 - space.x0
    if side == "+y":
        return np.array([space.x1, space.y1]), np.array([-1.0, 0.0]), space.x1 - space.x0
    if side == "-x":
        return np.array([space.x0, space.y1]), np.array([0.0, -1.0]), space.y1 - space.y0
    return np.array([space.x1, space.y0]), np.array([0.0, 1.0]), space.y1 - space.y0


def _to_wall_coord(space: Space, side: str, c: float) -> float:
    """Distance along the wall (from `_wall_frame`'s start) of the world coordinate `c`."""
    return {"-y": c - space.x0, "+y": space.x1 - c, "-x": space.y1 - c, "+x": c - space.y0}[side]


def _wall_texture(rng, textures: dict, kind: str, i: int) -> tuple[str, tuple]:
    if kind == "corridor":
        return "paint_corridor", (2.0, 2.0)
    r = rng.random()
    if r < 0.4:
        name = f"paint_{i}"
        textures[name] = tx.plaster(rng, rng.uniform(0.7, 0.95, 3))
        return name, (2.0, 2.0)
    if r < 0.6:
        name = f"wallpaper_{i}"
        textures[name] = tx.wallpaper(rng)
        return name, (0.8, 0.8)
    if r < 0.8:
        name = f"bricks_{i}"
        textures[name] = tx.bricks(rng, rng.uniform(0.4, 0.7, 3) * [1.0, 0.6, 0.5])
        return name, (1.2, 0.6)
    name = f"walltiles_{i}"
    textures[name] = tx.tiles(rng, rng.uniform(0.6, 0.95, 3), n=4)
    return name, (0.8, 0.8)


def build(preset: dict, rng: np.random.Generator, textures: dict) -> Layout:
    """Builds the static space: geometry, furniture, lights and sweep positions."""
    spaces, doors = plan(preset, rng)
    lay = Layout(spaces, doors)
    textures.setdefault("paint_corridor", tx.plaster(rng, (0.86, 0.85, 0.8)))
    textures.setdefault("ceiling", tx.tiles(rng, (0.93, 0.93, 0.92), grout=(0.7, 0.7, 0.7), n=2, size=128))
    textures.setdefault("lamp", np.ones((4, 4, 3), np.float32))
    textures.setdefault("door_leaf", tx.wood(rng, base=(0.55, 0.4, 0.3), planks=1))
    textures.setdefault("floor_corridor", tx.tiles(rng, (0.55, 0.55, 0.5), n=4))
    floor_kinds = [lambda: tx.wood(rng), lambda: tx.carpet(rng, rng.uniform(0.2, 0.6, 3)),
                   lambda: tx.tiles(rng, rng.uniform(0.4, 0.9, 3), n=rng.integers(3, 6))]
    H = preset["height"]
    for si, s in enumerate(spaces):
        sx, sy = s.x1 - s.x0, s.y1 - s.y0
        if s.kind == "corridor":
            floor = "floor_corridor"
        else:
            floor = f"floor_{si}"
            textures[floor] = floor_kinds[int(rng.integers(0, 3))]()
        lay.parts.append(quad((s.x0, s.y0, 0), (sx, 0, 0), (0, sy, 0), floor, tile=(1.2, 1.2)))
        lay.parts.append(quad((s.x0, s.y0, H), (0, sy, 0), (sx, 0, 0), "ceiling", tile=(1.2, 1.2)))
        wall_busy: dict[str, list] = {}
        for side in ("-y", "+y", "-x", "+x"):
            tex, tile = _wall_texture(rng, textures, s.kind, si * 4 + len(wall_busy))
            start, direc, length = _wall_frame(s, side)
            opens = [tuple(sorted((_to_wall_coord(s, side, a), _to_wall_coord(s, side, b))))
                     for a, b in _wall_openings(s, doors, side)]
            wall_busy[side] = [(a - 0.15, b + 0.15) for a, b in opens]
            cuts = [0.0] + [c for ab in opens for c in ab] + [length]
            for k in range(0, len(cuts), 2):
                a, b = cuts[k], cuts[k + 1]
                if b - a > 1e-3:
                    o = np.r_[start + a * direc, H]
                    lay.parts.append(quad(o, np.r_[(b - a) * direc, 0], (0, 0, -H), tex, tile))
            for a, b in opens:
                o = np.r_[start + a * direc, H]
                lay.parts.append(quad(o, np.r_[(b - a) * direc, 0], (0, 0, -(H - DOOR_H)), tex, tile))
                normal = np.array([-direc[1], direc[0]])   # into the space
                for c in (a, b):   # jambs and head through the wall thickness
                    p = np.r_[start + c * direc, 0]
                    lay.parts.append(quad(p, np.r_[-normal * WALL, 0], (0, 0, DOOR_H), "door_leaf", (None, None)))
                p = np.r_[start + a * direc, DOOR_H]
                lay.parts.append(quad(p, np.r_[(b - a) * direc, 0], np.r_[-normal * WALL, 0], "door_leaf",
                                      (None, None)))
            if s.kind == "corridor":
                _fake_doors(lay, s, side, start, direc, length, wall_busy[side])
        if s.kind == "room":
            _furnish(lay, s, si, rng, textures, wall_busy)
        _lights(lay, s, si)
    _sweeps(lay, preset, rng)
    return lay


def _fake_doors(lay, s, side, start, direc, length, busy):
    """Closed doors at a regular pitch along corridor walls: repetitive structure on purpose."""
    if length < 3:
        return
    normal = np.array([-direc[1], direc[0]])
    for c in np.arange(1.2, length - 1.2, 3.0):
        if any(a - 0.1 < c + DOOR_W and c < b + 0.1 for a, b in busy):
            continue
        o = np.r_[start + c * direc + normal * 0.01, DOOR_H]
        lay.parts.append(quad(o, np.r_[DOOR_W * direc, 0], (0, 0, -DOOR_H), "door_leaf", (None, None)))
        busy.append((c, c + DOOR_W))


def _free_interval(busy, length, width, rng, tries=30):
    for _ in range(tries):
        a = rng.uniform(0.2, max(0.21, length - width - 0.2))
        if a + width > length - 0.1:
            continue
        if all(a + width < lo or a > hi for lo, hi in busy):
            return a
    return None


def _place_along_wall(s, side, a, width, parts, depth):
    """Stands furniture (built centred, front facing local -y) against a wall, its left end at
    distance `a` along the wall, its front facing into the room."""
    start, direc, _ = _wall_frame(s, side)
    normal = np.array([-direc[1], direc[0]])             # into the space
    yaw = np.arctan2(direc[1], direc[0]) + np.pi         # local -y -> normal
    centre = start + (a + width / 2) * direc + normal * (depth / 2 + 0.02)
    return [p.transformed(yaw, np.r_[centre, 0]) for p in parts]


def _footprint(parts: list[Part]):
    from shapely.geometry import MultiPoint
    v = np.vstack([p.vertices[:, :2] for p in parts])
    return MultiPoint(v).convex_hull


def _furnish(lay, s, si, rng, textures, busy):
    """Shelves, cabinet with a TV, desks and posters against the room's walls."""
    sides = ["-y", "+y", "-x", "+x"]
    rng.shuffle(sides)
    plan_ = ["shelf", "cabinet_tv", "desk", "shelf"]
    for side, item in zip(sides, plan_):
        _, _, length = _wall_frame(s, side)
        width = {"shelf": rng.uniform(1.0, 1.8), "cabinet_tv": rng.uniform(1.2, 1.6), "desk": 1.5}[item]
        a = _free_interval(busy[side], length, width, rng)
        if a is None:
            continue
        if item == "shelf":
            parts, depth = models.shelf(rng, textures, width), 0.35
        elif item == "cabinet_tv":
            parts, depth = models.cabinet(rng, textures, width), 0.45
        else:
            parts, depth = models.desk(rng, textures, f"desk{si}{side}"), 0.7
        placed = _place_along_wall(s, side, a, width, parts, depth)
        lay.parts += placed
        lay.footprints.append(_footprint(placed))
        busy[side].append((a, a + width))
        if item == "cabinet_tv":
            lay.tvs.append(_place_along_wall(s, side, a, width, models.tv(rng, textures, 0.8), depth))
    for side in sides:   # posters on free wall stretches
        _, _, length = _wall_frame(s, side)
        for _ in range(int(rng.integers(1, 3))):
            img = tx.framed(tx.unique_print(rng, 256))
            w = rng.uniform(0.6, 1.0)
            h = w * img.shape[0] / img.shape[1]
            a = _free_interval(busy[side], length, w, rng)
            if a is None:
                continue
            name = f"poster_{len(textures)}"
            textures[name] = img
            start, direc, _ = _wall_frame(s, side)
            normal = np.array([-direc[1], direc[0]])
            z1 = rng.uniform(1.9, 2.2)
            o = np.r_[start + a * direc + normal * 0.01, z1]
            lay.parts.append(quad(o, np.r_[w * direc, 0], (0, 0, -h), name, (None, None)))
            busy[side].append((a, a + w))


def _lights(lay, s, si):
    """Point lights on a ~2.5 m grid under the ceiling, each with a lamp panel above it."""
    nx = max(1, round((s.x1 - s.x0) / 2.5))
    ny = max(1, round((s.y1 - s.y0) / 2.5))
    for i in range(nx):
        for j in range(ny):
            x = s.x0 + (i + 0.5) * (s.x1 - s.x0) / nx
            y = s.y0 + (j + 0.5) * (s.y1 - s.y0) / ny
            z = s.height - 0.3
            lay.lights.append((np.array([x, y, z]), 4.0, si))
            lay.parts.append(quad((x - 0.3, y - 0.3, s.height - 0.01), (0, 0.6, 0), (0.6, 0, 0), "lamp",
                                  (None, None), emissive=1.0))


def _sweeps(lay: Layout, preset: dict, rng: np.random.Generator):
    """Scanner positions on a ~`spacing` m grid in every space, jittered, clear of furniture."""
    spacing = preset["sweep_spacing"]
    blocked = unary_union(lay.footprints) if lay.footprints else None
    for si, s in enumerate(lay.spaces):
        nx = max(1, int((s.x1 - s.x0 - 0.6) // spacing) + 1)
        ny = max(1, int((s.y1 - s.y0 - 0.6) // spacing) + 1)
        xs = (s.x0 + s.x1) / 2 + (np.arange(nx) - (nx - 1) / 2) * spacing
        ys = (s.y0 + s.y1) / 2 + (np.arange(ny) - (ny - 1) / 2) * spacing
        for x in xs:
            for y in ys:
                px, py = x + rng.uniform(-0.15, 0.15), y + rng.uniform(-0.15, 0.15)
                if not s.contains(px, py, margin=0.45):
                    continue
                if blocked is not None and blocked.distance(Point(px, py)) < 0.45:
                    continue
                lay.sweeps.append((float(px), float(py)))
                lay.sweep_space.append(si)
