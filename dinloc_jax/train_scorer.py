"""Training the learned scorer (`dinloc_jax.learned`) on pairs rendered from a map.

Pairs (`make_pairs`): each training image (a split of a training-seed dataset, true pose known)
against renders of the map mesh at its true pose and at perturbed poses. The perturbation
schedule is the authors' (t_max m, theta_max deg, count): 4 x (0.3, 15), 1 x (0.3, 30),
3 x (0.5, 15), 1 x (0.5, 30), 2 x (1, 15), 1 x (1, 30), 2 x (2, 180), magnitudes uniform in
[0, max]; unlike their code, translation directions and rotation axes are uniform on the sphere.
The target is `learned.target_error`. Pairs are split by place (the sweep of the image, the
`s<sweep>_` name prefix), never by pair.

Training (`train`): the stem and the first `frozen_blocks` blocks keep their ImageNet weights and
their outputs are computed once per image and cached; the remaining blocks and the head are
fine-tuned with Adam on the MSE, the best held-out MAE kept. Reports held-out MSE, MAE and
Spearman rank correlation with the target, and the time of each phase.
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dinloc_jax.learned import ScorerConfig, apply_head, encoder_spec, init_params, prepare, target_error

SCHEDULE = ((0.3, 15.0, 4), (0.3, 30.0, 1), (0.5, 15.0, 3), (0.5, 30.0, 1), (1.0, 15.0, 2), (1.0, 30.0, 1),
            (2.0, 180.0, 2))


def perturbations(rng: np.random.Generator, schedule=SCHEDULE) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(rotation vector (3,) rad, translation (3,) m)], the identity first, then the schedule."""
    out = [(np.zeros(3), np.zeros(3))]
    for t_max, a_max, n in schedule:
        for _ in range(n):
            axis, direction = rng.normal(size=3), rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            direction /= np.linalg.norm(direction)
            out.append((np.radians(rng.uniform(0, a_max)) * axis, rng.uniform(0, t_max) * direction))
    return out


def place_of(name: str) -> str:
    m = re.match(r"^(s\d+)_", name)
    return m.group(1) if m else name


def make_pairs(dataset_root: str | Path, map_root: str | Path, cfg: ScorerConfig, *, split: str = "db",
               limit: int | None = None, seed: int = 0, progress: bool = True) -> dict:
    """{"query" (Q, h, w, 3) uint8, "synth" (Q, P, h, w, 3) uint8, "target" (Q, P), "pos" / "rot"
    (Q, P) the perturbations' errors (m, deg), "place" (Q,) str} at the scorer's input size."""
    import cv2
    from scipy.spatial.transform import Rotation
    from tqdm import tqdm

    from dinloc_jax.dataset import load
    from dinloc_jax.geometry import scale_intrinsics
    from dinloc_jax.mapping import load_map
    from dinloc_jax.rendering import ColoredMeshRenderer

    ds = load(dataset_root, splits=(split,), check_files=False)
    m = load_map(map_root)
    renderer = ColoredMeshRenderer(m.mesh_vertices, m.mesh_faces, m.mesh_colors)
    sp = ds[split]
    W, H = ds.intrinsics.width, ds.intrinsics.height
    K = scale_intrinsics(ds.intrinsics.K, (W, H), (cfg.width, cfg.height))
    rng = np.random.default_rng(seed)
    names = sp.names[:limit] if limit else sp.names
    queries, synths, pos, rot = [], [], [], []
    for name in tqdm(names, desc="scorer pairs", unit="image", disable=not progress):
        i = sp.index(name)
        R, t = sp.R[i], sp.t[i]
        C = -R.T @ t
        poses, p, r = [], [], []
        for rv, dt in perturbations(rng):
            R_p = Rotation.from_rotvec(rv).as_matrix() @ R
            C_p = C + dt
            poses.append((R_p, -R_p @ C_p))
            p.append(np.linalg.norm(dt))
            r.append(np.degrees(np.linalg.norm(rv)))
        rgb, _, _ = renderer.render_views(K, poses, cfg.width, cfg.height)
        queries.append(cv2.resize(ds.read_rgb(split, name), (cfg.width, cfg.height), interpolation=cv2.INTER_AREA))
        synths.append(rgb)
        pos.append(p)
        rot.append(r)
    pos, rot = np.array(pos), np.array(rot)
    return {"query": np.stack(queries), "synth": np.stack(synths), "pos": pos, "rot": rot,
            "target": np.asarray(target_error(rot, pos)), "place": np.array([place_of(n) for n in names])}


def split_by_place(places: np.ndarray, held_out: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (Q,) train / test masks: whole places held out (at least one each side when possible)."""
    uniq = np.unique(places)
    rng = np.random.default_rng(seed)
    n_test = min(max(1, int(round(held_out * len(uniq)))), max(len(uniq) - 1, 1))
    test_places = set(rng.permutation(uniq)[:n_test].tolist())
    test = np.array([p in test_places for p in places])
    return ~test, test


def _adam(grads, state, lr, b1=0.9, b2=0.999, eps=1e-8):
    m, v, step = state
    step = step + 1
    m = jax.tree_util.tree_map(lambda a, g: b1 * a + (1 - b1) * g, m, grads)
    v = jax.tree_util.tree_map(lambda a, g: b2 * a + (1 - b2) * g * g, v, grads)
    upd = jax.tree_util.tree_map(lambda a, b: -lr * (a / (1 - b1 ** step)) / (jnp.sqrt(b / (1 - b2 ** step)) + eps),
                                 m, v)
    return upd, (m, v, step)


def train(pairs: dict, cfg: ScorerConfig, *, epochs: int = 10, lr: float = 1e-4, batch: int = 16, seed: int = 0,
          progress: bool = True) -> tuple[dict, dict]:
    """Fine-tunes the scorer on `make_pairs` output; returns (params, report) with held-out
    "mse", "mae", "spearman", the split sizes and "seconds" per phase."""
    from scipy.stats import spearmanr
    from tqdm import tqdm

    from dinloc_jax.efficientnet import encode

    spec = encoder_spec()
    k = cfg.frozen_blocks
    params = init_params(jax.random.PRNGKey(seed), cfg)
    seconds = {}
    t0 = time.perf_counter()
    prefix = jax.jit(lambda enc, x: encode(spec, enc, x, upto=k - 1))
    prep = jax.jit(jax.vmap(lambda im: prepare(im, None, cfg)))
    Q, P = pairs["synth"].shape[:2]
    q_feat = np.concatenate([np.asarray(prefix(params["encoder"], prep(jnp.asarray(pairs["query"][i:i + 8],
                                                                                     jnp.float32))))
                             for i in range(0, Q, 8)])
    flat = pairs["synth"].reshape((Q * P,) + pairs["synth"].shape[2:])
    s_feat = np.concatenate([np.asarray(prefix(params["encoder"], prep(jnp.asarray(flat[i:i + 8], jnp.float32))))
                             for i in range(0, len(flat), 8)]).reshape((Q, P) + q_feat.shape[1:])
    seconds["frozen_features"] = time.perf_counter() - t0

    trainable = {"blocks": params["encoder"]["blocks"][k:], "head": params["encoder"]["head"],
                 "scorer_head": params["head"]}

    def predict(tp, fq, fs):
        enc = {**params["encoder"], "blocks": params["encoder"]["blocks"][:k] + list(tp["blocks"]),
               "head": tp["head"]}
        f = encode(spec, enc, jnp.stack([fq, fs]), start=k)
        return apply_head(cfg, tp["scorer_head"], f)

    batched = jax.vmap(predict, in_axes=(None, 0, 0))

    def loss(tp, fq, fs, y):
        return jnp.mean((batched(tp, fq, fs) - y) ** 2)

    @jax.jit
    def step(tp, state, fq, fs, y):
        val, g = jax.value_and_grad(loss)(tp, fq, fs, y)
        upd, state = _adam(g, state, lr)
        return jax.tree_util.tree_map(jnp.add, tp, upd), state, val

    train_q, test_q = split_by_place(pairs["place"], seed=seed)
    if not test_q.any() or not train_q.any():
        raise ValueError("need images from at least two places to hold some out")
    idx_train = np.array([(i, j) for i in np.nonzero(train_q)[0] for j in range(P)])
    idx_test = np.array([(i, j) for i in np.nonzero(test_q)[0] for j in range(P)])
    evaluate = jax.jit(batched)

    def held_out(tp):
        pred = np.concatenate([np.asarray(evaluate(tp, q_feat[idx_test[c:c + 32, 0]], s_feat[idx_test[c:c + 32, 0],
                                                                                           idx_test[c:c + 32, 1]]))
                               for c in range(0, len(idx_test), 32)])
        y = pairs["target"][idx_test[:, 0], idx_test[:, 1]]
        rho = spearmanr(pred, y).statistic if np.ptp(y) > 0 and np.ptp(pred) > 0 else float("nan")
        return {"mse": float(np.mean((pred - y) ** 2)), "mae": float(np.mean(np.abs(pred - y))),
                "spearman": float(rho)}

    state = (jax.tree_util.tree_map(jnp.zeros_like, trainable), jax.tree_util.tree_map(jnp.zeros_like, trainable),
             jnp.zeros((), jnp.int32))
    rng = np.random.default_rng(seed)
    best, best_tp, history = None, trainable, []
    t0 = time.perf_counter()
    for epoch in tqdm(range(epochs), desc="train scorer", unit="epoch", disable=not progress):
        order = rng.permutation(len(idx_train))
        for c in range(0, len(order), batch):
            b = idx_train[order[c:c + batch]]
            trainable, state, _ = step(trainable, state, q_feat[b[:, 0]], s_feat[b[:, 0], b[:, 1]],
                                       jnp.asarray(pairs["target"][b[:, 0], b[:, 1]], jnp.float32))
        metrics = held_out(trainable)
        history.append(metrics)
        if best is None or metrics["mae"] < best["mae"]:
            best, best_tp = metrics, trainable
    seconds["training"] = time.perf_counter() - t0
    params = {"encoder": {**params["encoder"], "blocks": params["encoder"]["blocks"][:k] + list(best_tp["blocks"]),
                          "head": best_tp["head"]}, "head": best_tp["scorer_head"]}
    report = {**best, "history": history, "train_pairs": int(len(idx_train)), "test_pairs": int(len(idx_test)),
              "test_places": sorted(set(pairs["place"][test_q].tolist())), "seconds": seconds,
              "config": asdict(cfg), "epochs": epochs, "lr": lr, "batch": batch, "seed": seed}
    return params, report


def train_scorer(dataset_root: str | Path, map_root: str | Path, out: str | Path, cfg: ScorerConfig = ScorerConfig(),
                 *, split: str = "db", limit: int | None = None, epochs: int = 10, lr: float = 1e-4, batch: int = 16,
                 seed: int = 0, progress: bool = True) -> dict:
    """Builds (or reuses, `out`.pairs.npz) the pairs, trains, writes the checkpoint `out`.npz +
    `out`.json (config, shapes, the training dataset, its seed and a hash of the pairs, the
    held-out metrics) and returns the report."""
    import hashlib
    import json

    from dinloc_jax.learned import save_checkpoint

    out = Path(out).with_suffix("")
    cache = out.with_name(out.name + ".pairs.npz")
    key = json.dumps({"dataset": str(Path(dataset_root).resolve()), "map": str(Path(map_root).resolve()),
                      "split": split, "limit": limit, "seed": seed, "width": cfg.width, "height": cfg.height})
    t0 = time.perf_counter()
    pairs = None
    if cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            if str(z["key"]) == key:
                pairs = {k: z[k] for k in z.files if k != "key"}
    if pairs is None:
        pairs = make_pairs(dataset_root, map_root, cfg, split=split, limit=limit, seed=seed, progress=progress)
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(cache.name + ".tmp.npz")
        np.savez(tmp, key=np.array(key), **pairs)
        tmp.replace(cache)
    pair_seconds = time.perf_counter() - t0
    params, report = train(pairs, cfg, epochs=epochs, lr=lr, batch=batch, seed=seed, progress=progress)
    report["seconds"] = {"pairs": pair_seconds, **report["seconds"]}
    summary = Path(dataset_root) / "summary.json"
    data_seed = json.loads(summary.read_text()).get("seed") if summary.exists() else None
    digest = hashlib.sha1(pairs["query"].tobytes() + pairs["synth"].tobytes()).hexdigest()
    save_checkpoint(out, cfg, params, {"dataset": str(Path(dataset_root).resolve()), "dataset_seed": data_seed,
                                       "split": split, "pairs_sha1": digest,
                                       **{k: v for k, v in report.items() if k != "config"}})
    return report
