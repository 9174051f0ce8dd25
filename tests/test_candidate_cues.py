"""Verification cues recorded with each candidate (dinloc_jax.localization.verification_cues): the grid
coverage and the agreement counts against analytic cases; on `tiny`, every candidate's cues against
what the record itself says (inliers, error, retrieval rank) and an independent recount of agreement."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax import LocalizeConfig, Localizer, load_dataset, load_map
from dinloc_jax.localization.records import QueryRecord, RecordError
from dinloc_jax.localization.verification_cues import CUE_NAMES, agreement_counts, coverage

SPLIT = "query_static"


def test_coverage_of_points_in_known_cells(seed):
    rng = np.random.default_rng(seed)
    cells = rng.choice(64, rng.integers(1, 20), replace=False)
    u = (cells % 8 + rng.uniform(0.1, 0.9, len(cells))) * 80
    v = (cells // 8 + rng.uniform(0.1, 0.9, len(cells))) * 60
    uv = np.stack([u, v], 1)
    assert coverage(np.repeat(uv, 3, 0), (640, 480)) == pytest.approx(len(cells) / 64)
    assert coverage(np.zeros((0, 2)), (640, 480)) == 0.0


def test_agreement_counts_nearby_poses(seed):
    rng = np.random.default_rng(seed)
    R0 = Rotation.random(random_state=seed % 2**32).as_matrix()
    C = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [3.0, 0, 0]]) + rng.normal(0, 1e-3, (4, 3))
    R = np.stack([R0, R0, Rotation.from_rotvec([0, np.radians(30), 0]).as_matrix() @ R0, R0])
    t = -np.einsum("nij,nj->ni", R, C)
    # 0 and 1 agree; 2 is near in space but 30 deg turned; 3 is far
    assert agreement_counts(R, t).tolist() == [1, 1, 0, 0]


def test_every_candidate_carries_its_cues(tiny_map, tiny_dataset):
    map_, ds = load_map(tiny_map), load_dataset(tiny_dataset)
    loc = Localizer(map_, LocalizeConfig(variant="inloc"))
    name = ds[SPLIT].names[0]
    rec = loc.localize(ds.read_rgb(SPLIT, name)).to_record(name)
    assert rec.candidates
    C = np.array([-np.asarray(c.R).T @ np.asarray(c.t) for c in rec.candidates])
    for i, c in enumerate(rec.candidates):
        q = c.cues
        assert set(q) == set(CUE_NAMES)
        assert q["inliers"] == c.inliers and q["retrieval_rank"] == rec.retrieved.index(c.db)
        assert (q["dense_error"] is None) == (c.error is None)
        if c.error is not None:
            assert q["dense_error"] == pytest.approx(c.error)
        assert 0 < q["coverage"] <= 1 and 0 < q["inlier_ratio"] <= 1 and 0 <= q["render_valid_share"] <= 1
        assert q["residual_median_px"] <= q["residual_p90_px"] <= loc.config.pnp_threshold_px
        near = [j for j in range(len(C)) if j != i and np.linalg.norm(C[j] - C[i]) <= 0.25 and np.degrees(np.arccos(
            np.clip((np.trace(np.asarray(rec.candidates[j].R) @ np.asarray(c.R).T) - 1) / 2, -1, 1))) <= 10]
        assert q["agreement"] == len(near)
        assert q["dynamic_share"] == 0.0 and q["refine_cost_change"] is None       # inloc: no masks, no refine
    back = QueryRecord.from_dict(json.loads(rec.to_json()))
    assert back.candidates[0].cues == rec.candidates[0].cues
    bad = json.loads(rec.to_json())
    bad["candidates"][0]["cues"] = {"inliers": "many"}
    with pytest.raises(RecordError, match="cues"):
        QueryRecord.from_dict(bad)
