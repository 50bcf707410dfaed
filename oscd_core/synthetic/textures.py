"""Rich albedo textures for the synthetic sites (issue 3; METHOD.md §1 needs keypoints).

Textures are made from the real photos bundled with scikit-image (cropped, resized,
tinted) and from procedural generators (fractal noise, wood grain, stone cells, book
spines, floor tiles). All albedos lie in [ALBEDO_MIN, ALBEDO_MAX]: nothing is pure
black, so a recolour always changes the rendered colour.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)

ALBEDO_MIN, ALBEDO_MAX = 0.04, 0.9

# scikit-image sample images that load offline (checked with skimage 0.26)
GRAY_PHOTOS = ("brick", "grass", "gravel", "camera", "moon", "coins", "clock", "text", "page", "cell")
COLOR_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
                "colorwheel", "cat")


@functools.lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray:
    """A skimage sample photo as float32 H×W×3 in [0, 1]."""
    import skimage.data

    im = np.asarray(getattr(skimage.data, name)())
    if im.dtype == bool:
        im = im.astype(np.uint8) * 255
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=2)
    im = im[..., :3].astype(np.float32)
    return im / 255.0


def _crop_resize(im: np.ndarray, size: int, rng: np.random.Generator, min_frac: float = 0.6) -> np.ndarray:
    h, w = im.shape[:2]
    side = int(min(h, w) * rng.uniform(min_frac, 1.0))
    y0 = int(rng.integers(0, h - side + 1))
    x0 = int(rng.integers(0, w - side + 1))
    crop = np.ascontiguousarray(im[y0:y0 + side, x0:x0 + side])
    interp = cv2.INTER_AREA if side > size else cv2.INTER_CUBIC
    return cv2.resize(crop, (size, size), interpolation=interp)


def fractal_noise(size: int, rng: np.random.Generator, base: int = 4, octaves: int = 5,
                  persistence: float = 0.55) -> np.ndarray:
    """Fractal value noise in [0, 1], size×size."""
    out = np.zeros((size, size), np.float32)
    amp, total, cells = 1.0, 0.0, base
    for _ in range(octaves):
        grid = rng.random((cells + 1, cells + 1)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
        cells *= 2
        if cells > size:
            break
    out /= total
    lo, hi = np.percentile(out, [1, 99])
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0, 1)


def _palette(t: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Map t in [0, 1] through a piecewise-linear colour ramp (K×3)."""
    k = len(colors) - 1
    x = np.clip(t, 0, 1) * k
    i = np.minimum(x.astype(int), k - 1)
    f = (x - i)[..., None]
    return colors[i] * (1 - f) + colors[i + 1] * f


def _random_color(rng: np.random.Generator, sat: float = 0.6, val: tuple[float, float] = (0.35, 0.85)) -> np.ndarray:
    h = rng.random()
    s = rng.uniform(0.2, sat)
    v = rng.uniform(*val)
    rgb = cv2.cvtColor(np.array([[[h * 360, s, v]]], np.float32), cv2.COLOR_HSV2RGB)[0, 0]
    return rgb.astype(np.float32)


def _gray_photo(name: str, size: int, rng) -> np.ndarray:
    g = _crop_resize(_photo(name), size, rng)[..., 0]
    g = (g - g.min()) / max(float(g.max() - g.min()), 1e-6)
    c0, c1 = _random_color(rng, val=(0.1, 0.35)), _random_color(rng, val=(0.6, 0.95))
    return _palette(g, np.stack([c0, (c0 + c1) / 2 + rng.uniform(-0.1, 0.1, 3), c1]).astype(np.float32))


def _color_photo(name: str, size: int, rng) -> np.ndarray:
    im = _crop_resize(_photo(name), size, rng)
    if rng.random() < 0.5:
        im = im[..., rng.permutation(3)]
    return im * rng.uniform(0.8, 1.1, 3).astype(np.float32)


def _noise_tex(size: int, rng) -> np.ndarray:
    n = fractal_noise(size, rng, base=int(rng.integers(3, 9)))
    cols = np.stack([_random_color(rng) for _ in range(4)])
    return _palette(n, cols)


def _wood(size: int, rng) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    warp = fractal_noise(size, rng, base=3) * rng.uniform(2, 5)
    rings = 0.5 + 0.5 * np.sin((xx * rng.uniform(8, 20) + warp) * 2 * np.pi)
    grain = fractal_noise(size, rng, base=32, octaves=3)
    t = 0.65 * rings + 0.35 * grain
    base = np.array([rng.uniform(0.35, 0.6), rng.uniform(0.2, 0.38), rng.uniform(0.08, 0.2)], np.float32)
    return _palette(t, np.stack([base * 0.45, base, np.minimum(base * 1.5, 0.9)]))


def _stones(size: int, rng) -> np.ndarray:
    from scipy.spatial import cKDTree

    n = int(rng.integers(60, 160))
    pts = rng.random((n, 2)) * size
    yy, xx = np.mgrid[0:size, 0:size]
    q = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64)
    d, idx = cKDTree(pts).query(q, k=2)
    edge = np.clip((d[:, 1] - d[:, 0]) / 4.0, 0, 1).reshape(size, size)
    cols = np.stack([_random_color(rng, sat=0.35) for _ in range(n)])
    im = cols[idx[:, 0]].reshape(size, size, 3)
    shade = 0.75 + 0.25 * fractal_noise(size, rng, base=16, octaves=3)
    return (im * (0.35 + 0.65 * edge[..., None]) * shade[..., None]).astype(np.float32)


def _books(size: int, rng) -> np.ndarray:
    im = np.zeros((size, size, 3), np.float32)
    rows = int(rng.integers(3, 6))
    edges = np.linspace(0, size, rows + 1).astype(int)
    for r in range(rows):
        x = 0
        while x < size:
            w = int(rng.integers(size // 40 + 2, size // 12 + 4))
            top = edges[r] + int(rng.integers(2, max(3, (edges[r + 1] - edges[r]) // 4)))
            im[top:edges[r + 1] - 2, x:x + w] = _random_color(rng, sat=0.9)
            band = int(rng.integers(top, edges[r + 1] - 2))
            im[band:band + 3, x:x + w] *= 0.5
            x += w + int(rng.integers(0, 3))
        im[edges[r + 1] - 3:edges[r + 1]] = 0.25
    n = fractal_noise(size, rng, base=32, octaves=3)[..., None]
    return np.maximum(im, 0.08) * (0.8 + 0.4 * n)


def _tiles(size: int, rng) -> np.ndarray:
    k = int(rng.integers(4, 9))
    cell = size // k
    cols = np.stack([_random_color(rng, sat=0.3, val=(0.4, 0.85)) for _ in range(k * k)])
    yy, xx = np.mgrid[0:size, 0:size]
    idx = np.minimum(yy // cell, k - 1) * k + np.minimum(xx // cell, k - 1)
    im = cols[idx]
    grout = ((yy % cell) < 2) | ((xx % cell) < 2)
    im[grout] = 0.2
    n = fractal_noise(size, rng, base=24, octaves=4)[..., None]
    return im * (0.7 + 0.5 * n)


GENERATORS = {
    "noise": _noise_tex,
    "wood": _wood,
    "stones": _stones,
    "books": _books,
    "tiles": _tiles,
}


def make_texture(kind: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """One texture, float32 size×size×3 within [ALBEDO_MIN, ALBEDO_MAX].

    `kind` is a generator name (`noise`, `wood`, `stones`, `books`, `tiles`),
    `photo:<name>` (a colour photo) or `gray:<name>` (a grey photo, tinted)."""
    if kind.startswith("photo:"):
        im = _color_photo(kind[6:], size, rng)
    elif kind.startswith("gray:"):
        im = _gray_photo(kind[5:], size, rng)
    else:
        im = GENERATORS[kind](size, rng)
    return np.clip(im, ALBEDO_MIN, ALBEDO_MAX).astype(np.float32)


@dataclass(frozen=True)
class TextureBank:
    """Named textures (power-of-two squares). The index of a texture is its id."""

    names: tuple[str, ...]
    images: tuple[np.ndarray, ...]

    def index(self, name: str) -> int:
        return self.names.index(name)


class TextureBankBuilder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.names: list[str] = []
        self.images: list[np.ndarray] = []

    def add(self, kind: str, size: int = 256) -> int:
        self.images.append(make_texture(kind, size, self.rng))
        self.names.append(f"{len(self.names):02d}:{kind}")
        return len(self.names) - 1

    def build(self) -> TextureBank:
        return TextureBank(tuple(self.names), tuple(self.images))


OBJECT_KINDS = tuple(GENERATORS) + tuple(f"gray:{n}" for n in GRAY_PHOTOS) + tuple(f"photo:{n}" for n in COLOR_PHOTOS)
