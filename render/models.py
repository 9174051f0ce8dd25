"""Object models built from textured primitives, in local coordinates (floor at z = 0, centred
on the origin, front facing -y).

Movable models (class in `MOVABLE_CLASSES`): person (dynamic), chair, box, table, trolley
(unknown/movable). Static furniture: desk, shelf, cabinet with TV, poster. Each builder takes an
`rng` for its proportions and the names of the textures it uses; textures are registered in
the `textures` dict passed in (name -> sRGB (H, W, 3) array).
"""

from __future__ import annotations

import numpy as np

from render import textures as tx
from render.primitives import Part, box, cylinder, sphere

CLASSES = {"person": "dynamic", "chair": "unknown", "box": "unknown", "table": "unknown",
           "trolley": "unknown", "tv": "static"}
MOVABLE_CLASSES = ("chair", "box", "table", "trolley")


def _tex(textures: dict, name: str, make) -> str:
    if name not in textures:
        textures[name] = make()
    return name


def person(rng: np.random.Generator, textures: dict, key: str) -> list[Part]:
    """A standing person ~1.6-1.9 m tall: legs, torso, arms, head with hair, shoes."""
    h = rng.uniform(1.6, 1.9)
    s = h / 1.75
    shirt = _tex(textures, f"{key}_shirt", lambda: tx.fabric(rng))
    trousers = _tex(textures, f"{key}_trousers", lambda: tx.fabric(rng) * 0.6)
    skin_c = rng.choice([[0.87, 0.69, 0.56], [0.6, 0.42, 0.3], [0.36, 0.24, 0.17], [0.95, 0.8, 0.7]])
    skin = _tex(textures, f"{key}_skin", lambda: tx.plain(rng, skin_c, 16, 0.03))
    hair = _tex(textures, f"{key}_hair", lambda: tx.plain(rng, rng.uniform(0.02, 0.35) * np.ones(3), 16, 0.05))
    shoe = _tex(textures, "shoe_black", lambda: tx.plain(rng, (0.05, 0.05, 0.05), 16))
    leg_h, torso_h = 0.82 * s, 0.6 * s
    parts = [
        cylinder(0.075 * s, leg_h, (-0.1 * s, 0), 0.06, trousers),
        cylinder(0.075 * s, leg_h, (0.1 * s, 0), 0.06, trousers),
        *box((0.12 * s, 0.26 * s, 0.06), (-0.1 * s, -0.04), 0.0, shoe),
        *box((0.12 * s, 0.26 * s, 0.06), (0.1 * s, -0.04), 0.0, shoe),
        cylinder(0.2 * s, torso_h, (0, 0), 0.06 + leg_h, shirt, radius_y=0.12 * s),
        cylinder(0.05 * s, 0.62 * s, (-0.25 * s, 0), 0.06 + leg_h - 0.05 * s, shirt),
        cylinder(0.05 * s, 0.62 * s, (0.25 * s, 0), 0.06 + leg_h - 0.05 * s, shirt),
        cylinder(0.05 * s, 0.1 * s, (0, 0), 0.06 + leg_h + torso_h, skin),
        sphere(0.11 * s, (0, 0, h - 0.12 * s), skin, scale=(0.85, 0.95, 1.1)),
        sphere(0.115 * s, (0, 0.015, h - 0.09 * s), hair, scale=(0.9, 0.95, 0.8)),
    ]
    return parts


def chair(rng: np.random.Generator, textures: dict, key: str) -> list[Part]:
    """Four-legged chair with an upholstered seat and backrest."""
    up = _tex(textures, f"{key}_fabric", lambda: tx.fabric(rng))
    metal = _tex(textures, "metal", lambda: tx.plain(rng, (0.55, 0.56, 0.6), 32, 0.05))
    w, d, sh = rng.uniform(0.42, 0.5), rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.48)
    parts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts += box((0.035, 0.035, sh), (sx * (w / 2 - 0.03), sy * (d / 2 - 0.03)), 0.0, metal)
    parts += box((w, d, 0.06), (0, 0), sh, up, tile=(0.5, 0.5), bottom=True)
    parts += box((w, 0.05, 0.45), (0, d / 2 - 0.025), sh + 0.06, up, tile=(0.5, 0.5))
    return parts


def cardboard_box(rng: np.random.Generator, textures: dict, key: str) -> list[Part]:
    """A cardboard box with printed labels (stack of one or two)."""
    label = _tex(textures, f"{key}_print", lambda: tx.printed_box(rng))
    size = (rng.uniform(0.4, 0.65), rng.uniform(0.35, 0.55), rng.uniform(0.35, 0.6))
    tex = {"front": label, "back": label, "left": label, "right": label, "top": label}
    parts = box(size, (0, 0), 0.0, tex)
    if rng.random() < 0.5:
        s2 = (size[0] * 0.8, size[1] * 0.8, size[2] * 0.7)
        parts += box(s2, (0.03, 0.0), size[2], tex)
    return parts


def table(rng: np.random.Generator, textures: dict, key: str, size=None) -> list[Part]:
    """A table with four legs; a few printed items on top."""
    top = _tex(textures, f"{key}_top", lambda: tx.wood(rng, base=rng.uniform(0.3, 0.7, 3)))
    metal = _tex(textures, "metal", lambda: tx.plain(rng, (0.55, 0.56, 0.6), 32, 0.05))
    sx, sy = size if size is not None else (rng.uniform(1.0, 1.5), rng.uniform(0.6, 0.8))
    hgt = 0.74
    parts = box((sx, sy, 0.04), (0, 0), hgt - 0.04, {"default": top, "top": top}, bottom=True)
    for ux in (-1, 1):
        for uy in (-1, 1):
            parts += box((0.05, 0.05, hgt - 0.04), (ux * (sx / 2 - 0.05), uy * (sy / 2 - 0.05)), 0.0, metal)
    book = _tex(textures, f"{key}_item", lambda: tx.printed_box(rng, 128))
    parts += box((0.3, 0.22, 0.05), (sx * 0.2, 0.0), hgt, {"default": book, "top": book})
    return parts


def trolley(rng: np.random.Generator, textures: dict, key: str) -> list[Part]:
    """A platform trolley with wheels, a push handle and printed boxes on it."""
    metal = _tex(textures, "metal_blue", lambda: tx.plain(rng, (0.15, 0.3, 0.6), 32, 0.05))
    rubber = _tex(textures, "shoe_black", lambda: tx.plain(rng, (0.05, 0.05, 0.05), 16))
    L, W = rng.uniform(0.8, 1.0), rng.uniform(0.5, 0.6)
    parts = box((L, W, 0.05), (0, 0), 0.12, metal, bottom=True)
    for ux in (-1, 1):
        for uy in (-1, 1):
            parts.append(cylinder(0.06, 0.04, (ux * (L / 2 - 0.08), uy * (W / 2 - 0.08)), 0.0, rubber, 10))
    for uy in (-1, 1):
        parts += box((0.03, 0.03, 0.9), (L / 2 - 0.02, uy * (W / 2 - 0.02)), 0.17, metal)
    parts += box((0.03, W, 0.03), (L / 2 - 0.02, 0), 1.07, metal)
    label = _tex(textures, f"{key}_print", lambda: tx.printed_box(rng))
    tex = {"front": label, "back": label, "left": label, "right": label, "top": label}
    parts += box((L * 0.45, W * 0.8, 0.35), (-L * 0.2, 0), 0.17, tex)
    parts += box((L * 0.35, W * 0.7, 0.3), (-L * 0.2, 0), 0.52, tex)
    return parts


MOVABLE_BUILDERS = {"person": person, "chair": chair, "box": cardboard_box, "table": table, "trolley": trolley}


def shelf(rng: np.random.Generator, textures: dict, width: float) -> list[Part]:
    """Bookshelf against a wall, front at -y: books on the front face, wooden carcass."""
    books = _tex(textures, f"books_{len(textures)}", lambda: tx.books(rng))
    wood = _tex(textures, "wood_dark", lambda: tx.wood(rng, base=(0.4, 0.26, 0.15)))
    return box((width, 0.35, rng.uniform(1.6, 2.0)), (0, 0), 0.0, {"default": wood, "front": books})


def cabinet(rng: np.random.Generator, textures: dict, width: float) -> list[Part]:
    """Low wooden cabinet with drawers."""
    wood = _tex(textures, "wood_light", lambda: tx.wood(rng, base=(0.7, 0.5, 0.3)))
    return box((width, 0.45, 0.8), (0, 0), 0.0, wood, tile=(0.6, 0.4))


def tv(rng: np.random.Generator, textures: dict, z0: float) -> list[Part]:
    """Flat TV on a stand: the screen shows a photo (an instance of the static class `tv`)."""
    scr = _tex(textures, f"screen_{len(textures)}", lambda: tx.screen(rng))
    black = _tex(textures, "tv_black", lambda: tx.plain(rng, (0.03, 0.03, 0.03), 16))
    w = rng.uniform(0.9, 1.2)
    return box((w, 0.06, w * 0.58), (0, 0), z0 + 0.05, {"default": black, "front": scr}) + \
        box((0.25, 0.2, 0.05), (0, 0), z0, black)


def desk(rng: np.random.Generator, textures: dict, key: str) -> list[Part]:
    """Office desk (static furniture): a table with a monitor-like box and books."""
    parts = table(rng, textures, key, size=(rng.uniform(1.2, 1.6), 0.7))
    black = _tex(textures, "tv_black", lambda: tx.plain(rng, (0.03, 0.03, 0.03), 16))
    scr = _tex(textures, f"monitor_{len(textures)}", lambda: tx.screen(rng))
    parts += box((0.55, 0.04, 0.35), (-0.2, 0.15), 0.82, {"default": black, "front": scr})
    parts += box((0.06, 0.06, 0.08), (-0.2, 0.17), 0.74, black)
    return parts
