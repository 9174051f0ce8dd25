"""The pipeline end to end on `tiny`: map building and exact reload, localization accuracy on
static queries, reproducibility, resume, bad input per query, evaluation and `dinloc demo`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dinloc_jax import LocalizeConfig, localize
from dinloc_jax.data.dataset import DatasetError
from dinloc_jax.evaluation.evaluate import evaluate, read_results
from dinloc_jax.localization.map_tracks import track_medians
from dinloc_jax.localization.mapping import MapError, build_map, load_map


def test_map_has_tracks_mesh_and_reloads_exactly(tiny_map, tiny_dataset):
    m = load_map(tiny_map)
    assert m.info["num_tracks"] > 100 and m.info["tracks_length_ge3"] > 10
    assert m.info["mesh_faces"] > 10_000
    # Track points agree with the keypoints' own depth points.
    has = (m.kp_track >= 0) & np.isfinite(m.kp_xyz[:, 0])
    err = np.linalg.norm(m.kp_xyz[has] - m.track_xyz[m.kp_track[has]], axis=1)
    assert np.median(err) < 0.05
    again = load_map(tiny_map)
    for k, v in m.arrays.items():
        assert v.dtype == again.arrays[k].dtype and np.array_equal(v, again.arrays[k]), k
    with np.load(tiny_map / "map.npz") as f:
        assert np.array_equal(f["keypoints"], m.keypoints)
    with pytest.raises(MapError, match="already holds a map"):
        build_map(tiny_dataset, tiny_map, progress=False)
    with pytest.raises(MapError, match="not a map folder"):
        load_map(tiny_map.parent / "nothing")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_track_medians_equal_a_nanmedian_per_track(seed):
    rng = np.random.default_rng(seed)
    print("seed", seed)
    n, num_tracks = 5000, 700
    track = rng.integers(-1, num_tracks, n)
    track[track == 5] = -1                                     # a track with no keypoint
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    xyz[rng.random(n) < 0.3] = np.nan                          # keypoints without depth
    xyz[track == 7] = np.nan                                   # a track without one finite point
    xyz[(track == 9)] = 1.5                                    # ties
    ref = np.full((num_tracks, 3), np.nan, np.float32)
    for k in range(num_tracks):
        members = xyz[track == k]
        if np.isfinite(members[:, 0]).any():
            ref[k] = np.nanmedian(members, axis=0)
    got = track_medians(track, xyz, num_tracks)
    assert got.dtype == np.float32 and np.array_equal(got, ref, equal_nan=True)
    assert np.isnan(got[[5, 7]]).all()
    assert track_medians(np.full(3, -1), np.zeros((3, 3), np.float32), 0).shape == (0, 3)


def test_localizes_most_static_queries_reproducibly(tiny_map, tiny_dataset, tmp_path):
    a = tmp_path / "a.txt"
    s = localize(tiny_map, tiny_dataset, "query_static", a, LocalizeConfig(variant="inloc"), progress=False)
    assert s["localized"] == s["queries"]
    rows = evaluate([a], tiny_dataset, "query_static", tmp_path / "eval", labels=["inloc"])["rows"]
    assert rows["inloc"]["0.25m_10deg"]["recall"] > 50, rows
    ceiling = rows["inloc"]["0.25m_10deg"]["ceiling"]["recall"]          # from the records beside the results
    assert ceiling >= rows["inloc"]["0.25m_10deg"]["recall"]
    assert (tmp_path / "eval" / "curves.png").stat().st_size > 1000
    b = tmp_path / "b.txt"
    localize(tiny_map, tiny_dataset, "query_static", b, LocalizeConfig(variant="inloc"), progress=False)
    assert a.read_text() == b.read_text()
    # Resume: drop the last records and the results; a re-run finishes them and gives the same file.
    log = Path(str(b) + ".jsonl")
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[: len(lines) // 2]) + "\n" + lines[len(lines) // 2][:20])
    b.unlink()
    localize(tiny_map, tiny_dataset, "query_static", b, LocalizeConfig(variant="inloc"), progress=False)
    assert a.read_text() == b.read_text()


def _copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("scene"))
    return dst


def test_bad_queries_fail_one_by_one(tiny_map, tiny_dataset, tmp_path):
    import cv2

    ds = _copy_dataset(tiny_dataset, tmp_path / "bad")
    names = (ds / "query_dynamic" / "poses.txt").read_text().split("\n")
    names = [line.split()[0] for line in names if line.strip()]
    (ds / "query_dynamic" / "rgb" / f"{names[0]}.png").unlink()                       # missing image
    intr = json.loads((ds / "intrinsics.json").read_text())
    w, h = intr["width"], intr["height"]
    cv2.imwrite(str(ds / "query_dynamic" / "rgb" / f"{names[1]}.png"), np.full((h // 2, w // 2, 3), 128,
                                                                             np.uint8))  # wrong size
    cv2.imwrite(str(ds / "query_dynamic" / "rgb" / f"{names[2]}.png"), np.full((h, w, 3), 128, np.uint8))  # blank
    inst = cv2.imread(str(ds / "query_dynamic" / "instances" / f"{names[3]}.png"), cv2.IMREAD_UNCHANGED)
    inst[:] = 9999                                                                     # all one person
    cv2.imwrite(str(ds / "query_dynamic" / "instances" / f"{names[3]}.png"), inst)
    table = json.loads((ds / "query_dynamic" / "instances" / f"{names[3]}.json").read_text())
    table["9999"] = "person"
    (ds / "query_dynamic" / "instances" / f"{names[3]}.json").write_text(json.dumps(table))
    out = tmp_path / "r.txt"
    s = localize(tiny_map, ds, "query_dynamic", out, LocalizeConfig(variant="d-inloc"), progress=False, limit=6)
    codes = s["failure_codes"]
    assert codes[names[0]] == "unreadable_image" and "missing image" in s["failed"][names[0]]
    assert codes[names[1]] == "wrong_size"
    assert codes[names[2]] in ("too_few_keypoints", "no_consensus")
    assert codes[names[3]] == "too_few_keypoints"          # every keypoint on the person
    assert set(codes) == set(names[:4])
    assert s["localized"] == 2 and set(read_results(out)) == set(names[4:6])
    rows = evaluate([out], ds, "query_dynamic", tmp_path / "ev", labels=["x"])["rows"]
    # No pose: the four failure codes above and the queries beyond the limit (no record).
    assert rows["x"]["1m_10deg"]["misses"]["failed"] == len(names) - 2
    assert rows["x"]["localized"] == 2 and rows["x"]["queries"] == len(names)


def test_corrupt_feature_cache_is_rebuilt(tiny_map, tiny_dataset, tmp_path):
    m = tmp_path / "map"
    shutil.copytree(tiny_map, m)
    for f in (m / "cache").rglob("features-*.h5"):
        f.write_bytes(b"not hdf5")
    out = tmp_path / "r.txt"
    with pytest.warns(UserWarning, match="corrupt"):
        s = localize(m, tiny_dataset, "query_static", out, LocalizeConfig(), progress=False, limit=2)
    assert s["localized"] == 2


def test_dinloc_demo_on_tiny(tiny_dataset, tmp_path):
    from dinloc_jax.cli import main

    shutil.copytree(tiny_dataset, tmp_path / "tiny")
    assert main(["demo", "--out", str(tmp_path), "--preset", "tiny"]) == 0
    report = (tmp_path / "report.md").read_text()
    assert "query_dynamic" in report and "d-inloc" in report and "d-inloc++ vs d-inloc" in report
    for split in ("query_static", "query_dynamic"):
        assert (tmp_path / "eval" / split / "curves.png").exists()
    assert main(["localize", str(tmp_path / "nope"), str(tiny_dataset), "--split", "query_static",
                 "--out", str(tmp_path / "x.txt")]) == 2


def test_wrong_size_depth_is_a_clear_error_before_any_work(tiny_dataset, tmp_path):
    import cv2

    ds = _copy_dataset(tiny_dataset, tmp_path / "bad")
    depth = sorted((ds / "db" / "depth").glob("*.png"))[3]
    cv2.imwrite(str(depth), np.zeros((10, 20), np.uint16))
    with pytest.raises(DatasetError, match=rf"{depth.name}: size 20 x 10, the dataset's intrinsics say"):
        build_map(ds, tmp_path / "map", progress=False)     # found by the header check, before any work
    assert not (tmp_path / "map").exists()


def test_map_holds_database_masks_with_gamma(tiny_map, tiny_dataset):
    """The map's per-keypoint instance ids, mask sizes and categories equal what segmenting the
    database image gives, and the small-mask reassignment (gamma) is applied to them."""
    from dinloc_jax.data.dataset import load
    from dinloc_jax.masks.criteria import NUM_INSTANCES, STATIC, UNKNOWN
    from dinloc_jax.masks.segmenters import OracleSegmenter, segment_compact

    m = load_map(tiny_map)
    ds = load(tiny_dataset, splits=("db",))
    cfg = m.config
    for i, name in enumerate(ds["db"].names[:40]):
        inst, cat = segment_compact(OracleSegmenter(), ds, "db", name, ds.read_rgb("db", name), NUM_INSTANCES)
        kp = m.keypoints[m.image_slice(i)]
        px = np.rint(kp).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < inst.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < inst.shape[0])
        rows, cols = np.clip(px[:, 1], 0, inst.shape[0] - 1), np.clip(px[:, 0], 0, inst.shape[1] - 1)
        expect = np.where(inside, inst[rows, cols], 0)
        assert np.array_equal(m.kp_instance[m.image_slice(i)], expect), name
        sizes = np.bincount(inst.ravel(), minlength=NUM_INSTANCES)[:NUM_INSTANCES]
        assert np.array_equal(m.mask_pixels[i], sizes)
        assert np.array_equal(m.mask_category_raw[i], cat)
        small = (cat == UNKNOWN) & (sizes < cfg.gamma)
        assert np.array_equal(m.mask_category[i], np.where(small, STATIC, cat))
    assert m.mask_category.dtype == np.int8 and m.kp_instance.dtype == np.uint8


def test_missing_database_masks_fail_at_map_time(tiny_dataset, tmp_path):
    ds = _copy_dataset(tiny_dataset, tmp_path / "bad")
    victim = sorted((ds / "db" / "instances").glob("*.json"))[5]
    victim.unlink()
    with pytest.raises(DatasetError, match=rf"missing file .*{victim.name}"):
        build_map(ds, tmp_path / "map", progress=False)
    assert not (tmp_path / "map").exists()
