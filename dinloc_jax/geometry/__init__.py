"""Pure geometry kernels (JAX / NumPy): the camera model, the one `Pose` type and pose files, the
epipolar criterion (paper Eq. 2-3), Lambda Twist P3P, batched LO-RANSAC PnP and the TSDF fusion.

Every public name of the submodules is available here (imported on first use)."""

from dinloc_jax._lazy import attach

_SUBMODULES = (
    "camera",
    "pose",
    "epipolar",
    "p3p",
    "ransac",
    "tsdf",
)
_EXPORTS = {
    "project": "dinloc_jax.geometry.camera",
    "backproject": "dinloc_jax.geometry.camera",
    "camera_center": "dinloc_jax.geometry.camera",
    "rotation_angle": "dinloc_jax.geometry.camera",
    "pose_error": "dinloc_jax.geometry.camera",
    "skew": "dinloc_jax.geometry.camera",
    "so3_exp": "dinloc_jax.geometry.camera",
    "scale_intrinsics": "dinloc_jax.geometry.camera",
    "PoseFileError": "dinloc_jax.geometry.pose",
    "Pose": "dinloc_jax.geometry.pose",
    "format_pose_line": "dinloc_jax.geometry.pose",
    "parse_pose_line": "dinloc_jax.geometry.pose",
    "read_pose_file": "dinloc_jax.geometry.pose",
    "write_pose_file": "dinloc_jax.geometry.pose",
    "fundamental_from_poses": "dinloc_jax.geometry.epipolar",
    "sampson_error": "dinloc_jax.geometry.epipolar",
    "verify_matches": "dinloc_jax.geometry.epipolar",
    "REFINE": "dinloc_jax.geometry.p3p",
    "eigh_sym3": "dinloc_jax.geometry.p3p",
    "PnPResult": "dinloc_jax.geometry.ransac",
    "ransac_pnp": "dinloc_jax.geometry.ransac",
    "PnPHypotheses": "dinloc_jax.geometry.ransac",
    "pnp_hypotheses": "dinloc_jax.geometry.ransac",
    "ransac_from_hypotheses": "dinloc_jax.geometry.ransac",
    "Volume": "dinloc_jax.geometry.tsdf",
    "empty_volume": "dinloc_jax.geometry.tsdf",
    "integrate": "dinloc_jax.geometry.tsdf",
    "extract_mesh": "dinloc_jax.geometry.tsdf",
}
__all__ = [
    "PnPHypotheses",
    "PnPResult",
    "Pose",
    "PoseFileError",
    "REFINE",
    "Volume",
    "backproject",
    "camera_center",
    "eigh_sym3",
    "empty_volume",
    "extract_mesh",
    "format_pose_line",
    "fundamental_from_poses",
    "integrate",
    "parse_pose_line",
    "pnp_hypotheses",
    "pose_error",
    "project",
    "ransac_from_hypotheses",
    "ransac_pnp",
    "read_pose_file",
    "rotation_angle",
    "sampson_error",
    "scale_intrinsics",
    "skew",
    "so3_exp",
    "verify_matches",
    "write_pose_file",
]

__getattr__, __dir__ = attach(__name__, _EXPORTS, _SUBMODULES)
