"""Absolute pose: the Lambda Twist P3P solver and a batched LO-RANSAC PnP, in JAX.

P3P follows Persson & Nordberg, "Lambda Twist" (ECCV 2018): the three distance constraints are
combined into a degenerate conic (a real root gamma of a cubic), whose factorisation into two
lines gives up to four depth triplets; each is polished by Gauss-Newton on the constraints and
turned into a rotation by aligning orthonormal frames. RANSAC solves all minimal samples at
once (vmap), ranks them preemptively on a random point subset (Nister 2005), scores the best
few on all points with MSAC, and locally optimises the winner by Gauss-Newton on the inlier
reprojection error. Fixed shapes throughout; deterministic given the key.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dinloc_jax.camera import so3_exp

_EPS = 1e-12
REFINE = 4   # Gauss-Newton steps polishing each depth triplet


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


# --------------------------------------------------------------------------------------- P3P
def _cubic_real_roots(c3, c2, c1, c0):
    """Roots of c3 g^3 + c2 g^2 + c1 g + c0 (3,) and whether each is real (3,)."""
    c3s = jnp.where(jnp.abs(c3) < _EPS, _EPS, c3)
    a, b, c = c2 / c3s, c1 / c3s, c0 / c3s
    p = b - a * a / 3.0
    q = 2.0 * a ** 3 / 27.0 - a * b / 3.0 + c
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    # Three real roots (disc < 0, so p < 0): trigonometric form.
    p_neg = jnp.minimum(p, -1e-30)
    r = 2.0 * jnp.sqrt(-p_neg / 3.0)
    arg = jnp.clip(3.0 * q / (p_neg * r), -1.0, 1.0)
    phi = jnp.arccos(arg) / 3.0
    trig = r * jnp.cos(phi - 2.0 * jnp.pi * jnp.arange(3) / 3.0)
    # One real root: Cardano.
    sd = jnp.sqrt(jnp.maximum(disc, 0.0))
    one = jnp.cbrt(-q / 2.0 + sd) + jnp.cbrt(-q / 2.0 - sd)
    three = disc < 0
    y = jnp.where(three, trig, jnp.array([1.0, 0.0, 0.0]) * one)
    real = jnp.where(three, jnp.ones(3, bool), jnp.array([True, False, False]))
    g = y - a / 3.0
    for _ in range(2):  # Newton polish on the monic cubic
        f = ((g + a) * g + b) * g + c
        df = (3.0 * g + 2.0 * a) * g + b
        step = jnp.where(jnp.abs(df) > _EPS, f / jnp.where(jnp.abs(df) > _EPS, df, 1.0), 0.0)
        g = g - step
    return g, real


def _det_coeffs(D1, D2):
    """Coefficients of det(D1 + g D2) = c3 g^3 + c2 g^2 + c1 g + c0."""
    def det3(a, b, c):  # columns
        return jnp.dot(a, jnp.cross(b, c))
    d1 = [D1[:, i] for i in range(3)]
    d2 = [D2[:, i] for i in range(3)]
    c3 = det3(*d2)
    c2 = det3(d1[0], d2[1], d2[2]) + det3(d2[0], d1[1], d2[2]) + det3(d2[0], d2[1], d1[2])
    c1 = det3(d2[0], d1[1], d1[2]) + det3(d1[0], d2[1], d1[2]) + det3(d1[0], d1[1], d2[2])
    c0 = det3(*d1)
    return c3, c2, c1, c0


def eigh_sym3(A: Float[Array, "3 3"]) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """Eigenvalues (3,) ascending and unit eigenvectors (columns of (3, 3)) of a symmetric 3 x 3
    matrix in closed form: the trigonometric solution of the characteristic cubic (Smith 1961)
    and each extreme eigenvector as the largest cross product of two rows of A - w I (the middle
    one completes the frame). Element-wise work that vectorises under vmap; `jnp.linalg.eigh`
    on a batch of 3 x 3 matrices is one LAPACK call a matrix on the CPU (70 % of a P3P sample's
    time). Eigenvector signs are arbitrary, as LAPACK's."""
    return _jacobi_polish(A, _eigh_sym3_closed_form(A)[1])


def _eigh_sym3_closed_form(A: Float[Array, "3 3"]) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """eigh_sym3 before the Jacobi polish (float32 loses digits when eigenvalues are close)."""
    dt = A.dtype
    off = A[0, 1] ** 2 + A[0, 2] ** 2 + A[1, 2] ** 2
    q = (A[0, 0] + A[1, 1] + A[2, 2]) / 3.0
    p2 = (A[0, 0] - q) ** 2 + (A[1, 1] - q) ** 2 + (A[2, 2] - q) ** 2 + 2.0 * off
    p = jnp.sqrt(p2 / 6.0)
    ps = jnp.where(p > 0, p, 1.0)
    Bm = (A - q * jnp.eye(3, dtype=dt)) / ps
    r = jnp.clip(jnp.dot(Bm[0], jnp.cross(Bm[1], Bm[2])) / 2.0, -1.0, 1.0)
    phi = jnp.arccos(r) / 3.0
    w_max = q + 2.0 * p * jnp.cos(phi)
    w_min = q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    w = jnp.stack([w_min, 3.0 * q - w_max - w_min, w_max])

    def vector(lam, fallback):
        M = A - lam * jnp.eye(3, dtype=dt)
        c = jnp.stack([jnp.cross(M[0], M[1]), jnp.cross(M[0], M[2]), jnp.cross(M[1], M[2])])
        n2 = jnp.sum(c * c, axis=1)
        best = jnp.argmax(n2)
        ok = n2[best] > 0
        return jnp.where(ok, c[best] / jnp.sqrt(jnp.where(ok, n2[best], 1.0)), fallback)

    v0 = vector(w_min, jnp.eye(3, dtype=dt)[0])
    v2 = vector(w_max, jnp.eye(3, dtype=dt)[2])
    v2 = v2 - jnp.dot(v2, v0) * v0                     # exact orthogonality (and a frame when w is repeated)
    n = jnp.linalg.norm(v2)
    helper = jnp.where(jnp.abs(v0[0]) < 0.6, jnp.eye(3, dtype=dt)[0], jnp.eye(3, dtype=dt)[1])
    v2 = jnp.where(n > 1e-3, v2 / jnp.where(n > 1e-3, n, 1.0), jnp.cross(v0, helper) /
                   jnp.linalg.norm(jnp.cross(v0, helper)))
    v1 = jnp.cross(v2, v0)
    return w, jnp.stack([v0, v1, v2], axis=1)


def _jacobi_polish(A: Float[Array, "3 3"], V: Float[Array, "3 3"]
                   ) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """One cyclic Jacobi sweep on V^T A V: the closed form loses digits in float32 when two
    eigenvalues are close (the cubic's trigonometric root and the cross products both degrade);
    from a nearly diagonal start one sweep restores the eigenvectors to working precision.
    Written on the columns v_i and A v_i (element-wise; no scatter or tiny matrix products).
    Returns the eigenvalues ascending and the matching columns."""
    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    v = [V[:, i] for i in range(3)]
    Av = [A[:, 0] * x[0] + A[:, 1] * x[1] + A[:, 2] * x[2] for x in v]
    for p, q in ((0, 1), (0, 2), (1, 2)):
        bpp, bqq, bpq = dot(v[p], Av[p]), dot(v[q], Av[q]), dot(v[p], Av[q])
        # tan(theta) of the rotation that zeroes b_pq: the smaller root of t^2 + 2 tau t - 1 = 0.
        tiny = jnp.abs(bpq) <= 1e-30 + 1e-12 * (jnp.abs(bpp) + jnp.abs(bqq))
        tau = (bqq - bpp) / (2.0 * jnp.where(tiny, 1.0, bpq))
        t = jnp.where(tau >= 0, 1.0, -1.0) / (jnp.abs(tau) + jnp.sqrt(1.0 + jnp.minimum(tau * tau, 1e30)))
        t = jnp.where(tiny, 0.0, t)
        c = 1.0 / jnp.sqrt(1.0 + t * t)
        s = t * c
        v[p], v[q] = c * v[p] - s * v[q], s * v[p] + c * v[q]
        Av[p], Av[q] = c * Av[p] - s * Av[q], s * Av[p] + c * Av[q]
    w = [dot(v[i], Av[i]) for i in range(3)]
    for i, j in ((0, 1), (1, 2), (0, 1)):              # sort ascending by compare-and-swap
        swap = w[j] < w[i]
        w[i], w[j] = jnp.where(swap, w[j], w[i]), jnp.where(swap, w[i], w[j])
        v[i], v[j] = jnp.where(swap, v[j], v[i]), jnp.where(swap, v[i], v[j])
    return jnp.stack(w), jnp.stack(v, axis=1)


def _frame(p0, p1, p2):
    """Orthonormal frame (columns) from three points and whether it is well defined."""
    a, b = p1 - p0, p2 - p0
    n = jnp.cross(a, b)
    na, nn = jnp.linalg.norm(a), jnp.linalg.norm(n)
    ok = nn > 1e-6 * na * jnp.linalg.norm(b) + 1e-30
    e1 = a / (na + 1e-30)
    e3 = n / (nn + 1e-30)
    return jnp.stack([e1, jnp.cross(e3, e1), e3], axis=1), ok


def p3p(bearings: Float[Array, "3 3"], X: Float[Array, "3 3"]
        ) -> tuple[Float[Array, "4 3 3"], Float[Array, "4 3"], Bool[Array, "4"]]:
    """Lambda Twist P3P. bearings (3, 3): rows are unit (or any-length) camera rays of the three
    points; X (3, 3): rows are their world coordinates. Returns up to four world-to-camera
    poses R (4, 3, 3), t (4, 3) with validity flags (4,); invalid entries are identity/zero."""
    dt = bearings.dtype
    # Relabel the points so that the pair (1, 2) is the farthest apart: both conics D1, D2 are
    # scaled by a23, so a short pair (1, 2) makes them nearly degenerate and float32 loses the
    # solution. The pose does not depend on the labelling.
    d2 = jnp.stack([jnp.sum((X[0] - X[1]) ** 2), jnp.sum((X[0] - X[2]) ** 2), jnp.sum((X[1] - X[2]) ** 2)])
    order = jnp.array([[2, 0, 1], [1, 0, 2], [0, 1, 2]])[jnp.argmax(d2)]
    bearings, X = bearings[order], X[order]
    y = bearings / (jnp.linalg.norm(bearings, axis=1, keepdims=True) + 1e-30)
    b12, b13, b23 = y[0] @ y[1], y[0] @ y[2], y[1] @ y[2]
    a12 = jnp.sum((X[0] - X[1]) ** 2)
    a13 = jnp.sum((X[0] - X[2]) ** 2)
    a23 = jnp.sum((X[1] - X[2]) ** 2)
    scale = a12 + a13 + a23 + 1e-30
    a12, a13, a23 = a12 / scale, a13 / scale, a23 / scale   # depths come out in units of sqrt(scale)
    z = jnp.zeros((), dt)
    M12 = jnp.array([[1.0, -b12, z], [-b12, 1.0, z], [z, z, z]], dtype=dt)
    M13 = jnp.array([[1.0, z, -b13], [z, z, z], [-b13, z, 1.0]], dtype=dt)
    M23 = jnp.array([[z, z, z], [z, 1.0, -b23], [z, -b23, 1.0]], dtype=dt)
    D1 = M12 * a23 - M23 * a12
    D2 = M13 * a23 - M23 * a13
    gammas, real = _cubic_real_roots(*_det_coeffs(D1, D2))
    D0s = D1[None] + gammas[:, None, None] * D2[None]
    w, V = jax.vmap(_eigh_sym3_closed_form)(D0s)      # ascending eigenvalues: (-, 0, +) wanted
    indef = jnp.minimum(-w[:, 0], w[:, 2]) / (jnp.abs(w[:, 0]) + jnp.abs(w[:, 2]) + 1e-30)
    k = jnp.argmax(jnp.where(real, indef, -1.0))
    gamma = gammas[k]
    wk, Vk = _jacobi_polish(D0s[k], V[k])              # polish only the conic that is used
    ok_conic = indef[k] > 1e-7
    s = jnp.sqrt(jnp.maximum(-wk[2] / jnp.minimum(wk[0], -1e-30), 0.0))
    D = jnp.where(jnp.abs(gamma) <= 1.0, D2, D1)

    # Pick the pair constraint with the largest distance to fix the scale of each solution.
    Ms = jnp.stack([M12, M13, M23])
    As = jnp.stack([a12, a13, a23])
    kbest = jnp.argmax(As)
    M_scale, a_scale = Ms[kbest], As[kbest]

    lams, oks = [], []
    for sign in (1.0, -1.0):
        n = Vk[:, 0] - sign * s * Vk[:, 2]           # the plane n . lambda = 0 (one line of the conic)
        n = n / (jnp.linalg.norm(n) + 1e-30)
        # Orthonormal basis (p, q) of the plane; lambda = alpha p + beta q.
        helper = jnp.where(jnp.abs(n[0]) < 0.6, jnp.array([1.0, 0, 0], dt), jnp.array([0, 1.0, 0], dt))
        p = jnp.cross(n, helper)
        p = p / (jnp.linalg.norm(p) + 1e-30)
        q = jnp.cross(n, p)
        A, B, C = p @ D @ p, p @ D @ q, q @ D @ q      # A a^2 + 2 B a b + C b^2 = 0
        disc = B * B - A * C
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        qq = -(B + jnp.where(B >= 0, sq, -sq))          # stable roots: a/b = qq / A = C / qq
        use_a = jnp.abs(A) >= jnp.abs(C)
        for root in range(2):
            # Direction (alpha, beta) from whichever of A, C is larger (avoids dividing by ~0).
            r_ab = jnp.where(root == 0, qq, C) / jnp.where(root == 0, jnp.where(A == 0, 1e-30, A),
                                                          jnp.where(qq == 0, 1e-30, qq))
            r_ba = jnp.where(root == 0, qq, A) / jnp.where(root == 0, jnp.where(C == 0, 1e-30, C),
                                                          jnp.where(qq == 0, 1e-30, qq))
            alpha = jnp.where(use_a, r_ab, 1.0)
            beta = jnp.where(use_a, 1.0, r_ba)
            d = alpha * p + beta * q
            d = d * jnp.where(jnp.sum(d) < 0, -1.0, 1.0)
            den = d @ M_scale @ d
            k = jnp.sqrt(jnp.maximum(a_scale / jnp.maximum(den, 1e-30), 0.0))
            lam_k = k * d
            lams.append(lam_k)
            oks.append(ok_conic & (disc >= -1e-6 * (B * B + jnp.abs(A * C))) & (den > 0) & jnp.all(lam_k > 0))
    lam = jnp.stack(lams)                              # (4, 3)
    ok = jnp.stack(oks)

    pairs = ((0, 1, a12), (0, 2, a13), (1, 2, a23))

    def residuals(l):
        """|l_i y_i - l_j y_j|^2 - a_ij, formed from the difference vectors (not from the
        expanded quadratic, whose terms cancel badly in float32 for distant points) and the
        Jacobian rows d/dl."""
        f, J = [], []
        for i, j, a in pairs:
            d = l[i] * y[i] - l[j] * y[j]
            f.append(d @ d - a)
            row = jnp.zeros(3, dt).at[i].set(2.0 * d @ y[i]).at[j].set(-2.0 * d @ y[j])
            J.append(row)
        return jnp.stack(f), jnp.stack(J)

    def refine(l):
        for _ in range(REFINE):
            f, J = residuals(l)
            # 3x3 solve by the adjugate (closed form: batched LAPACK calls are slow on the CPU).
            c0, c1, c2 = jnp.cross(J[1], J[2]), jnp.cross(J[2], J[0]), jnp.cross(J[0], J[1])
            det = J[0] @ c0
            good = jnp.abs(det) > 1e-20
            step = (c0 * f[0] + c1 * f[1] + c2 * f[2]) / jnp.where(good, det, 1.0)
            cand = l - jnp.where(good, step, 0.0)
            f_new, _ = residuals(cand)
            better = good & jnp.all(jnp.isfinite(cand)) & (jnp.sum(f_new ** 2) < jnp.sum(f ** 2))
            l = jnp.where(better, cand, l)
        return l

    lam = jax.vmap(refine)(lam) * jnp.sqrt(scale)
    Bw, ok_w = _frame(X[0], X[1], X[2])

    def pose(l):
        Xc = l[:, None] * y
        Bc, ok_c = _frame(Xc[0], Xc[1], Xc[2])
        R = Bc @ Bw.T
        t = jnp.mean(Xc, axis=0) - R @ jnp.mean(X, axis=0)
        return R, t, ok_c

    R, t, ok_c = jax.vmap(pose)(lam)
    ok = ok & ok_c & ok_w & jnp.all(jnp.isfinite(R), axis=(1, 2)) & jnp.all(jnp.isfinite(t), axis=1)
    R = jnp.where(ok[:, None, None], R, jnp.eye(3, dtype=dt)[None])
    t = jnp.where(ok[:, None], t, 0.0)
    return R, t, ok


# ------------------------------------------------------------------------------------ RANSAC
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
        hyp = _draw_hypotheses(k, num, order, n_s, rays, X, preemptive_points)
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
    `ransac_pnp`); deterministic given the key, independent of the padding N."""
    dt, uv, X, K, valid = _prepare(uv, X, valid, K)
    N = uv.shape[0]
    if N < 3:  # static shape: nothing to sample
        H, P = 4 * num_hypotheses, min(preemptive_points, N)
        return PnPHypotheses(jnp.broadcast_to(jnp.eye(3, dtype=dt), (H, 3, 3)), jnp.zeros((H, 3), dt),
                             jnp.zeros(H, bool), jnp.zeros(P, jnp.int32))
    order, n_s, rays = _sampling_frame(uv, valid, K)
    return _draw_hypotheses(key, num_hypotheses, order, n_s, rays, X, preemptive_points)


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


def _draw_hypotheses(key, num, order, n_s, rays, X, preemptive_points) -> PnPHypotheses:
    """`num` minimal samples solved at once and the random subset (valid points) that ranks them."""
    k_sample, k_sub = jax.random.split(key)
    triples = order[_distinct_triples(k_sample, n_s, num)]
    Rs, ts, oks = jax.vmap(p3p)(rays[triples], X[triples])
    P = min(preemptive_points, X.shape[0])
    sub = order[jnp.minimum((jax.random.uniform(k_sub, (P,)) * n_s).astype(jnp.int32), n_s - 1)]
    return PnPHypotheses(Rs.reshape(-1, 3, 3), ts.reshape(-1, 3), oks.reshape(-1), sub)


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
    for _ in range(lo_rounds):
        r2, front = _squared_reprojection(R, t, K, X, uv)
        inl = valid & front & (r2 < thr2)
        R_new, t_new = _gauss_newton(R, t, K, X, uv, inl.astype(dt), lo_steps)
        c_new = _msac_cost(R_new, t_new, K, X, uv, valid, thr2)
        better = jnp.isfinite(c_new) & (c_new <= best_cost) & jnp.all(jnp.isfinite(R_new))
        R = jnp.where(better, R_new, R)
        t = jnp.where(better, t_new, t)
        best_cost = jnp.where(better, c_new, best_cost)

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
