"""The colour-layout retrieval cue (features.colour_layout, retrieval_training.describe_colour /
load_colour, the Localizer's colour term): histograms against a float64 `np.histogramdd`
reference on random images and masks, cells of sizes the grid does not divide, the Bhattacharyya
identity, edge cases (no kept pixel, a cell with none, bad inputs and settings), and the map's
layouts end to end (written by build-map, used by learned retrieval, weight 0, older maps, bad files)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from dinloc_jax.features.colour_layout import ColourConfig, ColourError, colour_histogram, colour_histograms


def _reference(rgb, keep, bins, grid):
    """Float64: per cell (row y in cell i when i h / grid <= y < (i + 1) h / grid, columns alike: cut
    at ceil(i size / grid)), `np.histogramdd` of the kept pixels' RGB on `bins` equal bins a channel;
    all cells divided by the kept total, sqrt."""
    h, w = rgb.shape[:2]
    keep = np.ones((h, w), bool) if keep is None else keep
    edges = [np.linspace(0, 256, bins + 1)] * 3
    rows = [int(np.ceil(i * h / grid)) for i in range(grid + 1)]
    cols = [int(np.ceil(i * w / grid)) for i in range(grid + 1)]
    out = []
    for gy in range(grid):
        for gx in range(grid):
            sl = (slice(rows[gy], rows[gy + 1]), slice(cols[gx], cols[gx + 1]))
            px = rgb[sl][keep[sl]].astype(np.float64)
            out.append(np.histogramdd(px, bins=edges)[0].ravel())
    counts = np.concatenate(out)
    total = counts.sum()
    return np.zeros_like(counts) if total == 0 else np.sqrt(counts / total)


@pytest.mark.parametrize("bins,grid,size", [(8, 2, (48, 64)), (4, 3, (37, 53)), (2, 1, (5, 7)), (1, 4, (9, 11))])
def test_against_histogramdd(seed, bins, grid, size):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(*size, 3), dtype=np.uint8)
    keep = rng.random(size) < 0.6
    cfg = ColourConfig(bins, grid)
    for k in (None, keep):
        got = colour_histogram(rgb, k, cfg)
        assert got.shape == (cfg.dim,) and got.dtype == np.float32
        np.testing.assert_allclose(got, _reference(rgb, k, bins, grid), atol=1e-6)
        assert abs(np.linalg.norm(got.astype(np.float64)) - 1.0) < 1e-6
    other = rng.integers(0, 256, size=(*size, 3), dtype=np.uint8)
    p, q = (_reference(x, None, bins, grid) ** 2 for x in (rgb, other))
    cos = float(colour_histogram(rgb, None, cfg).astype(np.float64) @ colour_histogram(other, None, cfg))
    assert cos == pytest.approx(np.sqrt(p * q).sum(), abs=1e-6)            # the Bhattacharyya coefficient
    np.testing.assert_allclose(colour_histograms([rgb, other], cfg)[1], colour_histogram(other, None, cfg))


def test_edge_cases(seed):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    cfg = ColourConfig(4, 2)
    assert not colour_histogram(rgb, np.zeros((8, 8), bool), cfg).any()    # nothing kept: zeros
    left = np.zeros((8, 8), bool)
    left[:, :4] = True                                                      # the right cells keep nothing
    got = colour_histogram(rgb, left, cfg).reshape(4, 64)
    assert not got[[1, 3]].any() and got[[0, 2]].any()
    one = np.full((8, 8, 3), 200, np.uint8)                                 # one colour: one bin per cell
    got = colour_histogram(one, None, cfg).reshape(4, 64)
    np.testing.assert_allclose(got[:, (3 * 4 + 3) * 4 + 3], 0.5)
    assert colour_histograms([], cfg).shape == (0, 256)
    with pytest.raises(ColourError, match="uint8"):
        colour_histogram(rgb.astype(np.float32), None, cfg)
    with pytest.raises(ColourError, match="does not fit"):
        colour_histogram(rgb, np.ones((4, 8), bool), cfg)
    for bad in ({"bins": 3}, {"bins": 0}, {"grid": 0}):
        with pytest.raises(ColourError):
            ColourConfig(**bad)


def test_map_colour_end_to_end(tiny_map, tiny_dataset, tmp_path):
    """build-map writes the layouts; learned retrieval adds weight x their similarity to the head's and
    the VLAD's (ranked as the float64 sum); weight 0 or global retrieval: none; an older map warns and
    goes without; train-retrieval adds and removes them; bad files are named."""
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset
    from dinloc_jax.cli import main
    from dinloc_jax.localization import stages
    from dinloc_jax.localization.mapping import MapError, load_map
    from dinloc_jax.localization.retrieval_training import COLOUR_FILE, load_colour

    m = load_map(tiny_map)
    cfg, database = load_colour(m)
    map_ds = load_dataset(m.info["dataset"])
    expected = np.stack([colour_histogram(map_ds.read_rgb("db", str(n)), None, cfg) for n in m.db_names])
    np.testing.assert_allclose(database, expected, atol=1e-3)                   # stored as float16

    ds = load_dataset(tiny_dataset)
    rgb = ds.read_rgb("query_static", ds["query_static"].names[0])
    loc = Localizer(tiny_map, LocalizeConfig(retrieval="learned", retrieval_colour_weight=1.5))
    keep = np.zeros(rgb.shape[:2], bool)
    keep[:, : rgb.shape[1] // 2] = True
    part = loc.colour_part(rgb, keep)
    np.testing.assert_allclose(part.query, colour_histogram(rgb, keep, cfg))
    assert part.weight == 1.5
    feat = loc.extractor.extract(rgb)
    got = stages.retrieve(loc.describe, rgb, keep, loc.database_desc, 7, local=loc.local_part(feat, keep),
                          colour=part, database_norm=loc.database_norm)
    total = (loc.database_desc.astype(np.float64) @ loc.describe(rgb, keep).astype(np.float64)
             + loc.local_similarity(feat, keep) + 1.5 * database.astype(np.float64) @ part.query.astype(np.float64))
    np.testing.assert_array_equal(got.indices, np.argsort(-total, kind="stable")[:7])
    np.testing.assert_allclose(got.similarity, total[got.indices], rtol=1e-5)
    pre = stages.retrieve(loc.describe, rgb, keep, loc.database_desc, 7, loc.local_similarity(feat, keep),
                          colour=part)
    np.testing.assert_array_equal(pre.indices, got.indices)
    assert Localizer(tiny_map, LocalizeConfig(retrieval="learned", retrieval_colour_weight=0.0)).colour is None
    assert Localizer(tiny_map, LocalizeConfig(retrieval="global")).colour_part(rgb, None) is None
    with pytest.raises(ValueError, match="retrieval_colour_weight"):
        LocalizeConfig(retrieval_colour_weight=-1.0)

    bare = tmp_path / "bare_map"
    shutil.copytree(tiny_map, bare, ignore=shutil.ignore_patterns("cache"))
    (bare / COLOUR_FILE).unlink()
    with pytest.warns(UserWarning, match="no colour layouts.*dinloc train-retrieval"):
        older = Localizer(bare, LocalizeConfig(retrieval="learned"))
    assert older.colour is None and older.vlad is not None
    assert main(["train-retrieval", str(bare), "--colour-bins", "4", "--colour-grid", "1"]) == 0
    assert load_colour(load_map(bare))[1].shape == (len(m.db_names), 64)
    assert main(["train-retrieval", str(bare), "--colour-bins", "0"]) == 0
    assert not (bare / COLOUR_FILE).exists()
    (bare / COLOUR_FILE).write_bytes(b"not an npz")
    with pytest.raises(MapError, match="cannot be read"):
        Localizer(bare, LocalizeConfig(retrieval="learned"))
    np.savez(bare / COLOUR_FILE, bins=8, grid=2, database=database[:3])
    with pytest.raises(MapError, match="do not fit"):
        load_colour(load_map(bare))
