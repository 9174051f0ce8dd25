"""Image features (the torch side of the shell): local features and their matching (XFeat, ALIKED,
LightGlue, SIFT), the on-disk feature cache, the EfficientNet-Lite0 encoder in JAX and the global
descriptor of retrieval."""

from dinloc_jax.features.efficientnet import (  # noqa: F401
    BlockSpec,
    ConvSpec,
    Lite0Spec,
    encode,
    from_torch,
    load_lite0,
    normalise,
)
from dinloc_jax.features.local import (  # noqa: F401
    BACKENDS,
    ROW_BLOCK,
    Extractor,
    FeatureCache,
    FeatureError,
    Features,
    batched_mutual_nearest_neighbours,
    extract_split,
    match_many,
    mutual_nearest_neighbours,
)
from dinloc_jax.features.retrieval import (  # noqa: F401
    GlobalDescriptor,
    cosine_similarity,
    describe_split,
    recall_at_k,
    top_k,
)
