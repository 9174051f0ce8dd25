"""Per-miss causes on real data (dinloc_jax.evaluation.real_misses) on records built by hand: a
selected candidate off by a known rotation or translation, another candidate within the threshold."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dinloc_jax.evaluation.real_misses import cause_counts, classify_misses, format_misses
from dinloc_jax.localization.records import Candidate, QueryRecord


def _pose(rng, R_gt, t_gt, deg=0.0, cm=0.0):
    """A world-to-camera pose whose rotation is `deg` off and whose centre is `cm` off the truth."""
    dR = Rotation.from_rotvec(np.radians(deg) * _unit(rng)).as_matrix()
    R = dR @ R_gt
    C = -R_gt.T @ t_gt + cm / 100 * _unit(rng)
    return R, -R @ C


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _record(name, poses, selected, inliers=100):
    cands = [Candidate("db", inliers, 0.1, R.tolist(), t.tolist()) for R, t in poses]
    R, t = poses[selected]
    return QueryRecord(name, R.tolist(), t.tolist(), candidates=cands, selected=selected, num_inliers=inliers)


def test_each_cause_and_part(seed):
    rng = np.random.default_rng(seed)
    n = 5
    R_gt = Rotation.random(n, random_state=seed % 2**32).as_matrix()
    t_gt = rng.normal(size=(n, 3))
    names = [f"q{i}" for i in range(n)]
    good = _pose(rng, R_gt[0], t_gt[0], deg=0.5, cm=1.0)
    records = {
        "q0": _record("q0", [good, _pose(rng, R_gt[0], t_gt[0], deg=3.0, cm=1.0)], 0),       # a hit: no row
        "q1": _record("q1", [_pose(rng, R_gt[1], t_gt[1], deg=0.5, cm=2.0),
                             _pose(rng, R_gt[1], t_gt[1], deg=3.0, cm=1.0)], 1),                # selection, rotation
        "q2": _record("q2", [_pose(rng, R_gt[2], t_gt[2], deg=0.5, cm=9.0)], 0),              # pose, translation
        "q3": QueryRecord("q3", failure="no_matches"),                                         # failed
        "q4": _record("q4", [_pose(rng, R_gt[4], t_gt[4], deg=4.0, cm=8.0)], 0),              # refinement, both
    }
    unrefined = {"q4": _pose(rng, R_gt[4], t_gt[4], deg=1.0, cm=1.0)}
    rows = classify_misses(records, names, R_gt, t_gt, angular_speed=np.arange(n, dtype=float), unrefined=unrefined)
    by = {r["query"]: r for r in rows}
    assert set(by) == {"q1", "q2", "q3", "q4"}
    assert (by["q1"]["cause"], by["q1"]["misses"]) == ("selection", "rotation")
    assert abs(by["q1"]["rotation_deg"] - 3.0) < 1e-3 and abs(by["q1"]["best_position_cm"] - 2.0) < 1e-3
    assert (by["q2"]["cause"], by["q2"]["misses"]) == ("pose", "translation")
    assert abs(by["q2"]["position_cm"] - 9.0) < 1e-3
    assert by["q3"]["cause"] == "failed" and by["q3"]["angular_speed_deg_s"] == 3.0
    assert (by["q4"]["cause"], by["q4"]["misses"]) == ("refinement", "both")
    counts = cause_counts(rows)
    assert counts == {"failed": 1, "refinement": 1, "selection": 1, "pose": 1, "misses rotation": 1,
                      "misses translation": 1, "misses both": 1}
    assert format_misses(rows).count("\n") == 5


def test_no_records_no_misses():
    assert classify_misses({}, [], np.zeros((0, 3, 3)), np.zeros((0, 3))) == []
    assert cause_counts([])["pose"] == 0
