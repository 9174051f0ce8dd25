"""A retrieval head learned on the map: supervised whitening of the global descriptor.

The database images of a map, with their depth and poses, say exactly which pairs see the same
surface (`geometry.view_overlap`). `learn_whitening` turns that into a linear head over the
frozen GeM descriptor (Radenović, Tolias and Chum, "Fine-tuning CNN image retrieval with no
human annotation", TPAMI 2018, section 3.4): centre; whiten by the covariance of the differences
of *matching* pairs (what changes between two views of one place: viewpoint, lighting, people),
shrunk towards the identity; rotate to the principal axes of the differences of *non-matching*
pairs (what tells places apart) and keep the first `dim`; L2-normalise. Closed form in float64,
so it is deterministic (no keys, no iterations) and takes seconds.

Applying it (`RetrievalHead.apply`) sums products in a fixed order without BLAS, like
`retrieval.cosine_similarity`, so rankings do not depend on the CPU or its thread count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class RetrievalHeadError(ValueError):
    """The training data or the head's arrays are unusable (the message says which)."""


@dataclass(frozen=True)
class WhiteningConfig:
    positive_overlap: float = 0.5    # a pair matches when each sees >= this share of the other's view (mean of both)
    negative_overlap: float = 0.02   # ... and does not match below this share
    shrinkage: float = 1.0           # matching-pair covariance + shrinkage x its mean eigenvalue x I
    dim: int = 128                   # output dimensions


@dataclass(frozen=True)
class RetrievalHead:
    """mean (D,) and projection (D, d) float64: descriptor (D,) -> normalize((x - mean) @ projection)."""
    mean: np.ndarray
    projection: np.ndarray

    def __post_init__(self):
        m, p = np.asarray(self.mean), np.asarray(self.projection)
        fits = m.ndim == 1 and p.ndim == 2 and p.shape[0] == m.shape[0]
        if not fits or not (np.isfinite(m).all() and np.isfinite(p).all()):
            raise RetrievalHeadError(f"retrieval head: mean {m.shape} and projection {p.shape} do not fit "
                                     "(expected (D,) and (D, d), finite)")

    @property
    def dim(self) -> int:
        return int(self.projection.shape[1])

    def apply(self, desc: np.ndarray) -> np.ndarray:
        """Descriptors (Q, D) or (D,) -> unit vectors (Q, d) or (d,) float32, BLAS-free."""
        x = np.asarray(desc, np.float64)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.shape[1] != self.mean.shape[0]:
            raise RetrievalHeadError(f"retrieval head expects {self.mean.shape[0]}-D descriptors, got {x.shape[1]}")
        centred = x - self.mean
        out = np.empty((x.shape[0], self.dim), np.float64)
        chunk = max(1, (1 << 22) // self.projection.size)
        for s in range(0, len(x), chunk):            # fixed-order sums: (Q, D, 1) * (D, d) summed over D
            out[s:s + chunk] = (centred[s:s + chunk, :, None] * self.projection[None]).sum(1)
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
        out = out.astype(np.float32)
        return out[0] if single else out


def matching_pairs(overlaps: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs i < j (two (E,) int arrays) whose mean mutual overlap ((N, N), row i: the share of
    i's view that j sees) is >= threshold."""
    sym = (overlaps + overlaps.T) / 2
    i, j = np.nonzero(np.triu(sym >= threshold, 1))
    return i, j


def learn_whitening(desc: np.ndarray, overlaps: np.ndarray, config: WhiteningConfig = WhiteningConfig()
                    ) -> tuple[RetrievalHead, dict]:
    """The head from database descriptors (N, D) and their view overlaps (N, N); returns it and
    {"positive_pairs", "negative_pairs", "dim"}. Raises `RetrievalHeadError` with fewer than
    two matching or non-matching pairs, or a `dim` larger than D."""
    X = np.asarray(desc, np.float64)
    ov = np.asarray(overlaps, np.float64)
    N, D = X.shape
    if ov.shape != (N, N):
        raise RetrievalHeadError(f"overlaps {ov.shape} do not fit {N} descriptors")
    if not 1 <= config.dim <= D:
        raise RetrievalHeadError(f"dim {config.dim}: must be between 1 and the descriptor's {D}")
    ov = ov.copy()
    np.fill_diagonal(ov, 0.0)
    mean = X.mean(0)
    Xc = X - mean
    pi, pj = matching_pairs(ov, config.positive_overlap)
    if len(pi) < 2:
        raise RetrievalHeadError(f"only {len(pi)} database pairs overlap >= {config.positive_overlap}: too few "
                                 "to learn a retrieval head (a map of more, overlapping images is needed)")
    diff = Xc[pi] - Xc[pj]
    cs = diff.T @ diff / len(pi)
    cs += config.shrinkage * np.trace(cs) / D * np.eye(D)
    w, V = np.linalg.eigh(cs)
    whiten = (V * w ** -0.5) @ V.T
    # non-matching pairs: all pairs minus those that overlap at all, in closed form
    # sum over all i < j of d d^T = N X^T X - s s^T  (s = column sums of the centred X: 0)
    near_i, near_j = matching_pairs(ov, config.negative_overlap)
    total = N * (Xc.T @ Xc)
    dn = Xc[near_i] - Xc[near_j]
    far = total - dn.T @ dn
    num_far = N * (N - 1) // 2 - len(near_i)
    if num_far < 2:
        raise RetrievalHeadError("fewer than two database pairs with no overlap: cannot learn a retrieval head")
    cd = whiten.T @ (far / num_far) @ whiten
    w2, V2 = np.linalg.eigh((cd + cd.T) / 2)
    projection = whiten @ V2[:, ::-1][:, :config.dim]
    # a fixed sign per axis (eigenvectors are defined up to sign): the largest entry positive
    sign = np.sign(projection[np.abs(projection).argmax(0), np.arange(config.dim)])
    projection = projection * np.where(sign == 0, 1.0, sign)
    return RetrievalHead(mean, projection), {"positive_pairs": int(len(pi)), "negative_pairs": int(num_far),
                                             "dim": config.dim}
