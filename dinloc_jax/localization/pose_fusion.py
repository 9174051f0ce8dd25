"""Pose fusion: the verified candidates that agree with the selected one (PnP poses from neighbouring
database images, each with its own noise) averaged into one pose, weighted by their PnP inliers.

- `fuse_agreeing(R, t, weights, selected, radius_m, radius_deg)`: (R, t, how many were averaged).
"""

from __future__ import annotations

import numpy as np


def rotation_mean(R: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(3, 3) the weighted chordal mean of rotations R (N, 3, 3): the rotation nearest the weighted
    sum of the matrices (SVD projection, determinant +1)."""
    M = np.einsum("n,nij->ij", np.asarray(weights, np.float64), np.asarray(R, np.float64))
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def fuse_agreeing(R: np.ndarray, t: np.ndarray, weights: np.ndarray, selected: int, radius_m: float,
                  radius_deg: float) -> tuple[np.ndarray, np.ndarray, int]:
    """World-to-camera candidates R (C, 3, 3), t (C, 3) with weights (C,) >= 0 (PnP inliers): those
    whose camera centre is within `radius_m` of the `selected` candidate's and whose rotation is
    within `radius_deg` of it, averaged (rotation: weighted chordal mean; centre: weighted mean).
    Returns (R (3, 3), t (3,), the number averaged); the selected pose itself when it agrees with
    no other or the weights vanish."""
    R, t, w = np.asarray(R, np.float64), np.asarray(t, np.float64), np.asarray(weights, np.float64)
    C = -np.einsum("nji,nj->ni", R, t)
    Rs = R[selected]
    cos = np.clip((np.einsum("nij,ij->n", R, Rs) - 1.0) / 2.0, -1.0, 1.0)
    agree = (np.linalg.norm(C - C[selected], axis=1) <= radius_m) & (np.degrees(np.arccos(cos)) <= radius_deg)
    agree &= np.isfinite(C).all(1) & (w > 0)
    agree[selected] = True
    if agree.sum() < 2 or w[agree].sum() <= 0:
        return Rs, t[selected], 1
    Rm = rotation_mean(R[agree], w[agree])
    Cm = (C[agree] * w[agree, None]).sum(0) / w[agree].sum()
    return Rm, -Rm @ Cm, int(agree.sum())
