"""Batched LO-RANSAC PnP in JAX: all minimal samples solved at once by Lambda Twist P3P
(`dinloc_jax.geometry.p3p`, vmap), ranked preemptively on a random point subset (Nister 2005), the
best few scored on all points with MSAC, the winner locally optimised by Gauss-Newton on the
inlier reprojection error. Fixed shapes throughout; deterministic given the key."""


from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dinloc_jax.geometry.camera import so3_exp
from dinloc_jax.geometry.p3p import p3p


class PnPResult(NamedTuple):
    """R (3, 3), t (3,) world-to-camera; inliers (N,) bool; num_inliers () int32; success () bool;
    num_samples () int32, the minimal samples drawn. On failure R = I, t = 0 and inliers are
    all False (never NaN)."""

    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    inliers: Bool[Array, "N"]
    num_inliers: Int[Array, ""]
    success: Bool[Array, ""]
    num_samples: Int[Array, ""] = 0


def _camera_points(R, t, X):
    """x, y, z (N,) each: X (N, 3) in the camera, x_cam = R X + t, written out element-wise (a
    (N, 3) x (3, 3) product under vmap is a loop of tiny matrix products on the CPU, ~10x slower)."""
    return tuple(R[i, 0] * X[:, 0] + R[i, 1] * X[:, 1] + R[i, 2] * X[:, 2] + t[i] for i in range(3))


def _squared_reprojection(R, t, K, X, uv):
    """(N,) squared pixel residuals and (N,) in-front flags."""
    x, y, z = _camera_points(R, t, X)
    zs = jnp.where(z > 1e-9, z, 1.0)
    px, py = x / zs, y / zs
    u = K[0, 0] * px + K[0, 1] * py + K[0, 2]
    v = K[1, 0] * px + K[1, 1] * py + K[1, 2]
    return (u - uv[:, 0]) ** 2 + (v - uv[:, 1]) ** 2, z > 1e-9


def _msac_cost(R, t, K, X, uv, valid, thr2):
    r2, front = _squared_reprojection(R, t, K, X, uv)
    r2 = jnp.where(front, jnp.minimum(r2, thr2), thr2)
    return jnp.sum(jnp.where(valid, r2, 0.0))


def _msac_costs(Rs, ts, K, X, uv, valid, thr2):
    """(H,) MSAC costs of H poses Rs (H, 3, 3), ts (H, 3) on the same N points: the projections
    P_h = K [R_h | t_h] applied to all points as (H, N) element-wise products (a vmap over poses
    of `_msac_cost` builds (H, N, 3) intermediates; a (3H, 4) x (4, N) product under a vmap over
    problems is a loop of small matrix products; both run several times slower on the CPU)."""
    M = jnp.einsum("ij,hjk->hik", K, jnp.concatenate([Rs, ts[:, :, None]], axis=2))    # (H, 3, 4)
    p = [M[:, i, 0:1] * X[None, :, 0] + M[:, i, 1:2] * X[None, :, 1] + M[:, i, 2:3] * X[None, :, 2] + M[:, i, 3:4]
         for i in range(3)]                                                             # 3 x (H, N)
    front = p[2] > 1e-9
    zs = jnp.where(front, p[2], 1.0)
    r2 = (p[0] / zs - uv[None, :, 0]) ** 2 + (p[1] / zs - uv[None, :, 1]) ** 2
    r2 = jnp.where(front, jnp.minimum(r2, thr2), thr2)
    return jnp.sum(jnp.where(valid[None, :], r2, 0.0), axis=1)


def _solve_spd(A, b):
    """x = A^-1 b for a small symmetric positive definite A (n, n), by an unrolled Cholesky
    factorisation: element-wise work that vectorises under vmap (batched LAPACK calls do not)."""
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A[j, j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, 1e-30))
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = []
    for i in range(n):
        y.append((b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


def _gauss_newton(R, t, K, X, uv, w, steps: int):
    """Weighted Gauss-Newton (lightly damped) on the reprojection error; w (N,) weights."""
    fx, fy = K[0, 0], K[1, 1]

    def body(_, carry):
        R, t = carry
        x, y, z = _camera_points(R, t, X)
        zs = jnp.where(z > 1e-9, z, 1.0)
        u = fx * x / zs + K[0, 2]
        v = fy * y / zs + K[1, 2]
        ww = jnp.where(z > 1e-9, w, 0.0)
        ru, rv = u - uv[:, 0], v - uv[:, 1]
        # d(x_cam)/d(omega, delta) for x_cam' = exp([omega]) x_cam + delta: [-[x_cam]_x, I].
        iz, iz2 = 1.0 / zs, 1.0 / (zs * zs)
        du = jnp.stack([-fx * x * y * iz2, fx * (1 + x * x * iz2), -fx * y * iz,
                        fx * iz, jnp.zeros_like(x), -fx * x * iz2], axis=1)
        dv = jnp.stack([-fy * (1 + y * y * iz2), fy * x * y * iz2, fy * x * iz,
                        jnp.zeros_like(x), fy * iz, -fy * y * iz2], axis=1)
        H = (du * ww[:, None]).T @ du + (dv * ww[:, None]).T @ dv
        g = (du * ww[:, None]).T @ ru + (dv * ww[:, None]).T @ rv
        mu = 1e-4 * jnp.trace(H) / 6.0 + 1e-12
        delta = -_solve_spd(H + mu * jnp.eye(6, dtype=H.dtype), g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        dR = so3_exp(delta[:3])
        return dR @ R, dR @ t + delta[3:]

    return jax.lax.fori_loop(0, steps, body, (R, t))


def _distinct_triples(key, n, num):
    """num (3,) index triples of distinct integers in [0, n), n >= 3 (traced)."""
    u = jax.random.uniform(key, (num, 3))
    nf = n.astype(jnp.float32)
    i0 = jnp.minimum((u[:, 0] * nf).astype(jnp.int32), n - 1)
    i1 = jnp.minimum((u[:, 1] * (nf - 1)).astype(jnp.int32), n - 2)
    i2 = jnp.minimum((u[:, 2] * (nf - 2)).astype(jnp.int32), n - 3)
    i1 = i1 + (i1 >= i0)
    lo, hi = jnp.minimum(i0, i1), jnp.maximum(i0, i1)
    i2 = i2 + (i2 >= lo)
    i2 = i2 + (i2 >= hi)
    return jnp.stack([i0, i1, i2], axis=1)


def ransac_pnp(key: jax.Array, uv: Float[Array, "N 2"], X: Float[Array, "N 3"], valid: Bool[Array, "N"],
               K: Float[Array, "3 3"], *, threshold_px: float = 8.0, num_hypotheses: int = 512,
               adaptive: bool = True, confidence: float = 0.999, round_size: int = 64,
               preemptive_points: int = 128, preemptive_keep: int = 16, lo_rounds: int = 2,
               lo_steps: int = 4, min_inliers: int = 6) -> PnPResult:
    """LO-RANSAC PnP with Lambda Twist P3P minimal solutions.

    uv (N, 2) pixels, X (N, 3) world points (m), valid (N,) bool (points with NaN/inf are
    treated as invalid), K (3, 3). Minimal samples (up to 4 poses each) are solved at once and
    ranked by MSAC cost on `preemptive_points` random valid points; the best `preemptive_keep`
    are scored on all points; the winner is refined `lo_rounds` times by `lo_steps`
    Gauss-Newton iterations on its inliers (residual < `threshold_px`). Success needs >= 4
    valid points and >= max(4, `min_inliers`) inliers.

    Two paths:
    - `adaptive=True` (default): samples are drawn in rounds of `round_size` inside a
      `lax.while_loop`, each round ranked as above against the best so far, until the best
      inlier ratio w gives the usual bound 1 - (1 - w^3)^n >= `confidence` or `num_hypotheses`
      samples (the maximum) are spent. The default maximum, 512, reaches 0.999 confidence down to
      ~25 % inliers (439 samples); raise it for harder problems. Use it for one problem at a
      time, or for a batch whose problems have similar inlier ratios: under `vmap` the loop runs
      until the batch's slowest problem stops (a batch with one hopeless problem costs the
      maximum).
    - `adaptive=False`: exactly `num_hypotheses` samples in one pass (no loop). Use it under
      `vmap` over problems of very different difficulty (the pipeline's k retrieved images,
      most of them wrong), where the adaptive loop would run to the maximum anyway, and when a
      fixed cost per call matters.
    """
    dt, uv, X, K, valid = _prepare(uv, X, valid, K)
    N = uv.shape[0]
    if N < 3 or not adaptive:
        hyp = pnp_hypotheses(key, uv, X, valid, K, num_hypotheses=num_hypotheses,
                             preemptive_points=preemptive_points)
        return ransac_from_hypotheses(hyp, uv, X, valid, K, threshold_px=threshold_px, preemptive_keep=preemptive_keep,
                                      lo_rounds=lo_rounds, lo_steps=lo_steps, min_inliers=min_inliers)
    n_valid = jnp.sum(valid).astype(jnp.int32)
    thr2 = jnp.asarray(threshold_px, dt) ** 2
    order, n_s, rays = _sampling_frame(uv, valid, K)

    def sample_round(k, num):
        hyp = hypotheses_from_samples(_draw_samples(k, num, order, n_s, rays, X, preemptive_points))
        return _rank_hypotheses(hyp, X, uv, valid, K, thr2, preemptive_keep)

    R, t, best_cost, num_samples = _adaptive_rounds(sample_round, key, uv, X, valid, K, n_valid, thr2, dt,
                                                    max_hypotheses=num_hypotheses, confidence=confidence,
                                                    round_size=round_size)
    return _local_optimisation(R, t, best_cost, K, X, uv, valid, n_valid, thr2, lo_rounds, lo_steps, min_inliers,
                               num_samples)


class PnPHypotheses(NamedTuple):
    """The threshold-free half of a fixed-sample RANSAC: P3P poses of every minimal sample,
    R (H, 3, 3), t (H, 3), ok (H,) (H = 4 x samples), and the indices (P,) of the random point
    subset that ranks them preemptively. `ransac_from_hypotheses` finishes the estimate for one
    inlier threshold, so a sweep over thresholds solves the samples once."""

    R: Float[Array, "H 3 3"]
    t: Float[Array, "H 3"]
    ok: Bool[Array, "H"]
    subset: Int[Array, "P"]


class PnPSamples(NamedTuple):
    """Minimal samples before P3P: rays (S, 3, 3) (unit-depth camera rays of each sample's three
    points), points (S, 3, 3) (their world points, m) and the indices (P,) of the ranking subset."""

    rays: Float[Array, "S 3 3"]
    points: Float[Array, "S 3 3"]
    subset: Int[Array, "P"]


def _sampling_frame(uv, valid, K):
    """Valid points first (stable order), the count sampled from (>= 3), the camera rays (N, 3)."""
    N = uv.shape[0]
    order = jnp.argsort(~valid, stable=True)
    n_s = jnp.maximum(jnp.sum(valid).astype(jnp.int32), 3)
    rays = jnp.concatenate([uv, jnp.ones((N, 1), uv.dtype)], axis=1) @ jnp.linalg.inv(K).T
    return order, n_s, rays


def pnp_hypotheses(key: jax.Array, uv: Float[Array, "N 2"], X: Float[Array, "N 3"], valid: Bool[Array, "N"],
                   K: Float[Array, "3 3"], *, num_hypotheses: int = 512, preemptive_points: int = 128
                   ) -> PnPHypotheses:
    """`num_hypotheses` minimal samples of the valid points, solved by P3P (inputs as
    `ransac_pnp`); deterministic given the key, independent of the padding N. Exactly
    `hypotheses_from_samples(pnp_samples(...))` for N >= 3."""
    N = uv.shape[0]
    if N < 3:  # static shape: nothing to sample
        dt = _prepare(uv, X, valid, K)[0]
        H, P = 4 * num_hypotheses, min(preemptive_points, N)
        return PnPHypotheses(jnp.broadcast_to(jnp.eye(3, dtype=dt), (H, 3, 3)), jnp.zeros((H, 3), dt),
                             jnp.zeros(H, bool), jnp.zeros(P, jnp.int32))
    return hypotheses_from_samples(pnp_samples(key, uv, X, valid, K, num_hypotheses=num_hypotheses,
                                               preemptive_points=preemptive_points))


def pnp_samples(key: jax.Array, uv: Float[Array, "N 2"], X: Float[Array, "N 3"], valid: Bool[Array, "N"],
                K: Float[Array, "3 3"], *, num_hypotheses: int = 512, preemptive_points: int = 128) -> PnPSamples:
    """The half of `pnp_hypotheses` that depends on the padding N (>= 3): the minimal samples'
    rays and points and the ranking subset. Jit it apart from `hypotheses_from_samples`, whose
    compiled P3P then serves every N (the pipeline's `stages.pnp_hypotheses_kernel`)."""
    dt, uv, X, K, valid = _prepare(uv, X, valid, K)
    order, n_s, rays = _sampling_frame(uv, valid, K)
    return _draw_samples(key, num_hypotheses, order, n_s, rays, X, preemptive_points)


def hypotheses_from_samples(samples: PnPSamples) -> PnPHypotheses:
    """P3P on every minimal sample (`PnPSamples`, S samples): H = 4 S poses; independent of N."""
    Rs, ts, oks = _p3p_many(samples.rays, samples.points)
    return PnPHypotheses(Rs.reshape(-1, 3, 3), ts.reshape(-1, 3), oks.reshape(-1), samples.subset)


def ransac_from_hypotheses(hyp: PnPHypotheses, uv: Float[Array, "N 2"], X: Float[Array, "N 3"],
                           valid: Bool[Array, "N"], K: Float[Array, "3 3"], *, threshold_px: float = 8.0,
                           preemptive_keep: int = 16, lo_rounds: int = 2, lo_steps: int = 4,
                           min_inliers: int = 6) -> PnPResult:
    """The rest of the fixed-sample path of `ransac_pnp` for one threshold (which may be traced,
    e.g. vmapped over a grid): preemptive ranking, MSAC on all points, local optimisation.
    `ransac_pnp(adaptive=False)` is exactly `pnp_hypotheses` followed by this."""
    dt, uv, X, K, valid = _prepare(uv, X, valid, K)
    N = uv.shape[0]
    num_samples = jnp.int32(hyp.R.shape[0] // 4)
    if N < 3:
        return PnPResult(jnp.eye(3, dtype=dt), jnp.zeros(3, dt), jnp.zeros(N, bool), jnp.int32(0), jnp.bool_(False),
                         num_samples)
    n_valid = jnp.sum(valid).astype(jnp.int32)
    thr2 = jnp.asarray(threshold_px, dt) ** 2
    R, t, best_cost = _rank_hypotheses(hyp, X, uv, valid, K, thr2, preemptive_keep)
    return _local_optimisation(R, t, best_cost, K, X, uv, valid, n_valid, thr2, lo_rounds, lo_steps, min_inliers,
                               num_samples)


# P3P on (H, 3, 3) samples under its own jit: its trace does not depend on the number of
# correspondences, so a problem padded to another size re-traces only the sampling and scoring
# around it (Python tracing; XLA still compiles P3P into each enclosing kernel, which is why the
# pipeline compiles it apart: `pnp_samples` / `hypotheses_from_samples`, `stages.pnp_hypotheses_kernel`)
_p3p_many = jax.jit(jax.vmap(p3p))


def _draw_samples(key, num, order, n_s, rays, X, preemptive_points) -> PnPSamples:
    """`num` minimal samples of the `n_s` valid points (first in `order`) and the random subset
    (valid points) that ranks their poses."""
    k_sample, k_sub = jax.random.split(key)
    triples = order[_distinct_triples(k_sample, n_s, num)]
    P = min(preemptive_points, X.shape[0])
    sub = order[jnp.minimum((jax.random.uniform(k_sub, (P,)) * n_s).astype(jnp.int32), n_s - 1)]
    return PnPSamples(rays[triples], X[triples], sub)


def _rank_hypotheses(hyp: PnPHypotheses, X, uv, valid, K, thr2, preemptive_keep):
    """MSAC cost of every hypothesis on the subset, the best `preemptive_keep` on all points: the
    winner's R, t and MSAC cost."""
    Rs, ts, oks, sub = hyp
    cost_sub = jnp.where(oks, _msac_costs(Rs, ts, K, X[sub], uv[sub], valid[sub], thr2), jnp.inf)
    _, top = jax.lax.top_k(-cost_sub, min(preemptive_keep, Rs.shape[0]))
    cost_full = jnp.where(oks[top], _msac_costs(Rs[top], ts[top], K, X, uv, valid, thr2), jnp.inf)
    b = top[jnp.argmin(cost_full)]
    return Rs[b], ts[b], jnp.min(cost_full)


def _adaptive_rounds(sample_round, key, uv, X, valid, K, n_valid, thr2, dt, *, max_hypotheses, confidence,
                     round_size):
    """The adaptive path of `ransac_pnp`: rounds of `sample_round` in a `lax.while_loop` until the
    best pose's inlier ratio satisfies the confidence bound or `max_hypotheses` samples are spent.
    Returns the best R, t, its MSAC cost and the samples drawn."""
    round_size = max(1, min(round_size, max_hypotheses))
    max_rounds = -(-max_hypotheses // round_size)
    log_fail = jnp.log(jnp.asarray(1.0 - confidence, jnp.float32))

    def needed_rounds(R, t):
        r2, front = _squared_reprojection(R, t, K, X, uv)
        w = jnp.sum(valid & front & (r2 < thr2)) / jnp.maximum(n_valid, 1).astype(jnp.float32)
        p_good = jnp.clip(w.astype(jnp.float32) ** 3, 1e-12, 1.0 - 1e-7)
        return jnp.ceil(log_fail / jnp.log1p(-p_good) / round_size).astype(jnp.int32)

    def cond(state):
        r, _, _, _, need, _ = state
        return (r < max_rounds) & (r < need)

    def body(state):
        r, R, t, cost, _, k = state
        k, k_round = jax.random.split(k)
        R_r, t_r, c_r = sample_round(k_round, round_size)
        better = c_r < cost
        R = jnp.where(better, R_r, R)
        t = jnp.where(better, t_r, t)
        cost = jnp.where(better, c_r, cost)
        return r + 1, R, t, cost, needed_rounds(R, t), k

    init = (jnp.int32(0), jnp.eye(3, dtype=dt), jnp.zeros(3, dt), jnp.asarray(jnp.inf, dt), jnp.int32(max_rounds), key)
    rounds, R, t, best_cost, _, _ = jax.lax.while_loop(cond, body, init)
    return R, t, best_cost, rounds * round_size


def _local_optimisation(R, t, best_cost, K, X, uv, valid, n_valid, thr2, lo_rounds, lo_steps, min_inliers,
                        num_samples):
    """LO on the RANSAC winner (Gauss-Newton on its inliers, kept when the MSAC cost does not
    grow) and the final inliers / success flags."""
    dt = uv.dtype

    def lo_round(_, carry):              # a loop, not unrolled: traced and compiled once
        R, t, best_cost = carry
        r2, front = _squared_reprojection(R, t, K, X, uv)
        inl = valid & front & (r2 < thr2)
        R_new, t_new = _gauss_newton(R, t, K, X, uv, inl.astype(dt), lo_steps)
        c_new = _msac_cost(R_new, t_new, K, X, uv, valid, thr2)
        better = jnp.isfinite(c_new) & (c_new <= best_cost) & jnp.all(jnp.isfinite(R_new))
        return jnp.where(better, R_new, R), jnp.where(better, t_new, t), jnp.where(better, c_new, best_cost)

    R, t, best_cost = jax.lax.fori_loop(0, lo_rounds, lo_round, (R, t, jnp.asarray(best_cost, dt)))

    r2, front = _squared_reprojection(R, t, K, X, uv)
    inliers = valid & front & (r2 < thr2)
    num = jnp.sum(inliers).astype(jnp.int32)
    success = (n_valid >= 4) & (num >= max(4, min_inliers)) & jnp.isfinite(best_cost) \
        & jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    R = jnp.where(success, R, jnp.eye(3, dtype=dt))
    t = jnp.where(success, t, 0.0)
    inliers = inliers & success
    return PnPResult(R, t, inliers, jnp.where(success, num, 0), success, num_samples)


def _prepare(uv, X, valid, K):
    dt = uv.dtype if jnp.issubdtype(uv.dtype, jnp.floating) else jnp.float32
    uv, X, K = uv.astype(dt), X.astype(dt), K.astype(dt)
    valid = valid & jnp.all(jnp.isfinite(uv), axis=1) & jnp.all(jnp.isfinite(X), axis=1)
    uv = jnp.where(valid[:, None], uv, 0.0)
    X = jnp.where(valid[:, None], X, 0.0)
    return dt, uv, X, K, valid
