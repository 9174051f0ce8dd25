"""The batched ablation against the pipeline and against the plain loop over settings, on `tiny`."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from dinloc_jax import LocalizeConfig, Localizer, localize
from dinloc_jax.evaluation.ablation import (
    METRIC_COLUMNS,
    AblationError,
    cached_inputs,
    grid_settings,
    parse_grid,
    run_ablation,
    run_query_grid,
    run_query_loop,
)
from dinloc_jax.localization.pipeline import DatasetQueries

SPLIT = "query_dynamic"
QUERIES = 6
GRID = {"gamma": (100, 400), "delta": (3e-5, 1e-2), "pnp_threshold_px": (4.0, 8.0)}


def test_parse_grid_names_the_bad_argument():
    assert parse_grid(["gamma=100,400", "pnp_threshold_px=4,8"]) == {"gamma": (100, 400),
                                                                     "pnp_threshold_px": (4.0, 8.0)}
    with pytest.raises(AblationError, match="unknown field 'gama'"):
        parse_grid(["gama=1,2"])
    with pytest.raises(AblationError, match="expected FIELD=V1"):
        parse_grid(["gamma"])
    with pytest.raises(AblationError, match="must be floats"):
        parse_grid(["delta=a,b"])
    assert len(grid_settings(parse_grid(None), LocalizeConfig())) == 48
    assert parse_grid(["selection_tolerance=0,0.005"]) == {"selection_tolerance": (0.0, 0.005)}


def test_a_base_config_with_a_stage_the_ablation_does_not_run_is_refused(tmp_path):
    for field, value in (("fuse", True), ("correct", 3), ("refine", True)):
        with pytest.raises(AblationError, match=f"base config sets {field}"):
            run_ablation(tmp_path / "no_map", tmp_path / "no_data", SPLIT, tmp_path / "out", GRID,
                         LocalizeConfig(variant="d-inloc", **{field: value}))
    with pytest.raises(AblationError, match=r"variant 'd-inloc\+\+' selects with a ranker"):
        run_ablation(tmp_path / "no_map", tmp_path / "no_data", SPLIT, tmp_path / "out", GRID,
                     LocalizeConfig(variant="d-inloc++"))


@pytest.fixture(scope="module")
def ablation(tiny_map, tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    base = LocalizeConfig(variant="d-inloc")
    res = run_ablation(tiny_map, tiny_dataset, SPLIT, out, GRID, base, limit=QUERIES, progress=False)
    pipe = out / "pipeline.txt"
    localize(tiny_map, tiny_dataset, SPLIT, pipe, base, progress=False, limit=QUERIES)
    return out, res, pipe


def test_default_row_is_the_pipeline(ablation, tiny_dataset):
    from dinloc_jax.data.dataset import load
    from dinloc_jax.evaluation.evaluate import pose_errors, read_results, summarize
    from dinloc_jax.localization.records import read_records

    out, res, pipe = ablation
    j = next(i for i, s in enumerate(res.settings) if s == LocalizeConfig(variant="d-inloc"))
    records = read_records(pipe.with_name(pipe.name + ".jsonl"))
    for q, name in enumerate(res.names):
        a, rec = res.results[q][j], records[name]
        assert (a.R is None) == (rec.R is None), name
        if a.R is not None:
            assert np.array_equal(a.R, np.asarray(rec.R)) and np.array_equal(a.t, np.asarray(rec.t)), name
    # the row's numbers are evaluate's on the pipeline's results for the same queries
    ds = load(tiny_dataset, splits=(SPLIT,), check_files=False)
    idx = [ds[SPLIT].index(n) for n in res.names]
    pos, rot = pose_errors(read_results(pipe), res.names, ds[SPLIT].R[idx], ds[SPLIT].t[idx])
    ev = summarize(pos, rot)
    row = res.rows[j]
    for col, key in zip(METRIC_COLUMNS[:3], ("0.25m_10deg", "0.5m_10deg", "1m_10deg")):
        assert row[col] == ev[key]["recall"]
    # (the results file stores quaternions in text: equal to its rounding)
    assert row["median_pos_m"] == pytest.approx(ev["median_position_m"], abs=1e-5)
    assert row["median_rot_deg"] == pytest.approx(ev["median_rotation_deg"], abs=1e-3)


def test_batched_grid_equals_the_loop(ablation, tiny_map, tiny_dataset):
    from dinloc_jax.data.dataset import load
    from dinloc_jax.localization.mapping import load_map

    out, res, _ = ablation
    ds = load(tiny_dataset, splits=(SPLIT,), check_files=False)
    queries = DatasetQueries(Localizer(load_map(tiny_map), LocalizeConfig(variant="d-inloc")), ds, SPLIT)
    loc = queries.loc
    inputs = cached_inputs(queries, res.names[:3], out / "cache" / SPLIT, progress=False)
    distinct = set()
    for q, inp in enumerate(inputs):
        loop = run_query_loop(loc, inp, ds.read_rgb(SPLIT, inp.name), ds[SPLIT].index(inp.name), res.settings)
        for a, b in zip(res.results[q], loop):
            assert a.failure == b.failure
            if a.R is not None:
                assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
                distinct.add(a.t.tobytes())
    assert len(distinct) > 1          # the grid changes answers: the test can tell settings apart


def test_selection_tolerance_as_a_grid_field_equals_the_loop(ablation, tiny_map, tiny_dataset):
    from dataclasses import replace

    from dinloc_jax.data.dataset import load
    from dinloc_jax.localization.mapping import load_map

    out, res, _ = ablation
    ds = load(tiny_dataset, splits=(SPLIT,), check_files=False)
    queries = DatasetQueries(Localizer(load_map(tiny_map), LocalizeConfig(variant="d-inloc")), ds, SPLIT)
    loc = queries.loc
    settings = [replace(res.settings[0], selection_tolerance=v) for v in (None, 0.0, 0.005, 1.0)]
    settings.append(replace(res.settings[0], refit=False))          # the selected candidate's own PnP pose
    moved = []
    for inp in cached_inputs(queries, res.names[:3], out / "cache" / SPLIT, progress=False):
        rgb, index = ds.read_rgb(SPLIT, inp.name), ds[SPLIT].index(inp.name)
        grid, loop = run_query_grid(loc, inp, rgb, index, settings), run_query_loop(loc, inp, rgb, index, settings)
        for a, b in zip(grid, loop):
            assert a.failure == b.failure and (a.R is None or np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t))
        if grid[0].R is not None:
            assert np.array_equal(grid[0].R, grid[2].R)            # None is the scorer's resolution, 0.005
            moved.append(not np.array_equal(grid[0].t, grid[-1].t))
    assert any(moved)                                               # the refit (default) moved some pose


def test_outputs_written(ablation):
    out, res, _ = ablation
    with open(out / "ablation.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    head = list(rows[0])
    assert head[:7] == ["gamma", "delta", "min_track_length", "pnp_threshold_px", "candidates", "pnp_hypotheses",
                        "selection_tolerance"]
    assert head[7:12] == list(METRIC_COLUMNS)
    assert rows[0]["selection_tolerance"] == ""            # not gridded: None, the scorer's resolution
    for a, b in (("gamma", "delta"), ("gamma", "pnp_threshold_px"), ("delta", "pnp_threshold_px")):
        assert (out / f"heatmap_{a}_{b}.png").stat().st_size > 1000
    assert (out / "ablation.md").read_text().count("\n") >= 9
