"""Evaluation on hand-made results with known errors: thresholds, medians, failed queries
counted as not localized, malformed files named with their line."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinloc_jax.evaluation.evaluate import EvaluateError, pose_errors, read_results, summarize


def _line(name, R, t):
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return f"{name} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]}"


def test_known_errors_and_missing_queries(tmp_path, seed):
    rng = np.random.default_rng(seed)
    n = 6
    R_gt = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    t_gt = rng.normal(size=(n, 3))
    shifts = [0.1, 0.3, 0.7, 2.0, 0.1]                   # camera-centre offsets (m); query 5 missing
    turns = [1.0, 2.0, 3.0, 1.0, 20.0]                   # extra rotation (deg)
    lines = []
    for i, (d, a) in enumerate(zip(shifts, turns)):
        C = -R_gt[i].T @ t_gt[i] + d * np.array([0.6, 0.0, 0.8])
        R = Rotation.from_rotvec(np.radians(a) * np.array([0, 0, 1.0])).as_matrix() @ R_gt[i]
        lines.append(_line(f"q{i}", R, -R @ C))
    path = tmp_path / "r.txt"
    path.write_text("\n".join(lines) + "\n")
    pos, rot = pose_errors(read_results(path), [f"q{i}" for i in range(n)], R_gt, t_gt)
    assert np.allclose(pos[:5], shifts, atol=1e-6) and np.allclose(rot[:5], turns, atol=1e-4)
    assert np.isinf(pos[5]) and np.isinf(rot[5])
    row = summarize(pos, rot)
    assert row["0.25m_10deg"]["recall"] == pytest.approx(100 / 6)          # q4 is within 0.25 m but turned 20 deg
    assert row["0.5m_10deg"]["recall"] == pytest.approx(200 / 6)
    assert row["1m_10deg"]["recall"] == pytest.approx(300 / 6)
    lo, hi = row["1m_10deg"]["ci95"]
    assert 0 <= lo < 50 < hi <= 100
    assert row["localized"] == 5 and row["queries"] == 6
    assert row["median_position_m"] == pytest.approx(0.5)        # median of 0.1 0.1 0.3 0.7 2 inf


def test_malformed_results_name_the_line(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("q0 1 0 0 0 0 0 0\nq1 1 0 0\n")
    with pytest.raises(EvaluateError, match=r"bad.txt:2"):
        read_results(p)
    p.write_text("q0 1 0 0 0 0 nan 0\n")
    with pytest.raises(EvaluateError, match=r"bad.txt:1"):
        read_results(p)
    with pytest.raises(EvaluateError, match="does not exist"):
        read_results(tmp_path / "nope.txt")


def test_miss_causes_and_picked_best_on_known_records(seed):
    """Two queries with three candidates each: one picks its best candidate (by rot + 10 pos),
    one picks a worse one that misses while a good one was there (a selection miss)."""
    from dinloc_jax.evaluation.evaluate import miss_analysis
    from dinloc_jax.localization.records import Candidate, QueryRecord

    rng = np.random.default_rng(seed)
    R_gt = np.stack([np.eye(3), np.eye(3)])
    t_gt = rng.normal(size=(2, 3))

    def cand(dx):
        return Candidate("db0", 10, 0.5, np.eye(3).tolist(), (t_gt[0] - np.array([dx, 0, 0])).tolist())

    recs = {"a": QueryRecord("a", candidates=[cand(0.5), cand(0.01), cand(2.0)], selected=1),
            "b": QueryRecord("b", candidates=[cand(0.05), cand(3.0), cand(1.5)], selected=1)}
    for i, (name, r) in enumerate(recs.items()):
        r.candidates = [Candidate(c.db, c.inliers, c.error, c.R, (np.array(c.t) - t_gt[0] + t_gt[i]).tolist())
                        for c in r.candidates]
        r.R, r.t = r.candidates[r.selected].R, r.candidates[r.selected].t
    pos = np.array([0.01, 3.0])
    rot = np.zeros(2)
    out = miss_analysis(recs, ["a", "b"], pos, rot, R_gt, t_gt, {}, seed=seed)
    assert out["picked_best"]["rate"] == 50.0 and out["picked_best"]["queries"] == 2
    assert out["0.25m_10deg"]["misses"]["selection"] == 1
    assert out["0.25m_10deg"]["ceiling"]["recall"] == 100.0
    assert out["0.25m_10deg"]["kinds"] == {"selection": {"few matches": 1, "shifted": 0, "elsewhere": 0,
                                                         "near miss": 0, "no pose": 0}}     # no matches recorded: few
    # a reported pose within where no candidate is (a re-fitted pose, `--refit`): counted in the
    # ceiling (never below the rate) and no miss; reported outside, the ceiling drops with it
    far = {"c": QueryRecord("c", candidates=[cand(0.5), cand(2.0)], selected=0)}
    for pos_c, ceiling in ((0.1, 100.0), (0.4, 0.0)):
        out = miss_analysis(far, ["c"], np.array([pos_c]), np.zeros(1), R_gt[:1], t_gt[:1], {}, seed=seed)
        assert out["0.25m_10deg"]["ceiling"]["recall"] == ceiling
        assert sum(out["0.25m_10deg"]["misses"].values()) == (ceiling == 0.0)


def test_miss_kinds_on_known_records(seed):
    """Each kind from a record built for it: few matches (by the largest count, whatever the pose),
    shifted (the rotation within the missed threshold's angle, at any distance, when that angle is
    given), elsewhere (past 2 m or past 45 deg), near miss (inside both), no pose (a failure with
    matches); the table counts only the missed queries, under their causes."""
    from dinloc_jax.evaluation.miss_kinds import FEW_MATCHES, MISS_KINDS, format_kinds, kinds_by_cause, miss_kind
    from dinloc_jax.localization.records import QueryRecord

    rng = np.random.default_rng(seed)
    many = [int(x) for x in rng.integers(FEW_MATCHES, 500, size=4)]
    few = QueryRecord("few", matches=[FEW_MATCHES - 1, 3])
    ok = QueryRecord("ok", matches=many)
    inf = float("inf")
    assert miss_kind(few, 0.5, 1.0, 2.0, 45.0) == "few matches"
    assert miss_kind(None, inf, inf, 2.0, 45.0) == "few matches"
    assert miss_kind(ok, inf, inf, 2.0, 45.0) == "no pose"
    assert miss_kind(ok, 2.5, 1.0, 2.0, 45.0) == "elsewhere" == miss_kind(ok, 0.1, 170.0, 2.0, 45.0)
    assert miss_kind(ok, 1.9, 44.0, 2.0, 45.0) == "near miss"
    d, a = float(rng.uniform(0.3, 12.0)), float(rng.uniform(0.0, 10.0))      # right heading, wrong position
    assert miss_kind(ok, d, a, 2.0, 45.0, 10.0) == "shifted"
    assert miss_kind(ok, d, a, 2.0, 45.0) in ("elsewhere", "near miss")      # no threshold angle: no shifted kind
    assert miss_kind(ok, 0.1, 10.5, 2.0, 45.0, 10.0) == "near miss"           # past the angle: not shifted
    assert miss_kind(ok, 2.5, 44.0, 2.0, 45.0, 10.0) == "elsewhere"
    assert miss_kind(few, d, a, 2.0, 45.0, 10.0) == "few matches"
    assert miss_kind(ok, inf, inf, 2.0, 45.0, 10.0) == "no pose"
    names = ["few", "ok", "hit"]
    records = {"few": few, "ok": ok, "hit": QueryRecord("hit", matches=many)}
    table = kinds_by_cause(records, names, np.array([0.5, 3.0, 0.0]), np.array([1.0, 2.0, 0.0]),
                           ["pose", "retrieval", None], 2.0, 45.0)
    assert table == {"pose": dict(zip(MISS_KINDS, (1, 0, 0, 0, 0))),
                     "retrieval": dict(zip(MISS_KINDS, (0, 0, 1, 0, 0)))}
    assert kinds_by_cause(records, names, np.array([0.5, 3.0, 0.0]), np.array([1.0, 2.0, 0.0]),
                          ["pose", "retrieval", None], 2.0, 45.0, 10.0)["retrieval"]["shifted"] == 1
    text = format_kinds({"m": table}, ("failed", "retrieval", "pose"), "0.25 m, 10 deg")
    assert "| m | retrieval | 0 | 0 | 1 | 0 | 0 |" in text and "| m | pose | 1 | 0 | 0 | 0 | 0 |" in text
    assert "failed" not in text.split("\n", 2)[2]
