"""The generator's output checked independently of the renderer (geometry, masks, format)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from shapely.geometry import Polygon

from dinloc_jax.data import dataset as dsm
from render import generate as gen


def _backproject(depth, K, R, t):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    x_cam = np.linalg.inv(K) @ np.vstack([u, v, np.ones_like(u)]) * z
    return (R.T @ (x_cam - t[:, None])).T


def _project(X, K, R, t):
    xc = R @ X.T + t[:, None]
    uv = (K @ xc)[:2] / xc[2]
    return uv.T, xc[2]


def _depth_disagreement(ds, split_a, a, split_b, b):
    """Median |z_reprojected - z_observed| / z over points of image a seen in image b."""
    K = ds.intrinsics.K
    A, B = ds[split_a], ds[split_b]
    ia, ib = A.index(a), B.index(b)
    X = _backproject(ds.read_depth(split_a, a), K, A.R[ia], A.t[ia])
    uv, z = _project(X, K, B.R[ib], B.t[ib])
    db = ds.read_depth(split_b, b)
    h, w = db.shape
    px = np.rint(uv).astype(int)
    ok = (z > 0.1) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    zb = db[px[ok, 1], px[ok, 0]]
    good = zb > 0
    return np.median(np.abs(zb[good] - z[ok][good]) / z[ok][good]), good.sum()


def test_depth_reprojects_consistently(tiny_dataset):
    ds = dsm.load(tiny_dataset)
    db = ds["db"]
    names = db.names
    # Same sweep, neighbouring yaw (30 deg apart, strong overlap), and same yaw, other sweep.
    pairs = [(names[0], names[1])]
    sweeps = sorted({n.split("_")[0] for n in names})
    pairs.append((f"{sweeps[0]}_y000_p000", f"{sweeps[1]}_y000_p000"))
    pairs.append((f"{sweeps[0]}_y090_p-30", f"{sweeps[0]}_y090_p000"))
    for a, b in pairs:
        err, n = _depth_disagreement(ds, "db", a, "db", b)
        assert n > 1000, (a, b, n)
        assert err < 0.01, (a, b, err)
    # Queries against the map.
    q = ds["query_static"].names[0]
    err, n = _depth_disagreement(ds, "query_static", q, "db", names[0].split("_")[0] + "_" + q.split("_", 1)[1])
    assert err < 0.01


def _scene_meshes(root: Path, split: str):
    objs = json.loads((root / "scene" / "objects.json").read_text())
    meshes = [(0, trimesh.load(root / "scene" / "static_scene.ply", process=False))]
    for o in objs["objects"]:
        inst = o["instance"]
        present = (o["status"] == "map" and (split != "query_dynamic" or inst not in objs["moved_map_instances"])) \
            or (o["status"] != "map" and split == "query_dynamic")
        if present:
            meshes.append((inst, trimesh.load(root / "scene" / "objects" / f"{inst:04d}.ply", process=False)))
    return meshes


def _raycast_ids(meshes, K, R, t, w, h):
    """Instance id per pixel centre by embree ray casting of the exported meshes (TVs are part
    of static_scene.ply; their ids are checked as 'not background object')."""
    v, u = np.mgrid[0:h, 0:w]
    d = np.linalg.inv(K) @ np.vstack([u.ravel(), v.ravel(), np.ones(u.size)])
    d = (R.T @ (d / np.linalg.norm(d, axis=0))).T
    o = np.repeat((-R.T @ t)[None], len(d), 0)
    best = np.full(len(d), np.inf)
    ids = np.zeros(len(d), int)
    for inst, m in meshes:
        _, ray, loc = m.ray.intersects_id(o, d, multiple_hits=False, return_locations=True)
        dist = np.linalg.norm(loc - o[ray], axis=1)
        closer = dist < best[ray]
        best[ray[closer]] = dist[closer]
        ids[ray[closer]] = inst
    return ids.reshape(h, w)


@pytest.mark.parametrize("split", ["query_dynamic", "db"])
def test_instance_masks_match_silhouettes(tiny_dataset, split):
    ds = dsm.load(tiny_dataset)
    S = ds[split]
    tv = set(json.loads((tiny_dataset / "scene" / "objects.json").read_text())["tv_instances"])
    meshes = _scene_meshes(tiny_dataset, split)
    checked = 0
    for i, name in enumerate(S.names):
        ids, table = ds.read_instances(split, name)
        objects = [k for k in table if k not in tv]
        if not objects:
            continue
        ref = _raycast_ids(meshes, ds.intrinsics.K, S.R[i], S.t[i], ds.intrinsics.width, ds.intrinsics.height)
        rendered = np.where(np.isin(ids, list(tv)), 0, ids)
        for k in objects:
            a, b = rendered == k, ref == k
            iou = (a & b).sum() / max(1, (a | b).sum())
            assert iou > 0.95 or (a | b).sum() < 30, (name, k, iou)
        checked += 1
        if checked >= 4:
            break
    assert checked > 0


def test_database_has_no_people_and_queries_do(tiny_dataset):
    ds = dsm.load(tiny_dataset)
    for split, want_people in (("db", False), ("query_static", False)):
        for n in ds[split].names:
            _, table = ds.read_instances(split, n)
            assert "person" not in table.values(), (split, n)
    people = sum("person" in ds.read_instances("query_dynamic", n)[1].values() for n in ds["query_dynamic"].names)
    assert people > 0


def test_objects_rest_on_floor_without_collisions(tiny_dataset):
    objs = json.loads((tiny_dataset / "scene" / "objects.json").read_text())
    sweeps = json.loads((tiny_dataset / "scene" / "sweeps.json").read_text())
    spaces = [Polygon([(s["x0"], s["y0"]), (s["x1"], s["y0"]), (s["x1"], s["y1"]), (s["x0"], s["y1"])])
              for s in sweeps["spaces"]]
    moved = set(objs["moved_map_instances"])
    for split in ("db", "query_dynamic"):
        present = [o for o in objs["objects"]
                   if (o["status"] == "map" and not (split == "query_dynamic" and o["instance"] in moved))
                   or (o["status"] != "map" and split == "query_dynamic")]
        polys = []
        for o in present:
            m = trimesh.load(tiny_dataset / "scene" / "objects" / f"{o['instance']:04d}.ply", process=False)
            assert abs(m.vertices[:, 2].min()) < 1e-3, o["instance"]       # stands on the floor
            from shapely.geometry import MultiPoint
            p = MultiPoint(m.vertices[:, :2]).convex_hull      # footprint recomputed from the mesh
            assert any(s.contains(p) for s in spaces), o["instance"]
            polys.append((o["instance"], p))
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                assert polys[i][1].intersection(polys[j][1]).area < 1e-6, (polys[i][0], polys[j][0])
        cams = [(s["x"], s["y"]) for s in sweeps["sweeps"]
                if split == "db" or s["role"] == "query"]
        from shapely.geometry import Point
        for inst, p in polys:
            for c in cams:
                assert p.distance(Point(c)) > 0.3, (inst, c)


def _tree_hash(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_bytes(tiny_dataset, tmp_path):
    again = tmp_path / "tiny_again"
    gen.generate("tiny", 0, again, progress=False)
    a, b = _tree_hash(tiny_dataset), _tree_hash(again)
    assert a.keys() == b.keys()
    diff = [k for k in a if a[k] != b[k]]
    assert not diff, diff[:5]


def test_summary_and_format(tiny_dataset):
    ds = dsm.load(tiny_dataset)
    assert set(ds.splits) == {"db", "query_static", "query_dynamic"}
    assert ds.intrinsics.width == 320 and ds.intrinsics.height == 180
    assert len(ds["db"]) % 36 == 0 and len(ds["query_static"]) % 12 == 0
    assert ds["query_static"].names == ds["query_dynamic"].names
    assert all(n.endswith("_p000") for n in ds["query_static"].names)
    assert "s000_y000_p-30" in ds["db"].names or any(n.endswith("_p-30") for n in ds["db"].names)
    summary = json.loads((tiny_dataset / "summary.json").read_text())
    assert 0.05 < summary["occupancy"]["mean"] < 0.45
    occ = np.array(list(ds["query_dynamic"].occupancy.values()))
    assert abs(occ.mean() - summary["occupancy"]["mean"]) < 1e-5
    d = ds.read_depth("db", ds["db"].names[0])
    assert d.dtype == np.float32 and d.shape == (180, 320) and 0.3 < np.median(d[d > 0]) < 15
    # Poses: R orthonormal, camera height 1.5 m, pitch as named.
    C = ds["db"].centers
    assert np.allclose(C[:, 2], 1.5, atol=1e-6)
    R = ds["db"].R
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-6)


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "dinloc_jax.cli", *args], capture_output=True, text=True)


@pytest.mark.slow
def test_bad_input_gives_clear_errors(tmp_path):
    r = _run_cli("generate", "--preset", "huge", "--out", str(tmp_path / "x"))
    assert r.returncode != 0 and "unknown preset 'huge'" in r.stderr and "Traceback" not in r.stderr
    for occ in ("0", "0.95", "-1", "nan"):
        r = _run_cli("generate", "--preset", "tiny", "--occupancy", occ, "--out", str(tmp_path / "x"))
        assert r.returncode != 0 and "--occupancy" in r.stderr and "Traceback" not in r.stderr
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = _run_cli("generate", "--preset", "tiny", "--out", str(blocker / "sub" / "data"))
    assert r.returncode != 0 and "cannot create output folder" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    r = _run_cli("generate", "--preset", "tiny", "--sweeps", "1", "--out", str(tmp_path / "x"))
    assert r.returncode != 0 and "--sweeps must be at least 2" in r.stderr and "Traceback" not in r.stderr


def test_part_of_building_keeps_the_map_sweeps_nearest_the_first_query_sweep(seed):
    """`--sweeps N`: the N map sweeps nearest the first query sweep (checked against a brute-force
    sort), and only the query sweeps that have one of them within 2.2 m."""
    rng = np.random.default_rng(seed)
    sweeps = [(float(x), float(y)) for x, y in rng.uniform(0, 30, size=(60, 2))]
    q_idx = sorted(int(i) for i in rng.choice(60, size=6, replace=False))
    map_idx = [i for i in range(60) if i not in q_idx]
    kept, queries = gen._part_of_building(sweeps, map_idx, q_idx, 8)
    pts = np.asarray(sweeps)
    d = np.linalg.norm(pts[map_idx] - pts[q_idx[0]], axis=1)
    assert kept == sorted(np.asarray(map_idx)[np.argsort(d, kind="stable")[:8]].tolist())
    assert queries[0] == q_idx[0] and set(queries) <= set(q_idx)
    for q in q_idx[1:]:
        near = np.linalg.norm(pts[kept] - pts[q], axis=1).min() <= 2.2
        assert (q in queries) == near
    assert gen._part_of_building(sweeps, map_idx, q_idx, 100)[0] == map_idx      # more than there are: all


@pytest.mark.slow
def test_failure_leaves_nothing_half_written(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = gen.io.write_rgb

    def failing(path, rgb):
        calls["n"] += 1
        if calls["n"] > 20:
            raise OSError("disk full (simulated)")
        real(path, rgb)

    monkeypatch.setattr(gen.io, "write_rgb", failing)
    with pytest.raises(OSError):
        gen.generate("tiny", 1, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out.tmp-*"))


def test_paper_preset_layout_has_paper_scale():
    from render import layout

    cfg = gen.PRESETS["paper"]
    lay = layout.build({"height": cfg["room_height"], "rooms": cfg["rooms"], "corridor": cfg["corridor"],
                        "sweep_spacing": cfg["sweep_spacing"]}, np.random.default_rng(0), {})
    assert 95 <= len(lay.sweeps) <= 140
    assert cfg["width"] == 1344 and cfg["focal"] == 1034.0 and cfg["query_sweeps"] == 15


def test_occupancy_measurement_agrees_with_occupancy_txt_and_hits_the_target(tiny_dataset):
    """The placement's full-resolution measure (summary attempts) is the occupancy.txt figure, which
    in turn is the fraction of added/moved instance pixels in the written instance images."""
    ds = dsm.load(tiny_dataset)
    summary = json.loads((tiny_dataset / "summary.json").read_text())
    occ = ds["query_dynamic"].occupancy
    chosen = [a for a in summary["occupancy_attempts"] if a["chosen"]]
    assert len(chosen) == 1
    assert abs(chosen[0]["measured"] - np.mean(list(occ.values()))) < 1e-4
    objects = json.loads((tiny_dataset / "scene" / "objects.json").read_text())["objects"]
    dynamic = [o["instance"] for o in objects if o["status"] in ("moved", "added")]
    for name in ds["query_dynamic"].names:
        inst, _ = ds.read_instances("query_dynamic", name)
        assert abs(np.isin(inst, dynamic).mean() - occ[name]) < 1e-6, name
    assert abs(np.mean(list(occ.values())) - summary["occupancy_target"]) <= 0.02


@pytest.mark.slow
def test_medium_preset_has_the_papers_180_queries():
    from render import layout

    cfg = gen.PRESETS["medium"]
    for seed in range(4):
        rng = np.random.default_rng(seed)
        lay = layout.build({"height": cfg["room_height"], "rooms": cfg["rooms"], "corridor": cfg["corridor"],
                            "sweep_spacing": cfg["sweep_spacing"]}, rng, {})
        q = gen._select_query_sweeps(lay.sweeps, lay.sweep_space, cfg["query_sweeps"], rng)
        assert len(q) * 12 == 180, seed
        assert len(lay.sweeps) - len(q) >= 25
    assert (cfg["width"], cfg["height"]) == (672, 378)


def test_prints_are_unique(seed):
    from render.textures import new_print_deck, unique_print

    rng = np.random.default_rng(seed)
    new_print_deck(rng)
    prints = [unique_print(rng, 64) for _ in range(80)]      # 72 photograph regions, then procedural
    for i in range(len(prints)):
        for j in range(i):
            a, b = prints[i], prints[j]
            if a.shape == b.shape:
                assert np.abs(a - b).mean() > 0.01, (i, j)
