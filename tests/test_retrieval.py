"""Global descriptors (EfficientNet-Lite0 + GeM, shipped weights) on real TUM frames; the
dynamic-pixel mask; top-k and recall@k against brute force and hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest

from dinloc_jax.features.retrieval import GlobalDescriptor, kept_mean_colour, recall_at_k, top_k

from tum import read_rgb, tum_frames


@pytest.fixture(scope="module")
def describer():
    return GlobalDescriptor(320)


@pytest.mark.shared_data
def test_nearby_frames_are_retrieved_first(describer):
    frames = tum_frames()[::3][:24]
    g = np.stack([describer(read_rgb(f[0])) for f in frames])
    assert g.shape == (len(frames), 1280) and np.allclose(np.linalg.norm(g, axis=1), 1, atol=1e-5)
    near = top_k(g, g, 1, exclude_self=True)[:, 0]
    # Frames 15 apart in time (~0.5 s) overlap; the nearest in descriptor space is a time neighbour.
    assert np.mean(np.abs(near - np.arange(len(frames))) <= 2) > 0.7


@pytest.mark.shared_data
def test_mask_leaves_out_the_masked_pixels_exactly(describer, seed):
    rng = np.random.default_rng(seed)
    rgb = read_rgb(tum_frames()[int(rng.integers(0, 100))][0])
    keep = np.ones(rgb.shape[:2], bool)
    assert np.array_equal(describer(rgb, keep), describer(rgb))
    x0, y0 = int(rng.integers(0, 300)), int(rng.integers(0, 200))
    keep[y0:y0 + 200, x0:x0 + 250] = False
    other = rgb.copy()
    other[~keep] = rng.integers(0, 256, (int((~keep).sum()), 3))
    a, b = describer(rgb, keep), describer(other, keep)
    assert np.allclose(a, b, atol=1e-6)                    # what is left out does not count
    assert np.linalg.norm(describer(other) - describer(rgb)) > 10 * np.linalg.norm(a - b)
    assert np.array_equal(describer(rgb, np.zeros_like(keep)), describer(rgb))   # nothing left: plain
    with pytest.raises(ValueError, match="keep mask shape"):
        describer(rgb, keep[:10])


@pytest.mark.shared_data
def test_jax_backend_matches_the_torch_network(describer, seed):
    """The default backend (the JAX port, jit-compiled) against the wheel's torch network on real
    frames, whole and masked, at two widths (two compiled sizes)."""
    rng = np.random.default_rng(seed)
    frames = tum_frames()
    for width, jax_describer in ((320, describer), (448, GlobalDescriptor())):
        reference = GlobalDescriptor(width, backend="torch")
        assert jax_describer.backend == "jax" and jax_describer.resize_width == width
        rgb = read_rgb(frames[int(rng.integers(0, len(frames)))][0])
        keep = np.ones(rgb.shape[:2], bool)
        y0, x0 = int(rng.integers(0, 240)), int(rng.integers(0, 320))
        keep[y0:y0 + 200, x0:x0 + 300] = False
        for k in (None, keep):
            a, b = jax_describer(rgb, k), reference(rgb, k)
            assert np.abs(a - b).max() < 1e-5 and abs(float(a @ b) - 1) < 1e-6, np.abs(a - b).max()
    with pytest.raises(ValueError, match="backend 'tf'"):
        GlobalDescriptor(backend="tf")


def test_kept_mean_colour_against_float64(seed):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (int(rng.integers(5, 60)), int(rng.integers(5, 60)), 3), dtype=np.uint8)
    keep = rng.random(rgb.shape[:2]) < rng.uniform(0.05, 0.95)
    keep.flat[int(rng.integers(0, keep.size))] = True          # at least one pixel kept
    ref = rgb[keep].astype(np.float64).mean(0)
    assert np.allclose(kept_mean_colour(rgb, keep), ref, rtol=0, atol=1e-4)
    one = np.zeros_like(keep)
    one[0, 0] = True
    assert np.array_equal(kept_mean_colour(rgb, one), rgb[0, 0].astype(np.float32))   # one pixel: its colour


def test_top_k_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    q, d = rng.normal(size=(7, 16)), rng.normal(size=(30, 16))
    got = top_k(q, d, 5)
    ref = np.stack([sorted(range(30), key=lambda j: -float(q[i] @ d[j]))[:5] for i in range(7)])
    assert np.array_equal(got, ref)
    assert top_k(q, d[:3], 10).shape == (7, 3)                   # k larger than the database
    assert np.all(top_k(d, d, 4, exclude_self=True) != np.arange(30)[:, None])


def test_recall_at_k_hand_made():
    R0 = np.eye(3)
    Ry = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float)   # optical axis turned by 90 deg
    db_c = np.array([[0, 0, 0], [5, 0, 0], [0.5, 0, 0]], float)
    db_R = np.stack([Ry, R0, R0])
    q_c, q_R = np.zeros((2, 3)), np.stack([R0, R0])
    assert recall_at_k(np.array([[0], [2]]), q_c, q_R, db_c, db_R) == 0.5     # 1st: wrong direction
    assert recall_at_k(np.array([[0, 1], [1, 0]]), q_c, q_R, db_c, db_R) == 0.0
    assert recall_at_k(np.array([[0, 1, 2]] * 2), q_c, q_R, db_c, db_R) == 1.0


def _look_at_plane(K, W, H, z=2.0):
    """A camera at the origin looking down +z at a fronto-parallel wall at depth z."""
    return np.eye(3), np.zeros(3), np.full((H, W), z, np.float32)


def test_view_overlap_analytic_cases():
    """Same camera: 1; turned away: 0; shifted sideways by a quarter of the wall's visible width:
    0.75 of the samples; a nearer surface in the database image (occlusion): 0; no depth: 0."""
    from dinloc_jax.geometry.overlap import sample_points, view_overlap

    W, H, f = 64, 48, 50.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    R, t, depth = _look_at_plane(K, W, H)
    pts = sample_points(K, R, t, depth, stride=4)
    assert len(pts) == (W // 4) * (H // 4)
    shift = 0.25 * W / f * 2.0                          # a quarter of the visible width at z = 2 m
    turned = np.diag([-1.0, 1.0, -1.0])                 # 180 deg about y: looks down -z
    R_db = np.stack([R, turned, R, R])
    t_db = np.stack([t, t, -np.array([shift, 0, 0]), t])     # t = -R C, centre at +shift in x
    d_db = np.stack([depth, depth, depth, np.full_like(depth, 1.0)])      # the last sees a nearer wall
    ov = view_overlap(K, pts, R_db, t_db, d_db, depth_stride=1)
    assert ov[0] == 1.0 and ov[1] == 0.0 and ov[3] == 0.0
    assert ov[2] == pytest.approx(0.75, abs=1 / (W // 4))
    assert np.all(view_overlap(K, pts[:0], R_db, t_db, d_db, 1) == 0)
    assert len(sample_points(K, R, t, np.zeros_like(depth))) == 0


def test_view_overlap_against_a_per_point_float64_reference(seed):
    """Random poses and depths: each (camera, point) decided by an explicit loop."""
    from dinloc_jax.geometry.camera import so3_exp
    from dinloc_jax.geometry.overlap import sample_points, view_overlap

    rng = np.random.default_rng(seed)
    W, H, f, s = 40, 30, 35.0, 2
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    depth = rng.uniform(1.0, 4.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = 0
    R_q = np.asarray(so3_exp(rng.normal(0, 0.2, 3)), np.float64)
    t_q = rng.normal(0, 0.3, 3)
    pts = sample_points(K, R_q, t_q, depth, stride=3)
    N = 6
    R_db = np.stack([np.asarray(so3_exp(rng.normal(0, 0.3, 3)), np.float64) for _ in range(N)])
    t_db = rng.normal(0, 0.3, (N, 3))
    d_db = rng.uniform(1.0, 4.0, (N, H // s, W // s)).astype(np.float32)
    ov = view_overlap(K, pts, R_db, t_db, d_db, depth_stride=s, tolerance=0.5)
    ref = np.zeros(N)
    for n in range(N):
        for X in pts:
            x = R_db[n] @ X + t_db[n]
            if x[2] <= 1e-6:
                continue
            u, v = f * x[0] / x[2] + W / 2, f * x[1] / x[2] + H / 2
            iu, iv = int(np.floor(u / s)), int(np.floor(v / s))
            if u < 0 or v < 0 or not (0 <= iu < W // s and 0 <= iv < H // s):
                continue
            d = d_db[n, iv, iu]
            ref[n] += d > 0 and abs(d - x[2]) <= 0.5 * x[2]
    np.testing.assert_allclose(ov, ref / len(pts), atol=1e-12)
    assert ov.max() > 0                                  # the case is not vacuous


def test_oracle_retrieval_runs_the_pipeline_on_the_true_views(tiny_map, tiny_dataset, tmp_path):
    """`retrieval="oracle"`: the retrieved images are those that see most of the true view (each
    more than a third of it here), and the rest of the pipeline runs on them; without the dataset
    loop it is a `no_ground_truth` failure, not a silent global retrieval."""
    from dinloc_jax.data.dataset import load
    from dinloc_jax.localization.config import LocalizeConfig
    from dinloc_jax.localization.localizer import Localizer
    from dinloc_jax.localization.mapping import load_map
    from dinloc_jax.localization.pipeline import DatasetQueries

    cfg = LocalizeConfig(variant="inloc", retrieval="oracle", retrieval_k=3, candidates=3)
    loc = Localizer(load_map(tiny_map), cfg)
    ds = load(tiny_dataset, splits=("query_static",), check_files=False)
    queries = DatasetQueries(loc, ds, "query_static")
    name = ds["query_static"].names[0]
    overlaps = queries.oracle.overlaps(name)
    out = queries.localize(0, name)
    want = [loc.db_names[i] for i in np.argsort(-overlaps, kind="stable")[:3]]
    assert out.retrieved == want and np.all(out.similarity > 0.33), (out.retrieved, out.similarity)
    assert out.localized
    photo = loc.localize(ds.read_rgb("query_static", name))
    assert photo.failure == "no_ground_truth" and "dataset loop" in photo.reason
    with pytest.raises(ValueError, match="retrieval 'nearest'"):
        LocalizeConfig(retrieval="nearest")
