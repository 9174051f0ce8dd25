"""Ray (`--workers N`): the same dataset bytes, the same map and the same localization results as
one process, and a worker killed mid-run has its work retried with the output unchanged."""

from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")


def _same_tree(a: Path, b: Path) -> list[str]:
    """Relative paths that differ (content or presence) between two folders."""
    fa = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    diff = sorted(str(p) for p in fa ^ fb)
    diff += [str(p) for p in sorted(fa & fb) if not filecmp.cmp(a / p, b / p, shallow=False)]
    return diff


def test_generate_with_two_workers_gives_the_same_bytes(tiny_dataset, tmp_path):
    from render.generate import generate

    generate("tiny", 0, tmp_path / "tiny", progress=False, workers=2)
    assert _same_tree(tiny_dataset, tmp_path / "tiny") == []


def test_build_map_with_two_workers_gives_the_same_map(tiny_dataset, tiny_map, tmp_path):
    from dinloc_jax.localization.mapping import build_map, load_map

    m2 = build_map(tiny_dataset, tmp_path / "map", progress=False, workers=2)
    m1 = load_map(tiny_map)
    assert set(m1.arrays) == set(m2.arrays)
    for k, v in m1.arrays.items():
        assert np.array_equal(v, m2.arrays[k], equal_nan=v.dtype.kind == "f"), k
    assert {k: v for k, v in m1.info.items() if k != "timings"} == \
        {k: v for k, v in m2.info.items() if k != "timings"}


def test_localize_with_two_workers_and_a_killed_worker_gives_the_same_results(tiny_dataset, tiny_map, tmp_path,
                                                                               monkeypatch):
    from dinloc_jax import LocalizeConfig, localize
    from dinloc_jax.localization.records import read_records

    cfg = LocalizeConfig(variant="d-inloc")
    one = localize(tiny_map, tiny_dataset, "query_dynamic", tmp_path / "w1.txt", cfg, progress=False, limit=5)
    marker = tmp_path / "crashed"
    monkeypatch.setenv("DINLOC_TEST_CRASH_ONCE", str(marker))
    two = localize(tiny_map, tiny_dataset, "query_dynamic", tmp_path / "w2.txt", cfg, progress=False, limit=5,
                   workers=2)
    assert marker.exists(), "the test hook did not kill a worker"
    assert two["localized"] == one["localized"] == 5
    assert (tmp_path / "w1.txt").read_bytes() == (tmp_path / "w2.txt").read_bytes()
    r1, r2 = read_records(str(tmp_path / "w1.txt") + ".jsonl"), read_records(str(tmp_path / "w2.txt") + ".jsonl")
    assert set(r1) == set(r2)
    for name, a in r1.items():
        b = r2[name]
        assert (a.R, a.t, a.retrieved, a.matches, a.inliers, a.selected) == (b.R, b.t, b.retrieved, b.matches,
                                                                              b.inliers, b.selected)
        assert [(c.db, c.inliers, c.error) for c in a.candidates] == [(c.db, c.inliers, c.error)
                                                                      for c in b.candidates]


def test_workers_must_be_positive():
    from dinloc_jax.distributed import wanted

    with pytest.raises(ValueError, match="--workers 0"):
        wanted(0, None)
    assert not wanted(1, None) and wanted(2, None) and wanted(1, "10.0.0.1:6379")
