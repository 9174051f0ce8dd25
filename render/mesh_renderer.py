"""Renders a vertex-coloured triangle mesh (the map's TSDF mesh) with Mitsuba 3: the colour
stored at the vertices is shown as is (it already holds the lighting of the map images), so
a view is a ray cast plus a barycentric colour lookup; no sampling, reproducible."""

from __future__ import annotations

import numpy as np

from render.mitsuba_scene import camera_rays, init_mitsuba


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
