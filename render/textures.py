"""Textures for walls, floors, furniture and objects: sRGB float32 arrays (H, W, 3) in [0, 1].

Photographs come from scikit-image's bundled data (no download); the rest are procedural
patterns (tiles, wood, bricks, books, posters, fabric). Every function is deterministic given
its `rng`.
"""

from __future__ import annotations

import numpy as np
import skimage.data
from skimage.transform import resize

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field",
          "immunohistochemistry", "stereo_motorcycle", "retina", "colorwheel")
GREY_PHOTOS = ("camera", "moon", "coins", "clock", "text", "page", "brick", "grass", "gravel")


def _as_rgb(img: np.ndarray) -> np.ndarray:
    img = img[0] if isinstance(img, tuple) else img
    img = np.asarray(img, dtype=np.float32)
    if img.max() > 1.0:
        img = img / 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img[..., :3])


def photo(name: str, size: int | None = 256) -> np.ndarray:
    """A scikit-image sample photograph as (H, W, 3) sRGB, longest side `size` px."""
    img = _as_rgb(getattr(skimage.data, name)())
    if size is not None:
        h, w = img.shape[:2]
        s = size / max(h, w)
        img = resize(img, (max(8, round(h * s)), max(8, round(w * s))), anti_aliasing=True)
    return img.astype(np.float32)


_PRINT_DECK: list[tuple[str, int, int]] = []   # (photo, cell row, cell col) not yet printed


def new_print_deck(rng: np.random.Generator) -> None:
    """Shuffles the deck of photograph regions `unique_print` draws from without replacement:
    each sample photograph split into 2 x 2 disjoint cells (72 regions). Called once a dataset."""
    _PRINT_DECK[:] = [(name, r, c) for name in PHOTOS + GREY_PHOTOS for r in range(2) for c in range(2)]
    order = rng.permutation(len(_PRINT_DECK))
    _PRINT_DECK[:] = [_PRINT_DECK[i] for i in order]


def unique_print(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A printed picture no other surface repeats (posters, box labels, TV screens): one of the
    72 disjoint regions of scikit-image's sample photographs (a 2 x 2 split of each), drawn
    without replacement, cropped to 75-100 % of the region at a random offset, flipped or not,
    with its own colour balance (per-channel gain and gamma; grey photographs tinted). Once the
    regions are used up, a procedural print (a textured colour field with rectangles and discs).
    Real buildings rarely hang the same picture twice; repeated prints make rooms alias."""
    if _PRINT_DECK:
        name, r, c = _PRINT_DECK.pop()
        img = photo(name, 512)
        h, w = img.shape[:2]
        hh, hw = h // 2, w // 2
        ch, cw = int(hh * rng.uniform(0.75, 1.0)), int(hw * rng.uniform(0.75, 1.0))
        y0 = r * hh + int(rng.integers(0, hh - ch + 1))
        x0 = c * hw + int(rng.integers(0, hw - cw + 1))
        img = img[y0:y0 + ch, x0:x0 + cw]
        if rng.random() < 0.5:
            img = img[:, ::-1]
        gain = rng.uniform(0.75, 1.25, 3) if name not in GREY_PHOTOS else rng.uniform(0.4, 1.0, 3)
        img = np.clip(img, 0, 1) ** rng.uniform(0.7, 1.4) * gain
    else:
        ch, cw = size, int(size * rng.uniform(0.6, 1.4))
        field = np.stack([_value_noise(rng, (ch, cw), int(rng.integers(2, 6))) for _ in range(3)], -1)
        img = 0.25 + 0.5 * field * rng.uniform(0.5, 1.0, 3)
        yy, xx = np.mgrid[0:ch, 0:cw]
        for _ in range(int(rng.integers(4, 12))):
            color = rng.random(3)
            cy, cx, r = rng.uniform(0, ch), rng.uniform(0, cw), rng.uniform(0.05, 0.3) * ch
            if rng.random() < 0.5:
                img[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = color
            else:
                img[int(max(0, cy - r)):int(cy + r), int(max(0, cx - r * rng.uniform(0.3, 2))):int(cx + r)] = color
        img = img * (0.8 + 0.4 * _value_noise(rng, (ch, cw), 48)[..., None])      # paper grain: keypoints
    h, w = img.shape[:2]
    scale = size / max(h, w)
    img = resize(np.ascontiguousarray(img), (max(8, round(h * scale)), max(8, round(w * scale))), anti_aliasing=True)
    return np.clip(img, 0, 1).astype(np.float32)


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Smooth noise in [0, 1] from a bilinearly upsampled random grid; tiles seamlessly."""
    grid = rng.random((cells, cells)).astype(np.float32)
    grid = np.pad(grid, ((0, 1), (0, 1)), mode="wrap")
    return resize(grid, (shape[0] + shape[0] // cells, shape[1] + shape[1] // cells), order=1)[
        : shape[0], : shape[1]
    ].astype(np.float32)


def plain(rng: np.random.Generator, color, size: int = 64, grain: float = 0.02) -> np.ndarray:
    """A flat colour with faint grain (textureless)."""
    n = _value_noise(rng, (size, size), 8) - 0.5
    return np.clip(np.asarray(color, np.float32) + grain * n[..., None], 0, 1)


def plaster(rng: np.random.Generator, color, size: int = 256, grain: float = 0.10) -> np.ndarray:
    """Painted plaster wall: a flat colour with a sponge-like stucco pattern (blobs of ~3 cm
    and ~12 cm on a 2 m tile), weak enough to stay a low-texture surface but, like a real
    wall seen from 1-3 m, not a perfectly blank one."""
    fine = _value_noise(rng, (size, size), 64) - 0.5
    coarse = _value_noise(rng, (size, size), 16) - 0.5
    n = grain * fine + 0.5 * grain * coarse
    return np.clip(np.asarray(color, np.float32) + n[..., None], 0, 1)


def tiles(rng: np.random.Generator, color, grout=(0.35, 0.35, 0.33), n: int = 4, size: int = 256) -> np.ndarray:
    """Square tiles with grout lines and slight per-tile colour variation."""
    n = int(n)
    step = size // n
    cell = np.minimum(np.arange(size) // step, n - 1)
    shade = 0.9 + 0.2 * rng.random((n, n)).astype(np.float32)
    img = np.asarray(color, np.float32)[None, None, :] * shade[cell[:, None], cell[None, :]][..., None]
    g = max(2, size // 64)
    for k in range(n):
        img[k * step:k * step + g] = grout
        img[:, k * step:k * step + g] = grout
    img += 0.04 * (_value_noise(rng, (size, size), 32) - 0.5)[..., None]
    return np.clip(img, 0, 1)


def wood(rng: np.random.Generator, base=(0.55, 0.36, 0.2), size: int = 256, planks: int = 4) -> np.ndarray:
    """Wooden planks: grain stripes modulated by noise, with dark joints between planks."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    warp = _value_noise(rng, (size, size), 6)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (18 * y + 3 * warp + 0.3 * _value_noise(rng, (size, size), 24)))
    plank = np.floor(y * planks)
    shade = 0.85 + 0.3 * rng.random(planks)[plank.astype(int)]
    v = (0.75 + 0.25 * rings) * shade
    img = np.asarray(base, np.float32) * v[..., None]
    joint = (y * planks) % 1.0 < 0.02
    img[joint] *= 0.4
    return np.clip(img, 0, 1)


def bricks(rng: np.random.Generator, color=(0.62, 0.28, 0.2), size: int = 256) -> np.ndarray:
    """Running-bond brick wall with mortar."""
    img = np.full((size, size, 3), 0.75, np.float32)
    rows, cols = 8, 4
    bh, bw = size // rows, size // cols
    for r in range(rows):
        off = (bw // 2) * (r % 2)
        for c in range(-1, cols + 1):
            x0, y0 = c * bw + off + 2, r * bh + 2
            x1, y1 = x0 + bw - 4, y0 + bh - 4
            xs, xe = max(0, x0), min(size, x1)
            if xe > xs:
                img[y0:y1, xs:xe] = np.asarray(color) * (0.8 + 0.35 * rng.random())
    img += 0.08 * (_value_noise(rng, (size, size), 64) - 0.5)[..., None]
    return np.clip(img, 0, 1)


def wallpaper(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Periodic decorative pattern (stripes and dots) in two random colours."""
    a, b = rng.uniform(0.3, 0.9, 3), rng.uniform(0.3, 0.9, 3)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    stripes = (np.sin(2 * np.pi * 6 * x) > 0.3).astype(np.float32)
    dots = ((((x * 6) % 1 - 0.5) ** 2 + ((y * 6) % 1 - 0.5) ** 2) < 0.05).astype(np.float32)
    m = np.clip(stripes + dots, 0, 1)[..., None]
    return (a * m + b * (1 - m)).astype(np.float32)


def carpet(rng: np.random.Generator, color, size: int = 256) -> np.ndarray:
    """Speckled carpet."""
    n = 0.6 * _value_noise(rng, (size, size), 64) + 0.4 * rng.random((size, size)).astype(np.float32)
    return np.clip(np.asarray(color, np.float32) * (0.7 + 0.6 * n[..., None]), 0, 1)


def books(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Rows of book spines of random widths and colours, for shelves."""
    img = np.zeros((size, size, 3), np.float32)
    rows = 4
    rh = size // rows
    for r in range(rows):
        x = 0
        img[r * rh:r * rh + 6] = (0.35, 0.25, 0.15)
        while x < size:
            w = int(rng.integers(6, 20))
            h = int(rng.integers(rh // 2, rh - 6))
            c = rng.uniform(0.1, 0.9, 3)
            img[(r + 1) * rh - h:(r + 1) * rh, x:x + w] = c
            img[(r + 1) * rh - h + h // 3:(r + 1) * rh - h + h // 3 + 3, x:x + w] = 1 - c
            x += w + 1
    return img


def fabric(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """Clothing/upholstery: a random colour check or stripe pattern."""
    a, b = rng.uniform(0.05, 0.9, 3), rng.uniform(0.05, 0.9, 3)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    k = int(rng.integers(3, 9))
    if rng.random() < 0.5:
        m = ((np.floor(x * k) + np.floor(y * k)) % 2)[..., None]
    else:
        m = (np.floor(y * k * 2) % 2)[..., None]
    img = a * m + b * (1 - m)
    img += 0.05 * (_value_noise(rng, (size, size), 32) - 0.5)[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def printed_box(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Cardboard with a printed photo label and tape: distinctive, so it matches across views."""
    img = carpet(rng, (0.62, 0.47, 0.3), size) * 0.3 + np.asarray((0.62, 0.47, 0.3)) * 0.7
    label = unique_print(rng, size // 2)
    h, w = label.shape[:2]
    y0, x0 = (size - h) // 2, (size - w) // 2
    img[y0:y0 + h, x0:x0 + w] = label
    img[size // 2 - 6:size // 2 + 6] = (0.8, 0.75, 0.6)
    return np.clip(img, 0, 1).astype(np.float32)


def framed(img: np.ndarray, frame=(0.1, 0.08, 0.06), border: int = 10) -> np.ndarray:
    """Adds a frame around a poster image."""
    out = np.pad(img, ((border, border), (border, border), (0, 0)))
    out[:border], out[-border:], out[:, :border], out[:, -border:] = frame, frame, frame, frame
    return out.astype(np.float32)


def screen(rng: np.random.Generator) -> np.ndarray:
    """A TV screen showing a photo, with a black bezel."""
    return framed(unique_print(rng, 256), frame=(0.03, 0.03, 0.03), border=8)


def srgb_to_linear(img: np.ndarray) -> np.ndarray:
    img = np.clip(img, 0, 1)
    return np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(img: np.ndarray) -> np.ndarray:
    img = np.clip(img, 0, 1)
    return np.where(img <= 0.0031308, img * 12.92, 1.055 * img ** (1 / 2.4) - 0.055).astype(np.float32)
