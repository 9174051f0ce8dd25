"""Textured triangle-mesh primitives (quads, boxes, cylinders, spheres) for the scene builder.

A `Part` is one textured mesh in world coordinates (metres, z up, floor at z = 0). UVs are in
texture repeats: a texture tiles with `wrap_mode = repeat` in the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Part:
    """One textured mesh. vertices (V, 3) m, faces (F, 3) int, uv (V, 2) texture repeats."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: str
    emissive: float = 0.0

    def transformed(self, yaw: float = 0.0, offset=(0.0, 0.0, 0.0)) -> "Part":
        """Rotates by `yaw` (rad) about +z, then translates by `offset` (m)."""
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        v = self.vertices @ rot.T + np.asarray(offset, float)
        return Part(v, self.faces, self.uv, self.texture, self.emissive)


def quad(origin, axis_u, axis_v, texture: str, tile=(1.0, 1.0), emissive: float = 0.0) -> Part:
    """Rectangle origin + a*axis_u + b*axis_v, a, b in [0, 1]; one texture repeat per `tile` metres.

    `tile` None on an axis stretches the texture once over that side.
    """
    o, u, v = (np.asarray(a, float) for a in (origin, axis_u, axis_v))
    verts = np.stack([o, o + u, o + u + v, o + v])
    lu, lv = np.linalg.norm(u), np.linalg.norm(v)
    su = 1.0 if tile[0] is None else lu / tile[0]
    sv = 1.0 if tile[1] is None else lv / tile[1]
    # Image rows run downwards: v texture coordinate 0 at the top edge (o + v).
    uv = np.array([[0, 0], [su, 0], [su, sv], [0, sv]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return Part(verts, faces, uv, texture, emissive)


def box(size, center=(0.0, 0.0), z0: float = 0.0, texture: str | dict = "wood",
        tile=(1.0, 1.0), bottom: bool = False) -> list[Part]:
    """Axis-aligned box of `size` (sx, sy, sz) m standing on z0, centred at `center` (x, y).

    `texture` is one name or a dict with keys among front (-y), back (+y), left (-x),
    right (+x), top, bottom and "default"; a face's texture is stretched when its key is given
    in the dict, tiled otherwise.
    """
    sx, sy, sz = size
    x0, y0 = center[0] - sx / 2, center[1] - sy / 2
    tex = texture if isinstance(texture, dict) else {"default": texture}
    faces = {
        "front": ((x0, y0, z0 + sz), (sx, 0, 0), (0, 0, -sz)),
        "back": ((x0 + sx, y0 + sy, z0 + sz), (-sx, 0, 0), (0, 0, -sz)),
        "left": ((x0, y0 + sy, z0 + sz), (0, -sy, 0), (0, 0, -sz)),
        "right": ((x0 + sx, y0, z0 + sz), (0, sy, 0), (0, 0, -sz)),
        "top": ((x0, y0 + sy, z0 + sz), (sx, 0, 0), (0, -sy, 0)),
    }
    if bottom:
        faces["bottom"] = ((x0, y0, z0), (sx, 0, 0), (0, sy, 0))
    parts = []
    for name, (o, u, v) in faces.items():
        if name in tex:
            parts.append(quad(o, u, v, tex[name], tile=(None, None)))
        else:
            parts.append(quad(o, u, v, tex["default"], tile=tile))
    return parts


def cylinder(radius: float, height: float, center=(0.0, 0.0), z0: float = 0.0, texture: str = "metal",
             segments: int = 16, radius_y: float | None = None, caps: bool = True) -> Part:
    """Vertical (elliptic) cylinder; the texture wraps once around and once up the side."""
    ry = radius if radius_y is None else radius_y
    a = np.linspace(0, 2 * np.pi, segments + 1)
    ring = np.stack([center[0] + radius * np.cos(a), center[1] + ry * np.sin(a)], 1)
    bottom = np.column_stack([ring, np.full(len(a), z0)])
    top = np.column_stack([ring, np.full(len(a), z0 + height)])
    verts = np.vstack([top, bottom])
    uv = np.vstack([np.column_stack([a / (2 * np.pi), np.zeros_like(a)]),
                    np.column_stack([a / (2 * np.pi), np.ones_like(a)])])
    n = len(a)
    faces = [[i, i + 1, n + i + 1] for i in range(segments)] + [[i, n + i + 1, n + i] for i in range(segments)]
    if caps:
        ct, cb = len(verts), len(verts) + 1
        verts = np.vstack([verts, [center[0], center[1], z0 + height], [center[0], center[1], z0]])
        uv = np.vstack([uv, [0.5, 0.5], [0.5, 0.5]])
        faces += [[ct, i + 1, i] for i in range(segments)] + [[cb, n + i, n + i + 1] for i in range(segments)]
    return Part(verts, np.asarray(faces), uv, texture)


def sphere(radius: float, center=(0.0, 0.0, 0.0), texture: str = "skin", rings: int = 10,
           segments: int = 16, scale=(1.0, 1.0, 1.0)) -> Part:
    """UV sphere (optionally an ellipsoid by `scale`)."""
    th = np.linspace(0, np.pi, rings + 1)
    ph = np.linspace(0, 2 * np.pi, segments + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P) * scale[0], np.sin(T) * np.sin(P) * scale[1], np.cos(T) * scale[2]], -1)
    verts = (radius * v).reshape(-1, 3) + np.asarray(center, float)
    uv = np.stack([P / (2 * np.pi), T / np.pi], -1).reshape(-1, 2)
    m = segments + 1
    faces = []
    for i in range(rings):
        for j in range(segments):
            a, b = i * m + j, (i + 1) * m + j
            faces += [[a, b, b + 1], [a, b + 1, a + 1]]
    return Part(verts, np.asarray(faces), uv, texture)


def merge(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    """All vertices (V, 3) and faces (F, 3) of `parts` in one mesh (for collision and export)."""
    verts, faces, off = [], [], 0
    for p in parts:
        verts.append(p.vertices)
        faces.append(p.faces + off)
        off += len(p.vertices)
    return np.vstack(verts), np.vstack(faces)
