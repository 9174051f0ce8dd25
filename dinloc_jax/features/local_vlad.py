"""VLAD of a photo's local features over a codebook learned on the map: the second retrieval cue.

The global descriptor (one GeM vector of an ImageNet network) says what a photo looks like as a
whole; VLAD (Jégou et al., CVPR 2010) says which local patterns it holds: each local descriptor
is assigned to its nearest codeword and the residuals are summed per codeword, each block
L2-normalised (intra-normalisation, Arandjelović and Zisserman, "All about VLAD", CVPR 2013),
signed square root, L2-normalised. The codebook is k-means on the map's own database
descriptors (the dynamic ones left out), so it needs no download and no labels, and a query's
VLAD is made from the keypoints it already extracted for matching: with its dynamic keypoints
left out, a person in front of the camera does not enter it. Retrieval ranks by the sum of the
two cosine similarities (`localization.retrieval_training`).

Assignment is decided exactly where BLAS rounding could matter (`assign`) and similarities are
BLAS-free (`retrieval.cosine_similarity`), so a VLAD, and a ranking made from it, does not depend
on the CPU's BLAS kernels or thread count. Training uses BLAS products (it runs once; its result
is stored).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class VladError(ValueError):
    """A codebook cannot be learned or does not fit the descriptors (the message says which)."""


@dataclass(frozen=True)
class VladConfig:
    words: int = 64              # codewords (the VLAD has words x D dimensions)
    iterations: int = 20         # k-means rounds
    sample: int = 200_000        # database descriptors k-means runs on (drawn with `seed`)
    power: float = 0.5           # signed power normalisation
    seed: int = 0


@dataclass(frozen=True)
class VladCodebook:
    """centres (k, D) float32 unit vectors; `describe` turns local descriptors into a VLAD."""
    centres: np.ndarray
    power: float = 0.5

    def __post_init__(self):
        c = np.asarray(self.centres)
        if c.ndim != 2 or len(c) < 1 or not np.isfinite(c).all():
            raise VladError(f"VLAD codebook: centres {c.shape} must be (k, D), finite")

    @property
    def dim(self) -> int:
        return int(self.centres.size)

    def describe(self, desc: np.ndarray) -> np.ndarray:
        """Local descriptors (n, D) -> VLAD (k D,) float32, unit (all zeros for n = 0)."""
        return self.describe_many(desc, np.zeros(len(desc), np.int64), 1)[0]

    def describe_many(self, desc: np.ndarray, image: np.ndarray, count: int) -> np.ndarray:
        """VLADs (count, k D) float32 of descriptors (n, D) grouped by image (n,) int in [0, count)."""
        d = np.asarray(desc, np.float32)
        c = np.asarray(self.centres, np.float32)
        if d.ndim != 2 or (len(d) and d.shape[1] != c.shape[1]):
            raise VladError(f"VLAD: descriptors {d.shape} do not fit a codebook of {c.shape[1]}-D words")
        k, dim = c.shape
        sums = np.zeros((count * k, dim), np.float64)
        if len(d):
            key = np.asarray(image, np.int64) * k + assign(d, c)            # (image, word) of each descriptor
            order = np.argsort(key, kind="stable")
            cells, starts, counts = np.unique(key[order], return_index=True, return_counts=True)
            totals = np.add.reduceat(d[order].astype(np.float64), starts, axis=0)
            sums[cells] = totals - counts[:, None] * c[cells % k].astype(np.float64)   # sums of residuals
        sums = sums.reshape(count, k, dim)
        sums /= np.maximum(np.linalg.norm(sums, axis=2, keepdims=True), 1e-12)     # intra-normalisation
        flat = sums.reshape(count, -1)
        flat = np.sign(flat) * np.abs(flat) ** self.power
        flat /= np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-12)
        return flat.astype(np.float32)


AMBIGUOUS_GAP = 1e-3   # a BLAS float32 best-vs-second gap below this is decided again exactly


def assign(desc: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(n,) int64: the codeword of largest dot product with each unit descriptor (n, D) (unit
    centres (k, D)), ties to the lower index, the same on any CPU: a float32 BLAS product decides
    where the best word leads the second by >= AMBIGUOUS_GAP (BLAS rounding, ~1e-6 for unit
    vectors, cannot flip such a lead); the other rows are decided by fixed-order float64 sums."""
    d, c = np.asarray(desc, np.float32), np.asarray(centres, np.float32)
    if len(d) == 0:
        return np.zeros(0, np.int64)
    sim = d @ c.T
    out = np.argmax(sim, axis=1).astype(np.int64)
    if c.shape[0] > 1:
        top2 = -np.partition(-sim, 1, axis=1)[:, :2]
        rows = np.flatnonzero(top2[:, 0] - top2[:, 1] < AMBIGUOUS_GAP)
        if len(rows):
            out[rows] = _exact_assign(d[rows], c)
    return out


def _exact_assign(desc: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """`assign` by fixed-order float64 sums (no BLAS), first index on ties."""
    d, c = np.asarray(desc, np.float64), np.asarray(centres, np.float64)
    out = np.empty(len(d), np.int64)
    chunk = max(1, (1 << 22) // max(1, c.size))
    for s in range(0, len(d), chunk):
        out[s:s + chunk] = np.argmax((d[s:s + chunk, None, :] * c[None]).sum(-1), axis=1)
    return out


def learn_codebook(desc: np.ndarray, config: VladConfig = VladConfig()) -> VladCodebook:
    """Spherical k-means (cosine) on unit descriptors (n, D): `config.words` centres from a sample
    of `config.sample` drawn with `config.seed`, seeded by greedy k-means++ (Arthur and Vassilvitskii
    2007); an
    empty cluster keeps its centre. Raises `VladError` with fewer distinct descriptors than words."""
    x = np.asarray(desc, np.float32)
    if x.ndim != 2 or not np.isfinite(x).all():
        raise VladError(f"VLAD codebook: descriptors {x.shape} must be (n, D), finite")
    rng = np.random.default_rng(config.seed)
    if len(x) > config.sample:
        x = x[np.sort(rng.choice(len(x), config.sample, replace=False))]
    distinct = np.unique(x, axis=0)
    if len(distinct) < config.words:
        raise VladError(f"VLAD codebook: {len(distinct)} distinct descriptors, fewer than {config.words} words "
                        "(a map of more images is needed)")
    x64 = x.astype(np.float64)
    c = _kmeans_plus_plus(distinct.astype(np.float64), config.words, rng)
    for _ in range(config.iterations):
        a = np.argmax(x64 @ c.T, axis=1)
        sums = np.zeros_like(c)
        np.add.at(sums, a, x64)
        filled = np.bincount(a, minlength=len(c)) > 0
        c[filled] = sums[filled]
        c /= np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)
    return VladCodebook(c.astype(np.float32), config.power)


def _kmeans_plus_plus(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k seeds (k, D) among the distinct rows x (n, D): greedy k-means++ on squared Euclidean
    distance (each step draws 2 + ln k candidates in proportion to their distance from the nearest
    seed and keeps the one that lowers the total most)."""
    trials = 2 + int(np.log(k))
    seeds = [int(rng.integers(len(x)))]
    d2 = ((x - x[seeds[0]]) ** 2).sum(1)
    for _ in range(k - 1):
        cand = rng.choice(len(x), size=trials, p=d2 / d2.sum())
        options = [np.minimum(d2, ((x - x[c]) ** 2).sum(1)) for c in cand]
        best = int(np.argmin([o.sum() for o in options]))
        seeds.append(int(cand[best]))
        d2 = options[best]
    return x[seeds].copy()
