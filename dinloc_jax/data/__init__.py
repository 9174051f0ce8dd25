"""The dataset format (reader, writer) and converters of real recordings (TUM RGB-D, 7-Scenes)."""

from dinloc_jax.data.dataset import (  # noqa: F401
    SPLITS,
    CATEGORY_NAMES,
    DatasetError,
    Intrinsics,
    Split,
    Dataset,
    read_poses,
    load,
)
from dinloc_jax.data.convert import (  # noqa: F401
    TUM_CAMERAS,
    TUM_DEPTH_FACTOR,
    SEVENSCENES_K,
    TUM_DEFAULT_BLOCK_S,
    SEVENSCENES_DEFAULT_BLOCK,
    ConvertError,
    Camera,
    tum_camera,
    Frame,
    tum_frames,
    register_depth_in_time,
    sevenscenes_frames,
    sevenscenes_camera,
    assign_splits,
    undistort_maps,
    convert_tum,
    convert_7scenes,
)
