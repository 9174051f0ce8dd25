"""A learned ranker over the verification cues of a query's candidates (`verification_cues`): a
linear model or a small MLP scoring each candidate, trained with a listwise loss (softmax over the
query's candidates against targets from their true pose errors), in JAX.

- `ranker_features(cues)`: (C, F) features of one query's candidates (RANKER_FEATURES).
- `init_ranker(key, model, hidden)`, `ranker_scores(params, x)`: (C,) scores, higher = better.
- `listwise_loss(scores, target_err, valid, temperature)`: cross-entropy of the softmax of the
  scores against softmax(-err / temperature).
- `train_ranker(x, err, valid, ...)`: full-batch Adam with early stopping on held-out queries.
- `save_ranker` / `load_ranker`: npz + json (features, model, provenance, sha1);
  `TrainedRanker.load(path)`: the params with the cues they were trained without, ready to rank.
- `without_cues(cues, drop)`: the cue dicts with the `drop` cues unknown (None): a ranker trained
  that way never relies on them; RENDER_CUES are those not known before rendering, so a ranker
  trained without them can order the PnP candidates before any is rendered (the pruning of
  `localization.shortlist_pruning`).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.localization.verification_cues import CUE_NAMES
from dinloc_jax.scoring.adam import adam_init, adam_update

# per-candidate cues (None -> 0 with a presence flag for those that can be absent) and per-query
# relative ones: the gap to the query's lowest dense error, to its most inliers (log), the share
# of the other candidates agreeing
OPTIONAL = ("dense_error", "residual_median_px", "residual_p90_px", "retrieval_similarity", "render_valid_share",
            "refine_cost_change")
RANKER_FEATURES = (tuple(CUE_NAMES) + tuple(f"has_{c}" for c in OPTIONAL)
                   + ("dense_error_gap", "log_inliers_gap", "agreement_share"))
RENDER_CUES = ("dense_error", "render_valid_share", "refine_cost_change")
# The ranker the `inloc++` / `d-inloc++` variants select with (`ranker="shipped"`): linear, trained on
# `small` seeds 0-2 without the retrieval similarity (its json says how), evaluated on `medium`
# (docs/results/learned-scorer.md).
SHIPPED_RANKER = Path(__file__).resolve().parents[1] / "weights" / "ranker_linear"
RANKER_VERSION = 1
MODELS = ("linear", "mlp")


class RankerError(ValueError):
    """A ranker checkpoint or its training data cannot be used (the message names the file)."""


def without_cues(cues: list[dict], drop: tuple[str, ...] | list[str] = ()) -> list[dict]:
    """`cues` with every cue named in `drop` set to None (unknown); ValueError naming an unknown cue."""
    unknown = sorted(set(drop) - set(CUE_NAMES))
    if unknown:
        raise ValueError(f"unknown cue(s) {', '.join(unknown)}; choose among {', '.join(CUE_NAMES)}")
    return [{**q, **{n: None for n in drop}} for q in cues] if drop else list(cues)


def ranker_features(cues: list[dict]) -> np.ndarray:
    """(C, len(RANKER_FEATURES)) float32 features of one query's candidates' cue dicts."""
    C = len(cues)
    base = np.array([[0.0 if q.get(n) is None else float(q[n]) for n in CUE_NAMES] for q in cues],
                    np.float64).reshape(C, len(CUE_NAMES))
    has = np.array([[q.get(n) is not None for n in OPTIONAL] for q in cues], np.float64).reshape(C, len(OPTIONAL))
    col = {n: i for i, n in enumerate(CUE_NAMES)}
    base[:, col["inliers"]] = np.log1p(base[:, col["inliers"]])
    dense = np.array([np.nan if q.get("dense_error") is None else q["dense_error"] for q in cues], np.float64)
    gap = dense - np.nanmin(dense) if np.isfinite(dense).any() else np.zeros(C)
    gap = np.nan_to_num(gap, nan=1.0)
    inl = base[:, col["inliers"]]
    share = base[:, col["agreement"]] / max(C - 1, 1)
    rel = np.stack([gap, inl - inl.max() if C else inl, share], 1)
    return np.concatenate([base, has, rel], 1).astype(np.float32)


def init_ranker(key: jax.Array, model: str = "linear", hidden: int = 16, features: int = len(RANKER_FEATURES)
                ) -> dict:
    """Parameters of a `model` ranker ("linear" | "mlp" with `hidden` units) over `features` inputs."""
    if model not in MODELS:
        raise ValueError(f"ranker model {model!r}: choose one of {', '.join(MODELS)}")
    k1, k2 = jax.random.split(key)
    if model == "linear":
        return {"w": jnp.zeros(features), "b": jnp.zeros(())}
    return {"W1": jax.random.normal(k1, (features, hidden)) / math.sqrt(features), "b1": jnp.zeros(hidden),
            "w2": jax.random.normal(k2, (hidden,)) / math.sqrt(hidden), "b2": jnp.zeros(())}


def ranker_scores(params: dict, x: jnp.ndarray) -> jnp.ndarray:
    """(..., C) scores of standardized features x (..., C, F): higher = the better pose."""
    if "w" in params:
        return x @ params["w"] + params["b"]
    return jax.nn.relu(x @ params["W1"] + params["b1"]) @ params["w2"] + params["b2"]


def listwise_loss(scores: jnp.ndarray, target_err: jnp.ndarray, valid: jnp.ndarray, temperature: float = 0.5
                  ) -> jnp.ndarray:
    """One query: -sum_i p_i log softmax(scores)_i over valid candidates, p = softmax(-err / temperature)
    (err: the true error in units of the threshold, e.g. max(pos / 0.25 m, rot / 10 deg)); 0 with
    fewer than two valid candidates."""
    neg = jnp.where(valid, scores, -jnp.inf)
    logp = jax.nn.log_softmax(neg)
    p = jax.nn.softmax(jnp.where(valid, -target_err / temperature, -jnp.inf))
    loss = -jnp.sum(jnp.where(valid, p * logp, 0.0))
    return jnp.where(valid.sum() >= 2, loss, 0.0)


def picked_best(params: dict, x: np.ndarray, err: np.ndarray, valid: np.ndarray) -> float:
    """Share of queries (Q, C, F) whose top-scored valid candidate has the lowest true error."""
    s = np.where(valid, np.asarray(ranker_scores(params, jnp.asarray(x))), -np.inf)
    e = np.where(valid, err, np.inf)
    has = valid.sum(1) >= 1
    return float(np.mean(e[np.arange(len(e)), s.argmax(1)][has] <= e.min(1)[has] + 1e-9)) if has.any() else 0.0


def train_ranker(x: np.ndarray, err: np.ndarray, valid: np.ndarray, *, model: str = "linear", hidden: int = 16,
                 epochs: int = 400, lr: float = 0.02, temperature: float = 0.5, held_out: float = 0.25,
                 patience: int = 50, seed: int = 0) -> tuple[dict, dict]:
    """Trains on queries x (Q, C, F) raw features, err (Q, C) true errors in threshold units, valid
    (Q, C) bool; the queries whose index hashes into the last `held_out` share are held out and
    stop the training when their loss has not improved for `patience` epochs. Returns (params with
    the standardization "mean", "std", report)."""
    x, err, valid = np.asarray(x, np.float32), np.asarray(err, np.float32), np.asarray(valid, bool)
    if x.ndim != 3 or x.shape[:2] != err.shape or err.shape != valid.shape or len(x) < 4:
        raise RankerError(f"training data: x {x.shape}, err {err.shape}, valid {valid.shape}: need (Q >= 4, C, F)")
    rng = np.random.default_rng(seed)
    test = np.zeros(len(x), bool)
    test[rng.permutation(len(x))[:max(1, int(round(held_out * len(x))))]] = True
    flat = x[valid & ~test[:, None]]
    mean, std = flat.mean(0), flat.std(0) + 1e-6
    z = (x - mean) / std
    params = init_ranker(jax.random.PRNGKey(seed), model, hidden, x.shape[2])

    def loss(p, zq, eq, vq):
        return jnp.mean(jax.vmap(lambda s, e, v: listwise_loss(s, e, v, temperature))(ranker_scores(p, zq), eq, vq))

    @jax.jit
    def step(p, state, zq, eq, vq):
        val, g = jax.value_and_grad(loss)(p, zq, eq, vq)
        upd, state = adam_update(g, state, lr)
        return jax.tree_util.tree_map(jnp.add, p, upd), state, val

    state = adam_init(params)
    tr = [jnp.asarray(a[~test]) for a in (z, err, valid)]
    te = [jnp.asarray(a[test]) for a in (z, err, valid)]
    best, best_loss, since, history = params, float("inf"), 0, []
    for _ in range(epochs):
        params, state, train_loss = step(params, state, *tr)
        held = float(loss(params, *te))
        history.append((float(train_loss), held))
        if held < best_loss - 1e-6:
            best, best_loss, since = params, held, 0
        else:
            since += 1
            if since >= patience:
                break
    report = {"model": model, "epochs": len(history), "held_out_queries": int(test.sum()),
              "train_queries": int((~test).sum()), "held_out_loss": best_loss,
              "held_out_picked_best": picked_best(best, z[test], err[test], valid[test]),
              "train_picked_best": picked_best(best, z[~test], err[~test], valid[~test])}
    return {**{k: np.asarray(v) for k, v in best.items()}, "mean": mean, "std": std}, report


def save_ranker(path: str | Path, params: dict, provenance: dict) -> Path:
    """Writes `path`.npz (arrays) and `path`.json (features, version, sha1, provenance) atomically."""
    path = Path(path).with_suffix("")
    arrays = {k: np.asarray(v, np.float32) for k, v in sorted(params.items())}
    meta = {"version": RANKER_VERSION, "features": list(RANKER_FEATURES),
            "sha1": hashlib.sha1(b"".join(v.tobytes() for v in arrays.values())).hexdigest(), "provenance": provenance}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_npz, tmp_json = path.with_name(path.name + ".tmp.npz"), path.with_name(path.name + ".tmp.json")
    np.savez(tmp_npz, **arrays)
    tmp_json.write_text(json.dumps(meta, indent=1))
    tmp_npz.replace(path.with_suffix(".npz"))
    tmp_json.replace(path.with_suffix(".json"))
    return path.with_suffix(".npz")


def load_ranker(path: str | Path) -> tuple[dict, dict]:
    """(params, provenance) of a ranker checkpoint; RankerError naming the file when it does not fit."""
    path = Path(path).with_suffix("")
    npz, js = path.with_suffix(".npz"), path.with_suffix(".json")
    for f in (npz, js):
        if not f.is_file():
            raise RankerError(f"ranker checkpoint {f} does not exist")
    try:
        meta = json.loads(js.read_text(errors="replace"))
        with np.load(npz, allow_pickle=False) as zf:
            arrays = {k: zf[k] for k in zf.files}
    except Exception as e:          # noqa: BLE001 - any unreadable file is the same error for the user
        raise RankerError(f"{path}: not a ranker checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(meta, dict) or meta.get("version") != RANKER_VERSION or meta.get("features") != list(
            RANKER_FEATURES):
        raise RankerError(f"{js}: made for other features or another version; train it again with "
                          f"`dinloc train-ranker`")
    if hashlib.sha1(b"".join(arrays[k].tobytes() for k in sorted(arrays))).hexdigest() != meta.get("sha1"):
        raise RankerError(f"{npz}: its arrays are not the ones {js.name} describes")
    if not all(np.isfinite(v).all() for v in arrays.values()):
        raise RankerError(f"{npz}: holds NaN or inf values")
    return arrays, meta.get("provenance", {})


def ranker_checksum(path: str | Path) -> str:
    """The sha1 of a ranker checkpoint's arrays ("shipped": SHIPPED_RANKER), as `load_ranker` checks
    it: what a results file records so that a resumed run notices a changed checkpoint."""
    load_ranker(SHIPPED_RANKER if str(path) == "shipped" else path)          # a RankerError if unusable
    js = (SHIPPED_RANKER if str(path) == "shipped" else Path(path).with_suffix("")).with_suffix(".json")
    return str(json.loads(js.read_text())["sha1"])


def dropped_cues(provenance: dict) -> tuple[str, ...]:
    """The cues a checkpoint was trained without (its provenance's "dropped_cues"; () for none)."""
    return tuple(provenance.get("dropped_cues", ()))


def rank_candidates(params: dict, cues: list[dict], drop: tuple[str, ...] = ()) -> np.ndarray:
    """(C,) candidate indices of one query, best first, by a loaded ranker trained without the
    cues `drop` (`dropped_cues` of its provenance)."""
    x = (ranker_features(without_cues(cues, drop)) - params["mean"]) / params["std"]
    model = {k: jnp.asarray(v) for k, v in params.items() if k not in ("mean", "std")}
    return np.argsort(-np.asarray(ranker_scores(model, jnp.asarray(x))), kind="stable")


@dataclass(frozen=True)
class TrainedRanker:
    """A checkpoint's `params` and the cues it was trained without (`drop`), which `rank` hides
    from it as in training."""
    params: dict
    drop: tuple[str, ...] = ()

    @classmethod
    def load(cls, path: str | Path) -> TrainedRanker:
        """The checkpoint at `path` ("shipped": SHIPPED_RANKER) (`load_ranker`; RankerError naming
        the file)."""
        params, provenance = load_ranker(SHIPPED_RANKER if str(path) == "shipped" else path)
        return cls(params, dropped_cues(provenance))

    def rank(self, cues: list[dict]) -> np.ndarray:
        """(C,) indices of one query's candidates (their cue dicts), best first."""
        return rank_candidates(self.params, cues, self.drop)
