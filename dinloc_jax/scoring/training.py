"""Training the learned scorer (`dinloc_jax.scoring.learned`) on pairs rendered from a map.

Pairs (`make_pairs`): each training image (database cutouts and query images of a training-seed
dataset, true pose known) against renders of the map mesh at its true pose and at perturbed poses,
plus, for query images, hard negatives: the candidate poses the pipeline itself verified for that
query (a `dinloc localize` results file of the training seed: the distribution the scorer meets at
inference). The perturbation schedule is the authors' (t_max m, theta_max deg, count):
4 x (0.3, 15), 1 x (0.3, 30), 3 x (0.5, 15), 1 x (0.5, 30), 2 x (1, 15), 1 x (1, 30),
2 x (2, 180), magnitudes uniform in [0, max]; unlike their code, translation directions and
rotation axes are uniform on the sphere. The target is `learned.target_error`.

Pairs are split by place, never by pair: the place of an image is the 3 m floor cell of its
camera centre (and its dataset), so a held-out place's database cutouts and queries are all
held out.

Practical on 2 CPU cores: the stem and the first `frozen_blocks` blocks keep their ImageNet
weights, so their output is computed once per image right after rendering and only that is kept
(float16; the renders are not stored); the remaining blocks, the 1x1 head conv and the scorer head
are fine-tuned with Adam on the MSE, the best held-out MAE kept. Query images are encoded twice,
as they are and with their dynamic pixels painted white (the D-InLoc++ input), and each training
step draws one of the two. Reports held-out MSE, MAE and Spearman rank correlation with the
target, the gate threshold calibrated on the held-out pairs, and the time of each phase.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.features.efficientnet import encode
from dinloc_jax.locks import run_lock
from dinloc_jax.scoring.adam import adam_update
from dinloc_jax.scoring.gate import (  # noqa: F401
    GATE_CORRECT,
    GATE_RECALL,
    calibrate_gate,
    calibrate_gate_by_selection,
    gated_selection_accuracy,
    gated_selection_hits,
)
from dinloc_jax.scoring.learned import ScorerConfig, apply_head, encoder_spec, init_params, save_checkpoint
from dinloc_jax.scoring.pairs import (  # noqa: F401
    PLACE_CELL_M,
    SCHEDULE,
    concatenate_pairs,
    make_pairs,
    perturbations,
    place_of,
    pose_errors,
    split_by_place,
)
from dinloc_jax.scoring.scorer import DSIFT_RESOLUTION

RANK_MARGIN = 0.05                # target gap below which two candidates are not ordered by the ranking loss
RANK_TEMPERATURE = 0.05


def pairwise_ranking_loss(pred, target, valid, margin: float = RANK_MARGIN, temperature: float = RANK_TEMPERATURE):
    """Ranking loss of one query's candidates, pred / target / valid (P,): over the ordered pairs
    (i, j) of valid candidates with target_j - target_i > margin, the mean of
    temperature * softplus((pred_i - pred_j) / temperature) (a smooth hinge: ~0 when j is
    predicted worse than i by a few temperatures, ~pred_i - pred_j when the order is wrong); 0
    when no pair qualifies."""
    order = (target[None, :] - target[:, None] > margin) & valid[:, None] & valid[None, :]
    terms = temperature * jax.nn.softplus((pred[:, None] - pred[None, :]) / temperature)
    return jnp.sum(jnp.where(order, terms, 0.0)) / jnp.maximum(order.sum(), 1)


def predict_from_prefix(cfg: ScorerConfig, params: dict, fq, fs):
    """The scorer's prediction from the cached frozen-prefix features of a query and a render
    (the outputs of block frozen_blocks - 1)."""

    f = encode(encoder_spec(), params["encoder"], jnp.stack([fq, fs]).astype(jnp.float32), start=cfg.frozen_blocks)
    return apply_head(cfg, params["head"], f)


def _adam_step(loss, lr: float):
    """jit-ed (trainable, adam state, *inputs) -> (trainable, state, loss value): one Adam step on `loss`."""
    @jax.jit
    def step(tp, state, *inputs):
        val, g = jax.value_and_grad(loss)(tp, *inputs)
        upd, state = adam_update(g, state, lr)
        return jax.tree_util.tree_map(jnp.add, tp, upd), state, val
    return step


def train(pairs: dict, cfg: ScorerConfig, *, epochs: int = 10, lr: float = 1e-4, batch: int = 16, seed: int = 0,
          ranking_weight: float = 0.0, progress: bool = True) -> tuple[dict, dict]:
    """Fine-tunes the scorer on `make_pairs` output; returns (params, report) with held-out
    "mse", "mae", "spearman" (all pairs and the hard negatives alone), "query_spearman" (the rank
    correlation within each held-out image's renders, averaged: the order the selection needs),
    "gate_threshold", the split sizes and "seconds"; the best epoch by MAE, or by query_spearman
    when ranking. With `ranking_weight` > 0, each epoch also passes once over the training
    queries that have hard negatives, one query's renders a step (interleaved with the MSE
    batches): MSE + ranking_weight * `pairwise_ranking_loss` over all its renders (the selection
    ranks a query's candidates; the MSE alone does not ask for that order)."""
    from scipy.stats import spearmanr
    from tqdm import tqdm

    k = cfg.frozen_blocks
    params = init_params(jax.random.PRNGKey(seed), cfg)
    trainable = {"blocks": params["encoder"]["blocks"][k:], "head": params["encoder"]["head"],
                 "scorer_head": params["head"]}

    def predict(tp, fq, fs):
        enc = {**params["encoder"], "blocks": params["encoder"]["blocks"][:k] + list(tp["blocks"]),
               "head": tp["head"]}
        return predict_from_prefix(cfg, {"encoder": enc, "head": tp["scorer_head"]}, fq, fs)

    batched = jax.vmap(predict, in_axes=(None, 0, 0))

    def loss(tp, fq, fs, y):
        return jnp.mean((batched(tp, fq, fs) - y) ** 2)

    def group_loss(tp, fq, fs, y, ok):
        pred = jax.vmap(predict, in_axes=(None, None, 0))(tp, fq, fs)
        mse = jnp.sum(jnp.where(ok, (pred - y) ** 2, 0.0)) / jnp.maximum(ok.sum(), 1)
        return mse + ranking_weight * pairwise_ranking_loss(pred, y, ok)

    step, group_step = _adam_step(loss, lr), _adam_step(group_loss, lr)

    train_q, test_q = split_by_place(pairs["place"], seed=seed, must_hold=pairs["hard"].any(1))
    if not test_q.any() or not train_q.any():
        raise ValueError("need images from at least two places to hold some out")
    valid = pairs["valid"]
    idx_train = np.argwhere(valid & train_q[:, None])
    idx_test = np.argwhere(valid & test_q[:, None])
    evaluate = jax.jit(batched)
    q_all = np.stack([pairs["q_feat"], pairs["q_painted"]])        # (2, Q, h, w, C)

    def predictions(tp, idx, painted):
        return np.concatenate([np.asarray(evaluate(tp, q_all[painted, idx[c:c + 32, 0]],
                                                   pairs["s_feat"][idx[c:c + 32, 0], idx[c:c + 32, 1]]))
                               for c in range(0, len(idx), 32)])

    def rank_correlation(pred, y):
        return float(spearmanr(pred, y).statistic) if len(y) > 1 and np.ptp(y) > 0 and np.ptp(pred) > 0 \
            else float("nan")

    def metrics(pred, idx):
        y = pairs["target"][idx[:, 0], idx[:, 1]]
        per_query = [rank_correlation(pred[idx[:, 0] == q], y[idx[:, 0] == q]) for q in np.unique(idx[:, 0])]
        return {"mse": float(np.mean((pred - y) ** 2)), "mae": float(np.mean(np.abs(pred - y))),
                "spearman": rank_correlation(pred, y),
                "query_spearman": float(np.nanmean(per_query)) if np.isfinite(per_query).any() else float("nan")}

    def better(m, than):                    # the best epoch: by MAE, or by the within-query order when ranking
        if than is None:
            return True
        if ranking_weight > 0 and np.isfinite(m["query_spearman"]):
            return m["query_spearman"] > than["query_spearman"]
        return m["mae"] < than["mae"]

    state = (jax.tree_util.tree_map(jnp.zeros_like, trainable), jax.tree_util.tree_map(jnp.zeros_like, trainable),
             jnp.zeros((), jnp.int32))
    rng = np.random.default_rng(seed)
    best, best_tp, history = None, trainable, []
    groups = np.flatnonzero(train_q & pairs["hard"].any(1)) if ranking_weight > 0 else np.zeros(0, int)
    n_batches = -(-len(idx_train) // batch)
    t0 = time.perf_counter()
    bar = tqdm(total=epochs * (n_batches + len(groups)), desc="train scorer", unit="step", disable=not progress)
    for epoch in range(epochs):
        order = rng.permutation(len(idx_train))
        group_at: dict[int, list[int]] = {}
        for at, g in zip(np.linspace(0, n_batches, len(groups), endpoint=False).astype(int), rng.permutation(groups)):
            group_at.setdefault(int(at), []).append(int(g))
        for c in range(0, len(order), batch):
            for g in group_at.get(c // batch, []):
                trainable, state, _ = group_step(trainable, state, q_all[rng.integers(0, 2), g], pairs["s_feat"][g],
                                                 jnp.asarray(pairs["target"][g], jnp.float32), pairs["valid"][g])
                bar.update(1)
            b = idx_train[order[c:c + batch]]
            painted = rng.integers(0, 2, len(b))
            trainable, state, val = step(trainable, state, q_all[painted, b[:, 0]], pairs["s_feat"][b[:, 0], b[:, 1]],
                                         jnp.asarray(pairs["target"][b[:, 0], b[:, 1]], jnp.float32))
            bar.update(1)
        m = metrics(predictions(trainable, idx_test, 0), idx_test)
        history.append(m)
        bar.set_postfix(epoch=epoch, mae=f"{m['mae']:.4f}", rho=f"{m['spearman']:.3f}")
        if better(m, best):
            best, best_tp = m, trainable
    bar.close()
    seconds = {"training": time.perf_counter() - t0}
    pred = predictions(best_tp, idx_test, 0)
    hard = pairs["hard"][idx_test[:, 0], idx_test[:, 1]]
    gate = calibrate_gate(pred, pairs["pos"][idx_test[:, 0], idx_test[:, 1]],
                          pairs["rot"][idx_test[:, 0], idx_test[:, 1]])
    params = {"encoder": {**params["encoder"], "blocks": params["encoder"]["blocks"][:k] + list(best_tp["blocks"]),
                          "head": best_tp["head"]}, "head": best_tp["scorer_head"]}
    report = {**best, "hard_negatives": metrics(pred[hard], idx_test[hard]) if hard.sum() > 1 else None,
              "gate_threshold": gate, "history": history, "train_pairs": int(len(idx_train)),
              "test_pairs": int(len(idx_test)), "test_places": sorted(set(pairs["place"][test_q].tolist())),
              "seconds": seconds, "config": asdict(cfg), "epochs": epochs, "lr": lr, "batch": batch, "seed": seed,
              "ranking_weight": ranking_weight}
    return params, report


def _pairs_cached(source: dict, cfg: ScorerConfig, cache_dir: Path, seed: int, limit: int | None,
                  progress: bool) -> dict:
    """`make_pairs` of one source {"dataset", "map", "splits", "hard_negatives"}, cached on disk
    under a key of everything it depends on."""
    key = json.dumps({"version": 3, "dataset": str(Path(source["dataset"]).resolve()),
                      "map": str(Path(source["map"]).resolve()),
                      "splits": list(source.get("splits", ("db",))),
                      "hard": {s: [str(Path(p).resolve()) for p in v]
                               for s, v in sorted(source.get("hard_negatives", {}).items())},
                      "limit": limit, "seed": seed, "width": cfg.width, "height": cfg.height,
                      "frozen_blocks": cfg.frozen_blocks}, sort_keys=True)
    cache = cache_dir / f"pairs_{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"
    if cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            if str(z["key"]) == key:
                return {k: z[k] for k in z.files if k != "key"}
    pairs = make_pairs(source["dataset"], source["map"], cfg, splits=tuple(source.get("splits", ("db",))),
                       hard_negatives=source.get("hard_negatives"), limit=limit, seed=seed, progress=progress)
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_name(cache.name + ".tmp.npz")
    np.savez(tmp, key=np.array(key), **pairs)
    tmp.replace(cache)
    return pairs


def _calibrate_on_held_out_queries(params: dict, cfg: ScorerConfig, pairs: dict, seed: int, tolerance: float
                                   ) -> tuple[float | None, dict]:
    """`calibrate_gate_by_selection` on the held-out places' query images with hard negatives,
    selected with the pipeline's tie rule at `tolerance` (None when there are none)."""
    _, test_q = split_by_place(pairs["place"], seed=seed, must_hold=pairs["hard"].any(1))
    predict = jax.jit(jax.vmap(lambda fq, fs: predict_from_prefix(cfg, params, fq, fs), in_axes=(None, 0)))
    preds, ds_err, good, inliers = [], [], [], []
    for i in np.flatnonzero(test_q & pairs["hard"].any(1)):
        cols = np.flatnonzero(pairs["hard"][i])
        preds.append(np.asarray(predict(pairs["q_feat"][i], pairs["s_feat"][i, cols]), np.float64))
        ds_err.append(pairs["dsift"][i, cols])
        inliers.append(pairs["inliers"][i, cols])
        good.append((pairs["pos"][i, cols] <= GATE_CORRECT[0]) & (pairs["rot"][i, cols] <= GATE_CORRECT[1]))
    if not preds:
        return None, {}
    return calibrate_gate_by_selection(preds, ds_err, good, inliers, tolerance)


def sources_from_arguments(datasets: list[str], maps: list[str], splits: list[str],
                           hard_negatives: list[str]) -> list[dict]:
    """Training sources of the command line: datasets and maps pair up in order; each hard-negative
    results file goes to the dataset and split its `.config.json` names."""
    if len(datasets) != len(maps):
        raise ValueError(f"--map: {len(maps)} maps for {len(datasets)} datasets (give one map per dataset)")
    sources = [{"dataset": d, "map": m, "splits": list(splits), "hard_negatives": {}} for d, m in zip(datasets, maps)]
    by_root = {str(Path(d).resolve()): s for d, s in zip(datasets, sources)}
    for r in hard_negatives:
        cfg_file = Path(str(r) + ".config.json")
        if not cfg_file.is_file():
            raise ValueError(f"--hard-negatives {r}: {cfg_file} does not exist (not a `dinloc localize` results file)")
        meta = json.loads(cfg_file.read_text())
        src = by_root.get(str(Path(meta["dataset"]).resolve()))
        if src is None:
            raise ValueError(f"--hard-negatives {r}: localized dataset {meta['dataset']} is not one of the training "
                             f"datasets")
        if meta["split"] not in src["splits"]:
            src["splits"].append(meta["split"])
        src["hard_negatives"].setdefault(meta["split"], []).append(str(r))
    return sources


def train_scorer(sources: list[dict], out: str | Path, cfg: ScorerConfig = ScorerConfig(), *,
                 limit: int | None = None, epochs: int = 10, lr: float = 1e-4, batch: int = 16, seed: int = 0,
                 ranking_weight: float = 0.0, selection_tolerance: float | None = None,
                 progress: bool = True) -> dict:
    """Builds (or reuses, next to `out`) the pairs of each source {"dataset", "map", "splits",
    "hard_negatives": {split: [results files]}}, trains, writes the checkpoint `out`.npz +
    `out`.json (config, shapes, the training datasets, their seeds and a hash of the pairs, the
    held-out metrics, the gate threshold) and returns the report. The gate is calibrated for the
    selection at `selection_tolerance` (None: the one `learned+dsift` uses by default, dense
    RootSIFT's resolution)."""

    out = Path(out).with_suffix("")
    with run_lock(out.with_suffix(".npz"), "dinloc train-scorer"):
        return _train_scorer(sources, out, cfg, limit, epochs, lr, batch, seed, ranking_weight, selection_tolerance,
                             progress)


def _train_scorer(sources, out: Path, cfg, limit, epochs, lr, batch, seed, ranking_weight, selection_tolerance,
                  progress) -> dict:
    t0 = time.perf_counter()
    parts = [_pairs_cached(s, cfg, out.parent / "scorer_pairs", seed, limit, progress) for s in sources]
    pairs = concatenate_pairs(parts)
    pair_seconds = time.perf_counter() - t0
    params, report = train(pairs, cfg, epochs=epochs, lr=lr, batch=batch, seed=seed, ranking_weight=ranking_weight,
                           progress=progress)
    report["seconds"] = {"pairs_and_frozen_features": pair_seconds, **report["seconds"]}
    datasets = []
    for s in sources:
        summary = Path(s["dataset"]) / "summary.json"
        datasets.append({"dataset": str(Path(s["dataset"]).resolve()), "splits": list(s.get("splits", ("db",))),
                         "seed": json.loads(summary.read_text()).get("seed") if summary.exists() else None})
    tolerance = DSIFT_RESOLUTION if selection_tolerance is None else selection_tolerance
    gate, how = _calibrate_on_held_out_queries(params, cfg, pairs, seed, tolerance)
    if gate is not None:
        report["gate_threshold_recall"] = report["gate_threshold"]
        report["gate_threshold"], report["gate_calibration"] = gate, how
    digest = hashlib.sha1(pairs["q_feat"].tobytes() + pairs["s_feat"].tobytes()).hexdigest()
    report["pairs"] = {"images": int(len(pairs["place"])), "pairs": int(pairs["valid"].sum()),
                       "hard": int(pairs["hard"].sum())}
    save_checkpoint(out, cfg, params, {"datasets": datasets, "pairs_sha1": digest,
                                       **{k: v for k, v in report.items() if k != "config"}})
    return report
