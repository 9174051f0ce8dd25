"""The dataset format (reader, writer) and converters of real recordings (TUM RGB-D, 7-Scenes).

Every public name of the submodules is available here (imported on first use)."""

from dinloc_jax._lazy import attach

_SUBMODULES = (
    "dataset",
    "convert",
    "depth_registration",
)
_EXPORTS = {
    "SPLITS": "dinloc_jax.data.dataset",
    "CATEGORY_NAMES": "dinloc_jax.data.dataset",
    "DatasetError": "dinloc_jax.data.dataset",
    "Intrinsics": "dinloc_jax.data.dataset",
    "Split": "dinloc_jax.data.dataset",
    "Dataset": "dinloc_jax.data.dataset",
    "read_poses": "dinloc_jax.data.dataset",
    "load": "dinloc_jax.data.dataset",
    "TUM_CAMERAS": "dinloc_jax.data.convert",
    "TUM_DEPTH_FACTOR": "dinloc_jax.data.convert",
    "SEVENSCENES_K": "dinloc_jax.data.convert",
    "TUM_DEFAULT_BLOCK_S": "dinloc_jax.data.convert",
    "SEVENSCENES_DEFAULT_BLOCK": "dinloc_jax.data.convert",
    "ConvertError": "dinloc_jax.data.convert",
    "Camera": "dinloc_jax.data.convert",
    "tum_camera": "dinloc_jax.data.convert",
    "Frame": "dinloc_jax.data.convert",
    "tum_frames": "dinloc_jax.data.convert",
    "register_depth_in_time": "dinloc_jax.data.depth_registration",
    "pose_interpolator": "dinloc_jax.data.depth_registration",
    "sevenscenes_frames": "dinloc_jax.data.convert",
    "sevenscenes_camera": "dinloc_jax.data.convert",
    "assign_splits": "dinloc_jax.data.convert",
    "undistort_maps": "dinloc_jax.data.convert",
    "convert_tum": "dinloc_jax.data.convert",
    "convert_7scenes": "dinloc_jax.data.convert",
}
__all__ = [
    "CATEGORY_NAMES",
    "Camera",
    "ConvertError",
    "Dataset",
    "DatasetError",
    "Frame",
    "Intrinsics",
    "SEVENSCENES_DEFAULT_BLOCK",
    "SEVENSCENES_K",
    "SPLITS",
    "Split",
    "TUM_CAMERAS",
    "TUM_DEFAULT_BLOCK_S",
    "TUM_DEPTH_FACTOR",
    "assign_splits",
    "convert_7scenes",
    "convert_tum",
    "load",
    "read_poses",
    "register_depth_in_time",
    "pose_interpolator",
    "sevenscenes_camera",
    "sevenscenes_frames",
    "tum_camera",
    "tum_frames",
    "undistort_maps",
]

__getattr__, __dir__ = attach(__name__, _EXPORTS, _SUBMODULES)
