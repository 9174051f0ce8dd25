"""Pure geometry kernels (JAX / NumPy): the camera model, the one `Pose` type and pose files, the
epipolar criterion (paper Eq. 2-3), Lambda Twist P3P, batched LO-RANSAC PnP and the TSDF fusion."""

from dinloc_jax.geometry.camera import (  # noqa: F401
    backproject,
    camera_center,
    pose_error,
    project,
    rotation_angle,
    skew,
    so3_exp,
)
from dinloc_jax.geometry.epipolar import (  # noqa: F401
    fundamental_from_poses,
    sampson_error,
    verify_matches,
)
from dinloc_jax.geometry.p3p import (  # noqa: F401
    REFINE,
    eigh_sym3,
    p3p,
)
from dinloc_jax.geometry.pose import (  # noqa: F401
    Pose,
    PoseFileError,
    format_pose_line,
    parse_pose_line,
    read_pose_file,
    scale_intrinsics,
    write_pose_file,
)
from dinloc_jax.geometry.ransac import (  # noqa: F401
    PnPHypotheses,
    PnPResult,
    pnp_hypotheses,
    ransac_from_hypotheses,
    ransac_pnp,
)
from dinloc_jax.geometry.tsdf import (  # noqa: F401
    Volume,
    empty_volume,
    extract_mesh,
    integrate,
)
