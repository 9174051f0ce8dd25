"""Photometric refinement through Mitsuba's differentiable renderer, on an analytic scene: a
welded, vertex-coloured plane 3 m in front of the camera. The forward render against the
library's ray-cast renderer (an off-centre principal point checks the sensor's convention), the
reverse-mode gradient against central finite differences of the same renderer (same sampler
seed), a refinement from a perturbed pose, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.rendering.diffrender import DifferentiableMeshRenderer, PhotometricConfig, refine_photometric

W, H = 128, 96
K = np.array([[120.0, 0, 63.5 + 7.0], [0, 120.0, 47.5 - 4.0], [0, 0, 1]])


def _plane(n: int = 41):
    xs, ys = np.meshgrid(np.linspace(-3, 3, n), np.linspace(-2, 2, n))
    V = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, 3.0)], 1)
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()      # each grid cell's corner
    F = np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)])
    c = 0.5 + 0.35 * np.sin(2.5 * V[:, 0] + 0.3) * np.cos(2.0 * V[:, 1])
    colours = np.stack([c, 1 - c, 0.5 + 0.3 * np.sin(3 * V[:, 1])], 1)
    return V, F, np.clip(np.rint(colours * 255), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def renderer():
    return DifferentiableMeshRenderer(*_plane(), K, (W, H), PhotometricConfig(scale=1.0, spp=32))


def _perturbed(seed, metres=0.05, degrees=1.0):
    rng = np.random.default_rng(seed)
    print("seed", seed)
    ax, d = rng.normal(size=3), rng.normal(size=3)
    R0 = Rotation.from_rotvec(np.radians(degrees) * ax / np.linalg.norm(ax)).as_matrix()
    return R0, -R0 @ (metres * d / np.linalg.norm(d))


def test_forward_render_matches_the_ray_cast_renderer(renderer):
    from dinloc_jax.rendering.mesh import ColoredMeshRenderer

    R, t = Rotation.from_rotvec(np.radians([3.0, -4.0, 2.0])).as_matrix(), np.array([0.1, -0.05, 0.2])
    ours = renderer.render(R, t)
    ref, _, valid = ColoredMeshRenderer(*_plane()).render_views(K, [(R, t)], W, H, supersample=4)
    diff = np.abs(ours - ref[0].astype(np.float32) / 255.0)[valid[0]]
    assert valid[0].mean() > 0.95 and np.median(diff) < 0.01, np.median(diff)


@pytest.mark.slow
def test_gradient_matches_central_differences(renderer, seed):
    query = np.clip(np.rint(renderer.render(np.eye(3), np.zeros(3), seed=7) * 255), 0, 255).astype(np.uint8)
    R0, t0 = _perturbed(seed)
    cost, grad = renderer.cost_and_gradient(R0, t0, query, seed=3)
    assert np.isfinite(cost) and np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
    for k in range(6):
        e = np.zeros(6)
        e[k] = 2e-3
        c = []
        for s in (1, -1):
            dR = Rotation.from_rotvec(s * e[:3]).as_matrix()
            c.append(renderer.cost_and_gradient(dR @ R0, dR @ t0 + s * e[3:], query, seed=3)[0])
        fd = (c[0] - c[1]) / 4e-3
        assert fd == pytest.approx(grad[k], rel=0.05, abs=0.02 * np.abs(grad).max()), (k, fd, grad[k])


@pytest.mark.slow
def test_refine_photometric_moves_a_perturbed_pose_towards_the_truth(renderer, seed):
    query = np.clip(np.rint(renderer.render(np.eye(3), np.zeros(3), seed=7) * 255), 0, 255).astype(np.uint8)
    R0, t0 = _perturbed(seed, metres=0.06, degrees=1.0)
    out = refine_photometric(renderer, R0, t0, query)
    angle = lambda R: np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))   # noqa: E731
    assert out.cost_after < 0.5 * out.cost_before and out.steps > 0
    assert angle(out.R) < 0.5 * angle(R0), (angle(R0), angle(out.R))
    keep = np.zeros((H, W), bool)                   # nothing to compare: the pose stays
    still = refine_photometric(renderer, R0, t0, query, keep)
    assert still.steps == 0 and np.allclose(still.t, t0)


def test_bad_input_is_named():
    V, F, C = _plane(5)
    with pytest.raises(ValueError, match="empty mesh"):
        DifferentiableMeshRenderer(V, F[:0], C, K, (W, H))
    K2 = K.copy()
    K2[1, 1] = 130.0
    with pytest.raises(ValueError, match="square pixels"):
        DifferentiableMeshRenderer(V, F, C, K2, (W, H))
