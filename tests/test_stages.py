"""Each online stage of Algorithm 1 on its own (inputs built by hand or from `tiny`), and every
failure code of the per-query record."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import pytest

from dinloc_jax import LocalizeConfig, Localizer, localize
from dinloc_jax.data.dataset import load
from dinloc_jax.features.local import Features
from dinloc_jax.localization import stages
from dinloc_jax.localization.mapping import load_map
from dinloc_jax.masks.criteria import DYNAMIC, STATIC, UNKNOWN
from dinloc_jax.masks.segmenters import OracleSegmenter


@pytest.fixture(scope="module")
def loc(tiny_map, tiny_dataset):
    loc = Localizer(load_map(tiny_map), LocalizeConfig(variant="d-inloc"))
    loc.ds = load(tiny_dataset, check_files=False)          # the query dataset, for the tests' inputs
    return loc


class HandSegmenter:
    """A fixed instance image and class table (what a real segmenter returns)."""
    name = "hand"

    def __init__(self, instances, table):
        self.instances, self.table = instances, table

    def __call__(self, dataset, split, name, rgb):
        return self.instances, self.table


def _first(ds, split="query_dynamic"):
    return ds[split].names[0]


def test_read_query_and_its_failures(loc, tiny_dataset, tmp_path):
    import cv2

    ds = loc.ds
    rgb = stages.read_query(ds, "query_static", _first(ds, "query_static"), loc.size)
    assert rgb.shape == (loc.size[1], loc.size[0], 3) and rgb.dtype == np.uint8
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy, ignore=shutil.ignore_patterns("scene", "db", "query_dynamic"))
    bad = load(copy, splits=("query_static",), check_files=False)
    names = bad["query_static"].names
    (copy / "query_static" / "rgb" / f"{names[0]}.png").unlink()
    cv2.imwrite(str(copy / "query_static" / "rgb" / f"{names[1]}.png"), np.zeros((10, 12, 3), np.uint8))
    (copy / "query_static" / "rgb" / f"{names[2]}.png").write_bytes(b"not a png")
    for name, code in ((names[0], "unreadable_image"), (names[1], "wrong_size"), (names[2], "unreadable_image")):
        with pytest.raises(stages.StageFailure) as e:
            stages.read_query(bad, "query_static", name, loc.size)
        assert e.value.code == code, e.value.message
        assert name in e.value.message or code == "wrong_size"


def test_segment_query_applies_gamma_and_fails_with_no_masks(loc):
    h, w = loc.size[1], loc.size[0]
    inst = np.zeros((h, w), np.int32)
    inst[:10, :10] = 7          # 100 px chair: small, becomes static at gamma 400
    inst[20:60, 20:60] = 9      # 1600 px chair: stays unknown
    inst[60:100, 100:140] = 3   # 1600 px person: dynamic
    inst[0:2, 200:202] = 4      # 4 px person: small but dynamic masks are not reassigned
    seg = HandSegmenter(inst, {7: "chair", 9: "chair", 3: "person", 4: "person"})
    rgb = np.zeros((h, w, 3), np.uint8)
    m = stages.segment_query(seg, loc.ds, "query_dynamic", "x", rgb, gamma=400)
    cat_of = {old: m.category[m.instances[np.argwhere(inst == old)[0][0], np.argwhere(inst == old)[0][1]]]
              for old in (7, 9, 3, 4)}
    assert cat_of == {7: STATIC, 9: UNKNOWN, 3: DYNAMIC, 4: DYNAMIC}
    assert np.array_equal(m.dynamic, (inst == 3) | (inst == 4))
    assert m.instances.dtype == np.uint8 and m.category[0] == STATIC
    # Wrong size and missing mask files are `no_masks`.
    with pytest.raises(stages.StageFailure) as e:
        stages.segment_query(HandSegmenter(inst[:-1], {}), loc.ds, "query_dynamic", "x", rgb, gamma=400)
    assert e.value.code == "no_masks" and "size" in e.value.message
    with pytest.raises(stages.StageFailure) as e:
        stages.segment_query(OracleSegmenter(), loc.ds, "query_dynamic", "no_such_image", rgb, gamma=400)
    assert e.value.code == "no_masks" and "no_such_image" in e.value.message


def test_query_keypoints_drops_dynamic_ones(seed):
    rng = np.random.default_rng(seed)
    h, w = 60, 80
    inst = np.zeros((h, w), np.uint8)
    inst[:, :40] = 1
    masks = stages.QueryMasks(inst, np.array([STATIC, DYNAMIC] + [STATIC] * 62, np.int32), inst == 1)
    kp = np.column_stack([rng.uniform(0, w - 1, 50), rng.uniform(0, h - 1, 50)]).astype(np.float32)
    feat = Features(kp, rng.normal(size=(50, 8)).astype(np.float32), np.ones(50, np.float32))
    kept = stages.query_keypoints(feat, masks, pad_to=64)
    expect = np.round(kp[:, 0]) >= 40
    assert np.array_equal(kept.keypoints, kp[expect]) and len(kept.descriptors) == expect.sum()
    assert stages.query_keypoints(feat, None, pad_to=64) is feat
    with pytest.raises(stages.StageFailure) as e:
        stages.query_keypoints(Features(kp[:3], feat.descriptors[:3], feat.scores[:3]), None, pad_to=64)
    assert e.value.code == "too_few_keypoints"
    on_person = kp[:, 0] < 39
    with pytest.raises(stages.StageFailure) as e:
        stages.query_keypoints(Features(kp[on_person], feat.descriptors[on_person], feat.scores[on_person]), masks, 64)
    assert e.value.code == "too_few_keypoints" and "dynamic" in e.value.message


def test_retrieve_orders_by_cosine_and_passes_the_keep_mask(seed):
    rng = np.random.default_rng(seed)
    db = rng.normal(size=(30, 16)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    q = db[7] + 0.05 * rng.normal(size=16).astype(np.float32)
    seen = {}

    def describer(rgb, keep):
        seen["keep"] = keep
        return q / np.linalg.norm(q)

    keep = np.ones((4, 4), bool)
    r = stages.retrieve(describer, np.zeros((4, 4, 3), np.uint8), keep, db, 5)
    sim = db @ (q / np.linalg.norm(q))
    assert r.indices[0] == 7 and np.array_equal(r.indices, np.argsort(-sim)[:5])
    assert np.allclose(r.similarity, sim[r.indices], atol=1e-6) and seen["keep"] is keep
    assert len(stages.retrieve(describer, np.zeros((4, 4, 3), np.uint8), None, db, 100).indices) == 30


def _correspondences(loc, split, name, masked):
    rgb = stages.read_query(loc.ds, split, name, loc.size)
    m = stages.segment_query(loc.segmenter, loc.ds, split, name, rgb, 400) if masked else None
    feat = stages.query_keypoints(loc.extractor.extract(rgb), m, 2048)
    r = stages.retrieve(loc.describer, rgb, None, loc.map.global_desc, 10)
    corr = stages.correspondences_2d3d(loc.extractor, feat, r, [loc.db_features(int(i)) for i in r.indices], loc.map,
                                       m, image_size=loc.size, max_correspondences=2048, min_track_length=3,
                                       delta=3e-5)
    return rgb, m, corr


def test_correspondences_reproject_at_the_true_pose_and_avoid_dynamic_pixels(loc):
    from dinloc_jax.geometry.camera import project

    split = "query_dynamic"
    sp = loc.ds[split]
    total_masked, best_fraction = 0, []
    for qi in range(0, len(sp.names), 2):
        name = sp.names[qi]
        _, m, corr = _correspondences(loc, split, name, masked=True)
        assert corr.uv.shape[0] == 10 and corr.uv.shape[1] >= 256 and (corr.uv.shape[1] & (corr.uv.shape[1] - 1)) == 0
        assert np.array_equal(corr.valid.sum(1), corr.num_matches)
        consistent = []
        for r in range(10):
            uv_r, X_r = corr.uv[r][corr.valid[r]], corr.X[r][corr.valid[r]]
            if len(uv_r) >= 20:
                proj, _ = map(np.asarray, project(loc.K, sp.R[qi], sp.t[qi], X_r))
                consistent.append(np.mean(np.linalg.norm(proj - uv_r, axis=1) < 8))
        print(name, np.round(consistent, 2))
        best_fraction.append(max(consistent, default=0.0))
        uv = corr.uv[corr.valid]
        px = np.clip(np.rint(uv).astype(int), 0, [loc.size[0] - 1, loc.size[1] - 1])
        assert not m.dynamic[px[:, 1], px[:, 0]].any()               # nothing on a dynamic mask survives
        _, _, unmasked = _correspondences(loc, split, name, masked=False)
        total_masked += int(unmasked.num_matches.sum() - corr.num_matches.sum())
    assert total_masked > 0                  # the dynamic queries lose some matches to the masks
    # A broken 3D lookup or pixel convention gives ~0 everywhere; real data has hard views (a wall
    # close ahead, people in front): some retrieved image of several queries is consistent.
    assert sum(f > 0.5 for f in best_fraction) >= 2, best_fraction


def test_estimate_poses_batch_and_no_consensus(loc, seed):
    from test_pnp import K_SMALL, make_problem

    rng = np.random.default_rng(seed)
    probs = [make_problem(rng, N=300, outliers=0.3) for _ in range(2)]
    uv = np.zeros((3, 512, 2), np.float32)
    X = np.zeros((3, 512, 3), np.float32)
    valid = np.zeros((3, 512), bool)
    for r, (obs, pts, *_rest) in enumerate(probs):
        uv[r, :300], X[r, :300], valid[r, :300] = obs, pts, True
    uv[2, :300] = rng.uniform(0, 600, (300, 2))                    # pure outliers
    X[2, :300] = rng.uniform(-5, 5, (300, 3))
    valid[2, :300] = True
    corr = stages.Correspondences(uv, X, valid, valid.sum(1))
    for adaptive in (False, True):
        poses = stages.estimate_poses(jax.random.PRNGKey(seed % 1000), corr, K_SMALL, threshold_px=8.0,
                                      num_hypotheses=256, adaptive=adaptive)
        for r in range(2):
            C = -poses.R[r].T @ poses.t[r]
            assert poses.success[r] and np.linalg.norm(C - probs[r][4]) < 0.05
            assert poses.num_inliers[r] >= 180
        assert poses.num_inliers[2] < 30
        assert stages.shortlist(poses, 10).tolist()[:2] == sorted([0, 1], key=lambda j: -poses.num_inliers[j])
    nothing = stages.Correspondences(uv[2:], X[2:], np.zeros((1, 512), bool), np.zeros(1, int))
    with pytest.raises(stages.StageFailure) as e:
        stages.estimate_poses(jax.random.PRNGKey(0), nothing, K_SMALL, threshold_px=8.0, num_hypotheses=64)
    assert e.value.code == "no_consensus"


def test_shortlist_keeps_successes_by_inliers_then_retrieval_order():
    poses = stages.PoseCandidates(np.zeros((5, 3, 3)), np.zeros((5, 3)), np.array([10, 50, 0, 50, 20]),
                                  np.array([True, True, False, True, True]))
    assert stages.shortlist(poses, 3).tolist() == [1, 3, 4]
    assert stages.shortlist(poses, 10).tolist() == [1, 3, 4, 0]


def test_render_score_select_prefers_the_true_pose(loc):
    from scipy.spatial.transform import Rotation

    split = "query_static"
    sp = loc.ds[split]
    name = sp.names[0]
    rgb = stages.read_query(loc.ds, split, name, loc.size)
    R, t = sp.R[0], sp.t[0]
    dR = Rotation.from_rotvec([0, np.deg2rad(12), 0]).as_matrix()
    poses = stages.PoseCandidates(np.stack([dR @ R, R]), np.stack([dR @ t + [0.4, 0, 0], t]), np.array([90, 80]),
                                  np.array([True, True]))
    order = stages.shortlist(poses, 10)
    assert order.tolist() == [0, 1]
    renders = stages.render_candidates(loc.renderer, poses, order, loc.K, loc.size, 1 / 3, pad_to=10)
    assert renders.grey.shape[0] == 10 and renders.count == 2 and renders.valid[:2].mean() > 0.9
    assert not renders.valid[2:].any()
    errors = stages.score_candidates(loc.scorer, rgb, None, renders)
    assert errors.shape == (2,) and errors[1] < errors[0]
    best = stages.select_pose(poses, order, errors)
    assert best.index == 1 and np.array_equal(best.R, R) and best.num_inliers == 80
    # Nothing comparable: the candidate with most inliers.
    fallback = stages.select_pose(poses, order, np.array([np.inf, np.inf]))
    assert fallback.index == 0 and fallback.num_inliers == 90


def test_selection_ranking_matches_a_brute_force_reference(seed):
    """Ties within the tolerance go to most inliers (then lower error), the rest follow by error;
    unscored candidates are left out; tolerance 0 is plain argmin."""
    rng = np.random.default_rng(seed)
    for _ in range(200):
        c = int(rng.integers(1, 12))
        errors = rng.uniform(0.4, 0.7, c).round(3)           # rounded: exact ties happen
        errors[rng.random(c) < 0.2] = rng.choice([np.inf, np.nan])
        inliers = rng.integers(0, 500, c)
        tol = float(rng.choice([0.0, 0.002, 0.01, 0.1]))
        share = float(rng.choice([0.0, 0.0, 0.3, 0.5, 1.0]))
        ranking = stages.selection_ranking(errors, inliers, tol, share)
        scored = [i for i in range(c) if np.isfinite(errors[i])]
        if not scored:
            assert ranking.size == 0
            continue
        most = max(inliers[i] for i in scored)
        eligible = [i for i in scored if inliers[i] >= share * most]
        best = min(errors[i] for i in eligible)
        tied = sorted((i for i in eligible if errors[i] <= best + tol), key=lambda i: (-inliers[i], errors[i], i))
        rest = sorted((i for i in eligible if errors[i] > best + tol), key=lambda i: (errors[i], i))
        demoted = sorted((i for i in scored if i not in eligible), key=lambda i: (errors[i], i))
        assert ranking.tolist() == tied + rest + demoted, (errors, inliers, tol, share)
        if tol == 0.0 and share == 0.0:
            assert errors[ranking[0]] == min(errors[i] for i in scored)


def test_a_pose_on_a_handful_of_inliers_does_not_win_on_its_render():
    """Session 10's selection losses: 8 inliers and the lowest error against 960 inliers and a
    slightly higher one; with a minimum inlier share the well-supported pose is chosen."""
    errors, inliers = np.array([0.752, 0.840, 0.838]), np.array([8, 960, 540])
    assert stages.selection_ranking(errors, inliers).tolist() == [0, 2, 1]
    assert stages.selection_ranking(errors, inliers, 0.0, 0.5).tolist() == [2, 1, 0]
    assert stages.selection_ranking(errors, inliers, 0.005, 0.5).tolist() == [1, 2, 0]   # 0.838 / 0.840 tie
    assert stages.selection_ranking(errors, np.zeros(3, int), 0.0, 0.5).tolist() == [0, 2, 1]   # no inliers: off


def test_minimum_inlier_share_is_on_by_default_only_on_maps_with_virtual_views():
    from dinloc_jax.localization.config import LocalizeConfig

    assert LocalizeConfig().min_inliers_for({"num_virtual": 2362}) == 0.5
    assert LocalizeConfig().min_inliers_for({}) == 0.0 == LocalizeConfig().min_inliers_for({"num_virtual": 0})
    assert LocalizeConfig(selection_min_inliers=0.0).min_inliers_for({"num_virtual": 9}) == 0.0
    with pytest.raises(ValueError, match="selection_min_inliers"):
        LocalizeConfig(selection_min_inliers=1.5)


def test_select_pose_with_a_tolerance_takes_the_most_inliers_among_ties():
    poses = stages.PoseCandidates(np.stack([np.eye(3) * (i + 1) for i in range(4)]), np.zeros((4, 3)),
                                  np.array([300, 200, 900, 50]), np.ones(4, bool))
    order = np.array([2, 0, 1, 3])                          # the shortlist: by inliers
    errors = np.array([0.603, 0.601, 0.600, np.inf])        # scored in shortlist order
    assert stages.select_pose(poses, order, errors).index == 2                       # by error alone
    tied = stages.select_pose(poses, order, errors, tolerance=0.005)
    assert tied.index == 0 and tied.num_inliers == 900
    assert stages.select_pose(poses, order, errors, tolerance=0.0015).index == 1     # 0.603 is not a tie
    none = stages.select_pose(poses, order, np.full(4, np.inf), tolerance=0.005)
    assert none.index == 0 and none.num_inliers == 900      # nothing scored: the shortlist's first


def test_the_localizer_takes_the_scorers_resolution_unless_told(loc, tiny_map, tiny_dataset):
    from dinloc_jax.scoring.scorer import DSIFT_RESOLUTION

    assert loc.scorer.resolution == DSIFT_RESOLUTION > 0 and loc.selection_tolerance == DSIFT_RESOLUTION
    plain = Localizer(load_map(tiny_map), LocalizeConfig(variant="d-inloc", selection_tolerance=0.0))
    assert plain.selection_tolerance == 0.0


def test_unexpected_exception_is_an_error_record(tiny_map, tiny_dataset, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(stages, "retrieve", broken)
    s = localize(tiny_map, tiny_dataset, "query_static", tmp_path / "r.txt", LocalizeConfig(), progress=False,
                 limit=1)
    (name,) = s["failure_codes"]
    assert s["failure_codes"][name] == "error" and "boom" in s["failed"][name]
    rec = json.loads((tmp_path / "r.txt.jsonl").read_text().splitlines()[0])
    assert rec["failure"] == "error" and rec["R"] is None


def test_failure_codes_are_a_fixed_set():
    with pytest.raises(ValueError):
        stages.StageFailure("something_else", "x")
    assert set(stages.FAILURE_CODES) == {"unreadable_image", "wrong_size", "no_masks", "too_few_keypoints",
                                         "no_consensus", "no_ground_truth", "error"}


def test_refine_candidates_runs_batched_and_improves_some_perturbed_poses(loc, seed):
    """Poses perturbed by 20 cm / 3 deg on every `tiny` static query, refined in one batch against
    renders of the map: finite poses, at least one round each, and several moved towards the truth
    (mesh colours only: on blank walls it may not converge, see the README basin)."""
    from scipy.spatial.transform import Rotation

    from dinloc_jax.localization.refine import RefineConfig

    rng = np.random.default_rng(seed)
    split = "query_static"
    sp = loc.ds[split]
    improved = 0
    for i, name in enumerate(sp.names):
        rgb = stages.read_query(loc.ds, split, name, loc.size)
        d, ax = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
        R0 = np.stack([Rotation.from_rotvec(np.radians(3.0) * a / np.linalg.norm(a)).as_matrix() @ sp.R[i]
                       for a in ax])
        C_gt = -sp.R[i].T @ sp.t[i]
        t0 = -np.einsum("nij,nj->ni", R0, C_gt + 0.2 * d / np.linalg.norm(d, axis=1, keepdims=True))
        out = stages.refine_candidates(loc.renderer, rgb, None, R0, t0, loc.K, loc.size, RefineConfig())
        assert out.R.shape == (2, 3, 3) and np.all(np.isfinite(out.R)) and np.all(out.rounds >= 1)
        after = np.linalg.norm(-np.einsum("nji,nj->ni", out.R, out.t) - C_gt, axis=1)
        improved += int(np.sum(after < 0.15))
    assert improved >= 4, improved


def test_textured_and_anchored_refinement_brings_perturbed_poses_closer(loc, seed):
    """The pipeline's refinement: database colours projected onto the renders and the true pose's
    projections of map points as anchors. From 10 cm / 2 deg on `tiny` static queries, most end
    nearer the truth; with the anchors marked invalid it still runs (texture alone)."""
    from scipy.spatial.transform import Rotation

    from dinloc_jax.localization.refine import RefineConfig

    print("seed", seed)
    rng = np.random.default_rng(seed)
    split = "query_static"
    sp = loc.ds[split]
    closer, total = 0, 0
    for i, name in enumerate(sp.names[:6]):
        rgb = stages.read_query(loc.ds, split, name, loc.size)
        C_gt = -sp.R[i].T @ sp.t[i]
        X = loc.map.track_xyz[rng.choice(len(loc.map.track_xyz), 400)]
        xc = X @ sp.R[i].T + sp.t[i]
        uv = xc[:, :2] / np.maximum(xc[:, 2:], 1e-3) * np.diag(loc.K)[:2] + loc.K[:2, 2]
        ok = (xc[:, 2] > 0.2) & np.all((uv > 0) & (uv < np.array(loc.size) - 1), axis=1)
        d, ax = rng.normal(size=3), rng.normal(size=3)
        R0 = (Rotation.from_rotvec(np.radians(2.0) * ax / np.linalg.norm(ax)).as_matrix() @ sp.R[i])[None]
        t0 = -np.einsum("nij,j->ni", R0, C_gt + 0.1 * d / np.linalg.norm(d))
        for valid in (ok, np.zeros_like(ok)):
            out = stages.refine_candidates(loc.renderer, rgb, None, R0, t0, loc.K, loc.size, RefineConfig(),
                                           texture_views=loc.db_images.nearest(3),
                                           anchors=(uv[None], X[None], valid[None]))
            assert np.all(np.isfinite(out.R)) and np.all(out.rounds >= 1)
            if valid.any():
                total += 1
                closer += int(np.linalg.norm(-out.R[0].T @ out.t[0] - C_gt) < 0.05)
    assert closer >= total - 1, (closer, total)


def test_textured_verification_renders_are_closer_to_the_photo(loc):
    """Renders at the true poses of `tiny` static queries: with the nearest database images'
    values projected onto them they are closer to the query photo than the mesh's vertex colours."""
    import cv2

    sp = loc.ds["query_static"]
    order = np.arange(4)
    poses = stages.PoseCandidates(sp.R[:4], sp.t[:4], np.zeros(4, int), np.ones(4, bool))
    plain = stages.render_candidates(loc.renderer, poses, order, loc.K, loc.size, 0.5, 5)
    textured = stages.render_candidates(loc.renderer, poses, order, loc.K, loc.size, 0.5, 5,
                                        texture_views=loc.db_images.nearest(3))
    assert textured.grey.shape == plain.grey.shape == (5, *plain.grey.shape[1:]) and textured.count == 4
    assert np.all(textured.grey[4] == 0)
    h, w = plain.grey.shape[1:]
    diffs = []
    for i, name in enumerate(sp.names[:4]):
        q = cv2.resize(cv2.cvtColor(loc.ds.read_rgb("query_static", name), cv2.COLOR_RGB2GRAY), (w, h),
                       interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        v = plain.valid[i]
        diffs.append((np.mean(np.abs(plain.grey[i] - q)[v]), np.mean(np.abs(textured.grey[i] - q)[v])))
    diffs = np.array(diffs)
    assert np.all(diffs[:, 1] < diffs[:, 0]), diffs


def test_localize_with_refine_records_the_trace(tiny_map, tiny_dataset, tmp_path):
    from dinloc_jax.localization.records import read_records

    out = tmp_path / "r.txt"
    s = localize(tiny_map, tiny_dataset, "query_static", out, LocalizeConfig(variant="inloc", refine=True),
                 progress=False, limit=3)
    assert s["localized"] == 3
    recs = read_records(str(out) + ".jsonl")
    for r in recs.values():
        assert 1 <= len(r.refinement) <= 3 and "refinement" in r.timings
        for step in r.refinement:
            assert set(step) >= {"candidate", "accepted", "error_before", "error_after", "R", "t", "steps",
                                 "inliers_before", "inliers_after"}
            if step["accepted"]:
                assert step["error_after"] < step["error_before"] + LocalizeConfig().refine_score_tolerance
                assert step["inliers_after"] >= LocalizeConfig().refine_keep_inliers * step["inliers_before"]
            if step["accepted"] and step["candidate"] == r.selected:     # the refit (on) keeps a refined pose
                np.testing.assert_allclose(r.R, step["R"], atol=1e-9)
                np.testing.assert_allclose(r.t, step["t"], atol=1e-9)


def test_count_inliers_agrees_with_opencv(seed):
    """Inliers of a pose by re-projection, against cv2.projectPoints on random points (some
    behind the camera, some padded rows invalid)."""
    import cv2
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.2).as_matrix()
    t = rng.normal(size=3)
    # The reference sees the stage's float32 inputs: a point a few mm in front of the camera
    # projects to ~1e6 px, where float32 rounding of X alone moves it by more than the threshold.
    X = (rng.uniform(-3, 3, size=(2, 300, 3)) + np.array([0, 0, 4.0])).astype(np.float32).astype(np.float64)
    uv_true, _ = cv2.projectPoints(X[0], cv2.Rodrigues(R)[0], t, K, None)
    uv = np.stack([uv_true[:, 0], uv_true[:, 0]]) + rng.normal(scale=6.0, size=(2, 300, 2))
    uv = uv.astype(np.float32).astype(np.float64)
    valid = rng.random((2, 300)) < 0.8
    corr = stages.Correspondences(uv.astype(np.float32), X.astype(np.float32), valid, valid.sum(1))
    z = (X[0] @ R.T + t)[:, 2]
    d = np.linalg.norm(uv_true[:, 0] - uv[0], axis=1)
    expected = int(np.sum(valid[0] & (z > 0) & (d <= 8.0)))
    assert stages.count_inliers(corr, 0, R, t, K, 8.0) == expected
    empty = stages.Correspondences(uv.astype(np.float32), X.astype(np.float32), np.zeros((2, 300), bool),
                                   np.zeros(2, int))
    assert stages.count_inliers(empty, 0, R, t, K, 8.0) == 0


def test_a_run_resumes_across_a_new_setting_at_its_default():
    """Settings an earlier version did not write count as equal at their defaults (the run behaved
    as that default); any other difference starts over."""
    from dataclasses import asdict

    from dinloc_jax.localization.pipeline import _same_settings
    from dinloc_jax.plugins import get_variant

    new = {"config": asdict(LocalizeConfig(variant="d-inloc")), "variant": asdict(get_variant("d-inloc")),
           "map": "/m", "dataset": "/d", "split": "query_dynamic"}
    old = json.loads(json.dumps(new))
    del old["config"]["correct"], old["variant"]["ranker"]
    assert _same_settings(old, new)
    changed = {**new, "config": asdict(LocalizeConfig(variant="d-inloc", correct=3))}
    assert not _same_settings(old, changed)                       # the new setting, not at its default
    assert not _same_settings({**old, "split": "query_static"}, new)
    assert not _same_settings({**old, "config": {**old["config"], "retrieval_k": 25}}, new)
    assert not _same_settings({k: v for k, v in old.items() if k != "map"}, new)
    assert not _same_settings(["not", "a", "dict"], new)
    del old["config"]["retrieval_vlad_weight"]                    # a learned run from before the VLAD cue
    assert not _same_settings(old, new)                           # ... ran without it: not resumed with it
    head_only = {**new, "config": asdict(LocalizeConfig(variant="d-inloc", retrieval_vlad_weight=0.0))}
    assert _same_settings(old, head_only)
    global_old = {**old, "config": {**old["config"], "retrieval": "global"}}
    assert _same_settings(global_old, {**new, "config": asdict(LocalizeConfig(variant="d-inloc", retrieval="global"))})
    before_colour = json.loads(json.dumps(new))
    del before_colour["config"]["retrieval_colour_weight"]        # a learned run from before the colour cue
    assert not _same_settings(before_colour, new)
    no_colour = {**new, "config": asdict(LocalizeConfig(variant="d-inloc", retrieval_colour_weight=0.0))}
    assert _same_settings(before_colour, no_colour)
