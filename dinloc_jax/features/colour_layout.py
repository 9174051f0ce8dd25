"""A colour layout descriptor for retrieval: where the global descriptor and the VLAD of local
features see one bare wall like another, the wall's colour still tells rooms apart.

The photo is cut into `grid` x `grid` cells; each kept pixel votes for its cell and its colour bin
(R, G, B each quantised to `bins` levels). The descriptor is the square root of the share of kept
pixels in each (cell, colour) bin (Hellinger's kernel, as RootSIFT): unit L2 norm by
construction, so cosine similarity is the Bhattacharyya coefficient of the two histograms. Swain &
Ballard, "Color indexing", IJCV 1991; the spatial cells as MPEG-7's colour layout. Pure NumPy,
integer votes: the same on any CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class ColourError(ValueError):
    """A colour histogram asked with invalid settings or inputs."""


@dataclass(frozen=True)
class ColourConfig:
    bins: int = 8      # levels per channel (bins^3 colours)
    grid: int = 2      # cells per side (grid^2 cells)

    def __post_init__(self):
        if not 1 <= self.bins <= 256 or 256 % self.bins:
            raise ColourError(f"colour bins {self.bins}: must divide 256")
        if self.grid < 1:
            raise ColourError(f"colour grid {self.grid}: must be >= 1")

    @property
    def dim(self) -> int:
        return self.grid * self.grid * self.bins ** 3


def colour_histogram(rgb: np.ndarray, keep: np.ndarray | None = None, config: ColourConfig = ColourConfig()
                     ) -> np.ndarray:
    """(config.dim,) float32, unit norm: the Hellinger colour layout of `rgb` (H, W, 3) uint8 over
    the `keep` (H, W) bool pixels (all when None); all zeros when no pixel is kept (it then adds
    nothing to a similarity). Cell (gy, gx) holds rows [gy H / grid, (gy + 1) H / grid) and the
    same for columns; entries ordered cell-major, then R, G, B."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ColourError(f"colour_histogram: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    h, w = rgb.shape[:2]
    if keep is not None and np.shape(keep) != (h, w):
        raise ColourError(f"colour_histogram: keep {np.shape(keep)} does not fit the image {(h, w)}")
    b, g = config.bins, config.grid
    q = rgb.astype(np.int64) // (256 // b)
    colour = (q[..., 0] * b + q[..., 1]) * b + q[..., 2]
    cell = (np.arange(h) * g // h)[:, None] * g + (np.arange(w) * g // w)[None, :]
    code = cell * b ** 3 + colour
    if keep is not None:
        code = code[np.asarray(keep, bool)]
    counts = np.bincount(code.ravel(), minlength=config.dim).astype(np.float64)
    total = counts.sum()
    if total == 0:
        return np.zeros(config.dim, np.float32)
    return np.sqrt(counts / total).astype(np.float32)


def colour_histograms(images, config: ColourConfig = ColourConfig()) -> np.ndarray:
    """(N, config.dim) float32: `colour_histogram` of each (H, W, 3) uint8 image of the iterable."""
    rows = [colour_histogram(im, None, config) for im in images]
    return np.stack(rows) if rows else np.zeros((0, config.dim), np.float32)
