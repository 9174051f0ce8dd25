"""`dinloc densify` on the `tiny` dataset: virtual views between the stations, checked against the
real database images (depth and colour), and a map built on the result (fusion and tracks of the
real images only, the same mesh)."""

from __future__ import annotations

import numpy as np
import pytest

from dinloc_jax.data.dataset import DatasetError, load
from dinloc_jax.data.virtual_views import DensifyConfig, densify
from dinloc_jax.geometry.view_placement import tilt_degrees, up_direction


def _project(K, R, t, X):
    x = X @ R.T + t
    z = x[:, 2]
    uv = x[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


SPACING = DensifyConfig(spacing=1.2)      # coarser than the default: fewer views, a quicker test


@pytest.fixture(scope="module")
def dense(tiny_dataset, tiny_map, tmp_path_factory):
    out = tmp_path_factory.mktemp("dense") / "tiny_dense"
    summary = densify(tiny_dataset, tiny_map, out, SPACING, progress=False)
    return out, summary


def test_virtual_views_agree_with_the_real_images(dense, tiny_dataset, seed):
    out, summary = dense
    src, ds = load(tiny_dataset), load(out)
    db, real = ds["db"], src["db"]
    assert summary["virtual"] > 0 and len(db.virtual) == summary["virtual"]
    assert [n for n in db.names if n not in db.virtual] == real.names
    np.testing.assert_allclose(db.R[:len(real)], real.R) and np.testing.assert_allclose(db.t[:len(real)], real.t)
    up = up_direction(real.R)
    virt = [i for i, n in enumerate(db.names) if n in db.virtual]
    assert np.all(np.abs(tilt_degrees(db.R[virt], up)) <= 15.0 + 1e-6)
    d = np.linalg.norm(db.centers[virt][:, None] - real.centers[None], axis=2).min(1)
    assert np.all(d >= SPACING.spacing / 2 - 1e-6)      # none on top of a real camera
    K, W, H = ds.intrinsics.K, ds.intrinsics.width, ds.intrinsics.height
    rng = np.random.default_rng(seed)
    seen = agree = 0
    for i in rng.choice(virt, size=min(4, len(virt)), replace=False):
        depth, rgb = ds.read_depth("db", db.names[i]), ds.read_rgb("db", db.names[i]).astype(np.float64)
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(u), size=min(400, len(u)), replace=False)
        u, v = u[pick], v[pick]
        z = depth[v, u].astype(np.float64)
        X = (np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1) - db.t[i]) @ db.R[i]
        for j in np.argsort(np.linalg.norm(real.centers - db.centers[i], axis=1))[:12]:
            # float64 reference: the real images whose own depth sees the virtual view's surface point
            uv, zj = _project(K, real.R[j], real.t[j], X)
            ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            inside = (zj > 0.1) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
            ui, vi = np.clip(ui, 0, W - 1), np.clip(vi, 0, H - 1)
            dj = np.where(inside, src.read_depth("db", real.names[j])[vi, ui], 0.0)
            sees = inside & (dj > 0) & (np.abs(dj - zj) < 0.05 + 0.02 * zj)
            colour = src.read_rgb("db", real.names[j])[vi[sees], ui[sees]].astype(np.float64)
            seen += int(sees.sum())
            agree += int((np.abs(colour - rgb[v[sees], u[sees]]).max(1) <= 40).sum())
    # the mesh's depth puts the virtual pixels on surfaces the real images see, and their colours are
    # the real images' there (up to sampling and the choice among the images that see the point)
    assert seen > 200, f"only {seen} (point, real image) pairs agree in depth"
    assert agree / seen > 0.7, f"{agree} of {seen} colours agree"


def test_densify_refuses_bad_inputs(dense, tiny_dataset, tiny_map, tmp_path):
    out, _ = dense
    with pytest.raises(DatasetError, match="exists"):
        densify(tiny_dataset, tiny_map, out, progress=False)
    with pytest.raises(DatasetError, match="already holds virtual views"):
        densify(out, tiny_map, tmp_path / "again", progress=False)


@pytest.fixture(scope="module")
def dense_map(dense, tmp_path_factory):
    from dinloc_jax.localization.mapping import build_map

    return build_map(dense[0], tmp_path_factory.mktemp("dense_map") / "map", progress=False)


def test_map_of_a_densified_dataset(dense, dense_map, tiny_map):
    from dinloc_jax.localization.map_store import load_map

    out, summary = dense
    m, base = dense_map, load_map(tiny_map)
    assert m.info["num_virtual"] == summary["virtual"]
    assert m.info["num_images"] == len(base.db_names) + summary["virtual"]
    # pair matching and fusion read the real images only: the same pairs, tracks and mesh as the map of
    # the original dataset, the virtual views appended
    assert m.info["num_pairs"] == base.info["num_pairs"] and m.info["num_tracks"] == base.info["num_tracks"]
    n_real = int(base.kp_offsets[-1])
    np.testing.assert_array_equal(m.kp_track[:n_real], base.kp_track)
    np.testing.assert_array_equal(m.keypoints[:n_real], base.keypoints)
    np.testing.assert_array_equal(m.mesh_faces, base.mesh_faces)
    np.testing.assert_array_equal(m.mesh_vertices, base.mesh_vertices)
    virtual = load(out)["db"].virtual
    for i, n in enumerate(m.db_names):
        if str(n) in virtual:
            assert np.all(m.kp_track[m.image_slice(i)] == -1), f"{n}: a virtual view joined a track"
            assert np.isfinite(m.kp_xyz[m.image_slice(i)]).mean() > 0.9


def test_virtual_views_script(dense, dense_map, tiny_map, tiny_dataset, tmp_path):
    """experiments/virtual_views.py (listed in test_experiments' coverage) on two `tiny` queries, on the
    densified dataset and map made above: both rows, the cost line."""
    import importlib.util
    import json
    import os
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "virtual_views.py"
    spec = importlib.util.spec_from_file_location("experiments_virtual_views", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    os.symlink(dense[0], tmp_path / "virtual_map-views")
    os.symlink(dense_map.root, tmp_path / "virtual_map")
    assert mod.main([str(tiny_map), str(tiny_dataset), "--out", str(tmp_path), "--splits", "query_static",
                     "--limit", "2"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert set(m["query_static"]) == {"base", "virtual"}
    assert m["cost"]["virtual"]["images"] == m["cost"]["base"]["images"] + dense[1]["virtual"]
    table = (tmp_path / "table.md").read_text()
    assert "| query_static | virtual |" in table and "Cost: base map" in table


def test_densify_resumes_an_interrupted_run(dense, tiny_dataset, tiny_map, tmp_path):
    """A run stopped part-way (its `.OUT.partial` folder, some views missing) finishes with the files
    of an uninterrupted run; a partial folder of other settings is started afresh."""
    import hashlib
    import json
    import shutil

    out, summary = dense
    part = tmp_path / ".again.partial"
    shutil.copytree(out, part, symlinks=True)
    (part / "db" / "poses.txt").unlink()
    (part / "db" / "virtual.txt").unlink()
    (part / "densify.json").unlink()
    started = {k: summary[k] for k in ("source", "map", "config")}
    (part / "started.json").write_text(json.dumps(started))
    views = sorted((part / "db" / "rgb").glob("virtual_*.png"))
    for v in views[len(views) // 2:]:
        v.unlink()
    again = densify(tiny_dataset, tiny_map, tmp_path / "again", SPACING, progress=False)
    assert again == summary and not part.exists()

    def digest(root):
        return {p.relative_to(root).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*.png")) + [root / "db" / "poses.txt", root / "db" / "virtual.txt"]
                if "virtual" in p.name or p.suffix == ".txt"}
    assert digest(tmp_path / "again") == digest(out)
    stale = tmp_path / ".other.partial"                     # a partial run of other settings ...
    shutil.copytree(tmp_path / "again", stale, symlinks=True)
    (stale / "started.json").write_text(json.dumps(started))
    few = DensifyConfig(spacing=1.2, min_valid=1.01)          # ... (these keep no view: a quick run)
    assert densify(tiny_dataset, tiny_map, tmp_path / "other", few, progress=False)["virtual"] == 0
    assert not list((tmp_path / "other" / "db" / "rgb").glob("virtual_*")), "the stale partial's views survived"


def test_reused_real_part_equals_a_full_rebuild(dense, dense_map, tmp_path):
    """build-map of a densified dataset takes the real images' part from the source map
    (`map_reuse`): every array and the mesh equal a build that computes it all again."""
    from dinloc_jax.localization.mapping import build_map

    assert dense_map.info["reused_from"]
    full = build_map(dense[0], tmp_path / "full", progress=False, reuse=False, train_head=False)
    assert "reused_from" not in full.info
    assert full.arrays.keys() == dense_map.arrays.keys()
    for k, v in full.arrays.items():
        nan = v.dtype.kind == "f"
        assert v.dtype == dense_map.arrays[k].dtype and np.array_equal(v, dense_map.arrays[k], equal_nan=nan), k
    for k in ("num_pairs", "num_verified_matches", "num_tracks", "tracks_length_ge3", "mesh_faces", "num_virtual"):
        assert full.info[k] == dense_map.info[k], k


def test_build_map_with_virtual_views_in_one_command(tiny_dataset, tiny_map, tmp_path, capsys):
    """`dinloc build-map DATASET --out MAP --virtual-views`: the map of the real images (here already
    there, so kept: the step resumes), the views beside it, the map of both; a rerun refuses, a
    dataset without a level database is a one-line error."""
    import json
    import shutil

    from dinloc_jax.cli import main
    from dinloc_jax.localization.map_store import load_map

    out = tmp_path / "map"
    shutil.copytree(tiny_map, tmp_path / "map-base")
    assert main(["build-map", str(tiny_dataset), "--out", str(out), "--virtual-views", "on"]) == 0
    said = capsys.readouterr().out
    assert "virtual views:" in said and str(tmp_path / "map-views") in said
    m = load_map(out)
    info = json.loads((out / "virtual_build.json").read_text())
    assert m.info["num_virtual"] == info["virtual"] > 0 and m.info["reused_from"] == str((tmp_path / "map-base"))
    assert info["seconds"]["base_map"] < 5.0, "the map of the real images was rebuilt, not kept"
    assert load(tmp_path / "map-views")["db"].virtual and (out / "retrieval.json").exists()
    assert main(["build-map", str(tiny_dataset), "--out", str(out)]) == 2
    assert "already holds a map" in capsys.readouterr().err


@pytest.mark.parametrize("segmenter", ["oracle", "none"])
def test_maskless_images_equal_their_segmentation(dense, dense_map, segmenter):
    """The images `maskless_images` skips (the rendered views with the oracle, all with `none`) get
    the arrays segmenting them gives: their instance maps are empty."""
    from dataclasses import replace

    from dinloc_jax.localization.map_masks import maskless_images, segment_database

    ds = load(dense[0])
    db, m = ds["db"], dense_map
    skip = maskless_images(db, segmenter)
    assert skip == (frozenset(db.names) if segmenter == "none" else db.virtual) and db.virtual
    keypoints = {str(n): m.keypoints[m.image_slice(i)] for i, n in enumerate(m.db_names)}
    config = replace(m.config, segmenter=segmenter)
    fast = segment_database(ds, db.names, keypoints.get, config, False, skip)
    slow = segment_database(ds, db.names, keypoints.get, config, False)
    assert fast.keys() == slow.keys()
    for k in fast:
        assert fast[k].dtype == slow[k].dtype and np.array_equal(fast[k], slow[k]), k
    if segmenter == "oracle":     # the real images' dynamic masks are there (not all background)
        assert (fast["mask_category_raw"] != fast["mask_category_raw"][0]).any()
