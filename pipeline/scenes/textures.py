"""Procedural textures (numpy + OpenCV), deterministic from a numpy Generator.

The mix matters more than realism: flat paint and ceilings have no texture at all, tiles and
wallpaper repeat, books, posters and rugs are unique and feature-rich.
"""

from __future__ import annotations

import string

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, shape: int | tuple[int, int], octaves: tuple[int, ...] = (4, 8, 16, 32, 64)) -> np.ndarray:
    """Multi-octave value noise in [0, 1], float32; ``octaves`` are cells across the longer side."""
    h, w = (shape, shape) if isinstance(shape, int) else shape
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for cells in octaves:
        gh, gw = max(2, round(cells * h / max(h, w))), max(2, round(cells * w / max(h, w)))
        out += amp * cv2.resize(rng.random((gh, gw)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.6
    out /= total
    return np.clip((out - out.min()) / max(float(np.ptp(out)), 1e-6), 0, 1)


def _tint(gray: np.ndarray, lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    return (lo + gray[..., None] * (hi - lo)).clip(0, 255).astype(np.uint8)


def _octaves(h: int, w: int, ppm: float, sizes_m: tuple[float, ...]) -> tuple[int, ...]:
    """Noise octaves given as feature sizes in metres, for a texture of h x w pixels at ppm pixels/metre."""
    span_m = max(h, w) / ppm
    return tuple(max(2, int(span_m / s)) for s in sizes_m)


# Surface textures cover a whole wall or floor (h x w pixels at ppm pixels per metre), so that
# nothing repeats by accident; what repeats does so by design (tiles, stripes, brick).
def wood(rng: np.random.Generator, h: int, w: int, ppm: float = 128) -> np.ndarray:
    """Planks along x with grain and knots: feature-rich but self-similar."""
    n = value_noise(rng, (h, w), _octaves(h, w, ppm, (1.0, 0.4, 0.15, 0.05, 0.02)))
    y = np.arange(h, dtype=np.float32)[:, None] / ppm
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (y / 0.03 + 5 * n))
    plank_w = rng.uniform(0.12, 0.22)
    row = (y[:, 0] / plank_w).astype(int)
    shade = rng.uniform(0.6, 1.0, row.max() + 1).astype(np.float32)[row][:, None]
    g = (0.5 * grain + 0.5 * n) * shade
    g[(y[:, 0] % plank_w) < 2.0 / ppm] = 0  # gaps between planks
    for k in range(row.max() + 1):  # staggered plank ends
        for x in rng.uniform(0, w, max(1, int(w / ppm / 1.2))):
            g[(row == k), int(x) : int(x) + 2] = 0
    base = rng.uniform([90, 50, 20], [170, 110, 60])
    return _tint(np.clip(g, 0, 1), base * 0.45, base * 1.3)


def tiles(rng: np.random.Generator, h: int, w: int, ppm: float = 128, tile_m: float = 0.3) -> np.ndarray:
    """A regular tile grid with grout: the repetitive pattern that confuses matching."""
    c1 = rng.uniform(150, 240, 3)
    c2 = c1 * rng.uniform(0.6, 0.9)
    yy, xx = np.mgrid[0:h, 0:w] / (tile_m * ppm)
    checker = ((yy.astype(int) + xx.astype(int)) % 2 == 0)[..., None]
    img = np.where(checker, c1, c2).astype(np.float32)
    grout = (np.minimum(yy % 1, xx % 1) * tile_m * ppm) < 2
    img[grout] = (60, 60, 60)
    img *= (0.95 + 0.05 * value_noise(rng, (h, w), _octaves(h, w, ppm, (0.2, 0.05))))[..., None]
    return img.clip(0, 255).astype(np.uint8)


def carpet(rng: np.random.Generator, h: int, w: int, ppm: float = 128) -> np.ndarray:
    base = rng.uniform(60, 200, 3)
    return _tint(value_noise(rng, (h, w), _octaves(h, w, ppm, (0.5, 0.2, 0.08, 0.03))), base * 0.6, base * 1.2)


def wallpaper(rng: np.random.Generator, h: int, w: int, ppm: float = 160) -> np.ndarray:
    """Stripes and diamonds on a fixed period: high-contrast and periodic by design."""
    bg = rng.uniform(150, 230, 3)
    fg = (bg * rng.uniform(0.4, 0.7)).tolist()
    img = np.full((h, w, 3), bg, np.float32)
    period = int(rng.uniform(0.25, 0.4) * ppm)
    for x in range(0, w, period):
        img[:, x : x + period // 6] = fg
        for y in range(period // 2, h, period):
            cx = x + period // 2
            pts = np.array([[cx, y - period // 3], [cx + period // 4, y], [cx, y + period // 3], [cx - period // 4, y]], np.int32)
            cv2.fillPoly(img, [pts], fg)
    return img.clip(0, 255).astype(np.uint8)


def plaster(rng: np.random.Generator, h: int, w: int, ppm: float = 160) -> np.ndarray:
    """Mottled, hand-finished plaster: weak but stable texture (what scanned 'plain' walls look like)."""
    base = rng.uniform(150, 235, 3)
    n = value_noise(rng, (h, w), _octaves(h, w, ppm, (1.0, 0.4, 0.15, 0.06, 0.025)))
    img = _tint(n, base * 0.78, base * 1.08).astype(np.float32)
    for _ in range(int(rng.integers(40, 80) * h * w / ppm**2)):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, c, int(rng.integers(2, 7)), (base * rng.uniform(0.55, 0.85)).tolist(), -1, cv2.LINE_AA)
    return img.clip(0, 255).astype(np.uint8)


def brick(rng: np.random.Generator, h: int, w: int, ppm: float = 160) -> np.ndarray:
    """Running-bond brick with per-brick colour: semi-regular."""
    img = np.full((h, w, 3), rng.uniform(170, 210, 3), np.float32)
    bh, bw = int(0.075 * ppm), int(0.23 * ppm)
    base = rng.uniform([120, 40, 30], [190, 90, 70])
    for r in range(h // bh + 1):
        off = (bw // 2) * (r % 2)
        for x0 in range(-bw + off, w, bw):
            cv2.rectangle(img, (x0 + 2, r * bh + 2), (x0 + bw - 3, r * bh + bh - 3), (base * rng.uniform(0.7, 1.2)).tolist(), -1)
    img *= (0.85 + 0.3 * value_noise(rng, (h, w), _octaves(h, w, ppm, (0.3, 0.1, 0.04))))[..., None]
    return img.clip(0, 255).astype(np.uint8)


def floral(rng: np.random.Generator, h: int, w: int, ppm: float = 160) -> np.ndarray:
    """Wallpaper with scattered, irregular motifs: textured, never periodic."""
    bg = rng.uniform(140, 235, 3)
    img = np.full((h, w, 3), bg, np.float32)
    for _ in range(int(rng.integers(25, 45) * h * w / ppm**2)):
        col = (bg * rng.uniform(0.3, 0.8)).tolist()
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        r = int(rng.integers(4, 18))
        if rng.random() < 0.5:
            cv2.circle(img, c, r, col, -1, cv2.LINE_AA)
        else:
            cv2.ellipse(img, c, (r, r // 2 + 1), float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        if rng.random() < 0.5:
            q = tuple(int(v) for v in np.asarray(c) + rng.integers(-30, 30, 2))
            cv2.line(img, c, q, col, 2, cv2.LINE_AA)
    return img.clip(0, 255).astype(np.uint8)


def _random_text(rng: np.random.Generator, n: int) -> str:
    letters = string.ascii_uppercase + string.digits
    return "".join(letters[i] for i in rng.integers(0, len(letters), n))


def poster(rng: np.random.Generator, size: int = 384) -> np.ndarray:
    """A unique composition of shapes and text: the feature-rich landmark of a wall."""
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = rng.integers(0, 255, 3)
    for _ in range(rng.integers(12, 24)):
        col = tuple(int(c) for c in rng.integers(0, 255, 3))
        kind = rng.integers(0, 4)
        p = rng.integers(0, size, 2)
        if kind == 0:
            cv2.circle(img, tuple(int(v) for v in p), int(rng.integers(8, size // 5)), col, -1, cv2.LINE_AA)
        elif kind == 1:
            q = p + rng.integers(10, size // 3, 2)
            cv2.rectangle(img, tuple(int(v) for v in p), tuple(int(v) for v in q), col, -1)
        elif kind == 2:
            q = rng.integers(0, size, 2)
            cv2.line(img, tuple(int(v) for v in p), tuple(int(v) for v in q), col, int(rng.integers(2, 9)), cv2.LINE_AA)
        else:
            pts = rng.integers(0, size, (3, 2)).astype(np.int32)
            cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
    for _ in range(rng.integers(2, 5)):
        col = tuple(int(c) for c in rng.integers(0, 255, 3))
        org = (int(rng.integers(0, size // 2)), int(rng.integers(20, size)))
        cv2.putText(
            img,
            _random_text(rng, int(rng.integers(3, 8))),
            org,
            cv2.FONT_HERSHEY_SIMPLEX,
            float(rng.uniform(0.6, 1.6)),
            col,
            int(rng.integers(1, 4)),
            cv2.LINE_AA,
        )
    return img


def book_spines(rng: np.random.Generator, width: int = 512, height: int = 128) -> np.ndarray:
    """A row of books: varied widths, colours, bands and titles."""
    img = np.zeros((height, width, 3), np.uint8)
    x = 0
    while x < width:
        w = min(int(rng.integers(10, 34)), width - x)
        col = rng.integers(20, 235, 3)
        top = int(rng.integers(0, height // 4))
        img[top:, x : x + w] = col
        for _ in range(rng.integers(0, 3)):
            y = int(rng.integers(top, height - 6))
            img[y : y + int(rng.integers(2, 7)), x : x + w] = rng.integers(0, 255, 3)
        if w > 16:
            txt = np.zeros((w, height - top, 3), np.uint8)
            txt[:] = col
            cv2.putText(txt, _random_text(rng, 4), (2, w - 4), cv2.FONT_HERSHEY_PLAIN, 0.9, tuple(int(c) for c in 255 - col), 1)
            img[top:, x : x + w] = np.rot90(txt)[: height - top, :w]
        img[:, x : x + 1] = 0
        x += w
    return img


def fabric(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    base = rng.uniform(40, 200, 3)
    return _tint(value_noise(rng, size, (16, 32, 64)), base * 0.85, base * 1.1)


def rug(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Bordered rug with a random geometric field: a feature-rich patch on the floor."""
    img = poster(rng, size)
    b = size // 12
    col = tuple(int(c) for c in rng.integers(0, 255, 3))
    cv2.rectangle(img, (b, b), (size - b, size - b), col, b // 2)
    return img
