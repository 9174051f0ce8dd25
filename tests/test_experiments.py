"""Every script in experiments/ runs end to end on `tiny` with short settings and writes its outputs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_script_is_covered():
    assert {p.stem for p in EXPERIMENTS.glob("*.py")} == {"ablation", "benchmark", "curves", "mask_accuracy",
                                                           "occupancy", "refine_basin", "refine_references",
                                                           "tum_fr1_desk", "sevenscenes", "retrieval_recall",
                                                           "real_protocol", "hloc_recipe", "shortlist_grid",
                                                           "candidate_steps", "rolled_queries",
                                                           "sevenscenes_reference", "ranker_replay", "pooled_steps",
                                                           "virtual_views"}   # tested in test_densify.py


@pytest.fixture(scope="module")
def curves(tiny_map, tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("curves")
    assert _script("curves").main([str(tiny_map), str(tiny_dataset), "--split", "query_dynamic", "--out", str(out),
                                   "--variants", "inloc", "d-inloc", "--limit", "3"]) == 0
    return out


def test_curves(curves):
    for f in ("curves.png", "table.md", "metrics.json", "comparisons.json", "results/inloc.txt",
              "results/d-inloc.txt.jsonl"):
        assert (curves / f).stat().st_size > 0, f
    assert "d-inloc vs inloc" in (curves / "table.md").read_text()


def test_occupancy(curves, tiny_dataset, tmp_path):
    code = _script("occupancy").main([str(curves / "results/inloc.txt"), str(curves / "results/d-inloc.txt"),
                                      "--gt", str(tiny_dataset), "--split", "query_dynamic", "--out", str(tmp_path),
                                      "--bins", "0", "0.2", "1"])
    assert code == 0
    table = json.loads((tmp_path / "occupancy.json").read_text())
    assert set(table) == {"inloc", "d-inloc"}
    from dinloc_jax.data.dataset import load

    n = len(load(tiny_dataset, splits=("query_dynamic",), check_files=False)["query_dynamic"].names)
    assert sum(r["queries"] for r in table["inloc"]) == n
    assert (tmp_path / "occupancy.png").stat().st_size > 1000


def test_mask_accuracy_oracle_is_perfect(tiny_dataset, tmp_path):
    assert _script("mask_accuracy").main([str(tiny_dataset), "--split", "query_dynamic", "--out", str(tmp_path),
                                          "--limit", "3"]) == 0
    s = json.loads((tmp_path / "mask_accuracy.json").read_text())["summary"]
    assert s["pixel_accuracy"]["mean"] == 100.0 and s["instance_recall"]["n"] > 0


def test_mask_scores_can_fail():
    import numpy as np

    mod = _script("mask_accuracy")
    gt = np.zeros((10, 10), np.int32)
    gt[2:6, 2:6] = 1
    cat = np.array([0, 1], np.int32)
    empty = mod.image_scores(gt, cat, np.zeros_like(gt), cat)
    assert empty["hits"] == 0 and empty["count"] == 1 and empty["iou"] == 0.0
    assert empty["pixel_accuracy"] == pytest.approx(0.84)


def test_ablation_script(tiny_map, tiny_dataset, tmp_path):
    assert _script("ablation").main([str(tiny_map), str(tiny_dataset), "--split", "query_dynamic", "--out",
                                     str(tmp_path), "--limit", "2", "--grid", "delta=3e-5,1e-2",
                                     "pnp_threshold_px=8"]) == 0
    assert (tmp_path / "ablation.csv").read_text().count("\n") == 3
    assert _script("ablation").main([str(tiny_map), str(tiny_dataset), "--split", "query_dynamic", "--out",
                                     str(tmp_path), "--grid", "gama=1"]) == 2
    assert _script("ablation").main([str(tiny_map), str(tiny_dataset), "--split", "query_dynamic", "--out",
                                     str(tmp_path), "--variant", "d-inloc++"]) == 2     # its ranker: not ablated
    assert _script("ablation").main([str(tiny_map), str(tiny_dataset), "--split", "query_dynamic", "--out",
                                     str(tmp_path / "plain"), "--limit", "2", "--grid", "pnp_threshold_px=8",
                                     "--no-refit"]) == 0                     # the poses before the refit
    assert (tmp_path / "plain" / "ablation.csv").read_text().count("\n") == 2


def test_benchmark_script(tiny_map, tiny_dataset, tmp_path):
    root = tmp_path / "tiny_s0"
    root.mkdir()
    (root / "data").symlink_to(tiny_dataset)      # reuse the session's dataset and map
    (root / "map").symlink_to(tiny_map)
    _script("benchmark").main(["--presets", "tiny", "--seeds", "0", "--variants", "inloc", "d-inloc", "d-inloc++",
                               "--compare", "d-inloc", "d-inloc++", "--splits", "query_dynamic", "--limit", "2",
                               "--out", str(tmp_path)])
    report = (tmp_path / "report.md").read_text()
    assert "d-inloc++ vs d-inloc" in report and "picked the best candidate" in report


def test_refine_basin_script(tiny_map, tiny_dataset, tmp_path):
    _script("refine_basin").main(["--data", str(tiny_dataset), "--map", str(tiny_map), "--queries", "1",
                                  "--meters", "0.1", "--degrees", "2", "--texture", "2", "--out", str(tmp_path)])
    assert (tmp_path / "basin.png").stat().st_size > 1000 and "2 database images" in (tmp_path / "basin.md").read_text()


def test_refine_references_script(tiny_map, tiny_dataset, tmp_path):
    """Against the query's own image and depth the refinement must return to the truth (the method
    alone); the other references are measured, not bounded."""
    _script("refine_references").main(["--data", str(tiny_dataset), "--map", str(tiny_map), "--queries", "2",
                                       "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "references.json").read_text())["rows"]
    assert rows["start"]["median_m"] == pytest.approx(0.1, abs=1e-4)
    assert rows["own image at the truth"]["median_m"] < 0.01
    assert set(rows) == {"start", *_script("refine_references").REFERENCES}


def test_drop_occluded_keeps_visible_points_only():
    """A fronto-parallel wall 3 m away seen by the reference; the query at the same pose sees it
    all (kept), a query surface 1 m away hides it (dropped), a query turned away sees none."""
    drop = _script("refine_references").drop_occluded
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    depth = np.full((48, 64), 3.0, np.float32)
    R, t = np.eye(3), np.zeros(3)
    assert (drop(depth, K, R, t, R, t, np.full((48, 64), 3.0)) > 0).all()
    assert (drop(depth, K, R, t, R, t, np.full((48, 64), 1.0)) == 0).all()
    R_away = np.diag([-1.0, 1.0, -1.0])                 # turned by 180 deg about y: the wall behind it
    assert (drop(depth, K, R, t, R_away, t, np.zeros((48, 64))) == 0).all()


@pytest.mark.slow
@pytest.mark.shared_data
def test_sevenscenes_script(tmp_path):
    """On the shared real sample (first 20 frames: 10 map, 10 queries): the whole path, real data."""
    assert _script("sevenscenes").main(["--out", str(tmp_path), "--frames", "20"]) == 0
    metrics = json.loads((tmp_path / "results" / "metrics.json").read_text())
    row = metrics["rows"]["inloc"]
    assert row["queries"] == 10 and row["localized"] >= 9
    assert row["0.25m_10deg"]["recall"] >= 80.0                  # consecutive frames: easy
    assert "PoseLib on inloc's matches" in metrics["rows"]


@pytest.mark.slow
@pytest.mark.shared_data
def test_tum_fr1_desk_script(tmp_path):
    assert _script("tum_fr1_desk").main(["--out", str(tmp_path), "--frames", "24", "--query-blocks", "1",
                                         "--no-refit"]) == 0
    metrics = json.loads((tmp_path / "results" / "metrics.json").read_text())
    assert metrics["configs"]["inloc"]["refit"] is False                          # the flag reaches the config
    row = metrics["rows"]["inloc"]
    assert row["queries"] >= 8 and row["localized"] >= row["queries"] - 1        # 24 frames in 1 s blocks
    assert row["median_position_m"] < 0.05 and row["median_rotation_deg"] < 2.0   # near frames: cm precision
    assert 0 < metrics["split"]["median_m"] < 0.5
    assert (tmp_path / "results" / "table.md").read_text().count("|") > 20


@pytest.mark.slow
@pytest.mark.shared_data
def test_real_protocol_script(tmp_path):
    """One setting on the 7-Scenes tuning split (map frames 150-174, queries 175-199): converted with
    the depth re-projected into the colour camera, localized, tabled with the rule's choice."""
    mod = _script("real_protocol")
    loc = "inloc (default: tolerance 0.005)"
    conv = next(iter(mod.CONVERTERS["7scenes"]))
    assert mod.main(["--out", str(tmp_path), "--data", "7scenes", "--localize", loc, "--converters", conv,
                     "--splits", "tune"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())["7scenes"]
    row = m["localize"][loc]["tune"]
    assert m["chosen"] == loc and m["converter"] == conv and list(m["converters"]) == [conv]
    assert row["queries"] == 25 and row["localized"] == 25
    assert row["0.25m_10deg"]["recall"] == 100.0                     # 1-25 frames from the map
    summary = json.loads((tmp_path / "7scenes" / "tune.registration=focal" / "data" / "summary.json").read_text())
    assert summary["source"]["registration"] == "focal"
    assert "(chosen on tune)" in (tmp_path / "table.md").read_text()
    settings, refine = mod.LOCALIZE[loc]                              # a cached run made under other defaults
    done = mod._dirs("7scenes", "tune", conv, loc, tmp_path)[1] / "metrics.json"
    assert not mod.stale_run(done, settings, refine)
    saved = json.loads(done.read_text())
    saved["configs"]["inloc"]["refit"] = not saved["configs"]["inloc"]["refit"]
    done.write_text(json.dumps(saved))
    assert mod.stale_run(done, settings, refine)
    del saved["configs"]
    done.write_text(json.dumps(saved))
    assert mod.stale_run(done, settings, refine)


def test_retrieval_recall_script(tiny_map, tiny_dataset, tmp_path):
    """recall@k rises with k, never above the oracle's "any image", on tiny's static queries."""
    assert _script("retrieval_recall").main([str(tiny_map), str(tiny_dataset), "--splits", "query_static",
                                             "--limit", "3", "--ks", "1", "5", "--misses-at", "1", "--out",
                                             str(tmp_path)]) == 0
    r = json.loads((tmp_path / "recall.json").read_text())["query_static"]
    assert r["queries"] == 3 and len(r["unmasked_first_rank"]) == 3
    first = np.array(r["unmasked_first_rank"])
    assert np.all(first[np.array(r["any"])] >= 0) and np.all(first[~np.array(r["any"])] == -1)
    assert "recall@5" in (tmp_path / "recall.md").read_text()
    assert len(r["learned+vlad masked_first_rank"]) == 3              # the map's VLAD cue, beside the head alone
    # misses.md: one row per query the fullest masked ranking misses at --misses-at, with its first right rank
    assert r["miss_how"] == "learned+vlad+colour masked"                 # the map has colour layouts too
    first = np.array(r[f"{r['miss_how']}_first_rank"])
    missed = {name: ("none" if f < 0 else str(f + 1)) for name, f in zip(r["names"], first) if not 0 <= f < 1}
    text = (tmp_path / "misses.md").read_text()
    assert f"{len(missed)} of 3 queries missed at 1 (learned+vlad+colour masked)" in text
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| query")]
    assert {row[0]: row[1] for row in rows} == missed


def test_retrieval_recall_rejects_a_miss_list_at_zero(tmp_path, capsys):
    with pytest.raises(SystemExit):
        _script("retrieval_recall").main([str(tmp_path), str(tmp_path), "--misses-at", "0", "--out", str(tmp_path)])
    assert "--misses-at must be >= 1, got 0" in capsys.readouterr().err


def test_hloc_recipe_script(tiny_map, tiny_dataset, tmp_path):
    """The hloc recipe localizes most of tiny's static queries and `dinloc evaluate` reads its results."""
    from dinloc_jax.evaluation.evaluate import evaluate

    out = tmp_path / "hloc.txt"
    assert _script("hloc_recipe").main([str(tiny_map), str(tiny_dataset), "--split", "query_static",
                                        "--out", str(out)]) == 0
    assert out.exists() and out.with_name("hloc.txt.jsonl").exists()
    from dinloc_jax.data.dataset import load

    queries = load(tiny_dataset, splits=("query_static",), check_files=False)["query_static"].names
    localized = [ln for ln in out.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert len(localized) >= len(queries) // 2 > 0
    ev = evaluate([out], tiny_dataset, "query_static", tmp_path / "eval", labels=["hloc"])
    assert (tmp_path / "eval" / "table.md").exists() and ev


def test_shortlist_grid_script(tiny_map, tiny_dataset, tmp_path):
    """Cells by inliers and by a pruner; the ceiling never below the chosen rate, and a pruner that
    prefers the most inliers gives the inlier cells' poses (a zero paired difference)."""
    from dinloc_jax.scoring.ranker import RANKER_FEATURES, RENDER_CUES, save_ranker

    w = np.zeros(len(RANKER_FEATURES), np.float32)
    w[list(RANKER_FEATURES).index("inliers")] = 1.0
    n = len(RANKER_FEATURES)
    ckpt = save_ranker(tmp_path / "most_inliers", {"w": w, "b": np.zeros((), np.float32),
                                                   "mean": np.zeros(n, np.float32), "std": np.ones(n, np.float32)},
                       {"dropped_cues": list(RENDER_CUES)})
    args = ["--split", "query_static", "--variant", "inloc", "--ks", "4", "--ls", "2", "4", "--prune", str(ckpt),
            "--ranker", str(ckpt), "--limit", "3", "--out", str(tmp_path / "grid")]
    assert _script("shortlist_grid").main([str(tiny_map), str(tiny_dataset), *args]) == 0
    cells = json.loads((tmp_path / "grid" / "query_static" / "grid.json").read_text())
    assert set(cells) == {"k4_l2", "k4_l2_pruned", "k4_l4"}
    for c in cells.values():
        for key in ("0.05 m, 2 deg", "0.25 m, 10 deg", "1 m, 10 deg"):
            assert c[key]["ceiling"]["rate"] >= c[key]["chosen"]["rate"]
    assert cells["k4_l2_pruned"]["0.25 m, 10 deg"]["vs_inliers"]["diff"] == 0.0
    for c in cells.values():                      # the replayed ranker is a rate among the same candidates
        assert c["0.25 m, 10 deg"]["ranker"]["rate"] <= c["0.25 m, 10 deg"]["ceiling"]["rate"]
    assert "| 4 | 2 | ranker |" in (tmp_path / "grid" / "query_static" / "grid.md").read_text()



def test_ranker_replay_equals_the_live_ranker(tiny_map, tiny_dataset, tmp_path, capsys):
    """A ranker that prefers the fewest PnP inliers, replayed on a --no-refit run's records, gives the poses of
    `localize --ranker` with it (the same candidates: RANSAC keys come from the query index), and differs from
    the default's own choice somewhere (else the equality would say nothing)."""
    from dinloc_jax import LocalizeConfig, localize
    from dinloc_jax.evaluation.evaluate import read_results
    from dinloc_jax.scoring.ranker import RANKER_FEATURES, save_ranker

    n = len(RANKER_FEATURES)
    w = np.zeros(n, np.float32)
    w[list(RANKER_FEATURES).index("inliers")] = -1.0
    ckpt = save_ranker(tmp_path / "fewest_inliers", {"w": w, "b": np.zeros((), np.float32),
                                                     "mean": np.zeros(n, np.float32), "std": np.ones(n, np.float32)},
                       {"dropped_cues": []})
    base, live = tmp_path / "base" / "r.txt", tmp_path / "live" / "r.txt"
    for out, ranker in ((base, None), (live, str(ckpt))):
        localize(tiny_map, tiny_dataset, "query_static", out, LocalizeConfig(variant="inloc", ranker=ranker,
                                                                            refit=False), progress=False, limit=3)
    assert _script("ranker_replay").main([str(base), "--ranker", str(ckpt), "--out", str(tmp_path / "replay")]) == 0
    replay, want, default = (read_results(p) for p in (tmp_path / "replay" / "r.txt", live, base))
    assert set(replay) == set(want) == set(default) and replay
    for name in want:
        np.testing.assert_allclose(replay[name][0], want[name][0], atol=1e-9)
        np.testing.assert_allclose(replay[name][1], want[name][1], atol=1e-9)
    assert any(not np.allclose(replay[n][1], default[n][1]) for n in replay)
    assert (tmp_path / "replay" / "r.txt.jsonl").is_file()
    # a run made with --refit is refused by name (its candidates are the poses before the refit)
    cfg = base.with_name("r.txt.config.json")
    meta = json.loads(cfg.read_text())
    meta["config"]["refit"] = True
    cfg.write_text(json.dumps(meta))
    capsys.readouterr()
    with pytest.raises(SystemExit):
        _script("ranker_replay").main([str(base), "--ranker", str(ckpt), "--out", str(tmp_path / "replay2")])
    assert "r.txt: localized with --refit" in capsys.readouterr().err


def test_candidate_steps_script(tiny_map, tiny_dataset, tmp_path):
    """Base and pose correction on 3 static queries of tiny: a loss table whose causes add up to the
    misses, and the paired column against base."""
    out = tmp_path / "steps"
    assert _script("candidate_steps").main([str(tiny_map), str(tiny_dataset), "--out", str(out), "--steps",
                                            "correct3", "--splits", "query_static", "--limit", "3"]) == 0
    m = json.loads((out / "metrics.json").read_text())["query_static"]
    assert set(m) == {"base", "correct3"}
    for row in m.values():
        lost = sum(row["misses"].values())
        assert abs(lost - round(3 * (100 - row["coarse"]) / 100)) == 0 and row["ceiling"] >= row["coarse"] - 1e-9
    table = (out / "table.md").read_text()
    assert "| query_static | correct3 |" in table and "| query_static | base |" in table
    # pooled_steps over that run: the split's queries, the rates of candidate_steps' table
    from dinloc_jax.data.dataset import load as load_dataset

    n = len(load_dataset(tiny_dataset)["query_static"].names)
    assert _script("pooled_steps").main(["base", "correct3", f"{out}={tiny_dataset}", "--splits", "query_static",
                                         "--out", str(out / "pooled.md")]) == 0
    pooled = (out / "pooled.md").read_text().splitlines()[-1]
    coarse = [100 * round(3 * m[s]["coarse"] / 100) / n for s in ("base", "correct3")]
    assert f"**pooled ({n})**" in pooled and f"{coarse[0]:.1f} -> {coarse[1]:.1f}" in pooled.split("|")[3]
    with pytest.raises(SystemExit, match="does not exist"):
        _script("pooled_steps").main(["base", "pool", f"{out}={tiny_dataset}", "--splits", "query_static"])


@pytest.mark.slow
def test_rolled_queries_script(tiny_map, tiny_dataset, tmp_path):
    """Two `tiny` queries upright and turned by 30 deg, with and without a search, tabled; the runs
    are kept (a second call reads them back), `--no-refit` runs apart from the re-fitted ones, and
    another dataset in the same --out is refused."""
    mod = _script("rolled_queries")
    args = ["--data", str(tiny_dataset), "--map", str(tiny_map), "--split", "query_static", "--limit", "2",
            "--turns", "0", "30", "--searches", "off", "30x1", "--out", str(tmp_path)]
    assert mod.main(args) == 0
    table = (tmp_path / "table.md").read_text()
    assert table.count("| query_static |") == 4 and "reported only" in table
    errors = np.array(json.loads((tmp_path / "query_static" / "30x1-refit" / "turn30-first2.json").read_text()))
    assert errors.shape == (2, 2) and np.isfinite(errors).all()
    assert mod.main(args) == 0
    unrefitted = args[:args.index("--turns")] + ["--turns", "0", "--searches", "off", "--no-refit",
                                                 "--out", str(tmp_path)]
    assert mod.main(unrefitted) == 0                             # --no-refit: kept apart (the runs before the refit)
    assert (tmp_path / "query_static" / "off" / "turn0-first2.json").exists()
    with pytest.raises(SystemExit):
        mod.main([a if a != str(tiny_dataset) else str(tmp_path) for a in args])


@pytest.mark.shared_data
def test_sevenscenes_reference_disagreement(tmp_path, seed):
    """The references' disagreement is zero when the second reference is the dataset's own poses
    moved by one rigid motion (the relative rotations are the same), and the script refuses a
    missing pose file."""
    from scipy.spatial.transform import Rotation

    mod = _script("sevenscenes_reference")
    rng = np.random.default_rng(seed)
    frames = mod.sevenscenes_frames(mod.rp.SHARED / "sevenscenes_redkitchen_sample")
    G = Rotation.random(random_state=rng).as_matrix()
    lines = []
    for f in frames:
        R_wc = (G @ f.R_cw).T
        x, y, z, w = Rotation.from_matrix(R_wc).as_quat()
        t = -R_wc @ (G @ f.C + 1.0)
        lines.append(f"seq-01/{f.name}.color.png {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} 525.5")
    path = tmp_path / "pgt.txt"
    path.write_text("\n".join(lines) + "\n")
    rows = mod.rotation_disagreement(path)
    assert len(rows) == len(frames) and max(abs(d) for *_, d in rows) < 1e-5          # deg
    with pytest.raises(SystemExit):
        mod.main(["--poses", str(tmp_path / "missing.txt"), "--out", str(tmp_path)])
