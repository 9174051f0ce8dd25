"""The user's API on `tiny`: one photo through `Localizer.localize`, a typed `Localization`, a custom
scorer plugged in by object, by registration and by entry point (in-process, and through the CLI
with one and two Ray workers)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import dinloc_jax
from dinloc_jax import (
    Localization,
    LocalizeConfig,
    Localizer,
    Pose,
    Scorer,
    Variant,
    load_dataset,
    load_map,
    localize,
    register_scorer,
    register_variant,
)
from dinloc_jax.geometry.pose import read_pose_file

PLUGIN = Path(__file__).parent / "plugin"
SPLIT = "query_static"


def _mean_abs_diff(query, keep, synths, valid):
    w = keep[None] & valid
    return jnp.where(w, jnp.abs(synths - query[None]), 0).sum((1, 2)) / jnp.maximum(w.sum((1, 2)), 1)


@pytest.fixture(scope="module")
def setup(tiny_map, tiny_dataset):
    ds = load_dataset(tiny_dataset)
    return load_map(tiny_map), ds


def _error(pose: Pose, ds, split: str, i: int) -> tuple[float, float]:
    sp = ds[split]
    gt = Pose(sp.R[i], sp.t[i])
    cos = (np.trace(pose.R.T @ gt.R) - 1) / 2
    return float(np.linalg.norm(pose.center - gt.center)), float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def test_exports_are_the_documented_api():
    for name in ("load_map", "load_dataset", "LocalizeConfig", "Localizer", "Localization", "Scorer",
                 "register_scorer", "register_variant", "localize", "evaluate"):
        assert name in dinloc_jax.__all__ and getattr(dinloc_jax, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        dinloc_jax.nothing


def test_localize_one_photo_gives_a_typed_result(setup):
    map_, ds = setup
    loc = Localizer(map_, LocalizeConfig(variant="inloc"))
    names = ds[SPLIT].names
    res = loc.localize(ds.read_rgb(SPLIT, names[0]), keep_renders=True)
    assert isinstance(res, Localization) and res.localized and res.failure is None
    pos, rot = _error(res.pose, ds, SPLIT, 0)
    assert pos < 0.25 and rot < 10, (pos, rot)
    assert len(res.retrieved) == loc.config.retrieval_k and len(res.matches) == len(res.inliers)
    assert 0 < len(res.candidates) <= loc.config.candidates
    assert sorted(c.rank for c in res.candidates) == list(range(len(res.candidates)))
    chosen = res.candidates[res.selected]
    assert chosen.rank == 0 and "refit" in res.timings      # the pose: the chosen candidate's, re-fitted (default)
    assert res.correspondences is not None and res.correspondences.uv.shape[0] == len(res.retrieved)
    assert res.renders is not None and res.renders.count == len(res.candidates)
    table = res.candidate_table()
    assert table.count("\n") == len(res.candidates) + 1 and "yes" in table
    rec = res.to_record(names[0])
    assert rec.R == np.asarray(res.pose.R).tolist() and rec.selected == res.selected


def test_the_photo_loop_equals_the_dataset_loop(setup, tiny_map, tiny_dataset, tmp_path):
    """`localize` (the dataset loop) gives the poses of `Localizer.localize` called by hand with
    the same keys: one Algorithm 1, not two."""
    import jax

    map_, ds = setup
    cfg = LocalizeConfig(variant="inloc")
    localize(tiny_map, tiny_dataset, SPLIT, tmp_path / "r.txt", cfg, progress=False, limit=2)
    poses = read_pose_file(tmp_path / "r.txt")
    loc = Localizer(map_, cfg)
    for i, name in enumerate(ds[SPLIT].names[:2]):
        res = loc.localize(ds.read_rgb(SPLIT, name), key=jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i))
        np.testing.assert_allclose(res.pose.R, poses[name].R, atol=1e-6)
        np.testing.assert_allclose(res.pose.t, poses[name].t, atol=1e-5)


def test_bad_photos_and_masks_are_failures_not_tracebacks(setup):
    map_, ds = setup
    loc = Localizer(map_, LocalizeConfig(variant="d-inloc"))
    rgb = ds.read_rgb("query_dynamic", ds["query_dynamic"].names[0])
    small = loc.localize(rgb[:-2])
    assert not small.localized and small.failure == "wrong_size" and "differs" in small.reason
    grey = loc.localize(rgb[..., 0])
    assert grey.failure == "unreadable_image" and "(H, W, 3) uint8" in grey.reason
    oracle = loc.localize(rgb)                      # the oracle segmenter needs the dataset
    assert oracle.failure == "no_masks" and "masks=" in oracle.reason
    inst, table = ds.read_instances("query_dynamic", ds["query_dynamic"].names[0])
    given = loc.localize(rgb, masks=(inst, table))
    assert given.localized
    wrong = loc.localize(rgb, masks=(inst[:-1], table))
    assert wrong.failure == "no_masks" and "size" in wrong.reason


def test_custom_scorer_by_object_and_by_registration(setup, tiny_map, tiny_dataset, tmp_path):
    map_, ds = setup
    mad = Scorer("mean-abs-diff", _mean_abs_diff)
    loc = Localizer(map_, LocalizeConfig(variant="inloc"), scorer=mad)
    assert loc.scorer is mad
    rgb = ds.read_rgb(SPLIT, ds[SPLIT].names[1])
    res = loc.localize(rgb)
    assert res.localized and all(np.isfinite(c.error) and 0 <= c.error <= 1 for c in res.candidates)
    # the errors are the scorer's: the same scorer on the kept renders gives them again
    from dinloc_jax.localization import stages

    again = loc.localize(rgb, keep_renders=True)
    np.testing.assert_array_equal(stages.score_candidates(mad, rgb, None, again.renders),
                                  [c.error for c in res.candidates])

    register_scorer("mean-abs-diff", mad, replace=True)
    register_variant(Variant("inloc-mad", masks_in_matching=False, masks_in_verification=False,
                             scorer="mean-abs-diff"), replace=True)
    with pytest.raises(ValueError, match="already registered"):
        register_scorer("mean-abs-diff", mad)
    with pytest.raises(TypeError, match="needs a Scorer"):
        register_scorer("broken", 3)
    by_name = localize(tiny_map, tiny_dataset, SPLIT, tmp_path / "named.txt", LocalizeConfig(variant="inloc-mad"),
                       progress=False, limit=2)
    by_object = localize(tiny_map, tiny_dataset, SPLIT, tmp_path / "object.txt", LocalizeConfig(variant="inloc"),
                         progress=False, limit=2, scorer=mad)
    assert by_name["localized"] == by_object["localized"] == 2
    assert (tmp_path / "named.txt").read_bytes() == (tmp_path / "object.txt").read_bytes()
    with pytest.raises(ValueError, match="unknown scorer"):
        LocalizeConfig(scorer="no-such-scorer")


def _install_plugin(where: Path) -> dict:
    """Installs tests/plugin as pip would for a pure-Python package: the package and its
    dist-info (METADATA, entry_points.txt) in a folder on PYTHONPATH. Returns the environment."""
    shutil.copytree(PLUGIN / "dinloc_toy_plugin", where / "dinloc_toy_plugin")
    info = where / "dinloc_toy_plugin-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: dinloc-toy-plugin\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text("[dinloc_jax.scorers]\ntoy-ncc = dinloc_toy_plugin:register\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(where), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _dinloc(args: list[str], env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dinloc_jax.cli", *args], env=env, capture_output=True, text=True,
                          timeout=900)


@pytest.mark.slow
def test_candidates_a_scorer_cannot_score_rank_last(setup):
    """A scorer may give +inf (nothing to compare); those candidates rank after the scored ones,
    in shortlist order, and the selected one is scored."""
    map_, ds = setup

    def every_other(query, keep, synths, valid):
        e = _mean_abs_diff(query, keep, synths, valid)
        return jnp.where(jnp.arange(e.shape[0]) % 2 == 1, jnp.inf, e)

    res = Localizer(map_, LocalizeConfig(variant="inloc"), scorer=Scorer("every-other", every_other)).localize(
        ds.read_rgb(SPLIT, ds[SPLIT].names[1]))
    assert res.localized and len(res.candidates) >= 3
    ranks = [c.rank for c in res.candidates]
    assert sorted(ranks) == list(range(len(ranks)))
    scored = [c for c in res.candidates if np.isfinite(c.error)]
    assert max(c.rank for c in scored) < min(c.rank for c in res.candidates if not np.isfinite(c.error))
    assert np.isfinite(res.candidates[res.selected].error) and res.candidates[res.selected].rank == 0
    unscored = [c.rank for c in res.candidates if not np.isfinite(c.error)]
    assert unscored == sorted(unscored)


def test_entry_point_variant_from_the_cli_with_one_and_two_workers(tiny_map, tiny_dataset, tmp_path):
    env = _install_plugin(tmp_path / "site")
    help_text = _dinloc(["localize", "--help"], env)
    assert help_text.returncode == 0 and "inloc-ncc" in help_text.stdout and "ncc" in help_text.stdout
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.txt"
        r = _dinloc(["localize", str(tiny_map), str(tiny_dataset), "--split", SPLIT, "--variant", "inloc-ncc",
                     "--limit", "4", "--workers", str(workers), "--out", str(out)], env)
        assert r.returncode == 0, r.stderr[-3000:]
        assert "4 of 4 queries localized" in r.stdout
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    missing = _dinloc(["localize", str(tiny_map), str(tiny_dataset), "--split", SPLIT, "--variant", "inloc-ncc",
                       "--out", str(tmp_path / "x.txt")], dict(os.environ))
    assert missing.returncode == 2 and "inloc-ncc" in missing.stderr          # not installed: a usage error


@pytest.mark.slow
def test_scorer_object_travels_to_ray_workers(tiny_map, tiny_dataset, tmp_path):
    """A `Scorer` object passed to the dataset loop is pickled to the Ray workers: the same bytes as
    in one process."""
    mad = Scorer("mean-abs-diff", _mean_abs_diff)
    cfg = LocalizeConfig(variant="inloc")
    one = localize(tiny_map, tiny_dataset, SPLIT, tmp_path / "w1.txt", cfg, progress=False, limit=3, scorer=mad)
    two = localize(tiny_map, tiny_dataset, SPLIT, tmp_path / "w2.txt", cfg, progress=False, limit=3, scorer=mad,
                   workers=2)
    assert one["localized"] == two["localized"] == 3
    assert (tmp_path / "w1.txt").read_bytes() == (tmp_path / "w2.txt").read_bytes()


def test_entry_point_loads_in_process(tmp_path, monkeypatch):
    """The entry point registers its scorer and variants on the first look-up; a broken one is
    a one-line error naming it."""
    from dinloc_jax import plugins
    from dinloc_jax.plugins import make_scorer, variant_names

    env = _install_plugin(tmp_path / "site")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    monkeypatch.setattr(plugins, "_started", [False])
    monkeypatch.setattr(plugins, "_loaded", [])
    assert env["PYTHONPATH"].startswith(str(tmp_path / "site"))
    assert "inloc-ncc" in variant_names() and make_scorer("ncc").name == "ncc"
    assert plugins.load_plugins() == ["toy-ncc"]
    # the other forms: a Scorer object, a Variant object, a scorer factory, a module
    (tmp_path / "site" / "dinloc_toy_plugin-0.1.0.dist-info" / "entry_points.txt").write_text(
        "[dinloc_jax.scorers]\nncc-object = dinloc_toy_plugin:NCC\nncc-variant = dinloc_toy_plugin:VARIANT\n"
        "ncc-factory = dinloc_toy_plugin:make_ncc\nthe-module = dinloc_toy_plugin\n")
    monkeypatch.setattr(plugins, "_started", [False])
    monkeypatch.setattr(plugins, "_loaded", [])
    assert sorted(plugins.load_plugins()) == ["ncc-factory", "ncc-object", "ncc-variant", "the-module"]
    assert make_scorer("ncc-object").name == "ncc" and make_scorer("ncc-factory").name == "ncc"
    assert "inloc-ncc-direct" in variant_names()
    (tmp_path / "site" / "dinloc_toy_plugin-0.1.0.dist-info" / "entry_points.txt").write_text(
        "[dinloc_jax.scorers]\nbroken = dinloc_toy_plugin:no_such_name\n")
    monkeypatch.setattr(plugins, "_started", [False])
    with pytest.raises(plugins.PluginError, match="broken.*dinloc-toy-plugin"):
        plugins.load_plugins()
    monkeypatch.setattr(plugins, "_started", [True])
