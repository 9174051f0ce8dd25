"""The Lambda Twist P3P solver in JAX (minimal absolute pose from three bearings and points).

It follows Persson & Nordberg, "Lambda Twist" (ECCV 2018): the three distance constraints are
combined into a degenerate conic (a real root gamma of a cubic), whose factorisation into two
lines gives up to four depth triplets; each is polished by Gauss-Newton on the constraints and
turned into a rotation by aligning orthonormal frames. RANSAC solves all minimal samples at
once (vmap), ranks them preemptively on a random point subset (Nister 2005), scores the best
few on all points with MSAC, and locally optimises the winner by Gauss-Newton on the inlier
reprojection error. Fixed shapes throughout; deterministic given the key.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

_EPS = 1e-12
REFINE = 4   # Gauss-Newton steps polishing each depth triplet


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
