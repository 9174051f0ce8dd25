"""Photometric pose refinement through Mitsuba's differentiable rendering (Dr.Jit), no lifting.

The map mesh is an area emitter whose radiance is its vertex colour (what `rendering` shows: the
colours already hold the map images' lighting), rendered by `direct_projective` with `sppi` 0
(no indirect-visibility sampling: on 2 cores it cost 16-55 s an iteration) and the film's
`sample_border` on. Mitsuba 3.9 cannot differentiate `sensor.to_world` (the contribution is not
attached to the AD graph), so a camera motion is rendered as the inverse motion of the geometry:
for T <- exp(delta) T (left update of the world-to-camera pose), the camera stays at T and every
vertex X moves to T^-1 exp(delta) T X, to first order X + R^T (w x (R X + t) + v) with
delta = (w, v), exact for derivatives at delta = 0. Cost: mean over kept query pixels of the
squared colour difference between the render and the query (resized to the render's size).
Area emitters shine on one side, so each face is turned towards the camera at the start pose.
"""


import os
import tempfile
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from dinloc_jax.geometry.camera import scale_intrinsics
from dinloc_jax.rendering.mesh import init_mitsuba


@dataclass(frozen=True)
class PhotometricConfig:
    """scale: render size / query size; spp: samples a pixel; iterations: Gauss-Newton steps
    (each: one render + 6 forward-mode derivative renders); damping: LM lambda on diag(J^T J)."""

    scale: float = 0.25
    spp: int = 8
    iterations: int = 8
    damping: float = 1e-2
    stop_m: float = 0.002
    stop_deg: float = 0.02


class PhotometricRefined(NamedTuple):
    """R (3, 3), t (3,) refined world-to-camera pose (float64); cost_before / cost_after the
    photometric cost at the input and the returned pose; steps accepted steps."""

    R: np.ndarray
    t: np.ndarray
    cost_before: float
    cost_after: float
    steps: int


class DifferentiableMeshRenderer:
    """vertices (V, 3) m, faces (F, 3), colours (V, 3) uint8; K (3, 3) of the query at `size`
    (W, H) px (square pixels); renders at `cfg.scale` x that size."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, K: np.ndarray,
                 size: tuple[int, int], cfg: PhotometricConfig = PhotometricConfig()):
        if len(faces) == 0:
            raise ValueError("DifferentiableMeshRenderer: cannot render an empty mesh (no faces)")
        if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0]:
            raise ValueError(f"DifferentiableMeshRenderer: needs square pixels, K has fx {K[0, 0]} != fy {K[1, 1]}")
        init_mitsuba()
        import drjit as dr
        import mitsuba as mi

        self.mi, self.dr, self.cfg = mi, dr, cfg
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        tri = self.vertices[self.faces]
        self._normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # pose-independent
        self._centroids = tri.mean(1)
        self._V = [mi.Float(self.vertices[:, j].astype(np.float32)) for j in range(3)]
        W, H = size
        self.size = (max(8, int(round(W * cfg.scale))), max(8, int(round(H * cfg.scale))))
        w, h = self.size
        self.K = scale_intrinsics(K, (W, H), (w, h))
        mesh = mi.Mesh("map", len(vertices), len(faces))
        p = mi.traverse(mesh)
        p["vertex_positions"] = mi.Float(self.vertices.astype(np.float32).ravel())
        p["faces"] = mi.UInt32(self.faces.astype(np.uint32).ravel())
        p.update()
        mesh.add_attribute("vertex_color", 3, mi.Float((np.asarray(colors, np.float32) / 255.0).ravel()))
        with tempfile.TemporaryDirectory() as tmp:        # an emitter is attached when a shape is loaded
            path = os.path.join(tmp, "map.ply")
            mesh.write_ply(path)
            self.scene = mi.load_dict({
                "type": "scene", "integrator": {"type": "direct_projective", "sppi": 0},
                "sensor": {"type": "perspective", "fov_axis": "x",
                           "fov": float(np.degrees(2 * np.arctan(w / 2 / self.K[0, 0]))),
                           # Mitsuba's offsets point the other way (measured against the ray-cast renderer)
                           "principal_point_offset_x": float(((w - 1) / 2 - self.K[0, 2]) / w),
                           "principal_point_offset_y": float(((h - 1) / 2 - self.K[1, 2]) / h),
                           "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"},
                                    "pixel_format": "rgb", "sample_border": True},
                           "sampler": {"type": "independent", "sample_count": cfg.spp}},
                "map": {"type": "ply", "filename": path,
                        "emitter": {"type": "area", "radiance": {"type": "mesh_attribute", "name": "vertex_color"}}}})
        self.params = mi.traverse(self.scene)

    def _place(self, R: np.ndarray, t: np.ndarray) -> None:
        """The sensor at the world-to-camera pose (R, t) (OpenCV axes) and every face turned to it."""
        mi = self.mi
        C = -R.T @ t
        self.params["sensor.to_world"] = mi.ScalarTransform4f().look_at(
            origin=C.tolist(), target=(C + R[2]).tolist(), up=(-R[1]).tolist())
        away = np.einsum("fi,fi->f", self._normals, C - self._centroids) < 0
        faces = self.faces.copy()
        faces[away] = faces[away][:, ::-1]
        self.params["map.faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
        self.params["map.vertex_positions"] = mi.Float(self.vertices.astype(np.float32).ravel())
        self.params.update()
        self._R = R
        Xc = self.vertices @ R.T + t                               # camera coordinates at the placed pose
        self._xc = [mi.Float(Xc[:, i].astype(np.float32)) for i in range(3)]

    def _moved_vertices(self, delta):
        """Vertex positions (Dr.Jit) after the geometry moves by T^-1 exp(delta) T, to first order."""
        mi, dr = self.mi, self.dr
        R, xc = self._R, self._xc
        w, v = delta[:3], delta[3:]
        cross = [w[1] * xc[2] - w[2] * xc[1], w[2] * xc[0] - w[0] * xc[2], w[0] * xc[1] - w[1] * xc[0]]
        d = [cross[i] + v[i] for i in range(3)]
        out = [self._V[j] + sum(float(R[i, j]) * d[i] for i in range(3)) for j in range(3)]
        return dr.ravel(mi.Point3f(*out))

    def render(self, R: np.ndarray, t: np.ndarray, seed: int = 0) -> np.ndarray:
        """(h, w, 3) float32 linear radiance (= vertex colour in [0, 1]) at the world-to-camera (R, t)."""
        self._place(np.asarray(R, np.float64), np.asarray(t, np.float64))
        return np.asarray(self.mi.render(self.scene, self.params, spp=self.cfg.spp, seed=seed), np.float32)

    def _target(self, query_rgb: np.ndarray, keep: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        w, h = self.size
        target = cv2.resize(np.asarray(query_rgb), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        if keep is None:
            weight = np.ones((h, w), np.float32)
        else:
            weight = (cv2.resize(np.asarray(keep, np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.99)
            weight = weight.astype(np.float32)
        return target, weight

    def cost_and_gradient(self, R: np.ndarray, t: np.ndarray, query_rgb: np.ndarray, keep: np.ndarray | None = None,
                          seed: int = 0) -> tuple[float, np.ndarray]:
        """The photometric cost at (R, t) against query_rgb (H, W, 3) uint8 (keep (H, W) bool:
        pixels that count; None: all) and its gradient (6,) with respect to delta = (w, v) of
        T <- exp(delta) T, by reverse-mode differentiation through the renderer."""
        mi, dr = self.mi, self.dr
        target, weight = self._target(query_rgb, keep)
        self._place(np.asarray(R, np.float64), np.asarray(t, np.float64))
        delta = [mi.Float(0.0) for _ in range(6)]
        for d in delta:
            dr.enable_grad(d)
        self.params["map.vertex_positions"] = self._moved_vertices(delta)
        self.params.update()
        img = mi.render(self.scene, self.params, spp=self.cfg.spp, seed=seed)
        wt = mi.TensorXf(np.repeat(weight[..., None], 3, -1))
        n = max(float(weight.sum()) * 3, 1.0)
        cost = dr.sum(wt * dr.square(img - mi.TensorXf(target)), axis=None) / n
        dr.backward(cost)
        grad = np.array([float(dr.grad(d)[0]) for d in delta])
        return float(np.asarray(cost).ravel()[0]), grad

    def _residual_and_jacobian(self, target, weight, seed):
        """Weighted residuals (P,) and their Jacobian (P, 6) at the placed pose: one primal render
        and six forward-mode derivative renders."""
        mi, dr = self.mi, self.dr
        sw = np.sqrt(np.repeat(weight[..., None], 3, -1)).ravel()
        img = np.asarray(mi.render(self.scene, self.params, spp=self.cfg.spp, seed=seed), np.float64).ravel()
        r = sw * (img - target.ravel())
        J = np.zeros((len(r), 6))
        for i in range(6):
            delta = [mi.Float(0.0) for _ in range(6)]
            dr.enable_grad(delta[i])
            self.params["map.vertex_positions"] = self._moved_vertices(delta)
            self.params.update()
            out = mi.render(self.scene, self.params, spp=self.cfg.spp, seed=seed)
            dr.forward(delta[i])
            J[:, i] = sw * np.asarray(dr.grad(out), np.float64).ravel()
        self.params["map.vertex_positions"] = mi.Float(self.vertices.astype(np.float32).ravel())
        self.params.update()
        return r, J


def refine_photometric(renderer: DifferentiableMeshRenderer, R: np.ndarray, t: np.ndarray, query_rgb: np.ndarray,
                       keep: np.ndarray | None = None, seed: int = 0) -> PhotometricRefined:
    """Levenberg-Marquardt on the photometric cost, each step's Jacobian by forward-mode
    differentiation through Mitsuba; a step is kept only if the cost (same sampler seed) drops."""
    cfg = renderer.cfg
    target, weight = renderer._target(query_rgb, keep)
    n = max(float(weight.sum()) * 3, 1.0)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    renderer._place(R, t)
    r, J = renderer._residual_and_jacobian(target, weight, seed)
    cost0 = cost = float(r @ r) / n
    lam, steps = cfg.damping, 0
    for _ in range(cfg.iterations):
        A = J.T @ J
        delta = -np.linalg.solve(A + lam * np.diag(np.diag(A)) + 1e-12 * np.eye(6), J.T @ r)
        from scipy.spatial.transform import Rotation

        dR = Rotation.from_rotvec(delta[:3]).as_matrix()
        R_new, t_new = dR @ R, dR @ t + delta[3:]
        renderer._place(R_new, t_new)
        r_new, J_new = renderer._residual_and_jacobian(target, weight, seed)
        c_new = float(r_new @ r_new) / n
        if c_new < cost:
            R, t, r, J, cost, lam, steps = R_new, t_new, r_new, J_new, c_new, lam * 0.3, steps + 1
            if np.linalg.norm(delta[3:]) < cfg.stop_m and np.degrees(np.linalg.norm(delta[:3])) < cfg.stop_deg:
                break
        else:
            lam *= 10.0
            renderer._place(R, t)
    return PhotometricRefined(R, t, cost0, cost, steps)
