"""Mitsuba 3 scene and camera rendering: RGB, z-depth and instance ids from one pinhole camera.

Rays are generated here from the intrinsics K and the world-to-camera pose (R, t), so the
images follow the library's conventions exactly (OpenCV axes, pixel centres at integer
coordinates). Mitsuba/Dr.Jit does the ray tracing, texture lookups and shadow rays; shading is
direct lighting from point lights (with hard shadows), an ambient term and emissive lamp
panels. No random sampling is used, so renders are bit-for-bit reproducible; anti-aliasing is
a fixed `supersample` x `supersample` grid of sub-pixel rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dinloc_jax.rendering.mesh import camera_rays, init_mitsuba  # noqa: F401  (shared with the library)


@dataclass
class Shape:
    """One mesh for the renderer. vertices (V, 3) m, faces (F, 3), uv (V, 2), texture: linear RGB
    (h, w, 3) float32; instance id (0 = background) and emission (radiance, 0 = lit surface)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    instance: int = 0
    emissive: float = 0.0


@dataclass
class PointLight:
    position: np.ndarray  # (3,) m
    intensity: float      # W/sr (radiance scale)
    space: int            # index of the room it lights


class SceneRenderer:
    """A Mitsuba scene plus the lighting model; renders views for given K, R, t.

    spaces: list of (x0, y0, x1, y1) rectangles; a surface point is lit by the lights of the
    space that contains it (walls block the others anyway; this saves shadow rays).
    """

    def __init__(self, shapes: list[Shape], lights: list[PointLight], spaces: list[tuple], ambient: float = 0.12):
        self.build_args = (shapes, lights, spaces, ambient)     # what a Ray worker rebuilds the scene from
        init_mitsuba()
        import drjit as dr
        import mitsuba as mi

        self.mi, self.dr = mi, dr
        scene = {"type": "scene"}
        bsdf_cache: dict[int, object] = {}
        for k, s in enumerate(shapes):
            m = mi.Mesh(f"shape{k}", len(s.vertices), len(s.faces), has_vertex_texcoords=True)
            p = mi.traverse(m)
            p["vertex_positions"] = mi.Float(np.asarray(s.vertices, np.float32).ravel())
            p["faces"] = mi.UInt32(np.asarray(s.faces, np.uint32).ravel())
            p["vertex_texcoords"] = mi.Float(np.asarray(s.uv, np.float32).ravel())
            p.update()
            m.add_attribute("vertex_instance", 1, mi.Float(np.full(len(s.vertices), s.instance, np.float32)))
            m.add_attribute("vertex_emission", 1, mi.Float(np.full(len(s.vertices), s.emissive, np.float32)))
            key = id(s.texture)
            if key not in bsdf_cache:
                bsdf_cache[key] = mi.load_dict({     # a copy: arrays from Ray's object store are read-only
                    "type": "diffuse",
                    "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(np.array(s.texture, np.float32, order="C")),
                                    "raw": True, "wrap_mode": "repeat", "filter_type": "bilinear"}})
            m.set_bsdf(bsdf_cache[key])
            scene[f"shape{k}"] = m
        self.scene = mi.load_dict(scene)
        self.ambient = ambient
        self.spaces = [tuple(map(float, s)) for s in spaces]
        per_space = [[l for l in lights if l.space == i] for i in range(len(spaces))]
        self.slots = max(1, max(len(p) for p in per_space))
        pos = np.zeros((len(spaces) + 1, self.slots, 3), np.float32)
        inten = np.zeros((len(spaces) + 1, self.slots), np.float32)
        for i, ls in enumerate(per_space):
            for j, l in enumerate(ls):
                pos[i, j], inten[i, j] = l.position, l.intensity
        self._light_pos = mi.Float(pos.ravel())
        self._light_int = mi.Float(inten.ravel())

    def _rays(self, K, poses, width: int, height: int, offsets):
        return camera_rays(K, poses, width, height, offsets)

    def _space_index(self, p):
        mi, dr = self.mi, self.dr
        idx = mi.UInt32(len(self.spaces))
        for i in reversed(range(len(self.spaces))):
            x0, y0, x1, y1 = self.spaces[i]
            m = 0.2
            inside = (p.x >= x0 - m) & (p.x <= x1 + m) & (p.y >= y0 - m) & (p.y <= y1 + m)
            idx = dr.select(inside, mi.UInt32(i), idx)
        return idx

    def _shade(self, ray):
        mi, dr = self.mi, self.dr
        si = self.scene.ray_intersect(ray)
        valid = si.is_valid()
        albedo = si.bsdf().eval_diffuse_reflectance(si, valid)
        emission = si.shape.eval_attribute_1("vertex_emission", si, valid)
        n = mi.Vector3f(si.n)
        n = dr.select(dr.dot(n, ray.d) > 0, -n, n)
        space = self._space_index(si.p)
        radiance = albedo * self.ambient
        for j in range(self.slots):
            idx = space * self.slots + j
            lp = dr.gather(mi.Point3f, self._light_pos, idx, valid)
            li = dr.gather(mi.Float, self._light_int, idx, valid)
            to_l = lp - si.p
            dist2 = dr.squared_norm(to_l)
            cos = dr.maximum(dr.dot(n, to_l) * dr.rsqrt(dist2), 0.0)
            active = valid & (cos > 0) & (li > 0)
            blocked = self.scene.ray_test(si.spawn_ray_to(lp), active)
            lit = active & ~blocked
            radiance += dr.select(lit, albedo * (li * cos / (dist2 * dr.pi)), mi.Color3f(0.0))
        radiance = dr.select(emission > 0, mi.Color3f(emission), radiance)
        return dr.select(valid, radiance, mi.Color3f(0.0))

    # -- public -----------------------------------------------------------------------------
    def _geometry(self, K, poses, width, height):
        ray, norm = self._rays(K, poses, width, height, [(0.0, 0.0)])
        si = self.scene.ray_intersect(ray)
        valid = si.is_valid()
        depth = self.dr.select(valid, si.t / norm, 0.0)
        inst = si.shape.eval_attribute_1("vertex_instance", si, valid)
        return depth, inst

    @staticmethod
    def _to_numpy_geometry(depth, inst, n, width, height):
        return (np.asarray(depth, np.float32).reshape(n, height, width),
                np.rint(np.asarray(inst)).astype(np.int32).reshape(n, height, width))

    def cast_views(self, K, poses, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Geometry at pixel centres of every view: z-depth (V, H, W) float32 m (0 where
        nothing is hit) and instance ids (V, H, W) int32. Mitsuba's ray distance is converted
        to depth along the optical axis: z = distance / |K^-1 (u, v, 1)|."""
        depth, inst = self._geometry(K, poses, width, height)
        self.dr.eval(depth, inst)
        return self._to_numpy_geometry(depth, inst, len(poses), width, height)

    def cast(self, K, R, t, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """`cast_views` for one view: depth (H, W), ids (H, W)."""
        d, i = self.cast_views(K, [(R, t)], width, height)
        return d[0], i[0]

    def render_views(self, K, poses, width: int, height: int, supersample: int = 2, exposure: float = 1.0):
        """RGB (V, H, W, 3) uint8 (sRGB), z-depth (V, H, W) float32 m, instance ids (V, H, W)
        int32 for the views `poses` [(R, t)], traced as one kernel. RGB averages
        `supersample`^2 sub-pixel rays on a regular grid; depth and ids are at pixel centres."""
        s, n = supersample, len(poses)
        offs = [((i + 0.5) / s - 0.5, (j + 0.5) / s - 0.5) for j in range(s) for i in range(s)]
        ray, _ = self._rays(K, poses, width, height, offs)
        rad = self._shade(ray)
        depth, inst = self._geometry(K, poses, width, height)
        self.dr.eval(rad, depth, inst)
        lin = np.stack([np.asarray(rad[i]) for i in range(3)], -1).reshape(n, len(offs), height, width, 3)
        lin = lin.mean(1) * exposure
        srgb = np.where(lin <= 0.0031308, lin * 12.92, 1.055 * np.clip(lin, 0, None) ** (1 / 2.4) - 0.055)
        rgb = np.clip(np.rint(srgb * 255.0), 0, 255).astype(np.uint8)
        return (rgb, *self._to_numpy_geometry(depth, inst, n, width, height))

    def render(self, K, R, t, width: int, height: int, supersample: int = 2, exposure: float = 1.0):
        """`render_views` for one view: rgb (H, W, 3), depth (H, W), ids (H, W)."""
        rgb, d, i = self.render_views(K, [(R, t)], width, height, supersample, exposure)
        return rgb[0], d[0], i[0]
