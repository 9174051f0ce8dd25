"""The ranker over candidate cues (dinloc_jax.scoring.ranker): the listwise loss against a float64
NumPy reference, training that recovers a known cue-to-error relation better than the dense error
alone on held-out queries, the checkpoint round trip and its refusals, `dinloc train-ranker` on the
records of a `tiny` run."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from dinloc_jax.localization.verification_cues import CUE_NAMES
from dinloc_jax.scoring.ranker import (
    RANKER_FEATURES,
    RankerError,
    listwise_loss,
    load_ranker,
    picked_best,
    rank_candidates,
    ranker_features,
    save_ranker,
    train_ranker,
)


def test_listwise_loss_against_numpy(seed):
    rng = np.random.default_rng(seed)
    s, e = rng.normal(size=7), rng.uniform(0, 3, 7)
    valid = np.ones(7, bool)
    valid[[2, 5]] = False
    p = np.exp(-e[valid] / 0.5) / np.exp(-e[valid] / 0.5).sum()
    logq = s[valid] - np.log(np.exp(s[valid]).sum())
    ref = -(p * logq).sum()
    got = float(listwise_loss(jnp.asarray(s), jnp.asarray(e), jnp.asarray(valid), 0.5))
    assert got == pytest.approx(ref, rel=1e-5)
    one = np.zeros(7, bool)
    one[0] = True
    assert float(listwise_loss(jnp.asarray(s), jnp.asarray(e), jnp.asarray(one))) == 0.0     # nothing to rank


def _synthetic(rng, queries, C=8):
    """Candidates whose true error shows weakly in the dense error and strongly in inliers + agreement."""
    cues, errs = [], []
    for _ in range(queries):
        e = rng.uniform(0, 3, C)
        q = []
        for k in range(C):
            d = {n: None for n in CUE_NAMES}
            d.update(dense_error=0.30 + 0.01 * e[k] + rng.normal(0, 0.02), inliers=int(800 * np.exp(-e[k]) + 20),
                     inlier_ratio=float(np.exp(-e[k])), coverage=0.5, retrieval_rank=k, dynamic_share=0.0,
                     agreement=int(rng.integers(0, 3) + (e[k] < 0.5) * 3))
            q.append(d)
        cues.append(q)
        errs.append(e)
    return cues, np.array(errs, np.float32)


def test_training_beats_the_dense_error_alone(seed):
    rng = np.random.default_rng(seed)
    cues, err = _synthetic(rng, 120)
    x = np.stack([ranker_features(q) for q in cues])
    assert x.shape == (120, 8, len(RANKER_FEATURES))
    valid = np.ones(err.shape, bool)
    params, report = train_ranker(x, err, valid, epochs=300, seed=seed % 1000)
    dense = x[:, :, list(RANKER_FEATURES).index("dense_error")]
    by_dense = float(np.mean(err[np.arange(len(err)), dense.argmin(1)] <= err.min(1) + 1e-9))
    assert report["held_out_picked_best"] > by_dense + 0.15, (report, by_dense)
    order = rank_candidates(params, cues[0])
    assert sorted(order.tolist()) == list(range(8))


def test_checkpoint_round_trip_and_refusals(tmp_path, seed):
    rng = np.random.default_rng(seed)
    cues, err = _synthetic(rng, 12)
    x = np.stack([ranker_features(q) for q in cues])
    params, _ = train_ranker(x, err, np.ones(err.shape, bool), epochs=5, model="mlp", hidden=4)
    path = save_ranker(tmp_path / "r", params, {"seed": 0})
    back, prov = load_ranker(path)
    assert prov == {"seed": 0} and all(np.array_equal(back[k], np.asarray(params[k], np.float32)) for k in params)
    z = np.asarray((x - back["mean"]) / back["std"], np.float32)
    model = {k: v for k, v in back.items() if k not in ("mean", "std")}
    assert 0.0 <= picked_best(model, z, err, np.ones(err.shape, bool)) <= 1.0
    meta = json.loads((tmp_path / "r.json").read_text())
    meta["features"] = meta["features"][:-1]
    (tmp_path / "r.json").write_text(json.dumps(meta))
    with pytest.raises(RankerError, match="other features"):
        load_ranker(path)
    (tmp_path / "r.npz").write_bytes(b"not a zip")
    with pytest.raises(RankerError, match="not a ranker checkpoint"):
        load_ranker(path)
    with pytest.raises(RankerError, match="does not exist"):
        load_ranker(tmp_path / "none")
    with pytest.raises(RankerError, match="need"):
        train_ranker(x[:2], err[:2], np.ones((2, 8), bool))


@pytest.mark.slow
def test_train_ranker_command_on_tiny_records(tiny_map, tiny_dataset, tmp_path, capsys):
    from dinloc_jax import LocalizeConfig, localize
    from dinloc_jax.cli import main

    out = tmp_path / "r.txt"
    localize(tiny_map, tiny_dataset, "query_static", out, LocalizeConfig(variant="inloc"), progress=False, limit=6)
    assert main(["train-ranker", str(out), "--out", str(tmp_path / "rk"), "--epochs", "20"]) == 0
    assert "ranker on" in capsys.readouterr().out
    params, prov = load_ranker(tmp_path / "rk")
    assert prov["queries"] >= 4 and prov["results"][0].endswith("r.txt.jsonl")
    assert main(["train-ranker", str(tmp_path / "missing.txt"), "--out", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err
    # a pruner: trained without the render cues (and one more, a cue ablation), which it records
    from dinloc_jax.localization.shortlist_pruning import load_pruner

    assert main(["train-ranker", str(out), "--out", str(tmp_path / "pr"), "--epochs", "20", "--before-render",
                 "--drop-cue", "coverage"]) == 0
    assert "without dense_error" in capsys.readouterr().out
    assert load_pruner(tmp_path / "pr").drop == ("dense_error", "render_valid_share", "refine_cost_change",
                                                 "coverage")
    assert main(["train-ranker", str(out), "--out", str(tmp_path / "x"), "--drop-cue", "nonsense"]) == 2
    assert "nonsense" in capsys.readouterr().err


def test_localizer_selects_by_a_ranker_checkpoint(tiny_map, tiny_dataset, tmp_path):
    """A hand-set linear ranker that prefers the fewest PnP inliers must select the shortlisted
    candidate with the fewest; one that prefers the most, the one with the most; an unreadable
    checkpoint is named."""
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset

    col = list(RANKER_FEATURES).index("inliers")
    ds = load_dataset(tiny_dataset)
    rgb = ds.read_rgb("query_static", ds["query_static"].names[1])
    for sign in (-1.0, 1.0):
        w = np.zeros(len(RANKER_FEATURES), np.float32)
        w[col] = sign
        params = {"w": w, "b": np.zeros((), np.float32), "mean": np.zeros(len(RANKER_FEATURES), np.float32),
                  "std": np.ones(len(RANKER_FEATURES), np.float32)}
        path = save_ranker(tmp_path / f"hand{sign:+.0f}", params, {"hand-set": True})
        res = Localizer(tiny_map, LocalizeConfig(variant="inloc", ranker=str(path))).localize(rgb)
        inliers = [c.inliers for c in res.candidates]
        assert len(inliers) >= 2
        chosen = res.candidates[res.selected].inliers
        assert chosen == (min(inliers) if sign < 0 else max(inliers))
        assert res.candidates[res.selected].rank == 0
    (tmp_path / "bad.npz").write_bytes(b"x")
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(RankerError, match="bad"):
        Localizer(tiny_map, LocalizeConfig(variant="inloc", ranker=str(tmp_path / "bad")))


def _hand_pruner(tmp_path, sign: float, drop=("dense_error", "render_valid_share", "refine_cost_change")):
    """A linear ranker that scores a candidate by sign x log inliers, saved as trained without `drop`."""
    col = list(RANKER_FEATURES).index("inliers")
    w = np.zeros(len(RANKER_FEATURES), np.float32)
    w[col] = sign
    params = {"w": w, "b": np.zeros((), np.float32), "mean": np.zeros(len(RANKER_FEATURES), np.float32),
              "std": np.ones(len(RANKER_FEATURES), np.float32)}
    return save_ranker(tmp_path / f"prune{sign:+.0f}_{len(drop)}", params, {"dropped_cues": list(drop)})


def test_without_cues_hides_them_and_names_an_unknown_one():
    from dinloc_jax.scoring.ranker import RENDER_CUES, without_cues

    cues = [{n: 1.0 for n in CUE_NAMES} for _ in range(3)]
    x_all, x_hidden = ranker_features(cues), ranker_features(without_cues(cues, RENDER_CUES))
    has = [list(RANKER_FEATURES).index(f"has_{c}") for c in RENDER_CUES]
    assert np.all(x_all[:, has] == 1) and np.all(x_hidden[:, has] == 0)
    assert cues[0]["dense_error"] == 1.0                                     # the input is not changed
    with pytest.raises(ValueError, match="nonsense"):
        without_cues(cues, ("nonsense",))


def test_pruner_chooses_which_candidates_are_rendered(tiny_map, tiny_dataset, tmp_path):
    """A pruner preferring the fewest inliers renders the l successful PnP candidates with the
    fewest, one preferring the most those with the most (= the pipeline's shortlist); with l at
    least the successful count pruning changes nothing; a checkpoint that uses a render cue is
    refused by name."""
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset
    from dinloc_jax.localization.shortlist_pruning import PruneError

    ds = load_dataset(tiny_dataset)
    rgb = ds.read_rgb("query_static", ds["query_static"].names[1])
    plain = Localizer(tiny_map, LocalizeConfig(variant="inloc", retrieval_k=6, candidates=2)).localize(rgb)
    succeeded = sorted(i for i in plain.inliers if i > 0)
    assert len(succeeded) >= 3, plain.inliers
    assert sorted(c.inliers for c in plain.candidates) == succeeded[-2:]
    for sign, want in ((-1.0, succeeded[:2]), (1.0, succeeded[-2:])):
        cfg = LocalizeConfig(variant="inloc", retrieval_k=6, candidates=2, prune=str(_hand_pruner(tmp_path, sign)))
        res = Localizer(tiny_map, cfg).localize(rgb)
        assert sorted(c.inliers for c in res.candidates) == want
    wide = LocalizeConfig(variant="inloc", retrieval_k=6, candidates=6, prune=str(_hand_pruner(tmp_path, -1.0)))
    res = Localizer(tiny_map, wide).localize(rgb)
    full = Localizer(tiny_map, LocalizeConfig(variant="inloc", retrieval_k=6, candidates=6)).localize(rgb)
    assert [c.inliers for c in res.candidates] == [c.inliers for c in full.candidates]
    with pytest.raises(PruneError, match="before-render"):
        Localizer(tiny_map, LocalizeConfig(variant="inloc", prune=str(_hand_pruner(tmp_path, 1.0, drop=()))))


def test_a_trained_ranker_hides_the_cues_it_was_trained_without(tmp_path):
    """A checkpoint trained without the dense error ranks as if it were absent, wherever it is
    loaded (`--ranker`, `--prune`, the grid all load `TrainedRanker`)."""
    from dinloc_jax.scoring.ranker import TrainedRanker

    n = len(RANKER_FEATURES)
    w = np.zeros(n, np.float32)
    w[list(RANKER_FEATURES).index("dense_error")] = -1.0            # would prefer the lowest error
    w[list(RANKER_FEATURES).index("inliers")] = 1e-3                # ... and otherwise the most inliers
    params = {"w": w, "b": np.zeros((), np.float32), "mean": np.zeros(n, np.float32), "std": np.ones(n, np.float32)}
    cues = [{**{c: None for c in CUE_NAMES}, "dense_error": e, "inliers": i} for e, i in ((0.1, 10), (0.5, 90))]
    assert TrainedRanker.load(save_ranker(tmp_path / "all", params, {})).rank(cues)[0] == 0
    hidden = TrainedRanker.load(save_ranker(tmp_path / "no_dense", params, {"dropped_cues": ["dense_error"]}))
    assert hidden.drop == ("dense_error",) and hidden.rank(cues)[0] == 1


def test_the_plus_plus_variants_select_with_the_shipped_ranker(tiny_map, tiny_dataset):
    """`inloc++` loads the shipped checkpoint (small, its provenance names its training data) and
    selects the candidate it ranks first from the candidates' own cues; `--ranker` overrides it."""
    from dinloc_jax import LocalizeConfig, Localizer, load_dataset
    from dinloc_jax.scoring.ranker import SHIPPED_RANKER, TrainedRanker, load_ranker

    assert SHIPPED_RANKER.with_suffix(".npz").stat().st_size < 5 * 2 ** 20
    _, provenance = load_ranker(SHIPPED_RANKER)
    assert "medium" in provenance["trained_on"] and provenance["dropped_cues"] == ["retrieval_similarity"]
    ds = load_dataset(tiny_dataset)
    rgb = ds.read_rgb("query_static", ds["query_static"].names[1])
    loc = Localizer(tiny_map, LocalizeConfig(variant="inloc++"))
    assert loc.ranker is not None and np.array_equal(loc.ranker.params["w"], TrainedRanker.load("shipped").params["w"])
    res = loc.localize(rgb)
    first = int(TrainedRanker.load(SHIPPED_RANKER).rank([c.cues for c in res.candidates])[0])
    assert res.selected == first and res.candidates[first].rank == 0
    rescaled = [{**c.cues, "retrieval_similarity": 2.0 * (c.cues["retrieval_similarity"] or 0.0) + 0.5}
                for c in res.candidates]                  # another retrieval method's scale: the same order
    np.testing.assert_array_equal(TrainedRanker.load(SHIPPED_RANKER).rank(rescaled),
                                  TrainedRanker.load(SHIPPED_RANKER).rank([c.cues for c in res.candidates]))
    assert Localizer(tiny_map, LocalizeConfig(variant="inloc")).ranker is None


def test_a_run_records_its_ranker_checkpoint_and_restarts_when_it_changed(tiny_map, tiny_dataset, tmp_path):
    """The settings beside a run hold the ranker's checksum, not only its name ("shipped" can change
    between versions): a resumed run made with other ranker weights starts over."""
    from dinloc_jax import LocalizeConfig
    from dinloc_jax.localization.pipeline import localize
    from dinloc_jax.scoring.ranker import ranker_checksum

    out = tmp_path / "r.txt"
    localize(tiny_map, tiny_dataset, "query_static", out, LocalizeConfig(variant="inloc++"), limit=1, progress=False)
    cfg_path = out.with_name("r.txt.config.json")
    cfg = json.loads(cfg_path.read_text())
    assert cfg["ranker_sha1"] == ranker_checksum("shipped") and "prune_sha1" not in cfg
    localize(tiny_map, tiny_dataset, "query_static", out, LocalizeConfig(variant="inloc++"), limit=1, progress=False)
    cfg_path.write_text(json.dumps({**cfg, "ranker_sha1": "0" * 40}))     # as if made with other weights
    with pytest.warns(UserWarning, match="other settings.*starting over"):
        localize(tiny_map, tiny_dataset, "query_static", out, LocalizeConfig(variant="inloc++"), limit=1,
                 progress=False)
