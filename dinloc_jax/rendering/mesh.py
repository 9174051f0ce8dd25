"""The map-mesh renderer the pipeline and refinement use (Mitsuba 3), and the camera-ray kernel
it shares with the dataset generator (`render/` imports it from here; the library never imports
`render/`).

A view is a ray cast from K and the world-to-camera pose (R, t) in the library's conventions
(OpenCV axes, pixel centres at integers) plus a barycentric lookup of the colour stored at the
mesh vertices (it already holds the lighting of the map images); no sampling, reproducible.
Mitsuba and Dr.Jit are imported lazily: they take seconds to load and only rendering needs them.
"""

from __future__ import annotations

import os

import numpy as np

_LLVM_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1", "/usr/lib/aarch64-linux-gnu/libLLVM.so.19.1")


def init_mitsuba(variant: str | None = None) -> str:
    """Selects the Mitsuba variant: `llvm_ad_rgb` when LLVM 19 is found, else `scalar_rgb`."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        for path in _LLVM_CANDIDATES:
            if os.path.exists(path):
                os.environ["DRJIT_LIBLLVM_PATH"] = path
                break
    import mitsuba as mi

    if variant is None:
        variant = "llvm_ad_rgb" if "DRJIT_LIBLLVM_PATH" in os.environ else "scalar_rgb"
    if mi.variant() != variant:
        mi.set_variant(variant)
    return variant


def camera_rays(K, poses, width: int, height: int, offsets):
    """World rays for every view in `poses` [(R, t)], sub-pixel offset (S, 2) and pixel
    (view-major, then offset, then row-major pixel), generated inside the Dr.Jit kernel.
    Returns the rays and |K^-1 (u, v, 1)| per ray. Camera parameters are gathered from
    arrays, so one compiled kernel serves every pose and batch of the same size class."""
    import drjit as dr
    import mitsuba as mi

    offsets = np.asarray(offsets, np.float32).reshape(-1, 2)
    n_pix, n_off = width * height, len(offsets)
    idx = dr.arange(mi.UInt32, n_pix * n_off * len(poses))
    view, rest = idx // (n_pix * n_off), idx % (n_pix * n_off)
    sample, pix = rest // n_pix, rest % n_pix
    u = mi.Float(pix % width) + dr.gather(mi.Float, mi.Float(offsets[:, 0]), sample)
    v = mi.Float(pix // width) + dr.gather(mi.Float, mi.Float(offsets[:, 1]), sample)
    Kinv = np.linalg.inv(np.asarray(K, float))
    # Per view: R^T K^-1 (9 values, row-major) and the camera centre C (3 values).
    M = np.stack([np.asarray(R, float).T @ Kinv for R, _ in poses]).reshape(-1).astype(np.float32)
    C = np.stack([-np.asarray(R, float).T @ np.asarray(t, float) for R, t in poses]).reshape(-1).astype(np.float32)
    M, C = mi.Float(M), mi.Float(C)
    m = [dr.gather(mi.Float, M, view * 9 + k) for k in range(9)]
    d = [m[3 * i] * u + m[3 * i + 1] * v + m[3 * i + 2] for i in range(3)]
    # |K^-1 (u, v, 1)| = |R^T K^-1 (u, v, 1)| since R is a rotation.
    norm = dr.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    o = mi.Point3f(*[dr.gather(mi.Float, C, view * 3 + k) for k in range(3)])
    return mi.Ray3f(o, mi.Vector3f(d[0] / norm, d[1] / norm, d[2] / norm)), norm


class ColoredMeshRenderer:
    """vertices (V, 3) m, faces (F, 3), colours (V, 3) uint8 sRGB."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray):
        if len(faces) == 0:
            raise ValueError("cannot render an empty mesh (no faces)")
        init_mitsuba()
        import mitsuba as mi

        self.mi = mi
        mesh = mi.Mesh("map", len(vertices), len(faces))
        p = mi.traverse(mesh)
        p["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
        p["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
        p.update()
        mesh.add_attribute("vertex_color", 3, mi.Float((np.asarray(colors, np.float32) / 255.0).ravel()))
        self.scene = mi.load_dict({"type": "scene", "map": mesh})

    def render_views(self, K, poses, width: int, height: int, supersample: int = 1
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rgb (V, H, W, 3) uint8, depth (V, H, W) float32 m (0 = no geometry) and valid
        (V, H, W) bool for the world-to-camera `poses` [(R, t)], traced as one kernel."""
        import drjit as dr

        mi, n, s = self.mi, len(poses), supersample
        offs = [((i + 0.5) / s - 0.5, (j + 0.5) / s - 0.5) for j in range(s) for i in range(s)]
        ray, norm = camera_rays(K, poses, width, height, offs)
        si = self.scene.ray_intersect(ray)
        valid = si.is_valid()
        col = si.shape.eval_attribute_3("vertex_color", si, valid)
        col = dr.select(valid, col, mi.Color3f(0.0))
        depth = dr.select(valid, si.t / norm, 0.0)
        dr.eval(col, depth, valid)
        rgb = np.stack([np.asarray(col[i]) for i in range(3)], -1).reshape(n, len(offs), height, width, 3).mean(1)
        depth = np.asarray(depth, np.float32).reshape(n, len(offs), height, width)[:, 0]
        ok = np.asarray(valid).reshape(n, len(offs), height, width).all(1)
        return np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8), depth, ok
