"""The learned pose scorer of InLoc++ / D-InLoc++ (paper section 4): a siamese EfficientNet-Lite0
(`dinloc_jax.features.efficientnet`, shared weights) that predicts the pose error of a rendered candidate
from the query photo and the render, as a pure function of a parameter pytree.

    cfg = ScorerConfig(head="spatial")
    params = init_params(jax.random.PRNGKey(0), cfg)          # encoder from the ImageNet weights
    e = score(cfg, params, query, synth, query_keep)          # query, synth (H, W, 3) 0-255; keep (H, W) bool

`score` is jit-able, vmap-able over candidates and differentiable in the render and the
parameters. Dynamic query pixels (keep False) are painted white before encoding, as the paper
does. Two heads:
- `global` (the authors' released design, the baseline): each image's feature map averaged to a
  1280-vector, the two concatenated, a linear layer 2560 -> 1, abs();
- `spatial`: the two 1/32 feature maps compared cell by cell (cosine similarity and a learned 1x1
  projection of their product to 16 channels), ReLU, averaged over the cells, a linear layer,
  abs(): it sees where the images disagree, not only what they contain.
The target (the authors' code): min(1, (theta_deg + 10 t_m) / 50), `target_error`.

Checkpoints (`save_checkpoint` / `load_checkpoint`) are an .npz of the arrays plus a .json of the
config, the shapes and the training provenance: nothing in them can run code when loaded, and a
file whose config or shapes do not match is refused with an error naming it.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from dinloc_jax.features.efficientnet import Lite0Spec, encode, load_lite0, normalise

CHECKPOINT_VERSION = 1
HEADS = ("global", "spatial")


@dataclass(frozen=True)
class ScorerConfig:
    head: str = "spatial"
    width: int = 448                # input size of both images (the authors: 1/3 of 1344 x 756)
    height: int = 252
    frozen_blocks: int = 16         # blocks 0..k-1 (and the stem) keep their ImageNet weights (16 = all;
                                    # the 1x1 head conv and the scorer head are trained)
    spatial_channels: int = 16

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"head {self.head!r}: choose one of {', '.join(HEADS)}")


class CheckpointError(ValueError):
    """A checkpoint file is missing, malformed or does not fit the config (names the file)."""


def target_error(rot_deg, pos_m):
    """The training target: min(1, (theta_deg + 10 t_m) / 50)."""
    return jnp.minimum(1.0, (rot_deg + 10.0 * pos_m) / 50.0)


_SPEC: Lite0Spec | None = None


def encoder_spec() -> Lite0Spec:
    global _SPEC
    if _SPEC is None:
        _SPEC = load_lite0()[0]
    return _SPEC


def init_params(key: jax.Array, cfg: ScorerConfig) -> dict:
    """The encoder's ImageNet weights and a freshly initialised head."""
    _, enc = load_lite0()
    k1, k2 = jax.random.split(key)
    if cfg.head == "global":
        head = {"w": jax.random.normal(k1, (2560,)) * 0.01, "b": jnp.zeros(())}
    else:
        head = {"proj": jax.random.normal(k1, (1280, cfg.spatial_channels)) * (1.0 / np.sqrt(1280.0)),
                "w": jax.random.normal(k2, (cfg.spatial_channels + 1,)) * 0.1, "b": jnp.zeros(())}
    return {"encoder": enc, "head": head}


def prepare(image: Float[Array, "H W 3"], keep: Bool[Array, "H W"] | None, cfg: ScorerConfig
            ) -> Float[Array, "h w 3"]:
    """0-255 image -> the scorer's input size, left-out pixels painted white, normalised."""
    image = jnp.asarray(image)
    image = image.astype(image.dtype if jnp.issubdtype(image.dtype, jnp.floating) else jnp.float32)
    if keep is not None:
        image = jnp.where(keep[..., None], image, 255.0)
    image = jax.image.resize(image, (cfg.height, cfg.width, 3), "linear", antialias=True)
    return normalise(image)


def score(cfg: ScorerConfig, params: dict, query: Float[Array, "H W 3"], synth: Float[Array, "H W 3"],
          query_keep: Bool[Array, "H W"] | None = None) -> Float[Array, ""]:
    """Predicted pose error of the candidate rendered as `synth` (>= 0, ~ target_error)."""
    spec = encoder_spec()
    x = jnp.stack([prepare(query, query_keep, cfg), prepare(synth, None, cfg)])
    f = encode(spec, params["encoder"], x)                                 # (2, h, w, 1280)
    return apply_head(cfg, params["head"], f)


def score_many(cfg: ScorerConfig, params: dict, query: Float[Array, "H W 3"], synths: Float[Array, "C H W 3"],
               query_keep: Bool[Array, "H W"] | None = None) -> Float[Array, "C"]:
    """Predicted pose errors (C,) of C rendered candidates: the query encoded once (0-255 inputs)."""
    spec = encoder_spec()
    fq = encode(spec, params["encoder"], prepare(query, query_keep, cfg)[None])[0]
    fs = encode(spec, params["encoder"], jax.vmap(lambda s: prepare(s, None, cfg))(synths))
    return jax.vmap(lambda f: apply_head(cfg, params["head"], jnp.stack([fq, f])))(fs)


def apply_head(cfg: ScorerConfig, h: dict, f: Float[Array, "2 h w C"]) -> Float[Array, ""]:
    """The head on the encoded query and render f (2, h, w, 1280)."""
    if cfg.head == "global":
        v = jnp.concatenate([f[0].mean((0, 1)), f[1].mean((0, 1))])
        return jnp.abs(v @ h["w"] + h["b"])
    fq, fs = f[0], f[1]
    # cosine per cell; the norms as sqrt(sum + eps): ReLU6 cells can be all zero, where a norm's gradient is NaN
    cos = jnp.sum(fq * fs, -1) / jnp.sqrt((jnp.sum(fq * fq, -1) + 1e-6) * (jnp.sum(fs * fs, -1) + 1e-6))
    prod = jax.nn.relu((fq * fs) @ h["proj"])                              # (h, w, C)
    cells = jnp.concatenate([cos[..., None], prod], -1).mean((0, 1))
    return jnp.abs(cells @ h["w"] + h["b"])


# --------------------------------------------------------------------------------- checkpoints
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "weights" / "scorer_lite0.npz"   # dinloc_jax/weights/


def load_default_or(path: str | Path | None) -> tuple[ScorerConfig, dict, dict]:
    """`load_checkpoint(path)`, or of the checkpoint shipped with the package when path is None."""
    if path is None and not DEFAULT_CHECKPOINT.is_file():
        raise CheckpointError(f"no scorer checkpoint shipped at {DEFAULT_CHECKPOINT}; train one with "
                              "`dinloc train-scorer DATASET --map MAP --out scorer` and pass --scorer-checkpoint "
                              "scorer.npz")
    return load_checkpoint(DEFAULT_CHECKPOINT if path is None else path)


def _flatten(tree) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path): np.asarray(v) for path, v in leaves}


def save_checkpoint(path: str | Path, cfg: ScorerConfig, params: dict, provenance: dict | None = None) -> Path:
    """Writes `path`.npz (arrays) and `path`.json (config, shapes, provenance: training seeds,
    data hash, metrics); returns the .npz path."""
    path = Path(path).with_suffix("")
    arrays = _flatten(params)
    meta = {"version": CHECKPOINT_VERSION, "config": asdict(cfg),
            "shapes": {k: list(v.shape) for k, v in arrays.items()},
            "sha1": hashlib.sha1(b"".join(v.tobytes() for v in arrays.values())).hexdigest(),
            "provenance": provenance or {}}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_npz, tmp_json = path.with_name(path.name + ".tmp.npz"), path.with_name(path.name + ".tmp.json")
    np.savez(tmp_npz, **arrays)
    tmp_json.write_text(json.dumps(meta, indent=1))
    tmp_npz.replace(path.with_suffix(".npz"))        # a kill between the two renames: the sha1 tells
    tmp_json.replace(path.with_suffix(".json"))
    return path.with_suffix(".npz")


def load_checkpoint(path: str | Path, cfg: ScorerConfig | None = None) -> tuple[ScorerConfig, dict, dict]:
    """(config, params, provenance) of a checkpoint; with `cfg`, refuses one made for another config."""
    path = Path(path).with_suffix("")
    npz, js = path.with_suffix(".npz"), path.with_suffix(".json")
    for f in (npz, js):
        if not f.is_file():
            raise CheckpointError(f"scorer checkpoint {f} does not exist")
    try:
        meta = json.loads(js.read_text(errors="replace"))
        saved = ScorerConfig(**meta["config"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{js}: not a scorer checkpoint description ({e})") from None
    if meta.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{js}: checkpoint version {meta.get('version')}, this library reads "
                              f"{CHECKPOINT_VERSION}")
    if cfg is not None and saved != cfg:
        raise CheckpointError(f"{js}: made for {saved}, asked for {cfg}")
    template = init_params(jax.random.PRNGKey(0), saved)
    expected = _flatten(template)
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise CheckpointError(f"{npz}: cannot be read ({type(e).__name__}: {e}); restore it or train a new one "
                              f"with `dinloc train-scorer`") from None
    if set(arrays) != set(expected):
        raise CheckpointError(f"{npz}: arrays {sorted(set(arrays) ^ set(expected))[:3]} do not fit the scorer")
    for k, v in expected.items():
        if arrays[k].shape != v.shape:
            raise CheckpointError(f"{npz}: {k} has shape {arrays[k].shape}, the scorer needs {v.shape}")
        if arrays[k].dtype != v.dtype:
            raise CheckpointError(f"{npz}: {k} is {arrays[k].dtype}, the scorer needs {v.dtype}")
        if not np.isfinite(arrays[k]).all():
            raise CheckpointError(f"{npz}: {k} holds NaN or inf values; restore it or train a new one")
    if "sha1" in meta and hashlib.sha1(b"".join(arrays[k].tobytes() for k in expected)).hexdigest() != meta["sha1"]:
        raise CheckpointError(f"{npz}: its arrays are not the ones {js.name} describes (a write was interrupted?); "
                              f"train it again with `dinloc train-scorer`")
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    params = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(arrays[jax.tree_util.keystr(p)]) for p, _ in leaves])
    return saved, params, meta.get("provenance", {})
