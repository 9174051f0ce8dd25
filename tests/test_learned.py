"""The learned scorer: batched over candidates, differentiable, dynamic pixels ignored, checkpoints."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from piecewise import one_sided_slopes

from dinloc_jax.scoring.learned import (
    CheckpointError,
    ScorerConfig,
    init_params,
    load_checkpoint,
    save_checkpoint,
    score,
    target_error,
)

SMALL = dict(width=96, height=64)          # a small input keeps the tests fast


@pytest.fixture(scope="module", params=["global", "spatial"])
def scorer(request):
    cfg = ScorerConfig(head=request.param, **SMALL)
    return cfg, init_params(jax.random.PRNGKey(1), cfg)


def _images(rng, c=3):
    q = rng.uniform(0, 255, (60, 90, 3)).astype(np.float32)
    s = np.clip(q[None] + rng.normal(0, 30, (c, 60, 90, 3)), 0, 255).astype(np.float32)
    return jnp.asarray(q), jnp.asarray(s)


@pytest.mark.slow
def test_vmap_over_candidates_equals_one_by_one(scorer, seed):
    cfg, params = scorer
    q, s = _images(np.random.default_rng(seed))
    batched = jax.jit(jax.vmap(lambda syn: score(cfg, params, q, syn)))(s)
    assert batched.shape == (3,) and np.all(np.isfinite(batched)) and np.all(np.asarray(batched) >= 0)
    single = [float(score(cfg, params, q, s[i])) for i in range(3)]
    assert np.allclose(np.asarray(batched), single, rtol=1e-4, atol=1e-6)


def test_dynamic_pixels_are_ignored(scorer, seed):
    cfg, params = scorer
    rng = np.random.default_rng(seed)
    q, s = _images(rng, 1)
    keep = np.ones((60, 90), bool)
    keep[10:40, 20:60] = False
    q2 = np.asarray(q).copy()
    q2[~keep] = rng.uniform(0, 255, (int((~keep).sum()), 3))     # what a person would change
    a = score(cfg, params, q, s[0], jnp.asarray(keep))
    b = score(cfg, params, jnp.asarray(q2), s[0], jnp.asarray(keep))
    assert float(a) == pytest.approx(float(b), rel=1e-6)
    assert float(score(cfg, params, jnp.asarray(q2), s[0])) != pytest.approx(float(a), rel=1e-6)


@pytest.mark.slow
def test_gradients_finite_and_match_finite_differences(scorer, seed):
    """d score / d render (one-sided differences) and d score / d head bias (central) in float64, and
    a finite gradient for every encoder weight (float32)."""
    cfg, params = scorer
    rng = np.random.default_rng(seed)
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
        q, s = (jnp.asarray(a, jnp.float64) for a in _images(rng, 1))

        def f(syn, b):
            return score(cfg, {**p64, "head": {**p64["head"], "b": b}}, q, syn)

        f_jit = jax.jit(f)
        g_img, g_b = jax.jit(jax.grad(f, argnums=(0, 1)))(s[0], p64["head"]["b"])
        assert np.isfinite(np.asarray(g_img)).all() and np.abs(np.asarray(g_img)).max() > 0
        b0 = p64["head"]["b"]
        at_s = float(f_jit(s[0], b0))
        for _ in range(2):             # the encoder is piecewise linear: the slope of one side must match
            i = tuple(int(rng.integers(n)) for n in s[0].shape)
            forward, backward = one_sided_slopes(lambda v: f_jit(v, b0), s[0], at_s, i, 1e-3)
            error = min(abs(forward - float(g_img[i])), abs(backward - float(g_img[i])))
            assert error <= 1e-3 * abs(float(g_img[i])) + 1e-8, (forward, backward, g_img[i])
        fd_b = (f_jit(s[0], b0 + 1e-5) - f_jit(s[0], b0 - 1e-5)) / 2e-5
        assert float(g_b) == pytest.approx(float(fd_b), rel=1e-4, abs=1e-8)
    q, s = _images(rng, 1)
    genc = jax.jit(jax.grad(lambda enc: score(cfg, {**params, "encoder": enc}, q, s[0])))(params["encoder"])
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree_util.tree_leaves(genc))


def test_target():
    assert float(target_error(10.0, 1.0)) == pytest.approx(0.4)
    assert float(target_error(90.0, 3.0)) == 1.0


def test_checkpoint_roundtrip_and_refusals(scorer, tmp_path, seed):
    cfg, params = scorer
    q, s = _images(np.random.default_rng(seed), 1)
    params = {**params, "head": jax.tree_util.tree_map(lambda a: a + 0.5, params["head"])}   # "trained"
    path = save_checkpoint(tmp_path / "scorer", cfg, params, {"seeds": [100, 101]})
    cfg2, params2, prov = load_checkpoint(path, cfg)
    assert cfg2 == cfg and prov == {"seeds": [100, 101]}
    assert float(score(cfg, params, q, s[0])) == float(score(cfg2, params2, q, s[0]))
    other = ScorerConfig(head="global" if cfg.head == "spatial" else "spatial", **SMALL)
    with pytest.raises(CheckpointError, match="scorer.json: made for"):
        load_checkpoint(path, other)
    meta = json.loads((tmp_path / "scorer.json").read_text())
    meta["config"]["spatial_channels"] = 8                          # shapes no longer fit
    (tmp_path / "bad.json").write_text(json.dumps(meta))
    (tmp_path / "bad.npz").write_bytes((tmp_path / "scorer.npz").read_bytes())
    if cfg.head == "spatial":
        with pytest.raises(CheckpointError, match="bad.npz: .* has shape"):
            load_checkpoint(tmp_path / "bad.npz")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nothing.npz")


def test_train_scorer_end_to_end(tiny_dataset, tiny_map, tmp_path, capsys):
    """Pairs from tiny's map (database cutouts, and a query split with the pipeline's candidates as
    hard negatives), one short epoch at a small size, held-out metrics by place, a checkpoint that
    reloads, and the checkpoint used by `localize --variant d-inloc++`."""
    from dinloc_jax.cli import main
    from dinloc_jax.data.dataset import load
    from dinloc_jax.localization.records import read_records
    from dinloc_jax.scoring.training import perturbations, place_of, split_by_place

    rng = np.random.default_rng(0)
    p = perturbations(rng)
    assert len(p) == 15 and np.allclose(p[0][0], 0) and np.allclose(p[0][1], 0)
    axes = np.array([r / np.linalg.norm(r) for r, _ in p[1:]])
    assert (axes < 0).any()                                       # not only the positive octant
    hard = tmp_path / "hard.txt"
    assert main(["localize", str(tiny_map), str(tiny_dataset), "--split", "query_dynamic", "--variant", "inloc",
                 "--out", str(hard), "--limit", "3"]) == 0
    db = load(tiny_dataset, splits=("db",), check_files=False)["db"]
    places = np.array([place_of(-R.T @ t) for R, t in zip(db.R, db.t)])
    limit = int(np.argmax(places != places[0])) + 2                # two places of database images
    out = tmp_path / "scorer"
    assert main(["train-scorer", str(tiny_dataset), "--map", str(tiny_map), "--out", str(out), "--width", "96",
                 "--height", "64", "--epochs", "1", "--limit", str(limit), "--hard-negatives", str(hard)]) == 0
    printed = capsys.readouterr().out
    assert "Spearman" in printed and "frozen_features" in printed and "gate threshold" in printed
    cfg, params, prov = load_checkpoint(out.with_suffix(".npz"), ScorerConfig(width=96, height=64))
    n_hard = sum(len(r.candidates) for r in read_records(str(hard) + ".jsonl").values())
    n_queries = len(load(tiny_dataset, splits=("query_dynamic",), check_files=False)["query_dynamic"].names)
    assert prov["pairs"]["hard"] == n_hard > 0 and prov["pairs"]["images"] == limit + min(limit, n_queries)
    assert prov["test_pairs"] > 0 and prov["train_pairs"] > 0 and len(prov["pairs_sha1"]) == 40
    assert prov["gate_threshold"] > 0 and np.isfinite(prov.get("gate_threshold_recall", prov["gate_threshold"]))
    if "gate_calibration" in prov:                                   # held-out queries with hard negatives
        assert prov["gate_calibration"]["accuracy_with_gate"] >= prov["gate_calibration"]["accuracy_without_gate"]
    train, test = split_by_place(places[:limit])
    assert train.any() and test.any()
    assert not set(places[:limit][train]) & set(places[:limit][test])      # split by place, never by pair
    res = tmp_path / "dpp.txt"
    assert main(["localize", str(tiny_map), str(tiny_dataset), "--split", "query_dynamic", "--variant", "d-inloc++",
                 "--out", str(res), "--limit", "2", "--scorer-checkpoint", str(out.with_suffix(".npz"))]) == 0
    recs = read_records(str(res) + ".jsonl")
    assert len(recs) == 2 and all(r.localized for r in recs.values())


@pytest.mark.slow
def test_score_many_equals_score_per_candidate(scorer, seed):
    from dinloc_jax.scoring.learned import score_many

    cfg, params = scorer
    rng = np.random.default_rng(seed)
    q, s = _images(rng)
    keep = jnp.asarray(rng.uniform(size=(60, 90)) > 0.2)
    many = jax.jit(lambda q, s, k: score_many(cfg, params, q, s, k))(q, s, keep)
    single = [float(score(cfg, params, q, s[i], keep)) for i in range(3)]
    assert np.allclose(np.asarray(many), single, rtol=1e-4, atol=1e-6)


def test_gate_keeps_passing_candidates_and_falls_back_to_dsift_over_all(seed):
    from dinloc_jax.scoring.scorer import gated_errors

    rng = np.random.default_rng(seed)
    d = jnp.asarray(rng.uniform(0, 1, 6), jnp.float32)
    pred = jnp.asarray(rng.uniform(0.5, 1, 6), jnp.float32)
    assert np.array_equal(np.asarray(gated_errors(pred, d, 0.2)), np.asarray(d))       # all gated: dsift over all
    pred = pred.at[jnp.array([1, 4])].set(0.1)
    g = np.asarray(gated_errors(pred, d, 0.2))
    assert np.array_equal(np.isfinite(g), np.isin(np.arange(6), [1, 4]))
    assert np.array_equal(g[[1, 4]], np.asarray(d)[[1, 4]])
    assert int(np.argmin(g)) == [1, 4][int(np.argmin(np.asarray(d)[[1, 4]]))]


@pytest.mark.slow
def test_learned_scorer_in_the_scoring_stage(tmp_path, seed):
    """make_scorer('learned') from a checkpoint: colour inputs at the scorer's own size, the stage's
    output equal to score_many, padded views never chosen; a missing checkpoint named in the error."""
    import cv2

    from dinloc_jax.localization import stages
    from dinloc_jax.plugins import make_scorer
    from dinloc_jax.scoring.learned import score_many

    cfg = ScorerConfig(head="spatial", **SMALL)
    params = init_params(jax.random.PRNGKey(2), cfg)
    path = save_checkpoint(tmp_path / "ck", cfg, params, {"gate_threshold": 0.3})
    sc = make_scorer("learned", path)
    assert sc.colour and sc.size == (96, 64)
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    synth = np.clip(rgb[None].astype(int) + rng.integers(-40, 40, (2, 64, 96, 3)), 0, 255).astype(np.uint8)
    valid = np.ones((4, 64, 96), bool)
    valid[2:] = False
    renders = stages.Renders(np.zeros((4, 64, 96), np.float32), valid, 2, np.eye(3),
                             np.concatenate([synth, np.zeros((2, 64, 96, 3), np.uint8)]))
    dyn = np.zeros((64, 96), bool)
    dyn[:20, :30] = True
    errors = stages.score_candidates(sc, rgb, dyn, renders)
    ref = score_many(cfg, params, jnp.asarray(rgb, jnp.float32), jnp.asarray(synth, jnp.float32), jnp.asarray(~dyn))
    assert errors.shape == (2,) and np.allclose(errors, np.asarray(ref), rtol=1e-4, atol=1e-6)
    gate = make_scorer("learned+dsift", path)
    assert gate.gate is not None and gate.threshold == pytest.approx(0.3) and not gate.colour
    grey = np.stack([cv2.cvtColor(s, cv2.COLOR_RGB2GRAY) for s in renders.rgb]).astype(np.float32) / 255.0
    grey_renders = renders._replace(grey=grey)
    with pytest.raises(ValueError, match="has a gate"):
        stages.score_candidates(gate, rgb, dyn, grey_renders)
    gated = stages.score_candidates(gate, rgb, dyn, grey_renders, renders)
    plain = stages.score_candidates(make_scorer("dsift"), rgb, dyn, grey_renders)
    passed = np.asarray(ref) <= 0.3
    expect = np.where(passed, plain, np.inf) if passed.any() else plain
    assert np.array_equal(gated, expect)
    off = make_scorer("learned+dsift", save_checkpoint(tmp_path / "off", cfg, params, {"gate_threshold": float("inf")}))
    assert off.gate is not None and off.active_gate is None and gate.active_gate is gate.gate
    assert np.array_equal(stages.score_candidates(off, rgb, dyn, grey_renders), plain)    # no gate renders needed
    with pytest.raises(CheckpointError, match="nothing.npz does not exist"):
        make_scorer("learned", tmp_path / "nothing.npz")


def test_gate_calibration_by_selection_picks_the_threshold_that_helps(seed):
    """Query 0: dense RootSIFT prefers a wrong candidate that the scorer predicts badly, so a gate
    below 0.6 fixes it; query 1 needs the gate above 0.3 (its good candidate is predicted 0.3)."""
    from dinloc_jax.scoring.training import calibrate_gate_by_selection, gated_selection_accuracy

    pred = [np.array([0.2, 0.6]), np.array([0.3, 0.9])]
    dsift = [np.array([0.5, 0.1]), np.array([0.2, 0.4])]
    good = [np.array([True, False]), np.array([True, False])]
    t, how = calibrate_gate_by_selection(pred, dsift, good, require_significant=False)
    assert 0.3 <= t < 0.6 and how["accuracy_with_gate"] == 1.0 and how["accuracy_without_gate"] == 0.5
    t, how = calibrate_gate_by_selection(pred, dsift, good)          # one query won of two: not significant
    assert t == np.inf and not how["adopted"] and 0.3 <= how["best_threshold"] < 0.6 and how["won"] == 1
    t, how = calibrate_gate_by_selection(pred * 15, dsift * 15, good * 15)   # 15 won of 30: adopted
    assert 0.3 <= t < 0.6 and how["adopted"] and how["won"] == 15 and how["lost"] == 0 and how["gain_ci_pp"][0] > 0
    assert gated_selection_accuracy(0.1, pred, dsift, good) == 0.5          # all gated in both: dsift over all
    rng = np.random.default_rng(seed)                                     # a scorer that never helps: +inf
    p = [rng.uniform(size=4) for _ in range(5)]
    d = [rng.uniform(size=4) for _ in range(5)]
    g = [x == x.min() for x in d]                                         # dense RootSIFT is always right
    assert calibrate_gate_by_selection(p, d, g)[0] == np.inf


def test_gate_calibration_follows_the_pipelines_tie_rule(seed):
    """With the selection's tolerance the candidate with most inliers among the near-ties wins, as
    in `localize`: a query that argmin gets wrong is right without a gate, so no gate is needed."""
    from dinloc_jax.scoring.training import calibrate_gate_by_selection, gated_selection_accuracy

    pred = [np.array([0.2, 0.6, 0.4])]
    dsift = [np.array([0.302, 0.300, 0.5])]                    # the wrong one is 0.002 lower
    good = [np.array([True, False, False])]
    inliers = [np.array([400, 80, 900])]
    assert gated_selection_accuracy(np.inf, pred, dsift, good) == 0.0                 # argmin: wrong
    assert gated_selection_accuracy(np.inf, pred, dsift, good, inliers, 0.005) == 1.0  # tie rule: right
    t, how = calibrate_gate_by_selection(pred, dsift, good, inliers, 0.005)
    assert t == np.inf and how["accuracy_without_gate"] == 1.0 and how["tolerance"] == 0.005
    t0, how0 = calibrate_gate_by_selection(pred, dsift, good, require_significant=False)  # argmin needs a gate
    assert 0.2 <= t0 < 0.6 and how0["accuracy_with_gate"] == 1.0 and how0["accuracy_without_gate"] == 0.0
    rng = np.random.default_rng(seed)                 # the pipeline's ranking itself, on random candidates
    from dinloc_jax.localization.stages import selection_ranking
    for _ in range(20):
        d, n = rng.uniform(0.2, 0.21, 6), rng.integers(10, 500, 6)
        g = np.zeros(6, bool)
        g[selection_ranking(d, n, 0.004)[0]] = True
        assert gated_selection_accuracy(np.inf, [rng.uniform(size=6)], [d], [g], [n], 0.004) == 1.0


@pytest.mark.slow
def test_pairwise_ranking_loss_against_a_loop(seed):
    from dinloc_jax.scoring.training import pairwise_ranking_loss

    rng = np.random.default_rng(seed)
    for _ in range(5):
        P = int(rng.integers(2, 12))
        pred, y = rng.uniform(0, 1, P), rng.uniform(0, 1, P)
        ok = rng.uniform(size=P) < 0.8
        terms = [0.05 * np.logaddexp(0.0, (pred[i] - pred[j]) / 0.05) for i in range(P) for j in range(P)
                 if ok[i] and ok[j] and y[j] - y[i] > 0.05]
        want = np.mean(terms) if terms else 0.0
        got = float(pairwise_ranking_loss(jnp.asarray(pred), jnp.asarray(y), jnp.asarray(ok)))
        assert abs(got - want) < 1e-5 * max(1.0, want), (got, want)
    y = jnp.array([0.1, 0.5, 0.9])                  # a right order by a wide margin costs ~0, the reverse ~its gap
    assert float(pairwise_ranking_loss(y, y, jnp.ones(3, bool))) < 1e-3
    assert abs(float(pairwise_ranking_loss(-y, y, jnp.ones(3, bool))) - np.mean([0.4, 0.8, 0.4])) < 1e-2
    assert float(pairwise_ranking_loss(y, jnp.full(3, 0.4), jnp.ones(3, bool))) == 0.0     # nothing to order


def test_training_with_the_ranking_loss_takes_group_steps():
    """Synthetic frozen features (a render's drift from its query grows with its target): the
    ranking loss's group steps run (the result differs from MSE alone with the same seed) and the
    report has the within-image rank correlation that picks the best epoch. A fixed data seed: for
    some draws two short epochs leave every held-out prediction tied (the correlation is then NaN by
    definition), which says nothing about the loss; this checks the loop, not the data."""
    from dinloc_jax.scoring.training import train

    cfg = ScorerConfig(head="spatial", width=64, height=32)
    rng = np.random.default_rng(0)
    Q, P, shape = 12, 8, (1, 2, 320)
    q = np.abs(rng.normal(0, 1, (Q,) + shape))            # non-negative, as the encoder's ReLU6 features are
    target = rng.uniform(0, 1, (Q, P))
    s = np.abs(q[:, None] + target[..., None, None, None] * rng.normal(0, 2, (Q, P) + shape))
    pairs = {"q_feat": q.astype(np.float16), "q_painted": q.astype(np.float16), "s_feat": s.astype(np.float16),
             "valid": np.ones((Q, P), bool), "hard": np.tile(np.arange(P) >= 4, (Q, 1)),
             "dsift": np.full((Q, P), np.nan), "inliers": np.zeros((Q, P), np.int32),
             "pos": np.zeros((Q, P)), "rot": target * 50, "target": target.astype(np.float32),
             "place": np.array([f"p{i % 4}" for i in range(Q)])}
    runs = [train(pairs, cfg, epochs=2, lr=1e-3, batch=8, seed=1, ranking_weight=w, progress=False) for w in (0, 1)]
    (p0, r0), (p1, r1) = runs
    assert r1["ranking_weight"] == 1.0 and len(r1["history"]) == 2
    # the within-image rank correlation is measured once the predictions differ (the first epoch's may
    # all tie: NaN) and is a correlation
    rhos = [h["query_spearman"] for h in r1["history"] if np.isfinite(h["query_spearman"])]
    assert rhos and all(-1 <= r <= 1 for r in rhos), r1["history"]
    w0, w1 = np.asarray(p0["head"]["w"]), np.asarray(p1["head"]["w"])
    assert np.isfinite(w1).all() and not np.allclose(w0, w1)
