"""Two-view geometry from known poses: the fundamental matrix (paper Eq. 2), Sampson errors and
the verification of tentative matches (paper Eq. 3). Pure, jit-able, vmap-able."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from dinloc_jax.geometry.camera import camera_center, skew


def fundamental_from_poses(K1: Float[Array, "3 3"], R1: Float[Array, "3 3"], t1: Float[Array, "3"],
                           K2: Float[Array, "3 3"], R2: Float[Array, "3 3"], t2: Float[Array, "3"]
                           ) -> Float[Array, "3 3"]:
    """F = K2^-T R2 [C2 - C1]_x R1^T K1^-1 (paper Eq. 2), so that x2^T F x1 = 0 for pixels
    x = (u, v, 1) of one world point in image 1 and 2. Scaled to unit Frobenius norm (F is
    defined up to scale; this keeps float32 residuals well conditioned)."""
    C1, C2 = camera_center(R1, t1), camera_center(R2, t2)
    E = R2 @ skew(C2 - C1) @ R1.T
    K1i, K2i = jnp.linalg.inv(K1), jnp.linalg.inv(K2)
    F = K2i.T @ E @ K1i
    return F / (jnp.linalg.norm(F) + 1e-30)


def sampson_error(F: Float[Array, "3 3"], uv1: Float[Array, "N 2"], uv2: Float[Array, "N 2"]) -> Float[Array, "N"]:
    """First-order geometric (Sampson) distance in pixels of each pair to the epipolar geometry:
    |x2^T F x1| / sqrt((F x1)_1^2 + (F x1)_2^2 + (F^T x2)_1^2 + (F^T x2)_2^2)."""
    ones = jnp.ones_like(uv1[:, :1])
    x1 = jnp.concatenate([uv1, ones], axis=1)
    x2 = jnp.concatenate([uv2, ones], axis=1)
    Fx1 = x1 @ F.T
    Ftx2 = x2 @ F
    num = jnp.sum(x2 * Fx1, axis=1)
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return jnp.abs(num) / jnp.sqrt(den + 1e-30)


def verify_matches(K1, R1, t1, K2, R2, t2, uv1: Float[Array, "N 2"], uv2: Float[Array, "N 2"],
                   valid: Bool[Array, "N"], threshold_px: float) -> Bool[Array, "N"]:
    """Matches consistent with the two known poses (paper Eq. 3): valid, finite and with a
    Sampson error below `threshold_px` pixels. The paper thresholds the algebraic error
    x2^T F x1; the Sampson distance is its first-order normalisation to pixels, so one
    threshold means the same everywhere in the image."""
    finite = jnp.all(jnp.isfinite(uv1), axis=1) & jnp.all(jnp.isfinite(uv2), axis=1)
    ok = valid & finite
    F = fundamental_from_poses(K1, R1, t1, K2, R2, t2)
    err = sampson_error(F, jnp.where(ok[:, None], uv1, 0.0), jnp.where(ok[:, None], uv2, 0.0))
    return ok & (err < threshold_px)
