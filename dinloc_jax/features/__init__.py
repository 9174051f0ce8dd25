"""Image features (the torch side of the shell): local features and their matching (XFeat, ALIKED,
LightGlue, SIFT), the on-disk feature cache, the EfficientNet-Lite0 encoder in JAX and the global
descriptor of retrieval and the colour layout beside it.

Every public name of the submodules is available here (imported on first use)."""

from dinloc_jax._lazy import attach

_SUBMODULES = (
    "local",
    "efficientnet",
    "retrieval",
    "colour_layout",
)
_EXPORTS = {
    "BACKENDS": "dinloc_jax.features.local",
    "FeatureError": "dinloc_jax.features.local",
    "Features": "dinloc_jax.features.local",
    "Extractor": "dinloc_jax.features.local",
    "match_many": "dinloc_jax.features.local",
    "batched_mutual_nearest_neighbours": "dinloc_jax.features.local",
    "mutual_nearest_neighbours": "dinloc_jax.features.local",
    "FeatureCache": "dinloc_jax.features.local",
    "extract_split": "dinloc_jax.features.local",
    "ConvSpec": "dinloc_jax.features.efficientnet",
    "BlockSpec": "dinloc_jax.features.efficientnet",
    "Lite0Spec": "dinloc_jax.features.efficientnet",
    "from_torch": "dinloc_jax.features.efficientnet",
    "load_lite0": "dinloc_jax.features.efficientnet",
    "encode": "dinloc_jax.features.efficientnet",
    "normalise": "dinloc_jax.features.efficientnet",
    "GlobalDescriptor": "dinloc_jax.features.retrieval",
    "describe_split": "dinloc_jax.features.retrieval",
    "cosine_similarity": "dinloc_jax.features.retrieval",
    "top_k": "dinloc_jax.features.retrieval",
    "recall_at_k": "dinloc_jax.features.retrieval",
    "ColourConfig": "dinloc_jax.features.colour_layout",
    "ColourError": "dinloc_jax.features.colour_layout",
    "colour_histogram": "dinloc_jax.features.colour_layout",
    "colour_histograms": "dinloc_jax.features.colour_layout",
}
__all__ = [
    "BACKENDS",
    "BlockSpec",
    "ColourConfig",
    "ColourError",
    "ConvSpec",
    "Extractor",
    "FeatureCache",
    "FeatureError",
    "Features",
    "GlobalDescriptor",
    "Lite0Spec",
    "batched_mutual_nearest_neighbours",
    "colour_histogram",
    "colour_histograms",
    "cosine_similarity",
    "describe_split",
    "encode",
    "extract_split",
    "from_torch",
    "load_lite0",
    "match_many",
    "mutual_nearest_neighbours",
    "normalise",
    "recall_at_k",
    "top_k",
]

__getattr__, __dir__ = attach(__name__, _EXPORTS, _SUBMODULES)
