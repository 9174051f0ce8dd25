"""Candidate scoring (the verification step of Algorithm 1): the `Scorer` contract and its registry,
dense RootSIFT, the learned CNN scorer and its training.

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use)."""

from importlib import import_module

_SUBMODULES = (
    "dsift",
    "scorer",
    "learned",
    "pairs",
    "gate",
    "training",
)
_EXPORTS = {
    "NUM_ORIENTATIONS": "dinloc_jax.scoring.dsift",
    "NUM_BINS": "dinloc_jax.scoring.dsift",
    "CLIP": "dinloc_jax.scoring.dsift",
    "EPS": "dinloc_jax.scoring.dsift",
    "grid_centres": "dinloc_jax.scoring.dsift",
    "orientation_maps": "dinloc_jax.scoring.dsift",
    "dense_rootsift": "dinloc_jax.scoring.dsift",
    "query_descriptors": "dinloc_jax.scoring.dsift",
    "error_against": "dinloc_jax.scoring.dsift",
    "verification_error": "dinloc_jax.scoring.dsift",
    "batched_verification_error": "dinloc_jax.scoring.dsift",
    "Scorer": "dinloc_jax.scoring.scorer",
    "dsift_scorer": "dinloc_jax.scoring.scorer",
    "gated_errors": "dinloc_jax.scoring.scorer",
    "DSIFT_RESOLUTION": "dinloc_jax.scoring.scorer",
    "register_scorer": "dinloc_jax.scoring.scorer",
    "scorer_names": "dinloc_jax.scoring.scorer",
    "make_scorer": "dinloc_jax.scoring.scorer",
    "CHECKPOINT_VERSION": "dinloc_jax.scoring.learned",
    "HEADS": "dinloc_jax.scoring.learned",
    "ScorerConfig": "dinloc_jax.scoring.learned",
    "CheckpointError": "dinloc_jax.scoring.learned",
    "target_error": "dinloc_jax.scoring.learned",
    "encoder_spec": "dinloc_jax.scoring.learned",
    "init_params": "dinloc_jax.scoring.learned",
    "prepare": "dinloc_jax.scoring.learned",
    "score": "dinloc_jax.scoring.learned",
    "score_many": "dinloc_jax.scoring.learned",
    "apply_head": "dinloc_jax.scoring.learned",
    "DEFAULT_CHECKPOINT": "dinloc_jax.scoring.learned",
    "load_default_or": "dinloc_jax.scoring.learned",
    "save_checkpoint": "dinloc_jax.scoring.learned",
    "load_checkpoint": "dinloc_jax.scoring.learned",
    "SCHEDULE": "dinloc_jax.scoring.pairs",
    "PLACE_CELL_M": "dinloc_jax.scoring.pairs",
    "perturbations": "dinloc_jax.scoring.pairs",
    "place_of": "dinloc_jax.scoring.pairs",
    "pose_errors": "dinloc_jax.scoring.pairs",
    "make_pairs": "dinloc_jax.scoring.pairs",
    "concatenate_pairs": "dinloc_jax.scoring.pairs",
    "split_by_place": "dinloc_jax.scoring.pairs",
    "GATE_CORRECT": "dinloc_jax.scoring.gate",
    "GATE_RECALL": "dinloc_jax.scoring.gate",
    "calibrate_gate": "dinloc_jax.scoring.gate",
    "gated_selection_hits": "dinloc_jax.scoring.gate",
    "gated_selection_accuracy": "dinloc_jax.scoring.gate",
    "calibrate_gate_by_selection": "dinloc_jax.scoring.gate",
    "RANK_MARGIN": "dinloc_jax.scoring.training",
    "RANK_TEMPERATURE": "dinloc_jax.scoring.training",
    "pairwise_ranking_loss": "dinloc_jax.scoring.training",
    "predict_from_prefix": "dinloc_jax.scoring.training",
    "train": "dinloc_jax.scoring.training",
    "sources_from_arguments": "dinloc_jax.scoring.training",
    "train_scorer": "dinloc_jax.scoring.training",
}
__all__ = [
    "CHECKPOINT_VERSION",
    "CLIP",
    "CheckpointError",
    "DEFAULT_CHECKPOINT",
    "DSIFT_RESOLUTION",
    "EPS",
    "GATE_CORRECT",
    "GATE_RECALL",
    "HEADS",
    "NUM_BINS",
    "NUM_ORIENTATIONS",
    "PLACE_CELL_M",
    "RANK_MARGIN",
    "RANK_TEMPERATURE",
    "SCHEDULE",
    "Scorer",
    "ScorerConfig",
    "apply_head",
    "batched_verification_error",
    "calibrate_gate",
    "calibrate_gate_by_selection",
    "concatenate_pairs",
    "dense_rootsift",
    "dsift_scorer",
    "encoder_spec",
    "error_against",
    "gated_errors",
    "gated_selection_accuracy",
    "gated_selection_hits",
    "grid_centres",
    "init_params",
    "load_checkpoint",
    "load_default_or",
    "make_pairs",
    "make_scorer",
    "orientation_maps",
    "pairwise_ranking_loss",
    "perturbations",
    "place_of",
    "pose_errors",
    "predict_from_prefix",
    "prepare",
    "query_descriptors",
    "register_scorer",
    "save_checkpoint",
    "score",
    "score_many",
    "scorer_names",
    "sources_from_arguments",
    "split_by_place",
    "target_error",
    "train",
    "train_scorer",
    "verification_error",
]


def __getattr__(name: str):
    # Submodules are imported on first use: importing the package stays light and no package
    # import can close a cycle between the layers.
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
