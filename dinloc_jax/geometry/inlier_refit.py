"""A pose re-fitted on its inliers among more 2D-3D matches than the ones it was solved from: the
selected candidate of a query (one retrieved image's PnP) re-estimated on all k retrieved images'
matches (`LocalizeConfig.refit`). Each round takes the matches the current pose explains (pixel
reprojection error under the threshold, in front of the camera), runs a few weighted Gauss-Newton
steps on them (the LO step of `ransac_pnp`) and keeps the result only when it explains at least as
many matches; so the pose never moves to where fewer matches agree with it. Fixed shapes; jit."""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dinloc_jax.geometry.ransac import _gauss_newton, _squared_reprojection

REFIT_MIN_INLIERS = 12   # fewer explained matches: the pose comes back as it came (6 DoF, 2 equations a match)


class RefitResult(NamedTuple):
    """R (3, 3), t (3,) world-to-camera; inliers_before / inliers () int32, the matches explained
    before and after; rounds_kept () int32, the rounds whose result was kept (0: the input pose)."""

    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    inliers_before: Int[Array, ""]
    inliers: Int[Array, ""]
    rounds_kept: Int[Array, ""]


def _explained(R, t, K, X, uv, valid, thr2):
    r2, front = _squared_reprojection(R, t, K, X, uv)
    return valid & front & (r2 < thr2)


@partial(jax.jit, static_argnames=("rounds", "steps", "min_inliers"))
def refit_on_inliers(R: Float[Array, "3 3"], t: Float[Array, "3"], K: Float[Array, "3 3"],
                     X: Float[Array, "N 3"], uv: Float[Array, "N 2"], valid: Bool[Array, "N"],
                     threshold_px: float, *, rounds: int = 3, steps: int = 5,
                     min_inliers: int = REFIT_MIN_INLIERS) -> RefitResult:
    """The pose (R, t) re-fitted on the matches (uv (N, 2) px, X (N, 3) m world points, `valid`
    (N,)) it explains within `threshold_px`: `rounds` rounds of `steps` Gauss-Newton steps, a round
    kept when its pose explains no fewer matches (and is finite). With fewer than `min_inliers`
    explained matches the input pose comes back unchanged. Computed in the inputs' float dtype
    (float32 unless x64 is on); invalid rows may hold anything (NaN included)."""
    dt = jnp.result_type(uv.dtype, jnp.float32)
    uv, X, K, R, t = (jnp.asarray(a, dt) for a in (uv, X, K, R, t))
    valid = valid & jnp.all(jnp.isfinite(uv), axis=1) & jnp.all(jnp.isfinite(X), axis=1)
    uv = jnp.where(valid[:, None], uv, 0.0)
    X = jnp.where(valid[:, None], X, 0.0)
    thr2 = jnp.asarray(threshold_px, dt) ** 2
    n0 = jnp.sum(_explained(R, t, K, X, uv, valid, thr2)).astype(jnp.int32)

    def one_round(_, carry):
        R, t, n, kept = carry
        inl = _explained(R, t, K, X, uv, valid, thr2)
        R_new, t_new = _gauss_newton(R, t, K, X, uv, inl.astype(dt), steps)
        finite = jnp.all(jnp.isfinite(R_new)) & jnp.all(jnp.isfinite(t_new))
        R_new, t_new = jnp.where(finite, R_new, R), jnp.where(finite, t_new, t)
        n_new = jnp.sum(_explained(R_new, t_new, K, X, uv, valid, thr2)).astype(jnp.int32)
        better = finite & (n >= min_inliers) & (n_new >= n)
        return (jnp.where(better, R_new, R), jnp.where(better, t_new, t), jnp.where(better, n_new, n),
                kept + better.astype(jnp.int32))

    R, t, n, kept = jax.lax.fori_loop(0, rounds, one_round, (R, t, n0, jnp.int32(0)))
    return RefitResult(R, t, n0, n, kept)
